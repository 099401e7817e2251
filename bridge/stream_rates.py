"""The IMU stream a vehicle sends us: which message, at what rate, and keeping it there (SPEC §5).

Sans-I/O: :class:`ImuStreamPlanner` takes events (the vehicle appeared, an IMU message
arrived, a COMMAND_ACK, a ground station's stream request, the clock) and returns the
requests to send as plain values (:class:`SetMessageInterval`, :class:`RequestDataStream`);
the service packs and sends them. Times are seconds on any monotonic clock.

What it does, per vehicle:

* **Which message.** ``--imu auto`` asks for HIGHRES_IMU and takes it as soon as one with
  gyro/accelerometer data arrives; when the vehicle refuses the request, or none arrives
  within ``select_wait_s`` (2 s), it falls back to RAW_IMU (SPEC §4). If RAW_IMU does not
  come either but another IMU message does, it takes the best of those (tie order
  HIGHRES_IMU, RAW_IMU, SCALED_IMU, SCALED_IMU2, SCALED_IMU3). An explicit ``--imu`` is
  requested as is.
* **How.** MAV_CMD_SET_MESSAGE_INTERVAL first; when the vehicle answers anything but
  ACCEPTED, or twice does not answer, REQUEST_DATA_STREAM for the stream holding the
  message (MAV_DATA_STREAM_RAW_SENSORS; HIGHRES_IMU is in no stream).
* **Keeping the rate.** The arrival rate is measured over ``window_s``; when it stays
  below ``low_fraction`` of the request for ``check_s`` after a request, the request is
  sent again, with the wait doubling up to ``max_retry_s`` while it stays low.
* **Ground stations.** QGroundControl asks ArduPilot for its streams at low rates
  (REQUEST_DATA_STREAM, RAW_SENSORS at 2 Hz), MAVProxy repeats REQUEST_DATA_STREAM for all
  streams every 15 s, and either may send SET_MESSAGE_INTERVAL. ArduPilot applies a
  REQUEST_DATA_STREAM to every message of the stream, overriding an earlier message
  interval, so such a request would lower the IMU rate. Those requests are still forwarded
  unchanged (their bytes may be signed, and the other messages of the stream are the ground
  station's business); :meth:`ImuStreamPlanner.gcs_request` returns our own request to
  send right after, which restores the IMU rate. A request that raises the rate is left
  alone. Re-assertions are limited to one per ``reassert_min_s``; a later one waits for
  :meth:`ImuStreamPlanner.tick`.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

from bridge.imu_messages import BY_MSGID, BY_NAME, SOURCES, ImuSource

logger = logging.getLogger(__name__)

__all__ = [
    "COMMAND_INT",
    "COMMAND_LONG",
    "MAV_CMD_SET_MESSAGE_INTERVAL",
    "REQUEST_DATA_STREAM",
    "ImuStreamPlanner",
    "Request",
    "RequestDataStream",
    "SetMessageInterval",
    "lowers_imu_rate",
]

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_DATA_STREAM_ALL = 0
MAV_DATA_STREAM_RAW_SENSORS = 1
REQUEST_DATA_STREAM = 66
COMMAND_LONG = 76
COMMAND_INT = 75

# The REQUEST_DATA_STREAM stream of each IMU message (ArduPilot's STREAM_RAW_SENSORS holds
# RAW_IMU and SCALED_IMU2/3; MAVLink's RAW_SENSORS stream means "raw IMU"); HIGHRES_IMU: none.
STREAM_OF = {
    "highres_imu": None,
    "raw_imu": MAV_DATA_STREAM_RAW_SENSORS,
    "scaled_imu": MAV_DATA_STREAM_RAW_SENSORS,
    "scaled_imu2": MAV_DATA_STREAM_RAW_SENSORS,
    "scaled_imu3": MAV_DATA_STREAM_RAW_SENSORS,
}
SMI = "SET_MESSAGE_INTERVAL"
RDS = "REQUEST_DATA_STREAM"


@dataclass(frozen=True)
class SetMessageInterval:
    """MAV_CMD_SET_MESSAGE_INTERVAL: ``msgid`` every ``interval_us`` µs."""

    msgid: int
    interval_us: int


@dataclass(frozen=True)
class RequestDataStream:
    """REQUEST_DATA_STREAM: stream ``stream_id`` at ``rate_hz`` (uint16 Hz), start or stop."""

    stream_id: int
    rate_hz: int
    start: bool = True


Request = SetMessageInterval | RequestDataStream


def _targets(target_system: int, sysid: int) -> bool:
    return target_system == 0 or target_system == sysid


def lowers_imu_rate(msg, sysid: int, imu_msgid: int, rate_hz: float) -> bool:
    """Would this ground-station message lower ``imu_msgid`` of vehicle ``sysid`` below ``rate_hz``?

    ``msg`` is a decoded pymavlink message. REQUEST_DATA_STREAM for all streams or the raw
    sensors that stops them or asks less than ``rate_hz``; SET_MESSAGE_INTERVAL (in
    COMMAND_LONG or COMMAND_INT) for ``imu_msgid`` that disables it (−1), resets it to the
    default (0, rate unknown) or asks a longer interval.
    """
    msgid = msg.get_msgId()
    if msgid == REQUEST_DATA_STREAM:
        if not _targets(msg.target_system, sysid):
            return False
        if msg.req_stream_id not in (MAV_DATA_STREAM_ALL, MAV_DATA_STREAM_RAW_SENSORS):
            return False
        return msg.start_stop == 0 or msg.req_message_rate < rate_hz
    if msgid in (COMMAND_LONG, COMMAND_INT):
        if msg.command != MAV_CMD_SET_MESSAGE_INTERVAL or not _targets(msg.target_system, sysid):
            return False
        if int(round(msg.param1)) != imu_msgid:
            return False
        interval = msg.param2
        if interval == -1 or interval == 0:
            return True
        if interval < 0:
            return False
        return interval > 1e6 / rate_hz * 1.001
    return False


class ImuStreamPlanner:
    """Requests and re-requests one vehicle's IMU stream (see the module docstring).

    ``imu``: ``auto`` or a name of :data:`bridge.imu_messages.BY_NAME`; ``rate_hz``: the rate
    wanted. ``label`` names the vehicle in log lines.
    """

    def __init__(self, imu: str, rate_hz: float, *, label: str = "vehicle", select_wait_s: float = 2.0,
                 ack_timeout_s: float = 1.0, window_s: float = 2.0, check_s: float = 2.0,
                 low_fraction: float = 0.8, max_retry_s: float = 30.0, reassert_min_s: float = 0.05) -> None:
        if imu != "auto" and imu not in BY_NAME:
            raise ValueError(f"unknown IMU {imu!r}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.imu = imu
        self.rate_hz = float(rate_hz)
        self.label = label
        self.select_wait_s = select_wait_s
        self.ack_timeout_s = ack_timeout_s
        self.window_s = window_s
        self.check_s = check_s
        self.low_fraction = low_fraction
        self.max_retry_s = max_retry_s
        self.reassert_min_s = reassert_min_s
        # The message feeding the estimator: known from the start unless auto.
        self.source: ImuSource | None = None if imu == "auto" else BY_NAME[imu]
        self.requested: ImuSource | None = None  # the message we are asking for
        self.method = SMI
        self.started = False
        self.sending = True  # False when the link cannot carry requests (a played tlog): for the status only
        self.requests_sent = 0
        self.reasserts = 0
        self._phase = "idle"  # idle, select (auto: waiting for HIGHRES_IMU), fallback (waiting for RAW_IMU), run
        self._deadline = 0.0
        self._ack_deadline: float | None = None
        self._ack_tries = 0
        self._acked = False
        self._next_check = 0.0
        self._retry_s = check_s
        self._low_logged = False
        self._seen: dict[int, float] = {}  # IMU msgid with data -> last arrival
        self._count = 0  # samples of the requested message
        self._marks: deque[tuple[float, int]] = deque()
        self.measured_hz = 0.0
        self._last_reassert = -1e9
        self._reassert_pending = False

    # ------------------------------------------------------------------ requests
    @property
    def choosing(self) -> bool:
        """Still deciding which message to use (other IMU messages matter only until then)."""
        return self._phase != "run"

    @property
    def interval_us(self) -> int:
        return int(round(1e6 / self.rate_hz))

    def _request(self, now: float) -> list[Request]:
        """Our current request for ``self.requested``, by the current method."""
        src = self.requested
        if src is None:
            return []
        self.requests_sent += 1
        self._next_check = now + self.check_s
        if self.method == SMI:
            if not self._acked:  # once the vehicle has answered, it takes the command
                self._ack_deadline = now + self.ack_timeout_s
            return [SetMessageInterval(src.msgid, self.interval_us)]
        stream = STREAM_OF[src.name]
        if stream is None:
            return [SetMessageInterval(src.msgid, self.interval_us)]
        return [RequestDataStream(stream, max(1, min(65535, int(round(self.rate_hz)))))]

    def _ask_for(self, src: ImuSource, now: float) -> list[Request]:
        self.requested = src
        self.method = SMI
        self._acked = False
        self._ack_tries = 1
        self._count = 0
        self._marks.clear()
        self.measured_hz = 0.0
        self._retry_s = self.check_s
        return self._request(now)

    def start(self, now: float) -> list[Request]:
        """The vehicle appeared (its first HEARTBEAT): the first request."""
        if self.started:
            return []
        self.started = True
        self._marks.append((now, 0))
        if self.imu == "auto":
            self._phase = "select"
            self._deadline = now + self.select_wait_s
            return self._ask_for(BY_NAME["highres_imu"], now)
        self._phase = "run"
        self.source = BY_NAME[self.imu]
        return self._ask_for(self.source, now)

    def _choose(self, src: ImuSource, now: float, why: str) -> list[Request]:
        logger.info("%s: IMU source %s (%s)", self.label, src.name.upper(), why)
        self.source = src
        self._phase = "run"
        if self.requested is src:
            return []
        return self._ask_for(src, now)

    def _fall_back(self, now: float, why: str) -> list[Request]:
        raw = BY_NAME["raw_imu"]
        logger.info("%s: %s; asking for RAW_IMU", self.label, why)
        self._phase = "fallback"
        self._deadline = now + self.select_wait_s
        if raw.msgid in self._seen:
            return self._choose(raw, now, "RAW_IMU already arriving")
        self.source = raw
        return self._ask_for(raw, now)

    # ------------------------------------------------------------------ events
    def on_imu(self, msgid: int, has_data: bool, now: float) -> list[Request]:
        """An IMU message ``msgid`` arrived; ``has_data``: its gyro or accelerometer is nonzero."""
        if not has_data:
            return []
        self._seen[msgid] = now
        if self.requested is not None and msgid == self.requested.msgid:
            self._count += 1
        if self._phase == "select" and msgid == BY_NAME["highres_imu"].msgid:
            return self._choose(BY_MSGID[msgid], now, "HIGHRES_IMU arrives")
        if self._phase == "fallback" and msgid == BY_NAME["raw_imu"].msgid:
            self._phase = "run"
        return []

    def on_ack(self, command: int, result: int, now: float) -> list[Request]:
        """A COMMAND_ACK addressed to us."""
        if command != MAV_CMD_SET_MESSAGE_INTERVAL or self.method != SMI or result == MAV_RESULT_IN_PROGRESS:
            return []
        self._ack_deadline = None
        if result == MAV_RESULT_ACCEPTED:
            self._acked = True
            return []
        src = self.requested
        if src is None:
            return []
        if self._phase == "select" and src.name == "highres_imu":
            return self._fall_back(now, f"the vehicle refused HIGHRES_IMU (MAV_RESULT {result})")
        if STREAM_OF[src.name] is None:
            logger.warning("%s: the vehicle refused %s at %g Hz (MAV_RESULT %d) and it is in no data stream",
                           self.label, src.name.upper(), self.rate_hz, result)
            return []
        logger.info("%s: SET_MESSAGE_INTERVAL refused (MAV_RESULT %d): using REQUEST_DATA_STREAM",
                    self.label, result)
        self.method = RDS
        return self._request(now)

    def gcs_request(self, msg, sysid: int, now: float) -> list[Request]:
        """A ground station's message, forwarded to the vehicle: our request to send right after it
        when it would lower the IMU rate (else nothing)."""
        src = self.requested
        if src is None or not self.started:
            return []
        if not lowers_imu_rate(msg, sysid, src.msgid, self.rate_hz):
            return []
        if now - self._last_reassert < self.reassert_min_s:
            self._reassert_pending = True
            return []
        return self._reassert(now)

    def link_restarted(self, now: float) -> list[Request]:
        """The vehicle link was reconnected (a rebooted autopilot starts with its default rates): ask again."""
        if not self.started:
            return []
        self._acked = False
        self._ack_tries = 1
        return self._request(now)

    def _reassert(self, now: float) -> list[Request]:
        self._last_reassert = now
        self._reassert_pending = False
        self.reasserts += 1
        logger.debug("%s: a ground station's stream request would lower %s: re-asserting %g Hz",
                     self.label, self.requested.name.upper(), self.rate_hz)
        return self._request(now)

    def _measure(self, now: float) -> None:
        marks = self._marks
        marks.append((now, self._count))
        while len(marks) > 2 and marks[1][0] <= now - self.window_s:
            marks.popleft()
        t0, c0 = marks[0]
        if now - t0 >= 0.5 * self.window_s:
            self.measured_hz = (self._count - c0) / (now - t0)

    def tick(self, now: float) -> list[Request]:
        """Call a few times a second: time-outs, rate checks, deferred re-assertions."""
        if not self.started:
            return []
        self._measure(now)
        if self._phase == "select" and now >= self._deadline:
            return self._fall_back(now, f"no HIGHRES_IMU within {self.select_wait_s:g} s")
        if self._phase == "fallback" and now >= self._deadline:
            others = [s for s in SOURCES if s.msgid in self._seen and now - self._seen[s.msgid] < self.window_s]
            if others:
                return self._choose(others[0], now, f"no RAW_IMU within {self.select_wait_s:g} s")
            self._phase = "run"
        if self._reassert_pending and now - self._last_reassert >= self.reassert_min_s:
            return self._reassert(now)
        if self.method == SMI and self._ack_deadline is not None and now >= self._ack_deadline:
            self._ack_deadline = None
            if not self._rate_ok():
                if self._ack_tries < 2:
                    self._ack_tries += 1
                    return self._request(now)
                src = self.requested
                if src is not None and STREAM_OF[src.name] is not None:
                    logger.info("%s: no answer to SET_MESSAGE_INTERVAL: using REQUEST_DATA_STREAM", self.label)
                    self.method = RDS
                    return self._request(now)
        if now >= self._next_check:
            if self._rate_ok():
                self._retry_s = self.check_s
                self._next_check = now + self.check_s
                if self._low_logged:
                    logger.info("%s: %s at %.1f Hz", self.label, self.requested.name.upper(), self.measured_hz)
                    self._low_logged = False
                return []
            if not self._low_logged:
                logger.warning("%s: %s arrives at %.1f Hz, below the %g Hz requested: requesting again",
                               self.label, self.requested.name.upper(), self.measured_hz, self.rate_hz)
                self._low_logged = True
            out = self._request(now)
            self._retry_s = min(self._retry_s * 2.0, self.max_retry_s)
            self._next_check = now + self._retry_s
            return out
        return []

    def _rate_ok(self) -> bool:
        return self.measured_hz >= self.low_fraction * self.rate_hz

    def describe(self) -> str:
        """For the status line: message, measured and requested rate, method."""
        src = self.requested
        if src is None:
            return "no IMU requested"
        how = "" if not self.started or not self.sending else f" via {self.method}{' (acked)' if self._acked else ''}"
        return f"{src.name.upper()} {self.measured_hz:.1f}/{self.rate_hz:g} Hz{how}"
