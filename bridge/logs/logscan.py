"""One pass over a telemetry log: the IMU streams and the reference attitudes in it.

Only the messages mavatt uses are decoded (IMU messages, ATTITUDE, the
simulator's truth, PARAM_VALUE, the GNSS receivers' GPS_RAW_INT/GPS2_RAW with SYSTEM_TIME);
everything else is only counted by type.

Timing of references. ATTITUDE carries ``time_boot_ms`` and HIL_STATE_QUATERNION
``time_usec``. ArduPilot's SIMSTATE and SIM_STATE carry no time: SITL sends them
in the same 5 ms burst as the IMU messages of that loop, after RAW_IMU, so each
takes the time of the latest IMU message (any type) of its system.

GNSS fixes (:mod:`bridge.logs.gnss_messages`): GPS_RAW_INT and GPS2_RAW carry their own time (boot
or UNIX time, placed on the boot clock through SYSTEM_TIME); their arrival time is, as for
SIM_STATE, the time of the latest IMU message of the system before the record.
"""

from __future__ import annotations

import logging
import os
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as dialect

from bridge.errors import InputError
from bridge.logs import fastscan, gnss_messages, timeline, timeline_batch
from bridge.logs.codec import MavlinkCodec, make_frame
from bridge.logs.contents import DecodedChunk, LogContents, ReferenceTrack
from bridge.logs.gnss_messages import (  # GNSS_MSGIDS: GPS_RAW_INT, GPS2_RAW, SYSTEM_TIME
    GNSS_MSGIDS,
    RECEIVER,
    SYSTEM_TIME,
)
from bridge.logs.imu_messages import BY_MSGID, BY_NAME, FIELDS, RawStream, Samples, choose_stream, sample_row, to_si
from bridge.logs.prefetch import prefetch
from bridge.logs.timeline import TimeStats
from bridge.logs.tlog import TlogReader, TlogStats
from bridge.logs.tlog import logger as _tlog_logger
from bridge.logs.units import ARDUPILOT_SCALE, RawScale
from estimator import quaternion as quat
from estimator.gnss import GnssFixes

logger = logging.getLogger(__name__)

HEARTBEAT, ATTITUDE, SIMSTATE, SIM_STATE, HIL_STATE_QUATERNION, PARAM_VALUE = 0, 30, 164, 108, 115, 22
DECODED = set(BY_MSGID) | {HEARTBEAT, ATTITUDE, SIMSTATE, SIM_STATE, HIL_STATE_QUATERNION, PARAM_VALUE} | GNSS_MSGIDS
MAV_AUTOPILOT_INVALID = 8  # a HEARTBEAT from a component that is no flight controller (gimbal, camera, GCS)
TRUTH_MSGIDS = {"HIL_STATE_QUATERNION": HIL_STATE_QUATERNION, "SIM_STATE": SIM_STATE, "SIMSTATE": SIMSTATE}


def message_name(msgid: int) -> str:
    cls = dialect.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"msgid {msgid}"


def scan(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None) -> LogContents:
    """Read a .tlog once. ``progress`` is called now and then with the bytes read so far.

    The bulk path (:func:`scan_bulk`): the same contents as :func:`scan_per_frame`, which a
    test holds it to on clean, corrupted and truncated logs.
    """
    return scan_bulk(path, progress)


def scan_per_frame(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None) -> LogContents:
    """Read a .tlog once, frame by frame: TlogReader and pymavlink's decode of each frame."""
    reader = TlogReader(path)
    codec = MavlinkCodec()
    counts: Counter = Counter()
    streams: dict[tuple[int, str], RawStream] = {}
    references: dict[tuple[int, str], ReferenceTrack] = {}
    params: dict[tuple[int, str], float] = {}
    autopilots: dict[int, tuple[int, int]] = {}
    last_imu_time: dict[int, int] = defaultdict(int)
    gnss = gnss_messages.PerMessageGnss()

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
        elif frame.msgid == HEARTBEAT:
            if msg.autopilot != MAV_AUTOPILOT_INVALID:
                autopilots.setdefault(sysid, (int(msg.autopilot), int(msg.type)))
        elif frame.msgid == SYSTEM_TIME:
            gnss.system_time(sysid, int(msg.time_unix_usec), int(msg.time_boot_ms))
        else:  # GPS_RAW_INT, GPS2_RAW
            gnss.fix(sysid, msg, RECEIVER[frame.msgid], last_imu_time[sysid])
    if progress is not None:
        progress(reader.stats.bytes_total)
    if reader.stats.records == 0:
        raise InputError(f"{os.fspath(path)}: not a telemetry log (no MAVLink records found)")
    named = Counter({message_name(k): v for k, v in counts.items()})
    fixes, unplaced = gnss.result()
    return LogContents(os.fspath(path), reader.stats, codec.stats.decode_errors, named, streams, references, params,
                       fixes, unplaced, autopilots)


