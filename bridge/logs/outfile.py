"""An output file, from open to its end: OS errors as one line, and the partial file removed
when the work that writes it fails (the tlog writer, and every replay sink — CSV, tlog, MCAP,
plot — ends its file this way)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import BinaryIO

from bridge.errors import MavattError


class OutputFile:
    """A binary output file: every OS error becomes ``MavattError("cannot write PATH: reason")``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        try:
            self._f: BinaryIO | None = open(self.path, "wb")
        except OSError as exc:
            raise self._error(exc) from exc

    def _error(self, exc: OSError) -> MavattError:
        return MavattError(f"cannot write {self.path}: {exc.strerror or exc}")

    def write(self, data) -> None:
        """Append ``data`` (bytes or any buffer)."""
        if self._f is None:
            raise ValueError(f"write to closed {self.path}")
        try:
            self._f.write(data)
        except OSError as exc:
            raise self._error(exc) from exc

    def write_all(self, pieces: Iterator) -> None:
        """Append each buffer of ``pieces`` in turn."""
        for piece in pieces:
            self.write(piece)

    def close(self) -> None:
        """Flush and close (idempotent)."""
        f, self._f = self._f, None
        if f is not None:
            try:
                f.close()
            except OSError as exc:
                raise self._error(exc) from exc

    def discard(self) -> None:
        """Close without raising and remove the file."""
        f, self._f = self._f, None
        if f is not None:
            try:
                f.close()
            except OSError:
                pass
        remove_partial(self.path)


def remove_partial(path: str) -> None:
    """Remove the output ``path`` of a failed replay when it is a regular file (never a device
    such as /dev/null), silently."""
    try:
        if os.path.isfile(path):
            os.remove(path)
    except OSError:
        pass


def finish_output(out: OutputFile | None, summary: dict | None) -> None:
    """Close ``out`` after a replay; remove it when the replay failed (``summary`` None)."""
    if out is None:
        return
    if summary is None:
        out.discard()
        return
    try:
        out.close()
    except MavattError:
        out.discard()
        raise
