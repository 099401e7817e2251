"""Accuracy on real IMU data with optical ground truth: the BROAD benchmark.

BROAD — D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD — A Benchmark for
Robust Inertial Orientation Estimation", Data 6(7):72, 2021 (CC BY 4.0).

Each trial goes through mavatt's real path: the IMU data become a .tlog
(HIGHRES_IMU floats, and RAW_IMU int16 milli-units as ArduPilot sends them),
`mavatt replay -o out.csv` estimates, and the CSV is scored with the
benchmark's metric (RMSE of the total error over the `movement` samples; 9-D
as is, 6-D after removing one constant heading offset). ``fused … smoothed``: ``replay --smooth`` (non-causal: the
fused filter run forwards and backwards over the trial, blended). The reference filters
run on the same trials: VQF (6-D and 9-D), x-io Fusion (`imufusion`, its
example settings), Madgwick (β = 0.12) and Mahony (`ahrs`), plain gyro
integration from the true start, and mavatt's `paper` mode.

Frames: the body is FRD = the sensor frame turned 180° about x, the world NED
with magnetic north (declination 0); truth q_NED_FRD = q_NED_ENU ⊗ opt_quat ⊗ q_S_FRD.

Usage:  python bench/broad.py [DATA_DIR] [--trials 02,07] [--skip-slow]
        (DATA_DIR defaults to ../shared/data/broad beside the repository)
Needs the `bench` extra: pip install -e '.[bench]'
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridge import cli  # noqa: E402
from bridge.logs.codec import MavlinkCodec  # noqa: E402
from bridge.logs.tlog import TlogWriter  # noqa: E402
from bridge.logs.units import si_to_scaled  # noqa: E402
from estimator import quaternion as quat  # noqa: E402
from estimator.attitude import EstimatorParams, estimate_batch  # noqa: E402
from estimator.attitude_error import rms_errors  # noqa: E402
from estimator.integration import integrate  # noqa: E402

Q_NED_ENU = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
Q_S_FRD = np.array([0.0, 1.0, 0.0, 0.0])
Q_ENU_NWU = quat.exp(np.array([0.0, 0.0, np.pi / 2]))
SENSOR_TO_FRD = np.array([1.0, -1.0, -1.0])
START_USEC = 1_000_000


@dataclass
class Trial:
    name: str
    rate_hz: float
    gyr: np.ndarray  # sensor frame, rad/s
    acc: np.ndarray  # m/s²
    mag_ut: np.ndarray  # µT
    truth_enu: np.ndarray  # opt_quat (sensor → ENU), NaN where lost
    movement: np.ndarray

    @property
    def scored(self) -> np.ndarray:
        return self.movement & np.all(np.isfinite(self.truth_enu), axis=1)

    @property
    def disturbed(self) -> bool:
        return "disturbed" in self.name and "undisturbed" not in self.name

    def t_usec(self) -> np.ndarray:
        return START_USEC + np.round(np.arange(self.gyr.shape[0]) * 1e6 / self.rate_hz).astype(np.int64)


def load(path: Path) -> Trial:
    import h5py

    with h5py.File(path, "r") as f:
        return Trial(path.stem, float(f.attrs["sampling_rate"]), f["imu_gyr"][()], f["imu_acc"][()],
                     f["imu_mag"][()], f["opt_quat"][()], f["movement"][()].astype(bool))


def ned_frd(q_enu_sensor: np.ndarray) -> np.ndarray:
    return quat.multiply(quat.multiply(Q_NED_ENU, q_enu_sensor), Q_S_FRD)


def write_tlogs(trial: Trial, workdir: Path) -> dict[str, Path]:
    """The trial as HIGHRES_IMU and as RAW_IMU tlogs (FRD body, SI / milli-units)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    gyr, acc = trial.gyr * SENSOR_TO_FRD, trial.acc * SENSOR_TO_FRD
    mag_gauss = trial.mag_ut * SENSOR_TO_FRD / 100.0
    t = trial.t_usec()
    acc_mg, gyro_mrad, mag_mg = si_to_scaled(gyr, acc, mag_gauss)
    paths = {}
    for kind in ("highres_imu", "raw_imu"):
        path = workdir / f"{trial.name}_{kind}.tlog"
        codec = MavlinkCodec()
        with TlogWriter(path) as out:
            for k in range(t.size):
                if kind == "highres_imu":
                    msg = mav.MAVLink_highres_imu_message(int(t[k]), *acc[k], *gyr[k], *mag_gauss[k],
                                                          0.0, 0.0, 0.0, 20.0, 0x1FF, 0)
                else:
                    msg = mav.MAVLink_raw_imu_message(int(t[k]), *map(int, acc_mg[k]), *map(int, gyro_mrad[k]),
                                                      *map(int, mag_mg[k]), 0, 2000)
                out.write(1_767_225_600_000_000 + int(t[k]), codec.pack(msg, sysid=1, compid=1))
        paths[kind] = path
    return paths


