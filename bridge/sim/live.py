"""The simulated vehicle live (``mavatt sim --out CONN``): the same messages as the .tlog, in real time.

It sends, from --sysid/--compid: HEARTBEAT at 1 Hz, PARAM_VALUE ``COMPASS_DEC`` once at the
start, and the IMU message (--imu) with HIL_STATE_QUATERNION (the truth) at the current
stream rate: ``--stream-hz`` until asked otherwise, at most the sensor rate ``--rate-hz``
(a lower rate sends every n-th sensor sample, as an autopilot's telemetry does). Live, it
also sends ATTITUDE at 10 Hz, as an autopilot reports its own estimate (here: the true
attitude), so that a ground station has a horizon and ``serve --replace-attitude`` has
frames to stand in for. With a GNSS receiver (:class:`GnssStream`) it sends each fix's
GPS_RAW_INT with the first sensor sample at or after the fix's arrival (every fix until asked
for a lower rate; a higher one cannot make more fixes) and SYSTEM_TIME at 1 Hz. Like
ArduPilot it answers

* MAV_CMD_SET_MESSAGE_INTERVAL for its IMU message, HIL_STATE_QUATERNION, ATTITUDE and, with
  a receiver, GPS_RAW_INT and SYSTEM_TIME (interval µs, −1 off, 0 the default) with
  COMMAND_ACK ACCEPTED, and FAILED for messages it does not send;
* REQUEST_DATA_STREAM: MAV_DATA_STREAM_RAW_SENSORS sets RAW_IMU's and SCALED_IMU's rate
  (HIGHRES_IMU is in no stream), EXTENDED_STATUS GPS_RAW_INT's, EXTRA3 SYSTEM_TIME's, ALL
  every one of them, as ArduPilot does;
* PARAM_REQUEST_READ / PARAM_REQUEST_LIST with its parameters: COMPASS_DEC, and
  COMPASS_AUTODEC when it plays an autopilot that learns its declination (``--compass-autodec``);
* any other COMMAND_LONG / COMMAND_INT addressed to it with MAV_RESULT_UNSUPPORTED.

:class:`LiveVehicle` holds that behaviour without I/O (messages in, messages out);
:func:`run_live` paces it against the wall clock over a link from :mod:`bridge.live.transports`.
The scenario is computed in advance, so it ends after --duration; the process then exits.
Messages are built as they are sent (``messages(k)``), so a long run needs no more memory
than the scenario's arrays.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.errors import ConfigError
from bridge.live.transports import Link, TlogFile, open_link, parse_connection
from bridge.logs.codec import Frame, MavlinkCodec

logger = logging.getLogger(__name__)

__all__ = ["LiveVehicle", "run_live"]

MAV_CMD_SET_MESSAGE_INTERVAL = 511
ATTITUDE = 30
HIL_STATE_QUATERNION = 115
GPS_RAW_INT = 24
SYSTEM_TIME = 2
SYSTEM_TIME_HZ = 1.0
IMU_MSGID = {"raw_imu": 27, "scaled_imu": 26, "highres_imu": 105}
IN_STREAM = {"raw_imu": True, "scaled_imu": True, "highres_imu": False}
ATTITUDE_HZ = 10.0


@dataclass
class LiveStats:
    imu_sent: int = 0
    heartbeats: int = 0
    requests: int = 0
    fixes_sent: int = 0


@dataclass(frozen=True)
class GnssStream:
    """A receiver's output for :class:`LiveVehicle`: fix ``i`` (sample time ``t_usec[i]``, µs on
    the boot clock) arrives with sensor sample ``first_sample[i]`` (the first at or after its
    arrival; non-decreasing); ``message(i)`` is its GPS_RAW_INT; ``system_time(t)`` the
    SYSTEM_TIME at boot time ``t`` µs; ``period_us`` the receiver's fix interval."""

    first_sample: list[int]
    t_usec: list[int]
    message: Callable[[int], object]
    system_time: Callable[[int], object]
    period_us: float


