"""Reproduce the paper's table 1 (turntable) with the simulator, and the alignment budget.

For each rate of the paper (−10, −7, +7 °/s; ±100° about body x, from rest, then
rest) and each seed, a simulated MPU-9250 log goes through the real path
(`mavatt sim` → .tlog with RAW_IMU → `mavatt replay`), and the rotation measured
from the start of the turn to the end of the log is compared with the true
100°:

* raw: the raw gyro integrated (no bias removal, no filter), as the paper's
  "before filtering" column;
* paper-literal: the paper's Kalman filter as printed (dynamic tuning);
* paper: mavatt's paper mode (rate-augmented filter).

The paper reports 3.4–4.2 % (raw) and 0.27–0.47 % (filtered).

Usage:  python bench/table1.py [--seeds 10] [--rate-hz 200] [--budget-step 10]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.cli import build_parser  # noqa: E402
from bridge.logs import (
    imu_messages,  # noqa: E402
    logscan,  # noqa: E402
)
from bridge.replay import pipeline  # noqa: E402
from bridge.sim import command as sim  # noqa: E402
from bridge.sim import simulation as simu  # noqa: E402
from estimator import integration  # noqa: E402
from estimator import quaternion as quat  # noqa: E402
from estimator.alignment_budget import budget_table  # noqa: E402

PAPER_RATES = (-10.0, -7.0, 7.0)
REST_BEFORE_S = 10.0
PAPER_RAW = "3.4–4.2 %"
PAPER_FILTERED = "0.27–0.47 %"


def rotation_about_x_deg(q_from: np.ndarray, q_to: np.ndarray) -> float:
    """Signed rotation (deg) about body x taking attitude q_from to q_to."""
    rel = quat.multiply(quat.conjugate(q_from), q_to)
    return float(np.rad2deg(quat.log(rel)[0]))


def one_trial(rate_deg_s: float, seed: int, rate_hz: float, workdir: Path) -> dict[str, float]:
    motion = simu.turntable(rate_deg_s, rest_before_s=REST_BEFORE_S, rate_hz=rate_hz)
    meas = simu.measure(motion, simu.ImuErrorModel.mpu9250(), seed=seed)
    path = workdir / f"turntable_{rate_deg_s:+.0f}_{seed}.tlog"
    sim.write_tlog(path, motion, meas, imu="raw_imu")
    true_deg = 100.0 if rate_deg_s > 0 else -100.0
    errors = {}
    for mode in ("paper-literal", "paper"):
        args = build_parser().parse_args(["replay", str(path), "--mode", mode])
        result = pipeline.replay_file(str(path), args, None)
        start = int(np.searchsorted(result.t_usec, motion.t_usec[0] + REST_BEFORE_S * 1e6))
        measured = rotation_about_x_deg(result.q_nb[start], result.q_nb[-1])
        errors[mode] = abs(measured - true_deg) / 100.0 * 100.0
    # Raw integration of what the log holds, from the start of the turn.
    log = logscan.scan(path)
    samples = imu_messages.to_si(log.streams[(1, "raw_imu")])
    start = int(np.searchsorted(samples.t_usec, motion.t_usec[0] + REST_BEFORE_S * 1e6))
    dt = np.diff(samples.t_usec[start - 1:]) * 1e-6
    q = integration.integrate(quat.IDENTITY, samples.gyro_rad_s[start:], dt)
    errors["raw"] = abs(rotation_about_x_deg(quat.IDENTITY, q[-1]) - true_deg)
    return errors


def turntable_table(seeds: int, rate_hz: float) -> list[str]:
    lines = [
        f"Turntable, {seeds} seeds per rate, RAW_IMU at {rate_hz:g} Hz: |angle error| / 100° "
        "(mean and worst over seeds)",
        "",
        "| rate | raw integration | paper-literal | paper (mavatt) | paper's raw / filtered |",
        "|---|---|---|---|---|",
    ]
    worst_paper = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for rate in PAPER_RATES:
            trials = [one_trial(rate, seed, rate_hz, Path(tmp)) for seed in range(seeds)]
            cols = []
            for mode in ("raw", "paper-literal", "paper"):
                e = np.array([t[mode] for t in trials])
                cols.append(f"{e.mean():.3f} % (worst {e.max():.3f} %)")
            worst_paper = max(worst_paper, max(t["paper"] for t in trials))
            lines.append(f"| {rate:+.0f} °/s | " + " | ".join(cols) + f" | {PAPER_RAW} / {PAPER_FILTERED} |")
    lines += ["", f"paper mode's worst error over all rates and seeds: {worst_paper:.3f} % "
              f"({'under' if worst_paper < 0.27 else 'NOT under'} the paper's 0.27 %)"]
    return lines


def budget_lines(step_deg: float) -> list[str]:
    lines = [
        "Alignment error budget: worst case over the MPU-9250 accelerometer bias box "
        "(±0.06, ±0.06, ±0.08 g) and attitudes (all roll and yaw, pitch within a limit; grid "
        f"{step_deg:g}°), ideal magnetometer",
        "",
        "| attitudes | Δroll | Δpitch | Δyaw (incl. 30°) | Δyaw (incl. 60°) |",
        "|---|---|---|---|---|",
    ]
    limits = (0.0, 10.0, 30.0, 60.0, 80.0)
    rows30 = budget_table(limits, inclination_deg=30.0, step_deg=step_deg)
    rows60 = budget_table(limits, inclination_deg=60.0, step_deg=step_deg)
    for r30, r60 in zip(rows30, rows60, strict=True):
        label = "level" if r30.max_abs_pitch_deg == 0 else f"pitch within ±{r30.max_abs_pitch_deg:g}°"
        lines.append(f"| {label} | {r30.roll_deg:.2f}° | {r30.pitch_deg:.2f}° | {r30.yaw_deg:.2f}° | "
                     f"{r60.yaw_deg:.2f}° |")
    lines += ["", "The paper: Δroll 3.14°, Δpitch 0.34°, Δyaw 3.14°."]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--rate-hz", type=float, default=200.0)
    ap.add_argument("--budget-step", type=float, default=10.0, help="attitude grid step (deg)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    print("\n".join(turntable_table(args.seeds, args.rate_hz)))
    print()
    print("\n".join(budget_lines(args.budget_step)))
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