def replay_csv(tlog: Path, workdir: Path, t_usec: np.ndarray, *extra: str) -> np.ndarray:
    """q_nb per trial sample (times ``t_usec``) from `mavatt replay ... -o out.csv`; NaN where no row.
    With --smooth, the smoothed q_nb (CSV smoothed_qw … smoothed_qz)."""
    csv = workdir / (tlog.stem + "_" + "_".join(e.strip("-") for e in extra) + ".csv")
    with contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(["replay", str(tlog), "-o", str(csv), "--no-progress", "--declination-deg", "0", *extra])
    if rc != 0:
        raise RuntimeError(f"mavatt replay {tlog} {extra} exited {rc}")
    header = csv.open().readline().strip().split(",")
    first = header.index("smoothed_qw") if "--smooth" in extra else 1
    rows = np.loadtxt(csv, delimiter=",", skiprows=1)
    q = np.full((t_usec.size, 4), np.nan)
    q[np.searchsorted(t_usec, rows[:, 0].astype(np.int64))] = rows[:, first:first + 4]
    return q


def reference_filters(trial: Trial, skip_slow: bool) -> dict[str, tuple[np.ndarray, bool]]:
    """Name → (q_nb in NED/FRD for every sample, is 9-D)."""
    from vqf import VQF

    dt = 1.0 / trial.rate_hz
    gyr = np.ascontiguousarray(trial.gyr)
    acc = np.ascontiguousarray(trial.acc)
    mag = np.ascontiguousarray(trial.mag_ut)
    out = VQF(dt).updateBatch(gyr, acc, mag)
    refs = {"VQF 9-D": (ned_frd(out["quat9D"]), True), "VQF 6-D": (ned_frd(out["quat6D"]), False)}
    first = int(np.argmax(np.all(np.isfinite(trial.truth_enu), axis=1)))
    q0 = trial.truth_enu[first]
    q_int = np.full((gyr.shape[0], 4), np.nan)
    q_int[first:] = integrate(q0, gyr[first:], np.full(gyr.shape[0] - first, dt))
    refs["gyro integration"] = (ned_frd(q_int), True)
    if skip_slow:
        return refs
    import imufusion
    from ahrs.filters import Madgwick, Mahony

    settings = imufusion.AhrsSettings()
    settings.convention = imufusion.CONVENTION_ENU
    settings.gain = 0.5
    settings.gyroscope_range = 2000.0
    settings.acceleration_rejection = 10.0
    settings.magnetic_rejection = 20.0
    settings.rejection_timeout = 5.0
    settings.sample_rate = trial.rate_hz
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(settings)
    q_fusion = np.empty((gyr.shape[0], 4))
    gyr_dps, acc_g = np.degrees(gyr), acc / 9.81
    for k in range(gyr.shape[0]):
        ahrs.update(gyr_dps[k], acc_g[k], mag[k])  # the sample period comes from settings.sample_rate
        q_fusion[k] = ahrs.get_quaternion()
    refs["x-io Fusion 9-D"] = (ned_frd(q_fusion), True)
    # ahrs' Madgwick works in a north-west-up earth frame.
    madgwick = Madgwick(gyr=gyr, acc=acc, mag=mag, frequency=trial.rate_hz, gain=0.12).Q
    refs["Madgwick 9-D"] = (ned_frd(quat.multiply(Q_ENU_NWU, madgwick)), True)
    # ahrs' Mahony comes out in ENU as is (rotating it like Madgwick's puts north 90° off).
    mahony = Mahony(gyr=gyr, acc=acc, mag=mag, frequency=trial.rate_hz).Q
    refs["Mahony 9-D"] = (ned_frd(mahony), True)
    return refs


def score(q: np.ndarray, truth: np.ndarray, sel: np.ndarray, nine_d: bool) -> tuple[float, float]:
    """(total RMSE, inclination RMSE) in degrees; 6-D heading-aligned."""
    ok = sel & np.all(np.isfinite(q[: sel.size]), axis=1)
    r = rms_errors(q[: sel.size][ok], truth[ok], heading_aligned=not nine_d)
    return r.total_deg, r.inclination_deg


def per_sample_cost(trial: Trial) -> tuple[float, float]:
    """µs per sample: fused batch estimation (arrays in, no I/O) and VQF's updateBatch."""
    from vqf import VQF

    t = trial.t_usec()
    gyr, acc = trial.gyr * SENSOR_TO_FRD, trial.acc * SENSOR_TO_FRD
    mag = trial.mag_ut * SENSOR_TO_FRD / 100.0
    t0 = time.perf_counter()
    estimate_batch(t, gyr, acc, mag, EstimatorParams(mode="fused"))
    ours = (time.perf_counter() - t0) / t.size * 1e6
    t0 = time.perf_counter()
    VQF(1.0 / trial.rate_hz).updateBatch(np.ascontiguousarray(trial.gyr), np.ascontiguousarray(trial.acc),
                                         np.ascontiguousarray(trial.mag_ut))
    theirs = (time.perf_counter() - t0) / t.size * 1e6
    return ours, theirs