class LiveVehicle:
    """The simulated autopilot's MAVLink behaviour (see the module docstring), without I/O.

    ``messages(k)``: (IMU message, HIL_STATE_QUATERNION, ATTITUDE) of sensor sample ``k``;
    ``t_usec``: the samples' times (µs); ``gnss``: the receiver, or None for none.
    """

    def __init__(self, messages: Callable[[int], tuple], t_usec: list[int], *, imu: str, heartbeat,
                 declination_rad: float, sysid: int, compid: int, stream_hz: float,
                 gnss: GnssStream | None = None, compass_autodec: bool | None = None) -> None:
        self.messages = messages
        self.t_usec = t_usec
        self.imu = imu
        self.imu_msgid = IMU_MSGID[imu]
        self.heartbeat = heartbeat
        n_params = 1 if compass_autodec is None else 2
        self.declination = mav.MAVLink_param_value_message(b"COMPASS_DEC", declination_rad,
                                                           mav.MAV_PARAM_TYPE_REAL32, n_params, 0)
        self.params = [self.declination]  # by index; sent once at the start
        if compass_autodec is not None:
            self.params.append(mav.MAVLink_param_value_message(
                b"COMPASS_AUTODEC", float(compass_autodec), mav.MAV_PARAM_TYPE_INT8, n_params, 1))
        self.sysid = sysid
        self.compid = compid
        self.default_interval_us = None if stream_hz <= 0 else 1e6 / stream_hz
        self.imu_interval_us = self.default_interval_us
        self.truth_interval_us = self.default_interval_us
        self.attitude_interval_us: float | None = 1e6 / ATTITUDE_HZ
        self._imu_due: float | None = None
        self._truth_due: float | None = None
        self._attitude_due: float | None = None
        self.gnss = gnss
        # GPS_RAW_INT: every fix by default (an interval up to the receiver's sends them all).
        self.gnss_default_interval_us: float | None = None if gnss is None else gnss.period_us
        self.gnss_interval_us = self.gnss_default_interval_us
        self.system_time_interval_us: float | None = None if gnss is None else 1e6 / SYSTEM_TIME_HZ
        self._gnss_due: float | None = None
        self._system_time_due: float | None = None
        self._next_fix = 0
        self.stats = LiveStats()

    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, self.compid)

    def handle(self, msg) -> list:
        """A message from the link → the messages to answer with."""
        t = msg.get_msgId()
        if t in (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT):
            if not self._for_me(msg.target_system, msg.target_component):
                return []
            result = mav.MAV_RESULT_UNSUPPORTED
            if msg.command == MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self._set_interval(int(round(msg.param1)), msg.param2)
            return [mav.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                    msg.get_srcComponent())]
        if t == mav.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
            if self._for_me(msg.target_system, msg.target_component):
                self._request_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop)
            return []
        if t == mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if not self._for_me(msg.target_system, msg.target_component):
                return []
            name = _text(msg.param_id)
            for i, param in enumerate(self.params):
                if msg.param_index == i or (msg.param_index < 0 and name == _text(param.param_id)):
                    return [param]
            return []
        if t == mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            return list(self.params) if self._for_me(msg.target_system, msg.target_component) else []
        return []

    def _request_stream(self, stream_id: int, rate_hz: int, start_stop: int) -> None:
        """REQUEST_DATA_STREAM: the rate of the messages of the stream (see the module docstring)."""
        interval = 1e6 / rate_hz if start_stop and rate_hz > 0 else None
        every = stream_id == mav.MAV_DATA_STREAM_ALL
        counted = False
        if (every or stream_id == mav.MAV_DATA_STREAM_RAW_SENSORS) and IN_STREAM[self.imu]:
            self.imu_interval_us = interval
            self._imu_due = None
            counted = True
            logger.info("IMU stream: %s by REQUEST_DATA_STREAM", self._rate_text())
        if self.gnss is not None and (every or stream_id == mav.MAV_DATA_STREAM_EXTENDED_STATUS):
            self.gnss_interval_us = interval
            self._gnss_due = None
            counted = True
        if self.gnss is not None and (every or stream_id == mav.MAV_DATA_STREAM_EXTRA3):
            self.system_time_interval_us = interval
            self._system_time_due = None
            counted = True
        self.stats.requests += int(counted)

    def _set_interval(self, msgid: int, interval_us: float) -> int:
        gnss_msgids = () if self.gnss is None else (GPS_RAW_INT, SYSTEM_TIME)
        if msgid not in (self.imu_msgid, HIL_STATE_QUATERNION, ATTITUDE, *gnss_msgids):
            return mav.MAV_RESULT_FAILED
        self.stats.requests += 1
        if interval_us == -1:
            value = None
        elif interval_us == 0:
            value = self.default_interval_us
        elif interval_us > 0:
            value = float(interval_us)
        else:
            return mav.MAV_RESULT_DENIED
        if msgid == self.imu_msgid:
            self.imu_interval_us = value
            self._imu_due = None
            logger.info("IMU stream: %s by SET_MESSAGE_INTERVAL", self._rate_text())
        elif msgid == ATTITUDE:
            self.attitude_interval_us = value if interval_us != 0 else 1e6 / ATTITUDE_HZ
            self._attitude_due = None
        elif msgid == GPS_RAW_INT:
            self.gnss_interval_us = value if interval_us != 0 else self.gnss_default_interval_us
            self._gnss_due = None
        elif msgid == SYSTEM_TIME:
            self.system_time_interval_us = value if interval_us != 0 else 1e6 / SYSTEM_TIME_HZ
            self._system_time_due = None
        else:
            self.truth_interval_us = value
            self._truth_due = None
        return mav.MAV_RESULT_ACCEPTED

    def _rate_text(self) -> str:
        if self.imu_interval_us is None:
            return "off"
        return f"{1e6 / self.imu_interval_us:.1f} Hz"

    @staticmethod
    def _due(t: int, due: float | None, interval: float | None) -> tuple[bool, float | None]:
        """Send the sample at ``t``? Keeps the average rate exact when it is not a divisor of the sensor rate."""
        if interval is None:
            return False, due
        if due is None or due > t + 10 * interval:
            return True, t + interval
        if t >= due:
            due += interval
            return True, due if due > t else t + interval
        return False, due

    def sample(self, k: int) -> list:
        """The messages to send for sensor sample ``k``: its IMU message, truth and ATTITUDE if due,
        then the fixes that have arrived by then (if due) and SYSTEM_TIME (if due)."""
        t = self.t_usec[k]
        send_imu, self._imu_due = self._due(t, self._imu_due, self.imu_interval_us)
        send_truth, self._truth_due = self._due(t, self._truth_due, self.truth_interval_us)
        send_att, self._attitude_due = self._due(t, self._attitude_due, self.attitude_interval_us)
        out = []
        if send_imu or send_truth or send_att:
            imu, truth, attitude = self.messages(k)
            if send_imu:
                out.append(imu)
                self.stats.imu_sent += 1
            if send_truth:
                out.append(truth)
            if send_att:
                out.append(attitude)
        if self.gnss is not None:
            out.extend(self._gnss_messages(k, t))
        return out

    def _gnss_messages(self, k: int, t: int) -> list:
        gnss = self.gnss
        assert gnss is not None
        out = []
        while self._next_fix < len(gnss.first_sample) and gnss.first_sample[self._next_fix] <= k:
            i = self._next_fix
            self._next_fix += 1
            interval = self.gnss_interval_us
            if interval is not None and interval <= gnss.period_us * 1.001:
                send = True  # at or above the receiver's rate: every fix, once
            else:  # a lower rate: the fixes due by their own sample times
                send, self._gnss_due = self._due(gnss.t_usec[i], self._gnss_due, interval)
            if send:
                out.append(gnss.message(i))
                self.stats.fixes_sent += 1
        send_time, self._system_time_due = self._due(t, self._system_time_due, self.system_time_interval_us)
        if send_time:
            out.append(gnss.system_time(t))
        return out


