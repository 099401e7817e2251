"""How late a log's IMU is (bridge.logs.imu_delay): the rules, the autopilot from the log's
HEARTBEAT, and the replay that compensates it against the simulator's truth."""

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
from bridge.logs.imu_delay import imu_delay
from bridge.logs.tlog import TlogWriter
from tests.bridge.replay_helpers import main_quiet

ROOT = Path(__file__).resolve().parents[3]
SAMPLE_FLIGHT = ROOT / "logs" / "sim_flight.tlog"
ARDUCOPTER = {1: (AUTOPILOT_ARDUPILOT, mav.MAV_TYPE_QUADROTOR)}
BUTTERWORTH_20_HZ_S = math.sqrt(2) / (2 * math.pi * 20.0)


def test_the_logged_cutoffs_decide():
    d = imu_delay(None, {(1, "INS_GYRO_FILTER"): 40.0, (1, "INS_ACCEL_FILTER"): 10.0}, {}, 1)
    assert d.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S / 2) and d.accel_s == pytest.approx(BUTTERWORTH_20_HZ_S * 2)
    assert d.source == "INS_GYRO_FILTER 40 Hz"
    off = imu_delay(None, {(1, "INS_GYRO_FILTER"): 0.0, (1, "INS_ACCEL_FILTER"): 0.0}, ARDUCOPTER, 1)
    assert off.gyro_s == off.accel_s == 0.0  # ArduPilot's 0: no filter
    assert imu_delay(None, {(2, "INS_GYRO_FILTER"): 40.0}, {}, 1).gyro_s == 0.0  # another system's


def test_an_ardupilot_without_them_has_its_defaults_by_vehicle():
    copter = imu_delay(None, {}, ARDUCOPTER, 1)
    assert copter.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S) and copter.accel_s == pytest.approx(BUTTERWORTH_20_HZ_S)
    assert "default" in copter.source and copter.accel_usec == 11254
    rover = imu_delay(None, {}, {1: (AUTOPILOT_ARDUPILOT, mav.MAV_TYPE_GROUND_ROVER)}, 1)
    assert rover.gyro_s == pytest.approx(BUTTERWORTH_20_HZ_S * 5)  # 4 Hz
    assert rover.accel_s == pytest.approx(BUTTERWORTH_20_HZ_S * 2)  # 10 Hz


def test_px4_and_unknown_sources_are_taken_as_unfiltered_and_the_flag_wins():
    assert imu_delay(None, {}, {1: (AUTOPILOT_PX4, 0)}, 1).gyro_s == 0.0
    assert imu_delay(None, {}, {}, 1).source == "none"
    d = imu_delay(7.5, {(1, "INS_GYRO_FILTER"): 20.0}, ARDUCOPTER, 1)
    assert d.gyro_s == d.accel_s == pytest.approx(0.0075) and d.source == "--imu-delay-ms"
    for bad in (-1.0, math.nan, 501.0):
        with pytest.raises(ConfigError, match="--imu-delay-ms"):
            imu_delay(bad, {}, {}, 1)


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
    """The sample flight went through the simulated ArduPilot's 20 Hz low-pass (its log says
    INS_GYRO_FILTER 20): compensated, the attitude is much closer to the truth than without."""
    errors = {}
    for label, flags in (("compensated", ()), ("off", ("--imu-delay-ms", "0"))):
        out = tmp_path / f"{label}.json"
        rc, text = main_quiet("replay", SAMPLE_FLIGHT, "--no-progress", "--summary-json", out, *flags)
        assert rc == 0
        s = json.loads(out.read_text())
        errors[label] = s["compare"]["truth"]
        if label == "compensated":
            assert s["imu_delay"] == {"gyro_ms": 11.25, "accel_ms": 11.25, "source": "INS_GYRO_FILTER 20 Hz"}
            assert "IMU delay  gyro 11.25 ms" in text
        else:
            assert s["imu_delay"]["gyro_ms"] == 0.0 and "IMU delay" not in text
    for axis in ("roll_rms_deg", "pitch_rms_deg"):
        assert errors["compensated"][axis] < 0.8 * errors["off"][axis], axis
