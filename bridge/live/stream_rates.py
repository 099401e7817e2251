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

:class:`GnssStreamPlanner` does the same for the receiver: GPS_RAW_INT at 5 Hz and SYSTEM_TIME
(the boot ↔ UNIX clock) at 1 Hz, each by SET_MESSAGE_INTERVAL, falling back to
REQUEST_DATA_STREAM (ArduPilot: EXTENDED_STATUS holds GPS_RAW_INT, EXTRA3 SYSTEM_TIME), asked
again while the rate stays low, re-asserted after a ground station's request would lower it
(QGroundControl asks ArduPilot for EXTENDED_STATUS at 2 Hz).

A COMMAND_ACK names the command (MAV_CMD_SET_MESSAGE_INTERVAL) but not the message it was for.
An autopilot answers the commands of a link in order, so :class:`AckMatcher` gives each ACK to
the oldest of our unanswered SET_MESSAGE_INTERVALs: a refused GPS_RAW_INT must not look like a
refused IMU message to the IMU planner.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

from bridge.logs.imu_messages import BY_MSGID, BY_NAME, SOURCES, ImuSource

logger = logging.getLogger(__name__)

__all__ = [
    "AckMatcher",
    "COMMAND_INT",
    "GnssStreamPlanner",
    "COMMAND_LONG",
    "MAV_CMD_SET_MESSAGE_INTERVAL",
    "REQUEST_DATA_STREAM",
    "ImuStreamPlanner",
    "Request",
    "RequestDataStream",
    "SetMessageInterval",
    "lowers_imu_rate",
    "lowers_message_rate",
]

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_DATA_STREAM_ALL = 0
MAV_DATA_STREAM_RAW_SENSORS = 1
MAV_DATA_STREAM_EXTENDED_STATUS = 2
MAV_DATA_STREAM_EXTRA3 = 12
GPS_RAW_INT = 24
SYSTEM_TIME = 2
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


def measured_rate(marks, count: int, now: float, window_s: float) -> float | None:
    """Messages per second over the last ``window_s``: ``marks`` (a deque of (time, count so far))
    gets (now, count) and forgets what is older than the window; None until half a window is seen."""
    marks.append((now, count))
    while len(marks) > 2 and marks[1][0] <= now - window_s:
        marks.popleft()
    t0, c0 = marks[0]
    return (count - c0) / (now - t0) if now - t0 >= 0.5 * window_s else None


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


def lowers_message_rate(msg, sysid: int, msgid: int, rate_hz: float, stream_id: int | None) -> bool:
    """Would this ground-station message lower ``msgid`` of vehicle ``sysid`` below ``rate_hz``?

    ``msg`` is a decoded pymavlink message; ``stream_id`` the REQUEST_DATA_STREAM stream that
    holds ``msgid`` (None: none). REQUEST_DATA_STREAM for all streams or ``stream_id`` that stops
    them or asks less than ``rate_hz``; SET_MESSAGE_INTERVAL (in COMMAND_LONG or COMMAND_INT) for
    ``msgid`` that disables it (−1), resets it to the default (0, rate unknown) or asks a longer
    interval.
    """
    kind = msg.get_msgId()
    if kind == REQUEST_DATA_STREAM:
        if not _targets(msg.target_system, sysid):
            return False
        if msg.req_stream_id != MAV_DATA_STREAM_ALL and (stream_id is None or msg.req_stream_id != stream_id):
            return False
        return msg.start_stop == 0 or msg.req_message_rate < rate_hz
    if kind in (COMMAND_LONG, COMMAND_INT):
        if msg.command != MAV_CMD_SET_MESSAGE_INTERVAL or not _targets(msg.target_system, sysid):
            return False
        if int(round(msg.param1)) != msgid:
            return False
        interval = msg.param2
        if interval == -1 or interval == 0:
            return True
        if interval < 0:
            return False
        return interval > 1e6 / rate_hz * 1.001
    return False


