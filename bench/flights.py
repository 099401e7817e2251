"""Flights against truth: mavatt's modes beside VQF and the autopilot's own estimate, airborne.

Every row replays a log as a user would (``mavatt replay LOG --mode M``, through the same
pipeline and readers) and scores the attitude on the airborne samples (GNSS altitude more
than 1 m above the first fix; simulated flights: all of them after the alignment) with
BROAD's metric: the error quaternion q_est ⊗ q_ref*, its tilt (inclination) and its turn
about the vertical (heading), RMS in degrees.

* ArduPilot SITL (../shared/data/sitl, when present): the telemetry log (200 Hz HIGHRES_IMU,
  5 Hz GPS_RAW_INT) and the onboard log (400 Hz IMU, GPS/GPA) against the simulator's truth
  (SIM_STATE / SIM); the autopilot's EKF3 (ATTITUDE / ATT) on the same samples.
* Real PX4 flights (../shared/data/px4): against PX4's own EKF2 (vehicle_attitude), the only
  reference a real log has.
* Simulated multicopter flights (``mavatt sim``'s flight with its receiver), several seeds:
  a sustained circle, a large turn-on gyro bias, far from zero declination.

Aided mode runs with ``--smooth``: its causal estimate and, beside it, the smoothed one (non-causal,
from the whole flight). VQF 9-D runs on the same samples with the declination mavatt used (its heading is magnetic).
On logs with GNSS, a plain textbook error-state filter (bench/textbook_eskf.py, Solà 2017) runs
from the same alignment instant: with each fix applied when it arrived (causal, as aided mode)
and, as its best case, at its own sample time (non-causal: no live filter can).

``--aided NAME=VALUE`` (repeatable; here and in bench/sigma_coverage.py): the aided filter with
that :class:`estimator.aided.AidedParams` field in place of its default, a tuning what-if;
``--imu-delay-ms``, ``--gnss-delay-ms``: the replay's flags of those names on every log.

Usage:  python bench/flights.py [--seeds 3] [--bias-deg-s 1.5] [--modes aided,fused] [--aided NAME=VALUE ...]
        [--imu-delay-ms MS] [--gnss-delay-ms MS]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import textbook_eskf  # noqa: E402

from bridge.logs import logscan  # noqa: E402
from bridge.logs.delays import sensor_delays  # noqa: E402
from bridge.replay import command as replay  # noqa: E402
from bridge.replay import compare, pipeline  # noqa: E402
from bridge.sim import command as sim  # noqa: E402
from bridge.sim import simulation as simu  # noqa: E402
from calib.model import Calibration  # noqa: E402
from estimator import aided, attitude  # noqa: E402
from estimator import quaternion as quat  # noqa: E402
from estimator.gnss import to_local_ned  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
REAL_LOGS = (
    ("SITL telemetry .tlog (200 Hz)", DATA / "sitl" / "sitl_copter_flight.tlog"),
    ("SITL onboard .bin (400 Hz)", DATA / "sitl" / "sitl_copter_flight.bin"),
    ("PX4 CubeOrange hover .ulg", DATA / "px4" / "px4_cubeorange_takeoff_hover.ulg"),
    ("PX4 AUAV X2.1 2016 .ulg", DATA / "px4" / "px4_auav_x21_flight.ulg"),
)
FRD_TO_FLU = np.array([1.0, -1.0, -1.0])
Q_NED_ENU = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def inclination_heading_deg(q_est: np.ndarray, q_ref: np.ndarray) -> tuple[float, float]:
    """RMS inclination and heading error (deg) of q_est against q_ref (N, 4), BROAD's metric."""
    e = quat.multiply(quat.normalize(q_est), quat.conjugate(quat.normalize(q_ref)))
    w, z = e[:, 0], e[:, 3]
    heading = 2.0 * np.arctan2(np.abs(z), np.abs(w))
    inclination = 2.0 * np.arccos(np.clip(np.hypot(w, z), 0.0, 1.0))
    rms = lambda a: float(np.degrees(np.sqrt(np.mean(a**2))))  # noqa: E731
    return rms(inclination), rms(heading)


