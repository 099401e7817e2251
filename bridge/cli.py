"""The ``mavatt`` command line: argparse subcommands mapped to exit codes.

Exit codes: 0 success; 2 bad usage or unreadable/invalid input (one line on
stderr, no traceback); 1 unexpected internal error.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from bridge.errors import MavattError

logger = logging.getLogger(__name__)

# Subcommand → (module, one-line help). Modules are imported only when needed: each pulls in
# heavy libraries (numba, scipy, statsmodels, pandas), and a command needs only its own.
COMMANDS = {
    "replay": ("bridge.replay.command",
               "estimate the attitude from logs post-flight and compare it with the vehicle's"),
    "serve": ("bridge.live.serve", "the live bridge: route vehicle ↔ ground stations and add our attitude"),
    "calib": ("bridge.calib_cmd", "fit the gyro error model from the stationary parts of a log"),
    "sim": ("bridge.sim.command", "a simulated vehicle with an MPU-9250-like IMU, to a tlog or live"),
}


def _module(name: str):
    return importlib.import_module(COMMANDS[name][0])


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``only``, just that subcommand's options are built (and imported)."""
    parser = argparse.ArgumentParser(
        prog="mavatt",
        description="MAVLink attitude service: estimates a vehicle's attitude from its IMU "
        "(Wei et al. 2018) and re-emits it as ATTITUDE_QUATERNION.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=help_text)
            continue
        module = _module(name)
        module.add_arguments(sub.add_parser(name, help=help_text, description=module.__doc__,
                                            formatter_class=argparse.RawDescriptionHelpFormatter))
    return parser


def _command_in(argv: Sequence[str]) -> str | None:
    """The subcommand named in argv (the first argument that is one), if any."""
    return next((a for a in argv if a in COMMANDS), None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = _command_in(argv)
    parser = build_parser(only=command or "")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
        format="mavatt: %(message)s",
        stream=sys.stderr,
    )
    try:
        from bridge.compile_notice import compile_notice

        with compile_notice(logger.info):  # a machine's first run compiles the kernels: say so
            return int(_module(args.command).run(args) or 0)
    except MavattError as exc:
        print(f"mavatt {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"mavatt {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception:  # the boundary: anything unexpected is an internal error (exit 1)
        logger.exception("internal error")
        return 1