def _text(param_id: str | bytes) -> str:
    """A parameter name as pymavlink gives it (str, or bytes from a hand-built message), without NULs."""
    return (param_id.decode("ascii", "replace") if isinstance(param_id, bytes) else param_id).rstrip("\x00")


async def run_live(out: str, vehicle: LiveVehicle) -> LiveStats:
    """Send the scenario over ``out`` in real time, answering requests; until its end or a signal."""
    endpoint = parse_connection(out)
    if isinstance(endpoint, TlogFile):
        raise ConfigError("--out needs a link (udpout:, udpin:, tcp:, tcpin:, DEVICE); use -o for a .tlog")
    codec = MavlinkCodec()
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()

    def send(link: Link, msgs: list) -> None:
        for m in msgs:
            link.send(codec.pack(m, sysid=vehicle.sysid, compid=vehicle.compid))

    def on_frames(link: Link, peer: object, frames: list[Frame]) -> None:
        for f in frames:
            msg = codec.decode(f)
            if msg is not None:
                send(link, vehicle.handle(msg))

    link = open_link(endpoint, "sim", on_frames)
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
    await link.start()
    if link.local_address is not None:
        logger.info("sim: listening on %s:%d", *link.local_address)
    t_all = vehicle.t_usec
    t0 = t_all[0]
    wall0 = loop.time()
    next_hb = t0
    first = True
    try:
        for k, t in enumerate(t_all):
            wait = wall0 + (t - t0) * 1e-6 - loop.time()
            if wait > 0.0005:
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(stop.wait(), wait)
            if stop.is_set():
                break
            if t >= next_hb:
                send(link, [vehicle.heartbeat])
                vehicle.stats.heartbeats += 1
                if first:
                    send(link, vehicle.params)
                    first = False
                next_hb += 1_000_000
            send(link, vehicle.sample(k))
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        await link.close()
    return vehicle.stats