_DECODED_IDS = np.array(sorted(DECODED), dtype=np.int64)


def _groups(ids: np.ndarray, sysids: np.ndarray, counts: Counter) -> list[tuple[int, int, np.ndarray]]:
    """Count the chunk's messages by msgid into ``counts`` (a new msgid enters at its first
    appearance) and return, for the msgids mavatt decodes, (msgid, sysid, record indices)
    in the order each pair first appears."""
    if not ids.size:
        return []
    if int(ids.max()) >= 1 << 16:  # MAVLink 2 ids reach 2²⁴: too large for a count table
        uniq, first, cnt = np.unique(ids, return_index=True, return_counts=True)
    else:
        cnt_all = np.bincount(ids)
        uniq = np.flatnonzero(cnt_all)
        cnt = cnt_all[uniq]
        first = np.array([int(np.argmax(ids == m)) if int(m) not in counts else 0 for m in uniq], np.int64)
    for j in np.argsort(first, kind="stable"):
        counts[int(uniq[j])] += int(cnt[j])
    groups = []
    for m in uniq[np.isin(uniq, _DECODED_IDS)]:
        mask = ids == m
        present = np.flatnonzero(np.bincount(sysids[mask], minlength=256))
        for sid in present:
            sel = np.flatnonzero(mask) if present.size == 1 else np.flatnonzero(mask & (sysids == sid))
            groups.append((int(m), int(sid), sel))
    groups.sort(key=lambda g: int(g[2][0]))
    return groups


