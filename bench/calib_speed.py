"""Time `mavatt calib` on a 10-minute 1 kHz stationary log, against pymavlink's read loop.

Makes the log with the simulator (MPU-9250 model, RAW_IMU, 600 000 samples plus the
truth messages, ~76 MB) in a temporary directory, then times, in this process:

* ``mavatt calib LOG -o calib.toml --report calib.json`` end to end (read, fit, write),
  split into reading the log (bridge.logs.logscan) and the calibration itself;
* the baseline: pymavlink's ``mavutil`` message loop reading the same file and doing
  nothing with the messages (what any pymavlink script pays before its own work).

Usage:  python bench/calib_speed.py [--duration 600] [--rate-hz 1000] [--imu raw_imu]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge import cli  # noqa: E402
from bridge.logs import logscan  # noqa: E402
from bridge.sim import command as sim  # noqa: E402
from bridge.sim import simulation as simu  # noqa: E402


def pymavlink_loop_s(path: Path) -> tuple[float, int]:
    from pymavlink import mavutil

    start = time.perf_counter()
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    n = 0
    while conn.recv_msg() is not None:
        n += 1
    return time.perf_counter() - start, n


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="seconds of rest (default: 600)")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="IMU rate (default: 1000)")
    parser.add_argument("--imu", default="raw_imu", choices=("raw_imu", "highres_imu"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "stationary.tlog"
        t0 = time.perf_counter()
        motion = simu.stationary(args.duration, args.rate_hz)
        meas = simu.measure(motion, simu.ImuErrorModel.mpu9250(), args.seed)
        sim.write_tlog(log, motion, meas, imu=args.imu)
        size_mb = log.stat().st_size / 1e6
        print(f"log: {args.duration:g} s at {args.rate_hz:g} Hz {args.imu.upper()}, {len(motion.t_usec)} samples, "
              f"{size_mb:.0f} MB (made in {time.perf_counter() - t0:.1f} s)")

        t0 = time.perf_counter()
        logscan.scan(log)
        scan_s = time.perf_counter() - t0

        out = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(out):
            rc = cli.main(["calib", str(log), "-o", str(Path(tmp) / "calib.toml"),
                           "--report", str(Path(tmp) / "calib.json")])
        calib_s = time.perf_counter() - t0
        if rc != 0:
            print(out.getvalue())
            print(f"mavatt calib failed with exit code {rc}")
            return 1
        loop_s, n_msgs = pymavlink_loop_s(log)
    print(f"mavatt calib, end to end:          {calib_s:6.1f} s  (reading the log {scan_s:.1f} s, "
          f"calibration {calib_s - scan_s:.1f} s)")
    print(f"pymavlink mavutil loop, read only: {loop_s:6.1f} s  ({n_msgs} messages)")
    print(f"ratio calib / pymavlink read:      {calib_s / loop_s:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