def lowers_imu_rate(msg, sysid: int, imu_msgid: int, rate_hz: float) -> bool:
    """Would this ground-station message lower ``imu_msgid`` of vehicle ``sysid`` below ``rate_hz``?

    :func:`lowers_message_rate` with the raw-sensors stream (for every IMU message: a request
    for raw sensors is re-asserted even for HIGHRES_IMU, which no stream holds).
    """
    return lowers_message_rate(msg, sysid, imu_msgid, rate_hz, MAV_DATA_STREAM_RAW_SENSORS)


class AckMatcher:
    """Which of our SET_MESSAGE_INTERVAL commands to one vehicle a COMMAND_ACK answers (see the
    module docstring): :meth:`sent` for each request sent, :meth:`answered` for each ACK of
    MAV_CMD_SET_MESSAGE_INTERVAL addressed to us. A command unanswered for ``timeout_s`` is given
    up (the command or its ACK was lost), so a lost ACK does not shift the later ones for long."""

    def __init__(self, timeout_s: float = 1.0) -> None:
        self.timeout_s = timeout_s
        self._waiting: deque[tuple[float, int]] = deque()  # (sent at, msgid), oldest first

    def sent(self, requests: list[Request], now: float) -> None:
        for req in requests:
            if isinstance(req, SetMessageInterval):
                self._waiting.append((now, req.msgid))

    def answered(self, result: int, now: float) -> int | None:
        """The msgid of the command this ACK answers (None when none is waiting). A MAV_RESULT_IN_PROGRESS
        answer leaves the command waiting for its final ACK."""
        waiting = self._waiting
        while waiting and waiting[0][0] < now - self.timeout_s:
            waiting.popleft()
        if not waiting:
            return None
        if result == MAV_RESULT_IN_PROGRESS:
            return waiting[0][1]
        return waiting.popleft()[1]


