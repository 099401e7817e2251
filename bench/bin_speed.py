"""Time `mavatt replay` on an ArduPilot DataFlash .bin against pymavlink's DFReader loop, same run.

Times, in this process, on the same file:

* ``mavatt replay LOG.bin`` end to end (read, estimate, summary; through ``bridge.cli.main``),
  and, apart, only reading it (``bridge.logs.logscan.scan_any``: the vectorized DataFlash reader);
* the baseline: pymavlink's ``DFReader_binary`` message loop (``recv_msg`` until the end), doing
  nothing with the messages — what any DFReader script pays before its own work.

The default log is the shared SITL flight (20 MB, 186 s, IMU at 400 Hz on two instances).
``--copies N`` concatenates N copies into a temporary file for a longer log (each copy after the
first is a flight-controller reboot to mavatt: time jumps back).

Usage:  python bench/bin_speed.py [LOG.bin] [--copies N] [--mode fused|paper]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bridge import cli  # noqa: E402
from bridge.logs import logscan  # noqa: E402

DEFAULT = REPO / ".." / "shared" / "data" / "sitl" / "sitl_copter_flight.bin"


def dfreader_loop_s(path: Path) -> tuple[float, int]:
    from pymavlink import DFReader

    start = time.perf_counter()
    log = DFReader.DFReader_binary(str(path))
    n = 0
    while log.recv_msg() is not None:
        n += 1
    return time.perf_counter() - start, n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", nargs="?", default=str(DEFAULT), help="DataFlash .bin (default: the shared SITL flight)")
    p.add_argument("--copies", type=int, default=1, help="concatenate N copies for a longer log")
    p.add_argument("--mode", default="fused", help="replay --mode")
    args = p.parse_args(argv)
    src = Path(args.log)
    if not src.is_file():
        print(f"{src}: not found", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        path = src
        if args.copies > 1:
            path = Path(tmp) / "long.bin"
            data = src.read_bytes()
            with open(path, "wb") as f:
                for _ in range(args.copies):
                    f.write(data)
        size_mb = path.stat().st_size / 1e6

        start = time.perf_counter()
        log = logscan.scan_any(path)
        read_s = time.perf_counter() - start
        samples = sum(len(s.t_usec) for s in log.streams.values())
        del log

        out = io.StringIO()
        start = time.perf_counter()
        with contextlib.redirect_stdout(out):
            rc = cli.main(["replay", str(path), "--mode", args.mode, "--no-progress"])
        replay_s = time.perf_counter() - start
        if rc != 0:
            print(f"mavatt replay failed ({rc})", file=sys.stderr)
            return 1

        df_s, n_msgs = dfreader_loop_s(path)

    print(f"log: {path.name if args.copies == 1 else f'{args.copies} x {src.name}'}, {size_mb:.1f} MB, "
          f"{n_msgs} messages, {samples} IMU samples (all instances)")
    print(f"DFReader message loop (pymavlink):        {df_s:8.2f} s")
    print(f"mavatt read only (logscan.scan_any):      {read_s:8.2f} s   {df_s / read_s:6.1f}x faster than DFReader")
    print(f"mavatt replay end to end (--mode {args.mode}): {replay_s:8.2f} s   "
          f"ratio DFReader/replay = {df_s / replay_s:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
