"""IMU stream requests: which message, how, re-requests, and ground stations' requests."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.stream_rates import ImuStreamPlanner, RequestDataStream, SetMessageInterval, lowers_imu_rate

HIGHRES, RAW, SCALED2 = 105, 27, 116
ACCEPTED, FAILED, UNSUPPORTED = 0, 4, 3


def feed(p: ImuStreamPlanner, msgid: int, rate_hz: float, t0: float, t1: float, has_data: bool = True) -> list:
    """Samples of ``msgid`` at ``rate_hz`` over [t0, t1), ticking every 0.1 s; the requests made."""
    out = []
    n = int(round((t1 - t0) * rate_hz))
    next_tick = t0
    for k in range(n):
        t = t0 + k / rate_hz
        out += p.on_imu(msgid, has_data, t)
        if t >= next_tick:
            out += p.tick(t)
            next_tick += 0.1
    return out


def tick_until(p: ImuStreamPlanner, t0: float, t1: float) -> list:
    out = []
    t = t0
    while t < t1:
        out += p.tick(t)
        t += 0.1
    return out


def test_auto_takes_highres_imu_when_it_comes() -> None:
    p = ImuStreamPlanner("auto", 100.0)
    assert p.start(0.0) == [SetMessageInterval(HIGHRES, 10_000)]
    assert p.source is None
    assert p.on_ack(511, ACCEPTED, 0.05) == []
    assert feed(p, HIGHRES, 100.0, 0.1, 4.0) == []
    assert p.source.name == "highres_imu" and p.measured_hz == pytest.approx(100.0, rel=0.05)


def test_auto_falls_back_to_raw_imu_when_refused_or_after_2_s() -> None:
    p = ImuStreamPlanner("auto", 100.0)
    p.start(0.0)
    assert p.on_ack(511, FAILED, 0.05) == [SetMessageInterval(RAW, 10_000)]
    assert p.source.name == "raw_imu"
    q = ImuStreamPlanner("auto", 50.0)
    q.start(0.0)
    assert tick_until(q, 0.0, 1.95) == [SetMessageInterval(HIGHRES, 20_000)]  # one re-send, no answer
    assert tick_until(q, 1.95, 2.1) == [SetMessageInterval(RAW, 20_000)]
    assert feed(q, RAW, 50.0, 2.1, 6.0) == []
    assert q.source.name == "raw_imu"


def test_auto_takes_raw_imu_at_once_if_it_already_arrives() -> None:
    p = ImuStreamPlanner("auto", 100.0)
    p.start(0.0)
    assert p.on_imu(RAW, True, 0.01) == []
    assert p.on_imu(SCALED2, False, 0.01) == []
    assert tick_until(p, 0.0, 2.1)[-1] == SetMessageInterval(RAW, 10_000)
    assert p.source.name == "raw_imu"


def test_auto_takes_another_imu_when_raw_imu_never_comes() -> None:
    p = ImuStreamPlanner("auto", 100.0)
    p.start(0.0)
    p.on_ack(511, FAILED, 0.01)
    out = feed(p, SCALED2, 20.0, 0.1, 2.5)
    assert out[-1] == SetMessageInterval(SCALED2, 10_000)
    assert p.source.name == "scaled_imu2"


def test_refused_set_message_interval_falls_back_to_request_data_stream() -> None:
    p = ImuStreamPlanner("raw_imu", 100.0)
    assert p.source.name == "raw_imu"  # known before the vehicle appears
    assert p.start(0.0) == [SetMessageInterval(RAW, 10_000)]
    assert p.on_ack(511, UNSUPPORTED, 0.1) == [RequestDataStream(1, 100)]
    assert p.method == "REQUEST_DATA_STREAM"


def test_unanswered_set_message_interval_is_sent_twice_then_request_data_stream() -> None:
    p = ImuStreamPlanner("raw_imu", 200.0)
    p.start(0.0)
    out = tick_until(p, 0.1, 2.5)
    assert out == [SetMessageInterval(RAW, 5000), RequestDataStream(1, 200)]


def test_a_rate_that_stays_low_is_requested_again_with_growing_waits() -> None:
    p = ImuStreamPlanner("raw_imu", 100.0)
    p.start(0.0)
    p.on_ack(511, ACCEPTED, 0.05)
    times = []
    for k in range(300):  # the vehicle stays at 10 Hz for 30 s
        t = 0.1 + k * 0.1
        p.on_imu(RAW, True, t)
        times += [t for _ in p.tick(t)]
    assert times == pytest.approx([2.1, 6.1, 14.1, 30.0], abs=0.15)  # the wait doubles: 2, 4, 8, 16 s
    assert feed(p, RAW, 100.0, 30.1, 40.0) == []  # at the rate: no more requests
    assert p.method == "SET_MESSAGE_INTERVAL"  # the vehicle answered once: no fallback


def test_ground_station_requests_that_would_lower_the_rate_are_reasserted() -> None:
    p = ImuStreamPlanner("raw_imu", 100.0, reassert_min_s=0.05)
    p.start(0.0)
    qgc = mav.MAVLink_request_data_stream_message(1, 1, 1, 2, 1)  # QGroundControl: raw sensors at 2 Hz
    assert p.gcs_request(qgc, 1, 1.0) == [SetMessageInterval(RAW, 10_000)]
    mavproxy = mav.MAVLink_request_data_stream_message(1, 0, 0, 4, 1)  # MAVProxy: all streams at 4 Hz
    assert p.gcs_request(mavproxy, 1, 1.01) == []  # within 50 ms of the last: deferred
    assert p.tick(1.02) == []
    assert p.tick(1.06) == [SetMessageInterval(RAW, 10_000)]
    higher = mav.MAVLink_request_data_stream_message(1, 1, 1, 200, 1)
    other_stream = mav.MAVLink_request_data_stream_message(1, 1, 2, 1, 1)
    other_vehicle = mav.MAVLink_request_data_stream_message(2, 1, 1, 2, 1)
    assert p.gcs_request(higher, 1, 2.0) == [] and p.gcs_request(other_stream, 1, 2.1) == []
    assert p.gcs_request(other_vehicle, 1, 2.2) == []
    assert p.reasserts == 2


@pytest.mark.parametrize("msg, lowers", [
    (mav.MAVLink_request_data_stream_message(1, 1, 1, 2, 1), True),
    (mav.MAVLink_request_data_stream_message(1, 1, 1, 100, 0), True),  # stop
    (mav.MAVLink_request_data_stream_message(0, 0, 0, 4, 1), True),  # all streams, broadcast
    (mav.MAVLink_request_data_stream_message(1, 1, 1, 100, 1), False),
    (mav.MAVLink_request_data_stream_message(1, 1, 6, 2, 1), False),  # position stream
    (mav.MAVLink_command_long_message(1, 1, 511, 0, RAW, 500_000, 0, 0, 0, 0, 0), True),
    (mav.MAVLink_command_long_message(1, 1, 511, 0, RAW, -1, 0, 0, 0, 0, 0), True),  # disable
    (mav.MAVLink_command_long_message(1, 1, 511, 0, RAW, 0, 0, 0, 0, 0, 0), True),  # default
    (mav.MAVLink_command_long_message(1, 1, 511, 0, RAW, 5000, 0, 0, 0, 0, 0), False),  # faster
    (mav.MAVLink_command_long_message(1, 1, 511, 0, 30, 500_000, 0, 0, 0, 0, 0), False),  # ATTITUDE
    (mav.MAVLink_command_int_message(1, 1, 0, 511, 0, 0, RAW, 1e6, 0, 0, 0, 0, 0), True),
    (mav.MAVLink_command_long_message(3, 1, 511, 0, RAW, 500_000, 0, 0, 0, 0, 0), False),  # other vehicle
    (mav.MAVLink_command_long_message(1, 1, 400, 0, RAW, 500_000, 0, 0, 0, 0, 0), False),  # arm
])
def test_which_ground_station_requests_lower_the_imu_rate(msg: mav.MAVLink_message, lowers: bool) -> None:
    assert lowers_imu_rate(msg, 1, RAW, 100.0) is lowers


def test_describe_reports_message_rate_and_method() -> None:
    p = ImuStreamPlanner("raw_imu", 100.0)
    assert p.describe() == "no IMU requested"
    p.start(0.0)
    p.on_ack(511, ACCEPTED, 0.1)
    feed(p, RAW, 100.0, 0.1, 3.0)
    assert p.describe() == "RAW_IMU 100.0/100 Hz via SET_MESSAGE_INTERVAL (acked)"
