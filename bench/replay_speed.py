"""Replay speed (SPEC §7): ``mavatt replay`` end to end against pymavlink's message loop.

Generates two simulated flights with ``bridge.sim.simulation`` + ``bridge.sim.command.write_tlog``
(RAW_IMU at 1 kHz, HIL_STATE_QUATERNION per sample, GPS_RAW_INT at 5 Hz, HEARTBEAT and
SYSTEM_TIME at 1 Hz, one PARAM_VALUE):
a long one (default 1000 s ≈ 1 M IMU samples, 2 M records, 130 MB) and one 4× shorter, in a
temporary directory. Then, each in its own child process, timed from start to exit (Python
start-up and imports included), with its peak RSS from ``os.wait4``:

* ``pymavlink``: ``mavutil.mavlink_connection(path)`` and ``recv_match(type='RAW_IMU')``
  until None — the bare loop that reads the IMU, nothing else;
* ``scan``: ``bridge.logs.logscan.scan`` only (read, frame, CRC-check, decode, all of it kept in
  memory as calib uses it; replay streams instead);
* ``paper`` / ``fused`` / ``aided``: ``python -m bridge replay LOG -o out.csv --mode MODE --no-progress``
  (aided: the GNSS-aided filter on the receiver's fixes; fused and paper do not read them);
  and ``fused`` / ``aided`` with ``--smooth`` (the log read twice, a backward pass between).

A first ``fused`` run on the short log with an empty numba cache (``NUMBA_CACHE_DIR``) gives
the one-time compile cost. Memory flat in the number of runs: the long log ``--runs`` times end
to end (each copy a flight-controller reboot to mavatt), replayed in each mode, its peak RSS
against the long log's (goal: within 10 %). From the two lengths, each command's time is split into a fixed
part (start-up, imports, loading the compiled kernels) and a cost per sample; the ratio of the
per-sample costs is what the speed-up tends to on ever longer logs. Usage::

    python bench/replay_speed.py [--duration-s 1000] [--runs 10] [--keep DIR]
    python bench/replay_speed.py --sitl-copies 40    # SITL's telemetry mix, ~1 M samples
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PYMAVLINK_LOOP = """
import sys
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1])
n = 0
while m.recv_match(type='RAW_IMU') is not None:
    n += 1
