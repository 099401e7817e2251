"""``mavatt replay`` on real ArduPilot SITL logs (../shared/data/sitl, see its README); skipped when absent.

The truth is the simulator's own state (SIM_STATE / SIMSTATE), not the vehicle's EKF3 ATTITUDE. Each
log is scanned once per module (logscan.scan is memoized here): a replay of these logs takes ~5 s,
most of it reading.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from bridge import cli
from bridge.logs import contents, logscan
from bridge.replay import pipeline
from bridge.replay.chunks import Collected
from estimator import quaternion as quat

G = 9.80665
STATIONARY = "sitl_copter_stationary.tlog"
FLIGHT = "sitl_copter_flight.tlog"
TRUE_YAW_DEG = math.degrees(-0.12217)  # README: heading 353°, true yaw −0.12217 rad throughout the rest
GYRO_RAMP_RAD_S2 = 1.454e-5  # README: SITL's gyro drift, 0.05 °/s per minute on every axis
IMU_RATE_HZ = 200.0


@pytest.fixture(scope="module")
def sitl(shared_data: Path) -> Path:
    folder = shared_data / "sitl"
    if not (folder / STATIONARY).is_file() or not (folder / FLIGHT).is_file():
        pytest.skip(f"ArduPilot SITL logs not found in {folder}")
    return folder


@pytest.fixture(scope="module", autouse=True)
def scans() -> Iterator[dict[str, contents.LogContents]]:
    """Read each log once for the whole module: ``logscan.scan`` memoized by path."""
    cache: dict[str, contents.LogContents] = {}
    original = logscan.scan

    def scan(path, progress=None) -> contents.LogContents:
        key = str(path)
        if key not in cache:
            cache[key] = original(path, progress)
        return cache[key]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(logscan, "scan", scan)
        yield cache


class Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@dataclass
class Replayed:
    result: Collected
    log: contents.LogContents
    messages: list[str]

    @property
    def summary(self) -> dict:
        return self.result.summary


def replay_log(path: Path, *options: str) -> Replayed:
    """``replay_file`` in paper mode (pure integration from the alignment), with the log lines it wrote."""
    args = cli.build_parser().parse_args(["replay", str(path), "--mode", "paper", *options])
    handler = Collect()
    logger = logging.getLogger("bridge")
    saved = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        result = pipeline.replay_file(str(path), args, None)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(saved)
    return Replayed(result, logscan.scan(str(path)), handler.messages)


@pytest.fixture(scope="module")
def stationary(sitl: Path) -> Replayed:
    return replay_log(sitl / STATIONARY)


@pytest.fixture(scope="module")
def compass_dec_deg(stationary: Replayed) -> float:
    """ArduPilot's learned declination, from the stationary log's parameter download."""
    return math.degrees(stationary.log.params[(1, "COMPASS_DEC")])


@pytest.fixture(scope="module")
def flight(sitl: Path, compass_dec_deg: float) -> dict[str, Replayed]:
    """The flight log (which holds no COMPASS_DEC of its own: same boot, so the stationary log's) per --imu."""
    decl = ("--declination-deg", f"{compass_dec_deg:.6f}")
    return {imu: replay_log(sitl / FLIGHT, "--imu", imu, *decl) for imu in ("auto", "raw_imu", "scaled_imu2")}


def truth_rpy_deg(r: Replayed) -> np.ndarray:
    track = r.log.truth(1)
    assert track is not None
    return np.degrees(np.array(quat.to_euler(np.asarray(track.q_nb)))).T  # (N, 3)


# --------------------------------------------------------------------------- stationary
def test_stationary_alignment_roll_pitch_match_the_truth_within_the_accelerometer_bias(stationary: Replayed) -> None:
    """Bound: SITL's accelerometer offsets (INS_ACCOFFS_*, 0.001 m/s²) tilt the measured gravity by
    atan(0.001 / g) = 0.0058°; the scale factors (INS_ACCSCAL_* = 1.001 on every axis) scale it without
    turning it. Twice that, 0.0117°, also covers the noise left after averaging (6e-4 m/s²/√N)."""
    offsets = [stationary.log.params[(1, f"INS_ACCOFFS_{a}")] for a in "XYZ"]
    bound_deg = math.degrees(math.atan(2 * max(abs(o) for o in offsets) / G))
    assert bound_deg == pytest.approx(0.0117, abs=1e-4)
    run = stationary.summary["runs"][0]
    truth = truth_rpy_deg(stationary)
    assert np.ptp(truth[:, :2]) < 1e-6  # at rest: the truth is one attitude, roll 0, pitch 0
    assert abs(run["roll_deg"] - truth[0, 0]) < bound_deg
    assert abs(run["pitch_deg"] - truth[0, 1]) < bound_deg
    assert run["has_heading"] and run["bias_from_rest"]


def test_stationary_alignment_yaw_is_the_true_heading(stationary: Replayed, compass_dec_deg: float) -> None:
    """The field is noise-free (SIM_MAG_RND 0, offsets cancel); a 0.012° tilt error turns into at most
    tan(65.8° inclination) × 0.012° = 0.026° of heading. The log's COMPASS_DEC (12.797°, what SITL's
    tables give) is the learned value of COMPASS_AUTODEC = 1, which a real log never holds, so it is not
    used: the World Magnetic Model at the first fix makes the heading true, to the models' difference
    (WMM2025 12.69° there): bound 0.2°."""
    s = stationary.summary
    assert s["declination_source"] == "World Magnetic Model at the first fix"
    assert compass_dec_deg == pytest.approx(12.797, abs=1e-3)
    assert s["declination_deg"] == pytest.approx(compass_dec_deg, abs=0.15)
    truth_yaw = truth_rpy_deg(stationary)[0, 2]
    assert truth_yaw == pytest.approx(TRUE_YAW_DEG, abs=1e-3)
    assert abs(s["runs"][0]["yaw_deg"] - truth_yaw) < 0.2


def test_stationary_summary(stationary: Replayed) -> None:
    s = stationary.summary
    assert s["imu"] == "highres_imu"  # auto: all at 200 Hz, HIGHRES_IMU wins the tie
    assert s["rate_hz"] == pytest.approx(IMU_RATE_HZ, abs=0.2)
    assert (s["samples_read"], s["samples_used"]) == (18031, 18031)
    assert (s["duplicates"], s["reordered"], s["resets"], s["bytes_skipped"]) == (0, 0, 0, 0)
    assert (s["rejected_saturated"], s["rejected_non_finite"]) == (0, 0)
    # ArduPilot's HIGHRES_IMU magnetometer in µG: noticed, rescaled, said once
    assert s["magnetometer"] == "rescaled 1e-6 (µG)"
    assert sum("rescaled by 1e-6" in m for m in stationary.messages) == 1
    # 30 gaps of 19.99 ms, all in the last 0.6 s (the parameter download)
    assert s["gaps"] == 30 and s["longest_gap_s"] == pytest.approx(0.020, abs=0.001)
    t = stationary.result.t_usec
    steps = np.diff(t)
    gap_at = np.flatnonzero(steps > 15_000)
    assert gap_at.size == 30
    np.testing.assert_allclose(steps[gap_at], 19_992, atol=10)
    assert t[-1] - t[gap_at[0]] < 600_000


def test_stationary_paper_mode_drifts_as_the_simulated_gyro_ramp_predicts(stationary: Replayed) -> None:
    """Paper mode is pure integration. SITL adds a gyro ramp of 1.454e-5 rad/s² to every axis; the
    bias is the mean over the alignment window (the ramp's value at its middle, t_w/2), so the angle
    error at the end T is a/2·((T − t_w/2)² − (t_w/2)²) on each axis."""
    s = stationary.summary
    truth = s["compare"]["truth"]
    assert truth["reference"] == "SIM_STATE"  # preferred to SIMSTATE: it has a quaternion
    assert s["compare"]["vehicle"]["reference"] == "ATTITUDE"
    aligned = s["samples_used"] - s["runs"][0]["alignment_samples"]
    assert truth["samples"] == aligned and s["compare"]["vehicle"]["samples"] == aligned
    half_window = s["runs"][0]["alignment_samples"] / IMU_RATE_HZ / 2
    end = s["duration_s"]
    predicted_deg = math.degrees(GYRO_RAMP_RAD_S2 / 2 * ((end - half_window) ** 2 - half_window**2))
    for axis in ("roll", "pitch", "yaw"):
        assert truth[f"{axis}_max_deg"] == pytest.approx(predicted_deg, rel=0.15), axis


# --------------------------------------------------------------------------- flight
def test_flight_compares_with_attitude_and_truth(flight: dict[str, Replayed]) -> None:
    """Pure integration over 128 s of flight with the gyro ramp: degrees, not tenths (measured: total
    3.7° RMS, 8.9° max against the truth; 3.4° / 8.3° against EKF3's ATTITUDE)."""
    s = flight["auto"].summary
    assert s["imu"] == "highres_imu" and s["rate_hz"] == pytest.approx(IMU_RATE_HZ, abs=0.2)
    assert s["declination_source"] == "--declination-deg"
    vehicle, truth = s["compare"]["vehicle"], s["compare"]["truth"]
    assert (vehicle["reference"], truth["reference"]) == ("ATTITUDE", "SIM_STATE")
    aligned = s["samples_used"] - s["runs"][0]["alignment_samples"]
    assert vehicle["samples"] == truth["samples"] == aligned > 24_000
    for d in (vehicle, truth):
        assert 0.2 < d["roll_rms_deg"] < 4.0 and 0.2 < d["pitch_rms_deg"] < 4.0
        assert 0.5 < d["total_rms_deg"] < 7.0 and d["total_max_deg"] < 15.0
        assert d["yaw_rms_deg"] is not None
    # EKF3 is within ~0.5° of the truth (README), so both comparisons must nearly agree
    assert abs(vehicle["total_rms_deg"] - truth["total_rms_deg"]) < 1.0


@pytest.mark.parametrize("imu", ["raw_imu", "scaled_imu2"])
def test_flight_integer_imu_messages_align_like_highres(flight: dict[str, Replayed], imu: str) -> None:
    ref = flight["auto"].summary["runs"][0]
    s = flight[imu].summary
    assert s["imu"] == imu and s["samples_used"] == 25579
    run = s["runs"][0]
    for angle in ("roll_deg", "pitch_deg", "yaw_deg"):
        assert abs(run[angle] - ref[angle]) < 0.3, angle
    assert s["compare"]["truth"]["total_rms_deg"] < 7.0


def test_flight_scaled_imu3_has_no_motion_data(sitl: Path, run_mavatt) -> None:
    res = run_mavatt("replay", sitl / FLIGHT, "--imu", "scaled_imu3", "--no-progress")
    assert res.rc == 2 and "Traceback" not in res.err
    assert [line for line in res.err_lines if "error" in line] == res.err_lines[-1:]
    assert res.err_lines[-1] == "mavatt replay: error: SCALED_IMU3 of system 1 carries no gyro/accelerometer data"
