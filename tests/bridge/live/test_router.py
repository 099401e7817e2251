"""Routing decisions: frames packed by pymavlink, framed by our codec, decided as values."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.live.router import Action, Router, payload_byte
from bridge.logs.codec import Frame, MavlinkCodec

HB = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3, 3)
HB_COMPANION = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
HB_GCS = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
ATT = mav.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0, 0, 0)
AQ = mav.MAVLink_attitude_quaternion_message(1000, 1, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])
RAW = mav.MAVLink_raw_imu_message(1000, 0, 0, -1000, 1, 2, 3, 200, 50, -500, 0, 0)


def frame(msg: mav.MAVLink_message, sysid: int = 1, compid: int = 1, seq: int = 0, v1: bool = False) -> Frame:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    if v1:
        m.WIRE_PROTOCOL_VERSION = "1.0"
        m.protocol_marker = 0xFE
        m.mav20 = False
    data = msg.pack(m, force_mavlink1=v1)
    frames = MavlinkCodec().feed(data)
    assert len(frames) == 1
    return frames[0]


def live_router(**kw) -> Router:
    r = Router(**kw)
    assert r.from_vehicle(frame(HB), now=0.0).action is Action.FORWARD
    assert r.live(1)
    return r


def test_every_vehicle_frame_goes_to_the_ground_stations_and_imu_is_inspected() -> None:
    r = Router()
    assert r.from_vehicle(frame(RAW), 0.0).action is Action.FORWARD and r.from_vehicle(frame(RAW), 0.0).inspect
    for msg in (ATT, AQ, mav.MAVLink_sys_status_message(*[0] * 13)):
        route = r.from_vehicle(frame(msg), 0.0)
        assert route.action is Action.FORWARD and not route.inspect
    assert r.from_vehicle(frame(ATT, sysid=7), 0.0).action is Action.FORWARD  # any system


def test_liveness_needs_an_autopilot_heartbeat_and_expires_after_3_s() -> None:
    r = Router()
    r.from_vehicle(frame(HB_COMPANION, compid=191), 0.0)
    r.from_vehicle(frame(HB_GCS, sysid=1, compid=190), 0.0)
    assert not r.live(1) and r.take_changes() == []
    r.from_vehicle(frame(HB), 1.0)
    assert r.live(1) and r.vehicle(1).autopilot_compid == 1
    assert [(c.sysid, c.live) for c in r.take_changes()] == [(1, True)]
    r.tick(3.9)
    assert r.live(1)
    r.tick(4.01)
    assert not r.live(1)
    changes = r.take_changes()
    assert [(c.sysid, c.live) for c in changes] == [(1, False)] and changes[0].silent_s == pytest.approx(3.01)
    r.tick(5.0)
    assert r.take_changes() == []  # said once
    r.from_vehicle(frame(HB_COMPANION, compid=191), 6.0)
    assert not r.live(1)  # a companion's heartbeat does not make the vehicle live
    r.from_vehicle(frame(HB), 9.0)
    changes = r.take_changes()
    assert r.live(1) and changes[0].live and changes[0].silent_s == pytest.approx(8.0)


def test_replace_only_the_autopilots_attitude_when_live_and_ready() -> None:
    r = live_router(replace_attitude=True)
    assert r.from_vehicle(frame(ATT), 0.1).action is Action.FORWARD  # no estimate yet
    r.set_estimate_ready(1)
    assert r.from_vehicle(frame(ATT), 0.1).action is Action.REPLACE
    assert r.from_vehicle(frame(AQ), 0.1).action is Action.REPLACE
    assert r.from_vehicle(frame(ATT, compid=154), 0.1).action is Action.FORWARD  # a gimbal's, not the autopilot's
    assert r.from_vehicle(frame(ATT, sysid=2), 0.1).action is Action.FORWARD  # another system
    r.tick(3.5)
    assert r.from_vehicle(frame(ATT), 3.5).action is Action.FORWARD  # stale: nothing of ours under its id
    assert Router().from_vehicle(frame(ATT), 0).action is Action.FORWARD
    assert live_router(replace_attitude=False).from_vehicle(frame(ATT), 0.1).action is Action.FORWARD


def test_acks_addressed_to_us_are_inspected_and_still_forwarded() -> None:
    r = live_router(compid=200)
    ours = mav.MAVLink_command_ack_message(511, 0, 0, 0, 1, 200)
    theirs = mav.MAVLink_command_ack_message(511, 0, 0, 0, 255, 190)
    route = r.from_vehicle(frame(ours), 0.1)
    assert route.action is Action.FORWARD and route.inspect  # forwarded: no gap in the autopilot's sequence
    route = r.from_vehicle(frame(theirs), 0.1)
    assert route.action is Action.FORWARD and not route.inspect
    assert not r.from_vehicle(frame(mav.MAVLink_command_ack_message(511, 0), v1=True), 0.1).inspect
    assert r.stats.acks_for_us == 1


def test_ground_station_frames_go_up_unless_disabled_looped_or_for_us() -> None:
    r = live_router(compid=200)
    gcs_hb = frame(HB_GCS, sysid=255, compid=190)
    assert r.from_gcs(gcs_hb).action is Action.FORWARD
    smi = mav.MAVLink_command_long_message(1, 1, 511, 0, 27, 500000, 0, 0, 0, 0, 0)
    rds = mav.MAVLink_request_data_stream_message(1, 1, 0, 4, 1)
    arm = mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert r.from_gcs(frame(smi, 255, 190)).inspect and r.from_gcs(frame(rds, 255, 190)).inspect
    assert not r.from_gcs(frame(arm, 255, 190)).inspect
    to_us = mav.MAVLink_command_long_message(1, 200, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    assert r.from_gcs(frame(to_us, 255, 190)).action is Action.ANSWER
    assert r.from_gcs(frame(HB, 1, 1)).action is Action.DROP_LOOP  # the vehicle's own frame coming back
    assert r.from_gcs(frame(HB, 1, 200)).action is Action.DROP_LOOP  # ours coming back
    off = live_router(uplink=False)
    assert off.from_gcs(gcs_hb).action is Action.DROP_UPLINK
    assert off.from_gcs(frame(arm, 255, 190)).action is Action.DROP_UPLINK
    assert off.stats.dropped_uplink == 2


def test_payload_bytes_beyond_a_trimmed_payload_read_as_zero() -> None:
    f = frame(mav.MAVLink_command_ack_message(511, 0, 0, 0, 0, 0))
    assert f.buf[1] < 10  # MAVLink 2 trimmed the zero target fields
    assert payload_byte(f, 8) == 0 and payload_byte(f, 9) == 0
    g = frame(mav.MAVLink_command_ack_message(511, 3, 0, 0, 1, 200))
    assert payload_byte(g, 2) == 3 and payload_byte(g, 8) == 1 and payload_byte(g, 9) == 200
