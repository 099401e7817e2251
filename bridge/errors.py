"""Errors mapped to exit codes at the CLI boundary."""


class MavattError(Exception):
    """Base of mavatt's errors; the CLI prints its message on one line."""

    exit_code = 2


class InputError(MavattError):
    """An input file or stream is missing, unreadable or holds no usable data."""


class ConfigError(MavattError):
    """Bad usage: an invalid option, value or calibration file."""


class TransportError(MavattError):
    """A link could not be opened or was lost."""