def vqf_9d(t_usec, gyro, accel, mag, declination_rad: float) -> np.ndarray:
    """VQF on FRD data: it expects a z-up body, so run it on FLU and convert back to NED/FRD."""
    from vqf import VQF

    dt = float(np.median(np.diff(t_usec))) * 1e-6
    out = VQF(dt).updateBatch(np.ascontiguousarray(gyro * FRD_TO_FLU), np.ascontiguousarray(accel * FRD_TO_FLU),
                              np.ascontiguousarray(mag * FRD_TO_FLU))
    q = quat.multiply(quat.multiply(Q_NED_ENU, out["quat9D"]), Q_FLU_FRD)
    return quat.multiply(quat.exp(np.array([0.0, 0.0, declination_rad])), q)


REPLAY_FLAGS: list[str] = []  # the delay what-ifs (:func:`apply_tuning`), passed to every replay


def replay_run(path: Path, mode: str, cal: Calibration | None = None):
    """The replay in ``mode``; aided mode with --smooth (its causal outputs are the same); with the
    calibration ``cal`` as ``--calib`` gives it."""
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    flags = [str(path), "--mode", mode, "--no-progress"] + (["--smooth"] if mode == "aided" else []) + REPLAY_FLAGS
    return pipeline.replay_file(str(path), parser.parse_args(flags), cal)


def airborne_mask(path: Path, t_usec: np.ndarray, sysid: int, everything: bool) -> np.ndarray:
    """Samples with the receiver's altitude > 1 m above its first fix (all, for ``everything``)."""
    if everything:
        return np.ones(t_usec.size, bool)
    fixes = logscan.scan_any(path).gnss.get(sysid)
    if fixes is None or not len(fixes):
        return np.ones(t_usec.size, bool)
    fixes = fixes.take(fixes.usable())
    first = (float(fixes.lat_deg[0]), float(fixes.lon_deg[0]), float(fixes.alt_m[0]))
    up = -to_local_ned(fixes.lat_deg, fixes.lon_deg, fixes.alt_m, first)[:, 2]
    return np.interp(t_usec, fixes.t_usec, up, left=0.0, right=0.0) > 1.0


def reference_yaw_resets(path: Path, t0_usec: int, t1_usec: int) -> list[tuple[float, float]]:
    """PX4's own attitude resets (vehicle_attitude.delta_q_reset) between t0 and t1: [(boot s, yaw deg)].

    EKF2 steps its attitude when it realigns its yaw (in flight to the magnetometer, or to GNSS):
    a reference that jumps cannot be followed by an estimate that does not.
    """
    if path.suffix != ".ulg":
        return []
    from pyulog import ULog

    att = ULog(str(path), ["vehicle_attitude"]).get_dataset("vehicle_attitude").data
    if "quat_reset_counter" not in att:
        return []
    out = []
    for i in np.flatnonzero(np.diff(att["quat_reset_counter"].astype(np.int64))) + 1:
        t = int(att["timestamp"][i])
        if t0_usec <= t <= t1_usec:
            w, z = float(att["delta_q_reset[0]"][i]), float(att["delta_q_reset[3]"][i])
            out.append((t * 1e-6, math.degrees(2.0 * math.atan2(z, w))))
    return out