class ImuStreamPlanner:
    """Requests and re-requests one vehicle's IMU stream (see the module docstring).

    ``imu``: ``auto`` or a name of :data:`bridge.logs.imu_messages.BY_NAME`; ``rate_hz``: the rate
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
        rate = measured_rate(self._marks, self._count, now, self.window_s)
        if rate is not None:
            self.measured_hz = rate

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


@dataclass(frozen=True)
class WantedMessage:
    """A message to keep at ``rate_hz``; ``stream_id``: the REQUEST_DATA_STREAM stream holding it."""

    name: str
    msgid: int
    rate_hz: float
    stream_id: int | None


class _KeptMessage:
    """One message kept at its rate: the request, its method, the ACK, the measured rate, re-requests
    (the logic of :class:`ImuStreamPlanner` for a message whose choice is made)."""

    def __init__(self, wanted: WantedMessage, label: str, ack_timeout_s: float, window_s: float, check_s: float,
                 low_fraction: float, max_retry_s: float) -> None:
        self.wanted = wanted
        self.label = label
        self.ack_timeout_s = ack_timeout_s
        # A slow message needs a longer window for its rate to mean anything (8 messages at least).
        self.window_s = max(window_s, 8.0 / wanted.rate_hz)
        self.check_s = max(check_s, self.window_s)
        self.low_fraction = low_fraction
        self.max_retry_s = max_retry_s
        self.method = SMI
        self.acked = False
        self.requests_sent = 0
        self.measured_hz = 0.0
        self._ack_deadline: float | None = None
        self._ack_tries = 0
        self._next_check = 0.0
        self._retry_s = self.check_s
        self._low_logged = False
        self._count = 0
        self._marks: deque[tuple[float, int]] = deque()

    @property
    def interval_us(self) -> int:
        return int(round(1e6 / self.wanted.rate_hz))

    def request(self, now: float) -> list[Request]:
        self.requests_sent += 1
        self._next_check = now + self.check_s
        w = self.wanted
        if self.method == SMI or w.stream_id is None:
            if not self.acked:
                self._ack_deadline = now + self.ack_timeout_s
            return [SetMessageInterval(w.msgid, self.interval_us)]
        return [RequestDataStream(w.stream_id, max(1, min(65535, int(round(w.rate_hz)))))]

    def start(self, now: float) -> list[Request]:
        self._marks.append((now, 0))
        self._ack_tries = 1
        return self.request(now)

    def arrived(self) -> None:
        self._count += 1

    def on_ack(self, result: int, now: float) -> list[Request]:
        if self.method != SMI or result == MAV_RESULT_IN_PROGRESS:
            return []
        self._ack_deadline = None
        if result == MAV_RESULT_ACCEPTED:
            self.acked = True
            return []
        if self.wanted.stream_id is None:
            logger.info("%s: the vehicle refused %s (MAV_RESULT %d) and it is in no data stream", self.label,
                        self.wanted.name, result)
            return []
        logger.info("%s: SET_MESSAGE_INTERVAL for %s refused (MAV_RESULT %d): using REQUEST_DATA_STREAM",
                    self.label, self.wanted.name, result)
        self.method = RDS
        return self.request(now)

    def link_restarted(self, now: float) -> list[Request]:
        self.acked = False
        self._ack_tries = 1
        return self.request(now)

    def _measure(self, now: float) -> None:
        rate = measured_rate(self._marks, self._count, now, self.window_s)
        if rate is not None:
            self.measured_hz = rate

    def rate_ok(self) -> bool:
        return self.measured_hz >= self.low_fraction * self.wanted.rate_hz

    def tick(self, now: float) -> list[Request]:
        self._measure(now)
        if self.method == SMI and self._ack_deadline is not None and now >= self._ack_deadline:
            self._ack_deadline = None
            if not self.rate_ok():
                if self._ack_tries < 2:
                    self._ack_tries += 1
                    return self.request(now)
                if self.wanted.stream_id is not None:
                    logger.info("%s: no answer to SET_MESSAGE_INTERVAL for %s: using REQUEST_DATA_STREAM",
                                self.label, self.wanted.name)
                    self.method = RDS
                    return self.request(now)
        if now < self._next_check:
            return []
        w = self.wanted
        if self.rate_ok():
            self._retry_s = self.check_s
            self._next_check = now + self.check_s
            if self._low_logged:
                logger.info("%s: %s at %.1f Hz", self.label, w.name, self.measured_hz)
                self._low_logged = False
            return []
        if not self._low_logged:  # a vehicle without a receiver may never send it: info, not a warning
            logger.info("%s: %s arrives at %.1f Hz, below the %g Hz requested: requesting again (less and "
                        "less often while it stays low)", self.label, w.name, self.measured_hz, w.rate_hz)
            self._low_logged = True
        out = self.request(now)
        self._retry_s = min(self._retry_s * 2.0, self.max_retry_s)
        self._next_check = now + self._retry_s
        return out


GNSS_MESSAGES = (WantedMessage("GPS_RAW_INT", GPS_RAW_INT, 5.0, MAV_DATA_STREAM_EXTENDED_STATUS),
                 WantedMessage("SYSTEM_TIME", SYSTEM_TIME, 1.0, MAV_DATA_STREAM_EXTRA3))


class GnssStreamPlanner:
    """Requests and re-requests one vehicle's receiver messages (see the module docstring):
    ``messages`` (default GPS_RAW_INT at 5 Hz, SYSTEM_TIME at 1 Hz), each kept at its rate.

    Events as for :class:`ImuStreamPlanner`: :meth:`start`, :meth:`on_message` (one of the
    messages arrived), :meth:`on_ack` (an ACK :class:`AckMatcher` attributed to one of them),
    :meth:`gcs_request`, :meth:`link_restarted`, :meth:`tick`; each returns the requests to send.
    """

    def __init__(self, *, label: str = "vehicle", messages: tuple[WantedMessage, ...] = GNSS_MESSAGES,
                 ack_timeout_s: float = 1.0, window_s: float = 2.0, check_s: float = 2.0, low_fraction: float = 0.8,
                 max_retry_s: float = 30.0, reassert_min_s: float = 0.05) -> None:
        for w in messages:
            if not w.rate_hz > 0:
                raise ValueError(f"{w.name}: rate_hz must be > 0, got {w.rate_hz}")
        self.label = label
        self.reassert_min_s = reassert_min_s
        self.kept = {w.msgid: _KeptMessage(w, label, ack_timeout_s, window_s, check_s, low_fraction, max_retry_s)
                     for w in messages}
        self.started = False
        self.sending = True  # False when the link cannot carry requests (a played tlog): for the status only
        self.reasserts = 0
        self._last_reassert = -1e9
        self._pending: set[int] = set()  # msgids whose re-assertion waits for reassert_min_s

    @property
    def msgids(self) -> frozenset[int]:
        return frozenset(self.kept)

    def start(self, now: float) -> list[Request]:
        """The vehicle appeared: the first requests."""
        if self.started:
            return []
        self.started = True
        return [r for k in self.kept.values() for r in k.start(now)]

    def on_message(self, msgid: int, now: float) -> list[Request]:
        k = self.kept.get(msgid)
        if k is not None:
            k.arrived()
        return []

    def on_ack(self, msgid: int, result: int, now: float) -> list[Request]:
        """A COMMAND_ACK of our SET_MESSAGE_INTERVAL for ``msgid``."""
        k = self.kept.get(msgid)
        return k.on_ack(result, now) if k is not None and self.started else []

    def gcs_request(self, msg, sysid: int, now: float) -> list[Request]:
        """A ground station's message, forwarded to the vehicle: our requests to send right after it
        for the messages whose rate it would lower (else nothing)."""
        if not self.started:
            return []
        lowered = {msgid for msgid, k in self.kept.items()
                   if lowers_message_rate(msg, sysid, msgid, k.wanted.rate_hz, k.wanted.stream_id)}
        if not lowered:
            return []
        if now - self._last_reassert < self.reassert_min_s:
            self._pending |= lowered
            return []
        return self._reassert(lowered, now)

    def _reassert(self, msgids: set[int], now: float) -> list[Request]:
        self._last_reassert = now
        self._pending = set()
        self.reasserts += 1
        out: list[Request] = []
        for msgid, k in self.kept.items():
            if msgid not in msgids:
                continue
            logger.debug("%s: a ground station's stream request would lower %s: re-asserting %g Hz", self.label,
                         k.wanted.name, k.wanted.rate_hz)
            for req in k.request(now):
                if req not in out:  # one REQUEST_DATA_STREAM serves the messages of its stream
                    out.append(req)
        return out

    def link_restarted(self, now: float) -> list[Request]:
        """The vehicle link was reconnected: ask again."""
        if not self.started:
            return []
        return [r for k in self.kept.values() for r in k.link_restarted(now)]

    def tick(self, now: float) -> list[Request]:
        """Call a few times a second: time-outs, rate checks, deferred re-assertions."""
        if not self.started:
            return []
        if self._pending and now - self._last_reassert >= self.reassert_min_s:
            return self._reassert(self._pending, now)
        return [r for k in self.kept.values() for r in k.tick(now)]

    def measured_hz(self, msgid: int) -> float:
        return self.kept[msgid].measured_hz

    def describe(self) -> str:
        """For the status line: each message's measured and requested rate, and how it is asked for."""
        parts = []
        for k in self.kept.values():
            how = "" if not self.started or not self.sending else f" via {k.method}{' (acked)' if k.acked else ''}"
            parts.append(f"{k.wanted.name} {k.measured_hz:.1f}/{k.wanted.rate_hz:g} Hz{how}")
        return ", ".join(parts)
