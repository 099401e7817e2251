"""Flights against truth: mavatt's modes, VQF and the autopilot's own estimate.

* ArduPilot SITL (../shared/data/sitl/sitl_copter_flight.tlog, when present): the
  simulator's true attitude (SIM_STATE) against `fused`, `paper`, VQF 9-D on the
  same HIGHRES_IMU samples, and the autopilot's EKF3 (ATTITUDE) — which also uses GPS.
* Simulated multicopter flights (`mavatt sim --scenario flight`) with a large
  turn-on gyro bias and a sustained coordinated turn, several seeds.

RMS of the total attitude error in degrees, after the start-up window.

Usage:  python bench/flights.py [--seeds 3] [--bias-deg-s 1.5]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridge import compare, imu_messages, logscan, sim  # noqa: E402
from bridge import simulation as simu  # noqa: E402
from estimator import quaternion as quat  # noqa: E402
from estimator.attitude import EstimatorParams, estimate_batch  # noqa: E402

SITL_FLIGHT = ROOT.parent / "shared" / "data" / "sitl" / "sitl_copter_flight.tlog"
SITL_DECLINATION_DEG = 12.797  # COMPASS_DEC learned by the SITL run (its stationary log)
FRD_TO_FLU = np.array([1.0, -1.0, -1.0])
Q_NED_ENU = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def vqf_9d(t_usec, gyro, accel, mag, declination_rad: float) -> np.ndarray:
    """VQF on FRD data: it expects a z-up body, so run it on FLU and convert back to NED/FRD."""
    from vqf import VQF

    dt = float(np.median(np.diff(t_usec))) * 1e-6
    out = VQF(dt).updateBatch(np.ascontiguousarray(gyro * FRD_TO_FLU), np.ascontiguousarray(accel * FRD_TO_FLU),
                              np.ascontiguousarray(mag * FRD_TO_FLU))
    q = quat.multiply(quat.multiply(Q_NED_ENU, out["quat9D"]), Q_FLU_FRD)
    return quat.multiply(quat.exp(np.array([0.0, 0.0, declination_rad])), q)


def errors(path: Path, declination_deg: float, window_s: float = 10.0) -> dict[str, float]:
    log = logscan.scan(path)
    stream = imu_messages.choose_stream(log.streams, "auto", 1)
    s = imu_messages.to_si(stream)
    truth = log.truth(1)
    t_ref, q_ref = np.asarray(truth.t_usec), np.asarray(truth.q_nb)
    i_est, i_ref = compare.pair_by_time(s.t_usec, t_ref, 3000)
    keep = s.t_usec[i_est] >= s.t_usec[0] + window_s * 1e6
    i_est, i_ref = i_est[keep], i_ref[keep]
    dec = np.deg2rad(declination_deg)
    out = {}
    for mode in ("fused", "paper"):
        res = estimate_batch(s.t_usec, s.gyro_rad_s, s.accel_m_s2, s.mag_gauss,
                             EstimatorParams(mode=mode, declination_rad=dec))
        out[mode] = float(np.degrees(np.sqrt(np.mean(quat.angle_between(res.q_nb[i_est], q_ref[i_ref]) ** 2))))
    q_vqf = vqf_9d(s.t_usec, s.gyro_rad_s, s.accel_m_s2, s.mag_gauss, dec)
    out["VQF 9-D"] = float(np.degrees(np.sqrt(np.mean(quat.angle_between(q_vqf[i_est], q_ref[i_ref]) ** 2))))
    vehicle = log.references.get((1, "ATTITUDE"))
    if vehicle is not None and vehicle.t_usec:
        i_v, i_r = compare.pair_by_time(np.asarray(vehicle.t_usec), t_ref, 3000)
        err = quat.angle_between(np.asarray(vehicle.q_nb)[i_v], q_ref[i_r])
        out["autopilot (EKF3 + GPS)"] = float(np.degrees(np.sqrt(np.mean(err**2))))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--bias-deg-s", type=float, default=1.5, help="simulated turn-on gyro bias per axis")
    args = ap.parse_args()
    rows = []
    if SITL_FLIGHT.exists():
        rows.append(("ArduPilot SITL flight, 128 s", errors(SITL_FLIGHT, SITL_DECLINATION_DEG)))
    model = simu.ImuErrorModel.mpu9250()
    b = np.deg2rad(args.bias_deg_s)
    model = dataclasses.replace(model, gyro=dataclasses.replace(model.gyro, bias_rad_s=(b, -b, b)))
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            motion = simu.flight(duration_s=120.0, rate_hz=200.0, seed=seed)
            path = Path(tmp) / f"flight_{seed}.tlog"
            sim.write_tlog(path, motion, simu.measure(motion, model, seed=seed), imu="raw_imu")
            decl = float(np.degrees(np.arctan2(simu.SITL_HOME_FIELD_NED_GAUSS[1], simu.SITL_HOME_FIELD_NED_GAUSS[0])))
            rows.append((f"sim flight 120 s, seed {seed}, bias ±{args.bias_deg_s:g} °/s", errors(path, decl)))
    names = list(dict.fromkeys(k for _, r in rows for k in r))
    print("| flight | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for label, r in rows:
        print(f"| {label} | " + " | ".join(f"{r[n]:.2f}°" if n in r else "—" for n in names) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
