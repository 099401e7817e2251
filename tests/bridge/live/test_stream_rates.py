"""IMU and receiver stream requests: which message, how, re-requests, ground stations' requests, and
which of our requests an ACK answers."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.live.stream_rates import (
    AckMatcher,
    GnssStreamPlanner,
    ImuStreamPlanner,
    RequestDataStream,
    SetMessageInterval,
    lowers_imu_rate,
    lowers_message_rate,
)

HIGHRES, RAW, SCALED2 = 105, 27, 116
GPS, SYSTIME = 24, 2
EXTENDED_STATUS, EXTRA3 = 2, 12
GNSS_START = [SetMessageInterval(GPS, 200_000), SetMessageInterval(SYSTIME, 1_000_000)]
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


# --------------------------------------------------------------------------- the receiver's stream
def feed_gnss(p: GnssStreamPlanner, gps_hz: float, t0: float, t1: float, systime_hz: float = 1.0) -> list:
    """GPS_RAW_INT at ``gps_hz`` and SYSTEM_TIME at ``systime_hz`` over [t0, t1), ticking every 0.1 s."""
    out = []
    t = t0
    next_gps = next_st = t0
    while t < t1:
        if gps_hz and t >= next_gps - 1e-9:
            out += p.on_message(GPS, t)
            next_gps += 1.0 / gps_hz
        if systime_hz and t >= next_st - 1e-9:
            out += p.on_message(SYSTIME, t)
            next_st += 1.0 / systime_hz
        out += p.tick(t)
        t = round(t + 0.1, 9)
    return out


def test_gnss_planner_asks_for_gps_raw_int_at_5_hz_and_system_time_at_1_hz() -> None:
    p = GnssStreamPlanner()
    assert p.tick(0.0) == [] and p.gcs_request(mav.MAVLink_request_data_stream_message(1, 1, 0, 1, 1), 1, 0.0) == []
    assert p.start(0.0) == GNSS_START
    assert p.start(0.1) == []  # once
    assert p.on_ack(GPS, ACCEPTED, 0.05) == [] and p.on_ack(SYSTIME, ACCEPTED, 0.05) == []
    assert feed_gnss(p, 5.0, 0.1, 20.0) == []  # at the rates: nothing more to ask
    assert p.measured_hz(GPS) == pytest.approx(5.0, rel=0.1) and p.measured_hz(SYSTIME) == pytest.approx(1.0, rel=0.2)
    assert p.describe() == ("GPS_RAW_INT 5.0/5 Hz via SET_MESSAGE_INTERVAL (acked), "
                            "SYSTEM_TIME 1.0/1 Hz via SET_MESSAGE_INTERVAL (acked)")


def test_gnss_planner_falls_back_to_request_data_stream_per_message() -> None:
    p = GnssStreamPlanner()
    p.start(0.0)
    assert p.on_ack(GPS, UNSUPPORTED, 0.05) == [RequestDataStream(EXTENDED_STATUS, 5)]  # ArduPilot's stream of it
    assert p.on_ack(SYSTIME, ACCEPTED, 0.05) == []
    assert p.kept[GPS].method == "REQUEST_DATA_STREAM" and p.kept[SYSTIME].method == "SET_MESSAGE_INTERVAL"
    q = GnssStreamPlanner()
    q.start(0.0)  # no answer at all: sent twice, then the streams
    assert tick_until(q, 0.1, 2.5) == [*GNSS_START, RequestDataStream(EXTENDED_STATUS, 5), RequestDataStream(EXTRA3, 1)]


def test_gnss_planner_asks_again_with_growing_waits_while_the_rate_stays_low() -> None:
    p = GnssStreamPlanner()
    p.start(0.0)
    p.on_ack(GPS, ACCEPTED, 0.01)
    p.on_ack(SYSTIME, ACCEPTED, 0.01)
    out = feed_gnss(p, 1.0, 0.1, 40.0)  # GPS_RAW_INT at 1 Hz (a vehicle at its default rate)
    assert out and all(r == SetMessageInterval(GPS, 200_000) for r in out)
    assert 3 <= len(out) <= 5  # after 2, 4, 8, 16 s: not every check
    assert feed_gnss(p, 5.0, 40.0, 80.0) == []


def test_gnss_planner_reasserts_after_ground_station_requests_that_would_lower_it() -> None:
    p = GnssStreamPlanner(reassert_min_s=0.05)
    p.start(0.0)
    qgc = mav.MAVLink_request_data_stream_message(1, 1, EXTENDED_STATUS, 2, 1)  # QGroundControl's 2 Hz
    assert p.gcs_request(qgc, 1, 1.0) == [SetMessageInterval(GPS, 200_000)]
    mavproxy = mav.MAVLink_request_data_stream_message(1, 0, 0, 4, 1)  # all streams at 4 Hz: GPS lowered, time not
    assert p.gcs_request(mavproxy, 1, 1.01) == []  # within 50 ms of the last: deferred
    assert p.tick(1.07) == [SetMessageInterval(GPS, 200_000)]
    stop_extra3 = mav.MAVLink_request_data_stream_message(1, 1, EXTRA3, 0, 0)
    assert p.gcs_request(stop_extra3, 1, 2.0) == [SetMessageInterval(SYSTIME, 1_000_000)]
    everything_off = mav.MAVLink_request_data_stream_message(0, 0, 0, 0, 0)
    assert p.gcs_request(everything_off, 1, 3.0) == GNSS_START
    raises = mav.MAVLink_request_data_stream_message(1, 1, EXTENDED_STATUS, 10, 1)
    raw_sensors = mav.MAVLink_request_data_stream_message(1, 1, 1, 2, 1)
    assert p.gcs_request(raises, 1, 4.0) == [] and p.gcs_request(raw_sensors, 1, 5.0) == []
    assert p.reasserts == 4
    p.on_ack(GPS, FAILED, 6.0)  # by REQUEST_DATA_STREAM now: one request for the stream
    assert p.gcs_request(everything_off, 1, 7.0) == [RequestDataStream(EXTENDED_STATUS, 5),
                                                     SetMessageInterval(SYSTIME, 1_000_000)]


def test_gnss_planner_asks_again_on_a_new_connection() -> None:
    p = GnssStreamPlanner()
    assert p.link_restarted(0.0) == []
    p.start(0.0)
    p.on_ack(GPS, ACCEPTED, 0.01)
    assert p.link_restarted(5.0) == GNSS_START and not p.kept[GPS].acked


@pytest.mark.parametrize("msg, msgid, rate_hz, stream_id, lowers", [
    (mav.MAVLink_request_data_stream_message(1, 1, EXTENDED_STATUS, 2, 1), GPS, 5.0, EXTENDED_STATUS, True),
    (mav.MAVLink_request_data_stream_message(1, 1, EXTENDED_STATUS, 5, 1), GPS, 5.0, EXTENDED_STATUS, False),
    (mav.MAVLink_request_data_stream_message(1, 1, EXTRA3, 2, 1), GPS, 5.0, EXTENDED_STATUS, False),
    (mav.MAVLink_request_data_stream_message(0, 0, 0, 4, 1), GPS, 5.0, EXTENDED_STATUS, True),
    (mav.MAVLink_request_data_stream_message(0, 0, 0, 4, 1), SYSTIME, 1.0, EXTRA3, False),
    (mav.MAVLink_request_data_stream_message(1, 1, 1, 2, 1), HIGHRES, 100.0, None, False),  # in no stream
    (mav.MAVLink_request_data_stream_message(1, 1, 0, 2, 1), HIGHRES, 100.0, None, True),  # ALL: assume so
    (mav.MAVLink_command_long_message(1, 1, 511, 0, GPS, 1e6, 0, 0, 0, 0, 0), GPS, 5.0, EXTENDED_STATUS, True),
    (mav.MAVLink_command_long_message(1, 1, 511, 0, GPS, 1e5, 0, 0, 0, 0, 0), GPS, 5.0, EXTENDED_STATUS, False),
])
def test_which_ground_station_requests_lower_a_message_rate(msg, msgid: int, rate_hz: float, stream_id, lowers) -> None:
    assert lowers_message_rate(msg, 1, msgid, rate_hz, stream_id) is lowers


def test_ack_matcher_gives_each_ack_to_the_oldest_unanswered_command() -> None:
    m = AckMatcher(timeout_s=1.0)
    assert m.answered(ACCEPTED, 0.0) is None
    m.sent([SetMessageInterval(RAW, 10_000)], 0.0)
    m.sent([*GNSS_START, RequestDataStream(1, 100)], 0.01)  # REQUEST_DATA_STREAM has no ACK
    assert m.answered(5, 0.02) == RAW  # IN_PROGRESS: the same command's final ACK follows
    assert [m.answered(r, 0.03) for r in (ACCEPTED, FAILED, ACCEPTED)] == [RAW, GPS, SYSTIME]
    assert m.answered(ACCEPTED, 0.04) is None
    m.sent([SetMessageInterval(GPS, 200_000)], 1.0)  # its ACK is lost …
    m.sent([SetMessageInterval(RAW, 10_000)], 2.5)
    assert m.answered(ACCEPTED, 2.6) == RAW  # … and given up after 1 s