print(n)
"""
SCAN_ONLY = """
import sys
from bridge.logs import logscan
log = logscan.scan(sys.argv[1])
print(sum(len(s.t_usec) for s in log.streams.values()))
"""


GENERATE = """
import sys
from bridge.sim import simulation
from bridge.sim.command import write_tlog
duration_s, seed = float(sys.argv[2]), 7
motion = simulation.flight(duration_s, 1000.0, seed)
meas = simulation.measure(motion, simulation.ImuErrorModel.mpu9250(), seed)
gnss = simulation.measure_gnss(motion, simulation.GnssReceiverParams(), seed)
print(write_tlog(sys.argv[1], motion, meas, imu="raw_imu", armed=True, gnss=gnss))
"""


# the replays timed: each mode, and the smoothers (non-causal: the log read twice, a backward pass between)
REPLAYS = (("--mode", "paper"), ("--mode", "fused"), ("--mode", "aided"), ("--mode", "fused", "--smooth"),
           ("--mode", "aided", "--smooth"))
SITL_TLOG = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sitl" / "sitl_copter_flight.tlog"
COUNT_RAW_IMU = """
import sys
from bridge.logs import logscan
print(len(logscan.scan(sys.argv[1]).streams[(1, "raw_imu")].t_usec))
"""


def concatenate(source: Path, copies: int, path: Path) -> None:
    """``copies`` of ``source`` end to end, streamed (this process must stay small: see :func:`generate`)."""
    with open(path, "wb") as f:
        for _ in range(copies):
            with open(source, "rb") as src:
                shutil.copyfileobj(src, f, 1 << 20)


def generate(path: Path, duration_s: float) -> None:
    """Write a simulated 1 kHz RAW_IMU flight of ``duration_s`` (seed 7), in a child process:
    a child's peak RSS starts from its parent's at fork, so this process must stay small."""
    subprocess.run([sys.executable, "-c", GENERATE, str(path), str(duration_s)], check=True,
                   stdout=subprocess.DEVNULL)


def run_child(argv: list[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    """Run a child to completion: (wall time s, its own peak RSS MiB from ``os.wait4``).
    Raises on a non-zero exit."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    elapsed = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if proc.stderr:
        proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {err.strip()[-500:]}")
    return elapsed, usage.ru_maxrss / 1024.0  # Linux: KiB


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=1000.0, help="long log's length (s at 1 kHz)")
    parser.add_argument("--runs", type=int, default=10, metavar="N",
                        help="the memory rows: the long log N times end to end (0: none)")
    parser.add_argument("--keep", metavar="DIR", help="write the logs here and keep them (default: a temp dir)")
    parser.add_argument("--sitl-copies", type=int, metavar="N",
                        help="instead of the simulated flight: N copies (and N/4) of the shared ArduPilot SITL "
                             f"tlog end to end ({SITL_TLOG.name}: telemetry as SITL streams it, ~9 messages "
                             "per IMU sample; each copy a reboot to mavatt)")
    args = parser.parse_args(argv)
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        logs = {}
        if args.sitl_copies:
            if not SITL_TLOG.is_file():
                parser.error(f"{SITL_TLOG} not found")
            per_copy = int(subprocess.run([py, "-c", COUNT_RAW_IMU, str(SITL_TLOG)], check=True, capture_output=True,
                                          text=True).stdout)
            for label, copies in (("long", args.sitl_copies), ("short", max(1, args.sitl_copies // 4))):
                path = folder / f"sitl_x{copies}.tlog"
                if not path.is_file():
                    concatenate(SITL_TLOG, copies, path)
                logs[label] = (path, copies * per_copy)
        else:
            for label, duration in (("long", args.duration_s), ("short", args.duration_s / 4)):
                path = folder / f"flight_{duration:g}s.tlog"
                if not path.is_file():
                    generate(path, duration)
                logs[label] = (path, int(duration * 1000))
        out_csv = str(Path(tmp) / "out.csv")

        cold_env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba-cold"))
        replay = [py, "-m", "bridge", "replay"]
        cold, _ = run_child(replay + [str(logs["short"][0]), "-o", out_csv, "--mode", "fused", "--no-progress"],
                            cold_env)
        warm, _ = run_child(replay + [str(logs["short"][0]), "-o", out_csv, "--mode", "fused", "--no-progress"],
                            cold_env)
        imports, _ = run_child([py, "-c", "import bridge.replay.command, bridge.replay.outputs"])
        rows = []
        for label, (path, samples) in logs.items():
            size_mb = path.stat().st_size / 1e6
            base, base_rss = run_child([py, "-c", PYMAVLINK_LOOP, str(path)])
            rows.append((label, samples, size_mb, "pymavlink recv_match loop", base, base_rss, 1.0))
            t, rss = run_child([py, "-c", SCAN_ONLY, str(path)])
            rows.append((label, samples, size_mb, "logscan.scan (whole log in memory)", t, rss, base / t))
            for flags in REPLAYS:
                t, rss = run_child(replay + [str(path), "-o", out_csv, *flags, "--no-progress"])
                rows.append((label, samples, size_mb, "mavatt replay -o csv " + " ".join(flags), t, rss, base / t))
        memory = []
        if args.runs > 1:
            path, samples = logs["long"]
            many = Path(tmp) / f"{path.stem}_x{args.runs}.tlog"
            concatenate(path, args.runs, many)
            one = {what: rss for label, _, _, what, _, rss, _ in rows if label == "long"}
            for flags in REPLAYS:
                what = "mavatt replay -o csv " + " ".join(flags)
                t, rss = run_child(replay + [str(many), "-o", out_csv, *flags, "--no-progress"])
                memory.append((what, samples * args.runs, t, one[what], rss))
            many.unlink()
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs; every row a child process, wall time "
          "from start to exit")
    print(f"{'log':<6} {'IMU samples':>11} {'MB':>6}  {'what':<46} {'time s':>7} {'peak RSS MiB':>12} "
          f"{'× faster':>8}")
    for label, samples, size_mb, what, t, rss, ratio in rows:
        print(f"{label:<6} {samples:>11} {size_mb:>6.0f}  {what:<46} {t:>7.2f} {rss:>12.0f} "
              f"{ratio:>8.1f}")
    print(f"numba compile (first fused replay of the short log, empty cache): {cold:.2f} s; "
          f"same run with the cache: {warm:.2f} s; one-time cost {cold - warm:.2f} s")
    print_linear_fit(rows, imports)
    if memory:
        print(f"memory flat in the number of runs: the long log {args.runs}× end to end ({args.runs} runs)")
        print(f"{'what':<46} {'IMU samples':>11} {'time s':>7} {'1 run MiB':>10} {f'{args.runs} runs MiB':>12} "
              f"{'ratio':>6}")
        for what, samples, t, one_rss, rss in memory:
            print(f"{what:<46} {samples:>11} {t:>7.2f} {one_rss:>10.0f} {rss:>12.0f} {rss / one_rss:>6.2f}")
    return 0


def print_linear_fit(rows: list[tuple], imports: float) -> None:
    """Each command's time as fixed + per-sample cost, from the two log lengths; the ratio of the
    per-sample costs is what the speed-up tends to on ever longer logs."""
    times: dict[str, dict[str, tuple[float, float]]] = {}
    for label, samples, _, what, t, _, _ in rows:
        times.setdefault(what, {})[label] = (float(samples), t)
    fits = {}
    for what, by_label in times.items():
        (n_long, t_long), (n_short, t_short) = by_label["long"], by_label["short"]
        per_sample = (t_long - t_short) / (n_long - n_short)
        fits[what] = (t_long - per_sample * n_long, per_sample)
    base = fits["pymavlink recv_match loop"][1]
    print(f"start-up (python + imports of bridge.replay.command, no work): {imports:.2f} s")
    print(f"{'what':<46} {'fixed s':>8} {'µs/sample':>10} {'× per sample':>12}")
    for what, (fixed, per_sample) in fits.items():
        print(f"{what:<46} {fixed:>8.2f} {per_sample * 1e6:>10.2f} {base / per_sample:>12.1f}")


if __name__ == "__main__":
    raise SystemExit(main())
