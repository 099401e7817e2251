"""One pass over a telemetry log: the IMU streams and the reference attitudes in it.

Only the messages mavatt uses are decoded (IMU messages, ATTITUDE, the
simulator's truth, PARAM_VALUE); everything else is only counted by type.

Timing of references. ATTITUDE carries ``time_boot_ms`` and HIL_STATE_QUATERNION
``time_usec``. ArduPilot's SIMSTATE and SIM_STATE carry no time: SITL sends them
in the same 5 ms burst as the IMU messages of that loop, after RAW_IMU, so each
takes the time of the latest IMU message (any type) of its system.
"""

from __future__ import annotations

import logging
import os
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as dialect

from bridge import timeline
from bridge.codec import MavlinkCodec
from bridge.errors import InputError
from bridge.imu_messages import BY_MSGID, RawStream, Samples, choose_stream, sample_row, to_si
from bridge.timeline import TimeStats
from bridge.tlog import TlogReader, TlogStats
from bridge.units import ARDUPILOT_SCALE, RawScale
from estimator import quaternion as quat

logger = logging.getLogger(__name__)

ATTITUDE, SIMSTATE, SIM_STATE, HIL_STATE_QUATERNION, PARAM_VALUE = 30, 164, 108, 115, 22
DECODED = set(BY_MSGID) | {ATTITUDE, SIMSTATE, SIM_STATE, HIL_STATE_QUATERNION, PARAM_VALUE}
# Truth, best first: MAVLink (tlog), then onboard logs (ArduPilot SITL's SIM, PX4 SITL's ground truth).
TRUTH_PRIORITY = ("HIL_STATE_QUATERNION", "SIM_STATE", "SIMSTATE", "SIM", "vehicle_attitude_groundtruth")


def message_name(msgid: int) -> str:
    cls = dialect.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"msgid {msgid}"


@dataclass
class ReferenceTrack:
    """Attitudes of one kind from one system: record index, time (µs) and q_nb (N, 4)."""

    kind: str
    record_index: list[int] = field(default_factory=list)
    t_usec: list[int] = field(default_factory=list)
    q_nb: list[np.ndarray] = field(default_factory=list)  # (4,) each

    def add(self, index: int, t_usec: int, q: np.ndarray) -> None:
        self.record_index.append(index)
        self.t_usec.append(t_usec)
        self.q_nb.append(q)


@dataclass
class LogContents:
    path: str
    stats: TlogStats
    decode_errors: int
    counts: Counter
    streams: dict[tuple[int, str], RawStream]
    references: dict[tuple[int, str], ReferenceTrack]
    params: dict[tuple[int, str], float]

    def systems_with_imu(self) -> list[int]:
        """System ids with IMU data, the one with most samples first."""
        totals: Counter = Counter()
        for (sysid, _), s in self.streams.items():
            totals[sysid] += len(s.t_usec)
        return [sid for sid, _ in totals.most_common()]

    def truth(self, sysid: int) -> ReferenceTrack | None:
        for kind in TRUTH_PRIORITY:
            track = self.references.get((sysid, kind))
            if track is not None and track.t_usec:
                return track
        return None

    def found_types(self) -> str:
        names = [name for name, _ in self.counts.most_common(12)]
        more = len(self.counts) - len(names)
        return ", ".join(names) + (f" and {more} more" if more > 0 else "") if names else "no MAVLink messages"


def scan(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None) -> LogContents:
    """Read a .tlog once. ``progress`` is called now and then with the bytes read so far."""
    reader = TlogReader(path)
    codec = MavlinkCodec()
    counts: Counter = Counter()
    streams: dict[tuple[int, str], RawStream] = {}
    references: dict[tuple[int, str], ReferenceTrack] = {}
    params: dict[tuple[int, str], float] = {}
    last_imu_time: dict[int, int] = defaultdict(int)

    def track(sysid: int, kind: str) -> ReferenceTrack:
        key = (sysid, kind)
        if key not in references:
            references[key] = ReferenceTrack(kind)
        return references[key]

    for index, record in enumerate(reader):
        frame = record.frame
        counts[frame.msgid] += 1
        if progress is not None and index % 8192 == 0:
            progress(reader.stats.bytes_total)
        if frame.msgid not in DECODED:
            continue
        msg = codec.decode(frame)
        if msg is None:
            continue
        sysid = frame.sysid
        source = BY_MSGID.get(frame.msgid)
        if source is not None:
            t_usec, values = sample_row(msg, source)
            key = (sysid, source.name)
            stream = streams.get(key)
            if stream is None:
                stream = streams[key] = RawStream(sysid, source, [], [], [])
            stream.t_usec.append(t_usec)
            stream.values.append(values)
            stream.record_index.append(index)
            last_imu_time[sysid] = t_usec
        elif frame.msgid == ATTITUDE:
            track(sysid, "ATTITUDE").add(index, int(msg.time_boot_ms) * 1000,
                                         quat.from_euler(msg.roll, msg.pitch, msg.yaw))
        elif frame.msgid == HIL_STATE_QUATERNION:
            track(sysid, "HIL_STATE_QUATERNION").add(index, int(msg.time_usec),
                                                     np.asarray(msg.attitude_quaternion, dtype=float))
        elif frame.msgid == SIM_STATE:
            track(sysid, "SIM_STATE").add(index, last_imu_time[sysid],
                                          np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float))
        elif frame.msgid == SIMSTATE:
            track(sysid, "SIMSTATE").add(index, last_imu_time[sysid],
                                         quat.from_euler(msg.roll, msg.pitch, msg.yaw))
        elif frame.msgid == PARAM_VALUE:
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            params[(sysid, name.rstrip("\x00"))] = float(msg.param_value)
    if progress is not None:
        progress(reader.stats.bytes_total)
    if reader.stats.records == 0:
        raise InputError(f"{os.fspath(path)}: not a telemetry log (no MAVLink records found)")
    named = Counter({message_name(k): v for k, v in counts.items()})
    return LogContents(os.fspath(path), reader.stats, codec.stats.decode_errors, named, streams, references, params)


