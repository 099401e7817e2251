"""Does the learned gyro bias walk sit where the likelihood is highest?

Aided mode learns the walk (and the IMU white noise) by a recursive maximum-likelihood step per
fix (docs/method.md, item 7). This checks it against a batch fit: for each log with a receiver
(ArduPilot SITL's telemetry and onboard logs and PX4's from ../shared/data when present, and
``mavatt sim`` flights with a gyro bias that stays put and one that wanders at ``--walk``), replay
it (``mavatt replay LOG --mode aided``) once with each walk of a grid held fixed (its learning off,
the white noise still learned) and sum the log-likelihood of the horizontal velocity innovations
the filter took, −½·(ln 2πS + ν²/S) per component; then once as a user would, with the walk
learned. The table gives each grid walk's likelihood below the grid's best (0 at the best) and
the walk the filter learned on its own.

Usage:  python bench/walk_likelihood.py [--seeds 2] [--walk 5e-5] [--grid 1e-5,2e-5,5e-5,1e-4,1.5e-4]
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flights  # noqa: E402

from bridge.replay import command as replay  # noqa: E402
from bridge.replay import pipeline  # noqa: E402
from estimator import aided, attitude  # noqa: E402


def log_likelihood(path: Path, tuning: aided.AidedParams | None) -> tuple[float, str] | None:
    """The velocity innovations' log-likelihood of a replay with the aided filter tuned so (None:
    the defaults), and the walk it ended with (the summary's); None without a fix used."""
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    args = parser.parse_args([str(path), "--mode", "aided", "--no-progress"])
    params = pipeline.EstimatorParams
    if tuning is not None:
        pipeline.EstimatorParams = functools.partial(attitude.EstimatorParams, aided=tuning)
    events = []
    nis = aided.velocity_nis
    aided.velocity_nis = lambda ev: (events.append(ev), nis(ev))[1]  # the replay's fix events, as it checks them
    try:
        res = pipeline.replay_file(str(path), args, None)
    finally:
        pipeline.EstimatorParams, aided.velocity_nis = params, nis
    ev = aided.GnssEvents.concatenate(events)
    used = ev.verdict == aided.FixVerdict.USED
    nu, s = ev.vel_innovation_m_s[used, :2], ev.vel_innovation_var[used, :2]
    ok = np.isfinite(nu) & np.isfinite(s)
    learned = (res.summary.get("gnss") or {}).get("learned_noise")
    if not ok.any() or learned is None:
        return None
    ll = float(-0.5 * np.sum(np.log(2 * np.pi * s[ok]) + nu[ok] ** 2 / s[ok]))
    return ll, f"{learned['gyro_bias_walk_rad_s_sqrt_s']:.2g}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--walk", type=float, default=5e-5, help="the wandering simulated gyro's bias walk, rad/s/√s")
    ap.add_argument("--grid", default="1e-5,2e-5,5e-5,1e-4,1.5e-4", help="the fixed walks, rad/s/√s")
    args = ap.parse_args()
    grid = [float(v) for v in args.grid.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        logs = [(label, path) for label, path in flights.REAL_LOGS if path.exists()]
        logs += [(f"sim flight, bias still, seed {seed}", flights.sim_flight_log(Path(tmp), seed, 1.5))
                 for seed in range(args.seeds)]
        logs += [(f"sim flight, bias walk {args.walk:g}, seed {seed}",
                  flights.sim_flight_log(Path(tmp), seed, 1.5, args.walk)) for seed in range(args.seeds)]
        print("Velocity innovations' log-likelihood below the grid's best, per fixed gyro bias walk "
              "(rad/s/√s), and the walk learned.\n")
        print("| flight | " + " | ".join(f"{w:g}" for w in grid) + " | learned |")
        print("|---|" + "---|" * (len(grid) + 1))
        for label, path in logs:
            learned = log_likelihood(path, None)
            if learned is None:
                continue  # no receiver, or no fix taken
            fixed = [aided.AidedParams(gyro_bias_walk_rad_s_sqrt_s=w, gyro_bias_walk_scale_min=1.0) for w in grid]
            ll = np.array([log_likelihood(path, tuning)[0] for tuning in fixed])
            print(f"| {label} | " + " | ".join(f"{v:.1f}" for v in ll - ll.max()) + f" | {learned[1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
