"""The ``mavatt`` command line: argparse subcommands mapped to exit codes.

Exit codes: 0 success; 2 bad usage or unreadable/invalid input (one line on
stderr, no traceback); 1 unexpected internal error.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from bridge import calib_cmd, replay, serve, sim
from bridge.errors import MavattError

logger = logging.getLogger(__name__)

COMMANDS = {"replay": replay, "sim": sim, "serve": serve, "calib": calib_cmd}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mavatt",
        description="MAVLink attitude service: estimates a vehicle's attitude from its IMU "
        "(Wei et al. 2018) and re-emits it as ATTITUDE_QUATERNION.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        module.add_arguments(sub.add_parser(name, help=module.HELP, description=module.__doc__,
                                            formatter_class=argparse.RawDescriptionHelpFormatter))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
        format="mavatt: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(COMMANDS[args.command].run(args) or 0)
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