def scan_any(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None) -> LogContents:
    """Read a .tlog, DataFlash .bin or PX4 .ulg, recognized by content (:mod:`bridge.logformat`).

    Onboard logs come back in the same structures as a tlog: streams ``imu0``/``imu1``/… or
    ``sensor_combined`` in SI floats; references keyed ``(sysid, "ATTITUDE")`` for the
    autopilot's estimate (ArduPilot ATT, else XKQ; PX4 vehicle_attitude) and truth as
    :meth:`LogContents.truth` finds it; ``stats`` counts the onboard reader's messages and damage.
    """
    from bridge import dataflash, logformat, ulog

    kind = logformat.sniff(path)
    if kind == "dataflash":
        return dataflash.scan(path, progress)
    if kind == "ulog":
        return ulog.scan(path, progress)
    if kind == "empty":
        raise InputError(f"{os.fspath(path)}: not a telemetry log, DataFlash or ULog (empty file)")
    if kind == "unknown" and os.path.getsize(path) < 64:
        raise InputError(f"{os.fspath(path)}: not a telemetry log, DataFlash .bin or ULog .ulg")
    # A tlog, or something unknown: the tlog reader resynchronizes on MAVLink frames anywhere in it.
    try:
        return scan(path, progress)
    except InputError as exc:
        if kind == "unknown":
            raise InputError(f"{os.fspath(path)}: not a telemetry log, DataFlash .bin or ULog .ulg "
                             "(no MAVLink records, no DataFlash or ULog header)") from exc
        raise


@dataclass
class VehicleImu:
    """The IMU data a command works on: the vehicle, its chosen stream, the samples in SI,
    and the indices of the accepted samples split into runs at each reset."""

    sysid: int
    systems: list[int]
    stream: RawStream
    samples: Samples
    valid: np.ndarray  # indices into samples of the finite, unsaturated ones
    runs: list[np.ndarray]  # indices into ``valid``, one array per run
    time_stats: TimeStats


def vehicle_imu(log: LogContents, imu: str, scale: RawScale = ARDUPILOT_SCALE) -> VehicleImu:
    """Choose the vehicle (most IMU samples) and its stream (``--imu``), convert to SI and apply
    the time rules. Raises InputError with one line when nothing usable is there."""
    systems = log.systems_with_imu()
    if not systems:
        raise InputError(f"{log.path}: no IMU message (HIGHRES_IMU, RAW_IMU, SCALED_IMU/2/3) in the log; "
                         f"found {log.found_types()}")
    sysid = systems[0]
    if len(systems) > 1:
        logger.info("the log holds IMU data from systems %s; using system %d (the most samples)", systems, sysid)
    stream = choose_stream(log.streams, imu, sysid)
    samples = to_si(stream, scale)
    if samples.mag_rescaled:
        logger.warning("HIGHRES_IMU magnetometer reads ~10⁶ too large (ArduPilot before 2026 sends µG): "
                       "rescaled by 1e-6")
    valid = np.flatnonzero(samples.valid)
    verdicts, time_stats = timeline.classify(samples.t_usec[valid])
    runs = timeline.runs(verdicts)
    if not runs:
        raise InputError(f"{log.path}: no usable {stream.source.name.upper()} sample "
                         f"({samples.saturated} saturated, {samples.non_finite} non-finite)")
    return VehicleImu(sysid, systems, stream, samples, valid, runs, time_stats)