COLUMNS = ("fused 9-D", "fused 9-D smoothed", "VQF 9-D", "fused 6-D", "fused 6-D smoothed", "VQF 6-D",
           "fused 9-D (RAW_IMU)", "x-io Fusion 9-D", "Madgwick 9-D", "Mahony 9-D", "paper 9-D", "gyro integration")


def run(data_dir: Path, names: list[str] | None, skip_slow: bool) -> dict:
    files = sorted(data_dir.glob("*.hdf5"))
    if names:
        files = [f for f in files if any(f.stem.startswith(n) for n in names)]
    if not files:
        raise SystemExit(f"no BROAD trials in {data_dir}")
    results: dict[str, dict[str, tuple[float, float]]] = {}
    costs = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for path in files:
            trial = load(path)
            truth = ned_frd(trial.truth_enu)
            sel = trial.scored
            logs = write_tlogs(trial, work)
            t = trial.t_usec()
            highres, raw = logs["highres_imu"], logs["raw_imu"]
            row: dict[str, tuple[float, float]] = {}
            row["fused 9-D"] = score(replay_csv(highres, work, t, "--mode", "fused"), truth, sel, True)
            row["fused 9-D smoothed"] = score(replay_csv(highres, work, t, "--mode", "fused", "--smooth"), truth, sel,
                                              True)
            row["fused 6-D"] = score(replay_csv(highres, work, t, "--mode", "fused", "--no-mag"), truth, sel, False)
            row["fused 6-D smoothed"] = score(replay_csv(highres, work, t, "--mode", "fused", "--no-mag", "--smooth"),
                                              truth, sel, False)
            row["fused 9-D (RAW_IMU)"] = score(replay_csv(raw, work, t, "--mode", "fused"), truth, sel, True)
            row["paper 9-D"] = score(replay_csv(highres, work, t, "--mode", "paper"), truth, sel, True)
            for name, (q, nine_d) in reference_filters(trial, skip_slow).items():
                row[name] = score(q, truth, sel, nine_d)
            results[trial.name] = row
            costs.append(per_sample_cost(trial))
            print(f"  {trial.name}: fused 9-D {row['fused 9-D'][0]:.2f}°, VQF 9-D {row['VQF 9-D'][0]:.2f}°, "
                  f"fused 6-D {row['fused 6-D'][0]:.2f}°, VQF 6-D {row['VQF 6-D'][0]:.2f}°", file=sys.stderr)
    return {"results": results, "cost_us": costs}


def table(report: dict) -> str:
    results = report["results"]
    cols = [c for c in COLUMNS if any(c in r for r in results.values())]
    lines = ["| trial | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]

    def cells(rows: list[dict]) -> str:
        out = []
        for c in cols:
            vals = [r[c] for r in rows if c in r]
            total = np.mean([v[0] for v in vals])
            incl = np.mean([v[1] for v in vals])
            out.append(f"{total:.2f}° ({incl:.2f}°)")
        return " | ".join(out)

    for name, row in results.items():
        lines.append(f"| {name} | {cells([row])} |")
    groups = {
        "**mean, undisturbed**": [r for n, r in results.items() if "undisturbed" in n],
        "**mean, disturbed**": [r for n, r in results.items() if "undisturbed" not in n],
        "**mean, all**": list(results.values()),
    }
    for label, rows in groups.items():
        if rows:
            lines.append(f"| {label} | {cells(rows)} |")
    ours = np.mean([c[0] for c in report["cost_us"]])
    vqf = np.mean([c[1] for c in report["cost_us"]])
    lines += ["", "Cells: total RMSE (inclination RMSE in parentheses); 9-D as is, 6-D heading-aligned.",
              f"Per-sample cost, same run: fused batch {ours:.1f} µs/sample, VQF updateBatch {vqf:.2f} µs/sample "
              f"(fused / VQF = {ours / vqf:.0f}×)."]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_dir", nargs="?", default=str(ROOT.parent / "shared" / "data" / "broad"))
    ap.add_argument("--trials", help="comma-separated trial name prefixes (default: all)")
    ap.add_argument("--skip-slow", action="store_true", help="only VQF and gyro integration as references")
    ap.add_argument("--json", metavar="FILE", help="also write the raw figures as JSON")
    args = ap.parse_args()
    t0 = time.perf_counter()
    report = run(Path(args.data_dir), args.trials.split(",") if args.trials else None, args.skip_slow)
    print(table(report))
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
