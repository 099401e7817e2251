"""How late a log's IMU and fixes are (bridge.logs.delays): the rules, the autopilot from the
log's HEARTBEAT, and the replay that compensates them against the simulator's truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.errors import ConfigError
from bridge.logs import logscan
from bridge.logs.codec import MavlinkCodec
from bridge.logs.contents import AUTOPILOT_ARDUPILOT, AUTOPILOT_PX4
from bridge.logs.delays import sensor_delays
from bridge.logs.tlog import TlogWriter
from tests.bridge.replay_helpers import main_quiet

ROOT = Path(__file__).resolve().parents[3]
SAMPLE_FLIGHT = ROOT / "logs" / "sim_flight.tlog"
ARDUCOPTER = {1: (AUTOPILOT_ARDUPILOT, mav.MAV_TYPE_QUADROTOR)}
BUTTERWORTH_20_HZ_S = math.sqrt(2) / (2 * math.pi * 20.0)


def test_the_logged_cutoffs_decide():
    d = sensor_delays(None, None, {(1, "INS_GYRO_FILTER"): 40.0, (1, "INS_ACCEL_FILTER"): 10.0}, {}, 1)
    assert d.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S / 2) and d.accel_s == pytest.approx(BUTTERWORTH_20_HZ_S * 2)
    assert d.source == "INS_GYRO_FILTER 40 Hz"
    off = sensor_delays(None, None, {(1, "INS_GYRO_FILTER"): 0.0, (1, "INS_ACCEL_FILTER"): 0.0}, ARDUCOPTER, 1)
    assert off.gyro_s == off.accel_s == 0.0  # ArduPilot's 0: no filter
    assert sensor_delays(None, None, {(2, "INS_GYRO_FILTER"): 40.0}, {}, 1).gyro_s == 0.0  # another system's


def test_an_ardupilot_without_them_has_its_defaults_by_vehicle():
    copter = sensor_delays(None, None, {}, ARDUCOPTER, 1)
    assert copter.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S) and copter.accel_s == pytest.approx(BUTTERWORTH_20_HZ_S)
    assert "default" in copter.source and copter.fix_shift_usec == 11254 - 120_000
    rover = sensor_delays(None, None, {}, {1: (AUTOPILOT_ARDUPILOT, mav.MAV_TYPE_GROUND_ROVER)}, 1)
    assert rover.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S * 5)  # 4 Hz
    assert rover.accel_s == pytest.approx(BUTTERWORTH_20_HZ_S * 2)  # 10 Hz


def test_px4_and_unknown_sources_are_taken_as_unfiltered_and_the_flag_wins():
    assert sensor_delays(None, None, {}, {1: (AUTOPILOT_PX4, 0)}, 1).gyro_s == 0.0
    assert sensor_delays(None, None, {}, {}, 1).source == "none"
    d = sensor_delays(7.5, 30.0, {(1, "INS_GYRO_FILTER"): 20.0, (1, "GPS1_DELAY_MS"): 200.0}, ARDUCOPTER, 1)
    assert d.gyro_s == d.accel_s == pytest.approx(0.0075) and d.source == "--imu-delay-ms"
    assert d.receiver_s == pytest.approx(0.030) and d.receiver_source == "--gnss-delay-ms"
    for bad in (-1.0, math.nan, 501.0):
        with pytest.raises(ConfigError, match="--imu-delay-ms"):
            sensor_delays(bad, None, {}, {}, 1)
        with pytest.raises(ConfigError, match="--gnss-delay-ms"):
            sensor_delays(None, bad, {}, {}, 1)


def test_an_ardupilots_point_samples_take_half_their_interval_off_its_filters_delay():
    """ArduPilot's samples are its filtered values at their stamp, integrated over the interval
    before it: half an interval early. Off the filters' delay (both), below zero where it is the
    larger; not off a delay given by the flag, nor where no filter is known (PX4's integrated samples, unknown
    sources); an unknown interval takes nothing off."""
    d = sensor_delays(None, None, {}, ARDUCOPTER, 1, 0.005)
    assert d.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S - 0.0025) and d.accel_s == pytest.approx(d.gyro_s)
    assert d.source.endswith(", less half its 5 ms sample interval, as point samples")
    assert d.fix_shift_usec == 11254 - 2500 - 120_000
    # an 80 Hz filter's 2.8 ms in a 50 Hz stream: the sample runs 7.2 ms ahead, carried back
    fast = sensor_delays(None, None, {(1, "INS_GYRO_FILTER"): 80.0}, ARDUCOPTER, 1, 0.02)
    assert fast.gyro_s < 0.0 and fast.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S / 4 - 0.01)
    assert fast.accel_s == pytest.approx(BUTTERWORTH_20_HZ_S - 0.01)
    off = sensor_delays(None, None, {(1, "INS_GYRO_FILTER"): 0.0, (1, "INS_ACCEL_FILTER"): 0.0}, ARDUCOPTER, 1, 0.02)
    assert off.gyro_s == off.accel_s == 0.0 and off.source == "INS_GYRO_FILTER 0 Hz"  # nothing to take it off
    assert sensor_delays(7.5, None, {}, ARDUCOPTER, 1, 0.02).gyro_s == pytest.approx(0.0075)
    assert sensor_delays(None, None, {}, {1: (AUTOPILOT_PX4, 0)}, 1, 0.004).gyro_s == 0.0
    assert sensor_delays(None, None, {}, {}, 1, 0.004).source == "none"
    for unknown in (0.0, math.nan, -0.01):
        assert sensor_delays(None, None, {}, ARDUCOPTER, 1, unknown) == sensor_delays(None, None, {}, ARDUCOPTER, 1)


def test_an_ardupilots_fixes_are_older_than_their_stamps():
    """Stamped when the driver has them: GPS1_DELAY_MS (or GPS_DELAY_MS) when set, else 120 ms;
    the fix moves by the accelerometer's delay less that lag onto the IMU's clock."""
    default = sensor_delays(None, None, {(1, "GPS1_DELAY_MS"): 0.0}, ARDUCOPTER, 1)  # 0: the driver's own
    assert default.receiver_s == pytest.approx(0.120) and "u-blox" in default.receiver_source
    assert default.fix_shift_usec == 11254 - 120_000
    older = sensor_delays(None, None, {(1, "GPS_DELAY_MS"): 220.0}, ARDUCOPTER, 1)
    assert older.receiver_s == pytest.approx(0.220) and older.receiver_source == "GPS_DELAY_MS 220 ms"
    assert sensor_delays(None, None, {}, {1: (AUTOPILOT_PX4, 0)}, 1).receiver_s == 0.0  # the ULog reader's job


def test_the_autopilot_is_the_flight_controllers_heartbeat_in_both_scans(tmp_path: Path):
    """A gimbal's HEARTBEAT (autopilot INVALID) under the same system id comes first; the rover's
    own decides. The bulk scan and the per-frame scan agree."""
    codec = MavlinkCodec()
    path = tmp_path / "rover.tlog"
    gimbal = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GIMBAL, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    rover = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    imu = mav.MAVLink_raw_imu_message(1000, 0, 0, -1000, 0, 0, 0, 200, 0, 400, 0, 0)
    with TlogWriter(path) as out:
        for k, (msg, compid) in enumerate(((gimbal, 154), (rover, 1), (imu, 1))):
            out.write(k + 1, codec.pack(msg, sysid=1, compid=compid))
    for scan in (logscan.scan_bulk, logscan.scan_per_frame):
        assert scan(path).autopilots == {1: (mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav.MAV_TYPE_GROUND_ROVER)}


def test_replay_compensates_the_delay_and_is_closer_to_the_truth(tmp_path: Path):
    """The sample flight went through the simulated ArduPilot's 20 Hz low-pass, its 50 Hz RAW_IMU
    are point samples, and its fixes are stamped 120 ms after their instant (its log says
    INS_GYRO_FILTER 20, GPS1_DELAY_MS 120): compensated (the filter's 11.25 ms less half the 20 ms
    interval, and the receiver's lag), the attitude is closer to the truth than with the filter's
    delay alone (11.25 ms, the point samples taken for interval means) and than with nothing
    compensated; without, the filter learns most of the receiver's lag from the log itself."""
    errors, learned_lag_ms = {}, {}
    runs = (("compensated", ()), ("filter only", ("--imu-delay-ms", "11.25")),
            ("off", ("--imu-delay-ms", "0", "--gnss-delay-ms", "0")))
    for label, flags in runs:
        out = tmp_path / f"{label}.json"
        rc, text = main_quiet("replay", SAMPLE_FLIGHT, "--no-progress", "--summary-json", out, *flags)
        assert rc == 0
        s = json.loads(out.read_text())
        errors[label] = s["compare"]["truth"]
        learned_lag_ms[label] = s["gnss"]["learned_noise"]["receiver_lag_correction_ms"]
        if label == "compensated":
            assert s["delays"] == {"gyro_ms": 1.25, "accel_ms": 1.25,
                                   "source": "INS_GYRO_FILTER 20 Hz, less half its 20 ms sample interval, as point "
                                             "samples",
                                   "receiver_ms": 120.0, "receiver_source": "GPS1_DELAY_MS 120 ms"}
            assert "delays     gyro 1.25 ms, accelerometer 1.25 ms late" in text
            assert "receiver fixes 120.0 ms older than their stamps (GPS1_DELAY_MS 120 ms)" in text
        elif label == "off":
            assert s["delays"]["gyro_ms"] == s["delays"]["receiver_ms"] == 0.0 and "delays " not in text
    best, filter_only = errors["compensated"], errors["filter only"]
    # measured: roll 0.104 against 0.140°, pitch 0.112 against 0.166°, total 0.420 against 0.527°
    assert best["roll_rms_deg"] < 0.9 * filter_only["roll_rms_deg"]
    assert best["pitch_rms_deg"] < 0.8 * filter_only["pitch_rms_deg"]
    assert best["total_rms_deg"] < 0.9 * filter_only["total_rms_deg"]
    assert best["total_rms_deg"] < 0.6 * errors["off"]["total_rms_deg"]
    assert abs(learned_lag_ms["compensated"]) < 15.0 and learned_lag_ms["off"] > 60.0


def test_a_slow_stream_is_carried_back_and_is_closer_to_the_truth(sim_log, tmp_path: Path):
    """A 20 Hz telemetry stream behind the 20 Hz filter: half its 50 ms interval is more than the
    filter's 11.25 ms, so the attitude is carried back 13.75 ms — closer to the truth than not
    carried at all (measured on seed 3: total RMS 0.323 against 0.434°, smoothed 0.088 against
    0.257°)."""
    log = sim_log("slow_stream", "--scenario", "flight", "--duration", "120", "--rate-hz", "20", "--seed", "3")
    truth = {}
    for label, flags in (("carried back", ()), ("not carried", ("--imu-delay-ms", "0"))):
        out = tmp_path / f"{label}.json"
        rc, text = main_quiet("replay", log, "--no-progress", "--smooth", "--summary-json", out, *flags)
        assert rc == 0
        s = json.loads(out.read_text())
        truth[label] = (s["compare"]["truth"]["total_rms_deg"], s["smoothed"]["compare"]["truth"]["total_rms_deg"])
        if label == "carried back":
            assert s["delays"]["gyro_ms"] == s["delays"]["accel_ms"] == -13.75
            assert "the attitude carried back over it" in text
    assert truth["carried back"][0] < 0.85 * truth["not carried"][0]
    assert truth["carried back"][1] < 0.5 * truth["not carried"][1]