def score_log(path: Path, modes: list[str], everything_airborne: bool = False) -> dict[str, tuple[float, float]]:
    """{estimate: (inclination, heading) RMS deg} against the truth (else the vehicle's own)."""
    out: dict[str, tuple[float, float]] = {}
    runs = {mode: replay_run(path, mode) for mode in modes}
    first = runs[modes[0]]
    ref = first.truth if first.truth is not None and len(first.truth.t_usec) else first.vehicle
    has_truth = ref is first.truth
    t_ref, q_ref = np.asarray(ref.t_usec), np.asarray(ref.q_nb)
    i_est, i_ref = compare.pair_by_time(first.t_usec, t_ref, 3000)
    keep = first.aligned[i_est] & airborne_mask(path, first.t_usec[i_est], first.sysid, everything_airborne)
    i_est, i_ref = i_est[keep], i_ref[keep]
    for mode, res in runs.items():
        out[f"mavatt {mode}"] = inclination_heading_deg(res.q_nb[i_est], q_ref[i_ref])
        if res.smoothed_q_nb is not None:
            out[f"mavatt {mode} smoothed (non-causal)"] = inclination_heading_deg(res.smoothed_q_nb[i_est],
                                                                                  q_ref[i_ref])
    dec = math.radians(runs[modes[0]].summary["declination_deg"])
    q_vqf = vqf_9d(first.t_usec, first.gyro_rad_s, first.accel_m_s2, first.mag_gauss, dec)
    out["VQF 9-D"] = inclination_heading_deg(q_vqf[i_est], q_ref[i_ref])
    scan = logscan.scan_any(path)
    fixes = scan.gnss.get(first.sysid)
    if fixes is not None:
        # the receiver's own sample times: an ArduPilot stamps a fix when its driver has it
        lag = sensor_delays(None, None, scan.params, scan.autopilots, first.sysid).receiver_s
        fixes = fixes.lagged(-round(lag * 1e6))
        start = int(np.flatnonzero(first.aligned)[0])
        for column, fix_time in (("textbook ESKF", "arrival"), ("textbook ESKF, fixes at sample time", "sample")):
            q_tb = textbook_eskf.run(first.t_usec, first.gyro_rad_s, first.accel_m_s2, first.mag_gauss, fixes, start,
                                     fix_time)
            if q_tb is not None:
                out[column] = inclination_heading_deg(q_tb[i_est], q_ref[i_ref])
    vehicle = first.vehicle
    if has_truth and vehicle is not None and len(vehicle.t_usec):
        i_v, i_r = compare.pair_by_time(np.asarray(vehicle.t_usec), t_ref[i_ref], 3000)
        out["autopilot EKF"] = inclination_heading_deg(np.asarray(vehicle.q_nb)[i_v], q_ref[i_ref][i_r])
    out["_reference"] = ("truth" if has_truth else "autopilot", keep.sum())
    if not has_truth and i_est.size:
        out["_resets"] = reference_yaw_resets(path, int(first.t_usec[i_est[0]]), int(first.t_usec[i_est[-1]]))
    return out


def sim_flight_log(tmp: Path, seed: int, bias_deg_s: float, walk_rad_s_sqrt_s: float = 0.0,
                   accel_bias_m_s2: tuple[float, float, float] | None = None, duration_s: float = 120.0,
                   gyro_warmup: tuple[tuple[float, float, float], float] | None = None,
                   mag_offset_gauss: tuple[float, float, float] | None = None,
                   declination_error_deg: float = 0.0) -> Path:
    """A simulated flight of ``duration_s`` with a receiver: turn-on gyro bias ±``bias_deg_s`` per
    axis, the bias wandering at ``walk_rad_s_sqrt_s`` (0: not at all) and warming by
    ``gyro_warmup`` (its total drift, rad/s per axis, and time constant, s: ``mavatt sim
    --gyro-warmup``; None: not at all); the accelerometer's bias ``accel_bias_m_s2`` (None: the
    simulated MPU-9250's, the same for every seed); the compass's residual offset ``mag_offset_gauss``
    (None: the simulated AK8963's, the same for every seed); ``declination_error_deg``: how far east
    of the World Magnetic Model's the simulated field's declination is (the crustal field the model
    leaves out), which the filter, taking the model's, has to learn; the log then carries no
    declination (COMPASS_AUTODEC 1, as ArduPilot's default)."""
    model = simu.ImuErrorModel.mpu9250()
    b = np.deg2rad(bias_deg_s)
    accel = model.accel if accel_bias_m_s2 is None else dataclasses.replace(model.accel, bias_m_s2=accel_bias_m_s2)
    if mag_offset_gauss is not None:
        model = dataclasses.replace(model, mag=dataclasses.replace(model.mag, offset_gauss=mag_offset_gauss))
    warmup = {} if gyro_warmup is None else {"warmup_rad_s": gyro_warmup[0], "warmup_time_s": gyro_warmup[1]}
    model = dataclasses.replace(model, accel=accel, gyro=dataclasses.replace(
        model.gyro, bias_rad_s=(b, -b, b), bias_walk_rad_s_sqrt_s=walk_rad_s_sqrt_s, **warmup))
    field = simu.earth_field_at()
    field_ned = quat.rotate(quat.exp(np.array([0.0, 0.0, np.radians(declination_error_deg)])), field.ned_gauss)
    motion = simu.flight(duration_s=duration_s, rate_hz=200.0, seed=seed, field_ned_gauss=field_ned)
    gnss = simu.measure_gnss(motion, simu.GnssReceiverParams(), seed=seed)
    tags = ((f"_{duration_s:g}s" if duration_s != 120.0 else "") + ("_walk" if walk_rad_s_sqrt_s else "")
            + ("_warm" if gyro_warmup is not None else "") + ("_mag" if mag_offset_gauss is not None else "")
            + ("_decl" if declination_error_deg else ""))
    path = tmp / f"flight_{seed}{tags}{'_accel' if accel_bias_m_s2 is not None else ''}.tlog"
    # an autopilot that takes its declination from its own tables of the model, as ArduPilot does by
    # default (COMPASS_AUTODEC 1), logs none: the reader takes the model's, off by the error
    sim.write_tlog(path, motion, simu.measure(motion, model, seed=seed), imu="raw_imu", gnss=gnss,
                   compass_autodec=bool(declination_error_deg))
    return path