@dataclass
class ChunkScan:
    """A tlog read chunk by chunk (:mod:`bridge.logs.fastscan`): framing compiled, payloads decoded
    per message type with numpy; PARAM_VALUE (a few per log) through pymavlink.

    Iterate :meth:`chunks` once; ``stats``, ``counts`` (by msgid) and ``params`` fill as it
    goes. Memory: one chunk.
    """

    path: str
    chunk_bytes: int = fastscan.DEFAULT_CHUNK_BYTES
    stats: TlogStats = field(default_factory=TlogStats)
    counts: Counter = field(default_factory=Counter)
    params: dict[tuple[int, str], float] = field(default_factory=dict)
    autopilots: dict[int, tuple[int, int]] = field(default_factory=dict)
    codec: MavlinkCodec = field(default_factory=MavlinkCodec)
    # msgids decoded in full (None: all of DECODED); of the other IMU messages only the time is
    # decoded, for the timing of SIM_STATE/SIMSTATE and GNSS fixes. Set between chunks (a replay
    # sets it once its choices are made: one IMU stream, its references and GNSS_MSGIDS).
    # SYSTEM_TIME (1 Hz) is decoded whatever it says: the GPS fixes of later chunks need it.
    decode_only: frozenset[int] | None = None
    _last_imu_time: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    # sysid → the latest SYSTEM_TIME so far (time_unix_usec, time_boot_ms), and the latest with
    # a nonzero time_unix_usec.
    _system_time: dict[int, tuple[int, int]] = field(default_factory=dict)
    _system_time_known: dict[int, tuple[int, int]] = field(default_factory=dict)

    def chunks(self) -> Iterator[DecodedChunk]:
        for chunk in fastscan.records(self.path, self.stats, self.chunk_bytes):
            yield self._decode(chunk)

    def _decode(self, chunk: fastscan.Chunk) -> DecodedChunk:
        streams: dict[tuple[int, str], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        references: dict[tuple[int, str], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        out = DecodedChunk(streams, references, self.stats.bytes_total)
        groups = _groups(chunk.msgid, chunk.sysid, self.counts)
        if not groups:
            return out
        only = self.decode_only
        # IMU messages first: SIM_STATE/SIMSTATE take the time of the latest IMU message before them.
        imu_rec: dict[int, list[np.ndarray]] = defaultdict(list)
        imu_t: dict[int, list[np.ndarray]] = defaultdict(list)
        for msgid, sysid, sel in groups:
            source = BY_MSGID.get(msgid)
            if source is None:
                continue
            rec = chunk.first_record + sel
            if only is None or msgid in only:
                arr = fastscan.payloads(chunk, sel, msgid)
                t = arr[source.time_field].astype(np.int64)
            else:
                t = fastscan.field(chunk, sel, msgid, source.time_field).astype(np.int64)
            if source.time_field != "time_usec":
                t = t * 1000
            if only is None or msgid in only:
                streams[(sysid, source.name)] = (t, _imu_fields(arr), rec)
            imu_rec[sysid].append(rec)
            imu_t[sysid].append(t)
        previous_imu_time = dict(self._last_imu_time)
        imu_sorted: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for sysid in imu_rec:
            rec = np.concatenate(imu_rec[sysid])
            order = np.argsort(rec, kind="stable")
            imu_sorted[sysid] = (rec[order], np.concatenate(imu_t[sysid])[order])
            self._last_imu_time[sysid] = int(imu_sorted[sysid][1][-1])

        self._gnss(chunk, groups, imu_sorted, previous_imu_time, out)

        for msgid, sysid, sel in groups:
            if msgid == HEARTBEAT:
                self._heartbeats(chunk, sysid, sel)
            if (msgid in BY_MSGID or msgid in (PARAM_VALUE, HEARTBEAT) or msgid in GNSS_MSGIDS
                    or (only is not None and msgid not in only)):
                continue
            arr = fastscan.payloads(chunk, sel, msgid)
            rec = chunk.first_record + sel
            if msgid == ATTITUDE:
                kind, t = "ATTITUDE", arr["time_boot_ms"].astype(np.int64) * 1000
                q = _from_euler_each(arr["roll"], arr["pitch"], arr["yaw"])
            elif msgid == HIL_STATE_QUATERNION:
                kind, t = "HIL_STATE_QUATERNION", arr["time_usec"].astype(np.int64)
                q = arr["attitude_quaternion"].astype(float)
            elif msgid == SIM_STATE:
                kind, t = "SIM_STATE", _latest_before(rec, imu_sorted.get(sysid), previous_imu_time.get(sysid, 0))
                q = np.column_stack([arr[f].astype(float) for f in ("q1", "q2", "q3", "q4")])
            else:  # SIMSTATE
                kind, t = "SIMSTATE", _latest_before(rec, imu_sorted.get(sysid), previous_imu_time.get(sysid, 0))
                q = _from_euler_each(arr["roll"], arr["pitch"], arr["yaw"])
            references[(sysid, kind)] = (rec, t, q)

        param_groups = [g[2] for g in groups if g[0] == PARAM_VALUE]
        for k in np.sort(np.concatenate(param_groups)) if param_groups else ():
            msg = self.codec.decode(make_frame(chunk.frame_bytes(int(k)), 0, int(chunk.length[k]), True))
            if msg is None:
                continue
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            self.params[(int(chunk.sysid[k]), name.rstrip("\x00"))] = float(msg.param_value)
        return out

    def _heartbeats(self, chunk: fastscan.Chunk, sysid: int, sel: np.ndarray) -> None:
        """The system's autopilot and vehicle type, from its first flight controller's HEARTBEAT."""
        if sysid in self.autopilots:
            return
        arr = fastscan.payloads(chunk, sel, HEARTBEAT)
        own = np.flatnonzero(arr["autopilot"] != MAV_AUTOPILOT_INVALID)
        if own.size:
            self.autopilots[sysid] = (int(arr["autopilot"][own[0]]), int(arr["type"][own[0]]))

    def _gnss(self, chunk: fastscan.Chunk, groups: list[tuple[int, int, np.ndarray]],
              imu_sorted: dict[int, tuple[np.ndarray, np.ndarray]], previous_imu_time: dict[int, int],
              out: DecodedChunk) -> None:
        """The chunk's GPS_RAW_INT/GPS2_RAW fixes into ``out`` (per sysid, arrival order); then the
        SYSTEM_TIME state for the next chunks. A few records a second: numpy over each group."""
        only = self.decode_only
        system_times = {sysid: sel for msgid, sysid, sel in groups if msgid == SYSTEM_TIME}
        st_fields = {sysid: fastscan.payloads(chunk, sel, SYSTEM_TIME) for sysid, sel in system_times.items()}
        parts: dict[int, list[tuple[np.ndarray, np.ndarray, int]]] = {}
        for msgid, sysid, sel in groups:
            if msgid in RECEIVER and (only is None or msgid in only):
                parts.setdefault(sysid, []).append((sel, fastscan.payloads(chunk, sel, msgid), RECEIVER[msgid]))
        for sysid, pieces in parts.items():
            sel = np.concatenate([p[0] for p in pieces])
            order = np.argsort(sel, kind="stable")
            sel = sel[order]
            cols = {name: np.concatenate([gnss_messages.columns_of(p[1])[name] for p in pieces])[order]
                    for name in gnss_messages.COLUMNS}
            receiver = np.concatenate([np.full(p[0].size, p[2], np.int64) for p in pieces])[order]
            arrival = _latest_before(chunk.first_record + sel, imu_sorted.get(sysid), previous_imu_time.get(sysid, 0))
            st_sel, st = system_times.get(sysid, np.zeros(0, np.int64)), st_fields.get(sysid)
            unix = st["time_unix_usec"] if st is not None else np.zeros(0, np.uint64)
            boot = st["time_boot_ms"] if st is not None else np.zeros(0, np.uint32)
            latest = _system_time_before(sel, st_sel, unix, boot, self._system_time.get(sysid))
            known = unix != 0
            latest_known = _system_time_before(sel, st_sel[known], unix[known], boot[known],
                                               self._system_time_known.get(sysid))
            fixes, unplaced = gnss_messages.fixes(cols, receiver, arrival, *latest, *latest_known)
            out.gnss[sysid] = fixes
            out.gnss_unplaced += unplaced
        for sysid, st in st_fields.items():
            unix, boot = st["time_unix_usec"], st["time_boot_ms"]
            self._system_time[sysid] = (int(unix[-1]), int(boot[-1]))
            nonzero = np.flatnonzero(unix != 0)
            if nonzero.size:
                self._system_time_known[sysid] = (int(unix[nonzero[-1]]), int(boot[nonzero[-1]]))

    def finish(self) -> None:
        """After the last chunk: one line about damage, or InputError when no record was found."""
        stats = self.stats
        if stats.records == 0:
            raise InputError(f"{self.path}: not a telemetry log (no MAVLink records found)")
        if stats.bytes_skipped or stats.truncated_tail:
            _tlog_logger.info("%s: %d records, %d of %d bytes skipped, %d bad frames, %d unknown msgids%s",
                              self.path, stats.records, stats.bytes_skipped, stats.bytes_total, stats.bad_frames,
                              stats.unknown_msgid, ", truncated tail" if stats.truncated_tail else "")

    def contents(self, chunks: list[DecodedChunk]) -> LogContents:
        """The :class:`LogContents` of ``chunks`` (all or the first of this scan's)."""
        stream_parts: dict[tuple[int, str], list] = defaultdict(list)
        ref_parts: dict[tuple[int, str], list] = defaultdict(list)
        gnss_parts: dict[int, list[GnssFixes]] = defaultdict(list)
        for c in chunks:
            for key, part in c.streams.items():
                stream_parts[key].append(part)
            for key, part in c.references.items():
                ref_parts[key].append(part)
            for sysid, fixes in c.gnss.items():
                gnss_parts[sysid].append(fixes)
        streams = {}
        for (sysid, name), parts in stream_parts.items():
            t, values, rec = (np.concatenate(p) for p in zip(*parts, strict=True))
            streams[(sysid, name)] = RawStream(sysid, BY_NAME[name], t, values, rec)
        references = {}
        for (sysid, kind), parts in ref_parts.items():
            rec, t, q = (np.concatenate(p) for p in zip(*parts, strict=True))
            references[(sysid, kind)] = ReferenceTrack(kind, rec.tolist(), t.tolist(), q)
        named = Counter({message_name(k): v for k, v in self.counts.items()})
        gnss = {sysid: GnssFixes.concatenate(parts) for sysid, parts in gnss_parts.items()}
        return LogContents(self.path, self.stats, self.codec.stats.decode_errors, named, streams, references,
                           dict(self.params), gnss, sum(c.gnss_unplaced for c in chunks), dict(self.autopilots))


def scan_bulk(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None,
              chunk_bytes: int = fastscan.DEFAULT_CHUNK_BYTES) -> LogContents:
    """Read a .tlog once in chunks (:class:`ChunkScan`).

    The result equals :func:`scan_per_frame`'s, except that streams hold numpy arrays and
    reference tracks an (N, 4) ``q_nb`` array. Memory: one chunk plus the decoded samples.
    """
    reader = ChunkScan(os.fspath(path), chunk_bytes)
    chunks = []
    for c in reader.chunks():
        if progress is not None:
            progress(c.bytes_read)
        chunks.append(c)
    if progress is not None:
        progress(reader.stats.bytes_total)
    reader.finish()
    return reader.contents(chunks)


def _imu_fields(arr: np.ndarray) -> np.ndarray:
    """The nine :data:`FIELDS` of decoded IMU messages as floats (M, 9). Every IMU message lays
    them out one after another with one type, so they are read as one (M, 9) block."""
    kind = arr.dtype.fields[FIELDS[0]][0]
    offsets = [arr.dtype.fields[f][1] for f in FIELDS]
    if offsets != [offsets[0] + k * kind.itemsize for k in range(9)] or any(
            arr.dtype.fields[f][0] != kind for f in FIELDS):
        return np.column_stack([arr[f].astype(float) for f in FIELDS])
    raw = arr.view(np.uint8).reshape(arr.size, arr.dtype.itemsize)
    return raw[:, offsets[0]:offsets[0] + 9 * kind.itemsize].view(kind).astype(float)


def _latest_before(rec: np.ndarray, imu: tuple[np.ndarray, np.ndarray] | None, earlier_t_usec: int) -> np.ndarray:
    """t_usec of the latest IMU record before each of ``rec``: from this chunk's IMU records
    ``imu`` = (record indices increasing, times), else ``earlier_t_usec`` (0 when none yet)."""
    before = np.full(rec.size, earlier_t_usec, dtype=np.int64)
    if imu is not None:
        k = np.searchsorted(imu[0], rec) - 1
        before = np.where(k >= 0, imu[1][np.maximum(k, 0)], before)
    return before


def _system_time_before(sel: np.ndarray, st_sel: np.ndarray, unix: np.ndarray, boot_ms: np.ndarray,
                        earlier: tuple[int, int] | None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The latest SYSTEM_TIME before each record ``sel`` (chunk positions, increasing): among this
    chunk's (positions ``st_sel`` increasing, ``unix``/``boot_ms`` fields), else ``earlier`` (the
    latest of the earlier chunks, None when none). (time_unix_usec (N,) uint64, time_boot_ms (N,)
    uint32, seen (N,) bool)."""
    k = np.searchsorted(st_sel, sel) - 1
    here = k >= 0
    e_unix, e_boot = earlier if earlier is not None else (0, 0)
    kk = np.maximum(k, 0)
    st_unix = np.where(here, unix[kk] if unix.size else 0, e_unix).astype(np.uint64)
    st_boot = np.where(here, boot_ms[kk] if boot_ms.size else 0, e_boot).astype(np.uint32)
    return st_unix, st_boot, here | (earlier is not None)


def _from_euler_each(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """q_nb (M, 4) from float32 ZYX Euler angles (rad): :func:`quat.from_euler` over the arrays.

    numpy's sin/cos give each element the same bits over an array as alone, so this equals
    the per-frame scan's one call per message (the equality test on the SITL logs checks it).
    """
    return quat.from_euler(roll.astype(float), pitch.astype(float), yaw.astype(float))


def _onboard(path: str, kind: str, progress: Callable[[int], None] | None) -> LogContents | None:
    """An onboard log read whole, None for any other kind (the readers are imported only for theirs)."""
    if kind == "dataflash":
        from bridge.logs import dataflash

        return dataflash.scan(path, progress)
    if kind == "ulog":
        from bridge.logs import ulog

        return ulog.scan(path, progress)
    return None


def _not_a_log(path: str, kind: str) -> None:
    if kind == "empty":
        raise InputError(f"{path}: not a telemetry log, DataFlash or ULog (empty file)")
    if kind == "unknown" and os.path.getsize(path) < 64:
        raise InputError(f"{path}: not a telemetry log, DataFlash .bin or ULog .ulg")


def _no_records(path: str, kind: str, exc: InputError) -> InputError:
    if kind == "unknown":
        return InputError(f"{path}: not a telemetry log, DataFlash .bin or ULog .ulg "
                          "(no MAVLink records, no DataFlash or ULog header)")
    return exc


def scan_any(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None) -> LogContents:
    """Read a .tlog, DataFlash .bin or PX4 .ulg, recognized by content (:mod:`bridge.logs.logformat`).

    Onboard logs come back in the same structures as a tlog: streams ``imu0``/``imu1``/… or
    ``sensor_combined`` in SI floats; references keyed ``(sysid, "ATTITUDE")`` for the
    autopilot's estimate (ArduPilot ATT, else XKQ; PX4 vehicle_attitude) and truth as
    :meth:`LogContents.truth` finds it; ``stats`` counts the onboard reader's messages and damage.
    """
    from bridge.logs import logformat

    path = os.fspath(path)
    kind = logformat.sniff(path)
    onboard = _onboard(path, kind, progress)
    if onboard is not None:
        return onboard
    _not_a_log(path, kind)
    # A tlog, or something unknown: the tlog reader resynchronizes on MAVLink frames anywhere in it.
    try:
        return scan(path, progress)
    except InputError as exc:
        raise _no_records(path, kind, exc) from exc


# Choices that need a view of the whole log (the IMU stream, the magnetometer's units, the
# declination parameter) are made on its first part when a log is streamed.
DECIDE_BYTES = 16 << 20


class StreamedLog:
    """Any log (as :func:`scan_any` reads it) as a sequence of :class:`DecodedChunk`, in memory
    bounded by the chunk size for a tlog and a DataFlash log (:mod:`bridge.logs.dataflash_stream`);
    a ULog is read whole, as one chunk.

    ``prefix`` is the :class:`LogContents` of the first ``decide_bytes`` of a tlog or DataFlash
    log (all of it when shorter), read when the object is made; :meth:`chunks` then yields every chunk from
    the start, those already read first. ``stats`` is complete after the last chunk.
    """

    def __init__(self, path: str | os.PathLike[str], progress: Callable[[int], None] | None = None,
                 decide_bytes: int | None = None, chunk_bytes: int | None = None) -> None:
        from bridge.logs import logformat

        decide_bytes = DECIDE_BYTES if decide_bytes is None else decide_bytes
        chunk_bytes = fastscan.DEFAULT_CHUNK_BYTES if chunk_bytes is None else chunk_bytes

        self.path = os.fspath(path)
        self._progress = progress
        kind = logformat.sniff(self.path)
        self._scan: ChunkScan | None = None
        if kind == "dataflash":  # read stretch by stretch
            from bridge.logs.dataflash_stream import DataFlashStream

            stream = DataFlashStream(self.path, progress, decide_bytes, chunk_bytes)
            self.format, self.prefix, self.stats = kind, stream.prefix, stream.stats
            self._held = [stream.first_chunk]
            self._rest = prefetch(stream.chunks())
            return
        onboard = _onboard(self.path, kind, progress)
        if onboard is not None:
            self.format = kind
            self.prefix = onboard
            self.stats = onboard.stats
            self._held = [DecodedChunk(
                {key: s.arrays() for key, s in onboard.streams.items()},
                {key: (np.asarray(r.record_index, np.int64), np.asarray(r.t_usec, np.int64),
                       np.asarray(r.q_nb, float).reshape(-1, 4)) for key, r in onboard.references.items()},
                0, dict(onboard.gnss), onboard.gnss_unplaced)]
            self._rest: Iterator[DecodedChunk] = iter(())
            return
        _not_a_log(self.path, kind)
        self.format = "tlog"
        self._scan = ChunkScan(self.path, chunk_bytes)
        self.stats = self._scan.stats
        # Reading and decoding run a few chunks ahead in a thread, overlapping the consumer's work.
        self._rest = prefetch(self._scan.chunks())
        self._held = []
        self._kind = kind
        self._finished = False
        for c in self._rest:
            self._held.append(c)
            if progress is not None:
                progress(c.bytes_read)
            if c.bytes_read >= decide_bytes:
                break
        else:
            self._finish()
        self.prefix = self._scan.contents(self._held)

    def _finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        try:
            self._scan.finish()
        except InputError as exc:
            raise _no_records(self.path, self._kind, exc) from exc

    @property
    def params(self) -> dict[tuple[int, str], float]:
        """PARAM_VALUEs seen so far (all of them after the last chunk)."""
        return self._scan.params if self._scan is not None else self.prefix.params

    def decode_only(self, msgids: set[int]) -> None:
        """From the next chunk the reading thread takes on, decode only ``msgids`` (and
        PARAM_VALUE; SYSTEM_TIME always) in full — a tlog's; the other logs are decoded as they
        are. GNSS fixes come only when ``msgids`` holds GPS_RAW_INT/GPS2_RAW (:data:`GNSS_MSGIDS`)."""
        if self._scan is not None:
            self._scan.decode_only = frozenset(msgids | {PARAM_VALUE, HEARTBEAT})

    def forget_prefix(self) -> None:
        """Drop :attr:`prefix` (its decoded samples) once the choices are made."""
        self.prefix = None

    def chunks(self) -> Iterator[DecodedChunk]:
        while self._held:  # handed over one by one, so none outlives its turn
            yield self._held.pop(0)
        for c in self._rest:
            if self._progress is not None:
                self._progress(c.bytes_read)
            yield c
        if self._scan is not None:
            self._finish()
            if self._progress is not None:
                self._progress(self.stats.bytes_total)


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


def choose_vehicle_stream(log: LogContents, imu: str) -> tuple[int, list[int], RawStream]:
    """The vehicle (most IMU samples), every system with IMU data, and the vehicle's stream
    that ``--imu`` selects. Raises InputError with one line when there is none."""
    systems = log.systems_with_imu()
    if not systems:
        raise InputError(f"{log.path}: no IMU message (HIGHRES_IMU, RAW_IMU, SCALED_IMU/2/3) in the log; "
                         f"found {log.found_types()}")
    sysid = systems[0]
    if len(systems) > 1:
        logger.info("the log holds IMU data from systems %s; using system %d (the most samples)", systems, sysid)
    return sysid, systems, choose_stream(log.streams, imu, sysid)


def vehicle_imu(log: LogContents, imu: str, scale: RawScale = ARDUPILOT_SCALE) -> VehicleImu:
    """Choose the vehicle (most IMU samples) and its stream (``--imu``), convert to SI and apply
    the time rules. Raises InputError with one line when nothing usable is there."""
    sysid, systems, stream = choose_vehicle_stream(log, imu)
    samples = to_si(stream, scale)
    if samples.mag_rescaled:
        logger.warning("HIGHRES_IMU magnetometer reads ~10⁶ too large (ArduPilot before 2026 sends µG): "
                       "rescaled by 1e-6")
    valid = np.flatnonzero(samples.valid)
    verdicts, time_stats = timeline_batch.classify(samples.t_usec[valid])  # = timeline.classify, compiled
    runs = timeline.runs(verdicts)
    if not runs:
        raise InputError(f"{log.path}: no usable {stream.source.name.upper()} sample "
                         f"({samples.saturated} saturated, {samples.non_finite} non-finite)")
    return VehicleImu(sysid, systems, stream, samples, valid, runs, time_stats)