def aided_params(pairs: list[str]) -> aided.AidedParams:
    """AidedParams with the NAME=VALUE ``pairs`` in place of the defaults; SystemExit naming the
    fields on a pair that is not one."""
    names = [f.name for f in dataclasses.fields(aided.AidedParams)]
    values = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        try:
            if not sep or name not in names:
                raise ValueError
            values[name] = float(value)
        except ValueError:
            raise SystemExit(f"--aided {pair!r}: expected NAME=VALUE with a number, "
                             f"NAME one of {', '.join(names)}") from None
    return aided.AidedParams(**values)


def add_tuning_argument(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--aided", action="append", default=[], metavar="NAME=VALUE",
                    help="an AidedParams field in place of its default (repeatable): a tuning what-if")
    for flag in ("--imu-delay-ms", "--gnss-delay-ms"):
        ap.add_argument(flag, type=float, metavar="MS",
                        help=f"replay {flag} on every log, the simulated ones too: a what-if")


def apply_tuning(args: argparse.Namespace) -> None:
    """Every replay of this process with the aided filter tuned by ``args.aided`` (see
    :func:`aided_params`): the pipeline's EstimatorParams replaced, for this benchmark process only,
    by one that brings the tuning (the replay itself stays a user's); and with the delays given."""
    pairs = args.aided
    if pairs:
        tuning = aided_params(pairs)
        pipeline.EstimatorParams = functools.partial(attitude.EstimatorParams, aided=tuning)
    REPLAY_FLAGS.clear()
    for flag, value in (("--imu-delay-ms", args.imu_delay_ms), ("--gnss-delay-ms", args.gnss_delay_ms)):
        if value is not None:
            REPLAY_FLAGS.extend([flag, f"{value:g}"])
    if pairs or REPLAY_FLAGS:
        print("what-if: " + " ".join(pairs + REPLAY_FLAGS) + " (the defaults otherwise)\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--bias-deg-s", type=float, default=1.5, help="simulated turn-on gyro bias per axis")
    ap.add_argument("--modes", default="aided,fused", help="mavatt modes to score (comma-separated)")
    add_tuning_argument(ap)
    args = ap.parse_args()
    apply_tuning(args)
    modes = args.modes.split(",")
    rows = []
    for label, path in REAL_LOGS:
        if path.exists():
            rows.append((label, score_log(path, modes)))
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            path = sim_flight_log(Path(tmp), seed, args.bias_deg_s)
            rows.append((f"sim flight 120 s + GNSS, seed {seed}, bias ±{args.bias_deg_s:g} °/s",
                         score_log(path, modes, everything_airborne=True)))
    names = list(dict.fromkeys(k for _, r in rows for k in r if not k.startswith("_")))
    print("Inclination / heading RMS (deg), airborne.\n")
    print("| flight | against | samples | " + " | ".join(names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    for label, r in rows:
        ref, n = r["_reference"]
        cells = [f"{r[k][0]:.2f} / {r[k][1]:.2f}" if k in r else "—" for k in names]
        print(f"| {label} | {ref} | {n} | " + " | ".join(cells) + " |")
    for label, r in rows:
        for t_s, yaw in r.get("_resets", []):
            print(f"\n{label}: the reference itself steps its yaw by {yaw:+.1f}° at {t_s:.2f} s (boot time),"
                  " inside the scored window")
    return 0


if __name__ == "__main__":
    sys.exit(main())
