"""Replay outputs as streaming sinks (:class:`bridge.replay.chunks.Sink`): CSV rows, an annotated
copy of the input tlog (SPEC §6), a tlog made from an onboard log (DataFlash .bin, ULog .ulg: its
IMU as HIGHRES_IMU plus our ATTITUDE_QUATERNION), and :func:`open_sinks` choosing them by extension.

Each sink writes as the chunks come, in bounded memory (the onboard tlog keeps a few numbers
per sample: onboard logs are read whole anyway). ``close(None)`` (the replay failed) removes the
partial file. Write errors are :class:`MavattError` ``cannot write PATH: reason``.

Our MAVLink frames are packed in bulk (:func:`pack_frames`: numpy payloads through the wire
dtype, a compiled framer), byte for byte as :class:`bridge.logs.codec.MavlinkCodec` packs them;
values pymavlink could not pack (a float beyond float32, a negative ``time_usec``) go through
the codec, which raises its ValueError.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator

import numba
import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as dialect

from bridge.errors import ConfigError, MavattError
from bridge.logs import fastscan
from bridge.logs.attitude_message import MAV_COMP_ID_IMU, attitude_quaternion
from bridge.logs.codec import MavlinkCodec
from bridge.logs.fastscan import crc_x25
from bridge.logs.outfile import OutputFile, finish_output
from bridge.logs.tlog import TlogStats
from bridge.replay import csvfast
from bridge.replay.chunks import EstimateChunk, ReferenceChunk, Sink, StreamInfo
from estimator import quaternion as quat

CSV_HEADER = "time_usec,qw,qx,qy,qz,roll_deg,pitch_deg,yaw_deg,p_rad_s,q_rad_s,r_rad_s"
CSV_FORMAT = "%d," + ",".join(["%.9f"] * 4) + "," + ",".join(["%.6f"] * 3) + "," + ",".join(["%.9g"] * 3)
# aided mode: the filter's 1σ of the Euler angles after the columns above ("nan" before aiding starts)
CSV_SIGMA_HEADER = ",sigma_roll_deg,sigma_pitch_deg,sigma_yaw_deg"
CSV_SIGMA_FORMAT = ",%.4f,%.4f,%.4f"
# --smooth: the smoothed attitude (NON-CAUSAL: from the whole run) and its 1σ after those
CSV_SMOOTHED_HEADER = (",smoothed_qw,smoothed_qx,smoothed_qy,smoothed_qz,smoothed_roll_deg,smoothed_pitch_deg,"
                       "smoothed_yaw_deg,smoothed_sigma_roll_deg,smoothed_sigma_pitch_deg,smoothed_sigma_yaw_deg")
CSV_SMOOTHED_FORMAT = "," + ",".join(["%.9f"] * 4) + "," + ",".join(["%.6f"] * 3) + CSV_SIGMA_FORMAT
OUTPUT_FORMATS = (".csv", ".tlog", ".mcap")
SOURCE_CHUNK_BYTES = 4 << 20  # how much of the input tlog the annotated copy reads at a time
_TS_LEN = 8


# --------------------------------------------------------------------------- CSV


def csv_rows(chunk: EstimateChunk) -> NDArray[np.float64]:
    """The CSV table of a chunk (N, 11; with σ, N, 14; with --smooth, N, 24): time (µs, as float64:
    exact below 2⁵³ µs, 285 years of boot time), q_nb (w, x, y, z), ZYX Euler (deg), filtered rates
    (rad/s); in aided mode the 1σ of roll, pitch and yaw (deg); with --smooth the smoothed q_nb,
    its Euler angles and their 1σ."""
    roll, pitch, yaw = (np.rad2deg(a) for a in quat.to_euler(chunk.q_nb))
    columns = [chunk.t_usec.astype(float), chunk.q_nb, roll, pitch, yaw, chunk.rate_rad_s]
    if chunk.sigma_rad is not None:
        columns.append(np.rad2deg(chunk.sigma_rad))
    if chunk.smoothed_q_nb is not None:
        columns += [chunk.smoothed_q_nb, *(np.rad2deg(a) for a in quat.to_euler(chunk.smoothed_q_nb)),
                    np.rad2deg(chunk.smoothed_sigma_rad)]
    return np.column_stack(columns)


class CsvSink:
    """``-o FILE.csv``: a header, then one row per accepted sample, the bytes
    ``np.savetxt(f, csv_rows(...), fmt=CSV_FORMAT, delimiter=",")`` writes (via :mod:`bridge.replay.csvfast`)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self._out: OutputFile | None = None

    def start(self, info: StreamInfo) -> None:
        self._out = OutputFile(self.path)
        self._format = (CSV_FORMAT + (CSV_SIGMA_FORMAT if info.has_sigma else "")
                        + (CSV_SMOOTHED_FORMAT if info.has_smoothed else ""))
        header = (CSV_HEADER + (CSV_SIGMA_HEADER if info.has_sigma else "")
                  + (CSV_SMOOTHED_HEADER if info.has_smoothed else ""))
        self._out.write((header + "\n").encode("ascii"))

    def estimates(self, chunk: EstimateChunk) -> None:
        if len(chunk):
            self._out.write_all(csvfast.table_blocks(csv_rows(chunk), self._format))

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        pass

    def close(self, summary: dict | None) -> None:
        finish_output(self._out, summary)


# --------------------------------------------------------------------------- MAVLink packing

_AQ_ID = dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_HIGHRES_ID = dialect.MAVLINK_MSG_ID_HIGHRES_IMU
_HEARTBEAT_ID = dialect.MAVLINK_MSG_ID_HEARTBEAT


@numba.njit(cache=True, nogil=True)
def _frame_payloads(payload, msgid, crc_extra, seq, sysid, compid, frames, lengths):  # pragma: no cover - compiled
    """Unsigned MAVLink 2 frames of ``payload`` (M, L) as pymavlink packs them (trailing zero
    bytes dropped, at least one kept) into ``frames`` (M, ≥ L + 12); ``lengths`` (M,) out."""
    m, full = payload.shape
    for k in range(m):
        plen = full
        while plen > 1 and payload[k, plen - 1] == 0:
            plen -= 1
        f = frames[k]
        f[0] = 0xFD
        f[1] = plen
        f[2] = 0
        f[3] = 0
        f[4] = seq[k]
        f[5] = sysid
        f[6] = compid
        f[7] = msgid & 0xFF
        f[8] = (msgid >> 8) & 0xFF
        f[9] = (msgid >> 16) & 0xFF
        for j in range(plen):
            f[10 + j] = payload[k, j]
        crc = crc_x25(f, 1, 10 + plen, crc_extra)
        f[10 + plen] = crc & 0xFF
        f[11 + plen] = crc >> 8
        lengths[k] = 12 + plen


def pack_frames(payload: np.ndarray, msgid: int, seq: NDArray[np.int64], sysid: int, compid: int,
                fallback: NDArray[np.bool_] | None = None,
                message: Callable[[int], dialect.MAVLink_message] | None = None
                ) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """MAVLink 2 frames (M, L + 12) and their lengths (M,) of the structured ``payload`` (M,)
    (dtype :func:`bridge.logs.fastscan.wire_dtype` of ``msgid``), with sequence numbers ``seq``.

    Rows where ``fallback`` is true are packed by :meth:`MavlinkCodec.pack` from ``message(k)``
    instead (which raises ValueError for values pymavlink cannot pack).
    """
    if not (0 <= sysid <= 255 and 0 <= compid <= 255):
        raise ValueError(f"sysid and compid must be in 0..255, got {sysid}, {compid}")
    raw = np.ascontiguousarray(payload).view(np.uint8).reshape(payload.size, -1)
    frames = np.empty((payload.size, raw.shape[1] + 12), np.uint8)
    lengths = np.empty(payload.size, np.int64)
    seq8 = (np.asarray(seq) & 0xFF).astype(np.uint8)
    _frame_payloads(raw, msgid, dialect.mavlink_map[msgid].crc_extra, seq8, sysid, compid, frames, lengths)
    if fallback is not None and fallback.any():
        codec = MavlinkCodec()
        for k in np.flatnonzero(fallback).tolist():
            frame = codec.pack(message(k), sysid=sysid, compid=compid, seq=int(seq8[k]))
            frames[k, :len(frame)] = np.frombuffer(frame, np.uint8)
            lengths[k] = len(frame)
    return frames, lengths


def _float32_overflow(values: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Rows (first axis) with a finite value that is infinite as float32: struct's 'f' refuses it."""
    v = values.reshape(values.shape[0], -1)
    with np.errstate(over="ignore"):
        return np.any(np.isinf(v.astype(np.float32)) & np.isfinite(v), axis=1)


def attitude_quaternion_frames(t_usec: NDArray[np.int64], q_nb: NDArray[np.float64], rate: NDArray[np.float64],
                               seq: NDArray[np.int64], sysid: int, compid: int = MAV_COMP_ID_IMU
                               ) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """Frames of :func:`attitude_quaternion` for each sample (see :func:`pack_frames`)."""
    p = np.zeros(t_usec.size, fastscan.wire_dtype(_AQ_ID))
    p["time_boot_ms"] = (t_usec // 1000) & 0xFFFFFFFF
    with np.errstate(over="ignore"):  # such rows are packed by the codec (which refuses them)
        for j, name in enumerate(("q1", "q2", "q3", "q4")):
            p[name] = q_nb[:, j]
        for j, name in enumerate(("rollspeed", "pitchspeed", "yawspeed")):
            p[name] = rate[:, j]
    bad = _float32_overflow(np.column_stack([q_nb, rate]))
    return pack_frames(p, _AQ_ID, seq, sysid, compid, bad,
                       lambda k: attitude_quaternion(t_usec[k], q_nb[k], rate[k]))


# --------------------------------------------------------------------------- annotated tlog


@numba.njit(cache=True, nogil=True)
def _splice(data, pos, length, k0, k1, at, frames, flen, out):  # pragma: no cover - compiled
    """Records k0..k1-1 of a tlog buffer (timestamp + frame each) into ``out``, and after
    record ``at[j]`` the frame ``frames[j, :flen[j]]`` with that record's timestamp (``at``
    increasing, within k0..k1-1). Returns the bytes written."""
    o = 0
    j = 0
    k = k0
    while k < k1:
        run_end = k + 1  # consecutive records, adjacent in data and without an insertion between
        while (run_end < k1 and pos[run_end] - _TS_LEN == pos[run_end - 1] + length[run_end - 1]
               and (j >= at.size or at[j] >= run_end)):
            run_end += 1
        s = pos[k] - _TS_LEN
        e = pos[run_end - 1] + length[run_end - 1]
        out[o:o + e - s] = data[s:e]
        o += e - s
        last = run_end - 1
        t = pos[last] - _TS_LEN
        while j < at.size and at[j] == last:
            out[o:o + _TS_LEN] = data[t:t + _TS_LEN]
            n = flen[j]
            out[o + _TS_LEN:o + _TS_LEN + n] = frames[j, :n]
            o += _TS_LEN + n
            j += 1
        k = run_end
    return o


class AnnotatedTlogSink:
    """``-o FILE.tlog`` for a tlog input: every record of the input, and after the record of each
    accepted IMU sample our ATTITUDE_QUATERNION (system id of the vehicle, component 200, the
    record's timestamp). The input is read alongside with :func:`bridge.logs.fastscan.records` (the
    records TlogReader finds, in the same order) and copied in runs of bytes."""

    def __init__(self, path: str | os.PathLike[str], compid: int = MAV_COMP_ID_IMU) -> None:
        self.path = os.fspath(path)
        self.compid = compid
        self.records_written = 0
        self._out: OutputFile | None = None
        self._source: Iterator[fastscan.Chunk] | None = None
        self._cur: fastscan.Chunk | None = None
        self._k = 0  # next record of _cur to copy
        self._next = 0  # index in the input of the next record to copy
        self._last_ts = b""  # timestamp bytes of the last record copied
        self._seq = 0  # our messages so far (sequence numbers)
        self._sysid = 0
        self._input = ""

    def start(self, info: StreamInfo) -> None:
        self._sysid, self._input = info.sysid, info.input_path
        self._source = fastscan.records(info.input_path, TlogStats(), SOURCE_CHUNK_BYTES)
        self._out = OutputFile(self.path)

    def estimates(self, chunk: EstimateChunk) -> None:
        n = len(chunk)
        if n == 0:
            return
        rec = chunk.record_index
        if rec[0] < self._next - 1 or np.any(np.diff(rec) < 0):
            raise ValueError(f"record indices must increase across chunks (got {int(rec[0])} after "
                             f"{self._next - 1})")
        frames, flen = attitude_quaternion_frames(chunk.t_usec, chunk.q_nb, chunk.rate_rad_s,
                                                  self._seq + np.arange(n), self._sysid, self.compid)
        self._seq += n
        j = int(np.searchsorted(rec, self._next))  # samples of the record copied last
        for m in range(j):
            self._out.write(self._last_ts + frames[m, :flen[m]].tobytes())
        self.records_written += j
        while j < n:
            cur = self._current()
            end = cur.first_record + cur.pos.size
            if rec[j] >= end:
                self._copy_to(cur.pos.size)
                continue
            j2 = int(np.searchsorted(rec, end))
            self._copy_to(int(rec[j2 - 1]) - cur.first_record + 1, rec[j:j2] - cur.first_record,
                          frames[j:j2], flen[j:j2])
            j = j2

    def _current(self) -> fastscan.Chunk:
        """The chunk of the input holding the next record to copy (MavattError past the end)."""
        while self._cur is None or self._k >= self._cur.pos.size:
            self._cur, self._k = next(self._source, None), 0
            if self._cur is None:
                raise MavattError(f"cannot write {self.path}: {self._input} ends at record {self._next}, "
                                  "before the samples replayed")
        return self._cur

    def _copy_to(self, stop: int, at: NDArray[np.int64] | None = None, frames: NDArray[np.uint8] | None = None,
                 flen: NDArray[np.int64] | None = None) -> None:
        """Copy records _k..stop-1 of the current input chunk, with our frames after records ``at``."""
        cur, k0 = self._cur, self._k
        if at is None:
            at, frames, flen = np.zeros(0, np.int64), np.zeros((0, 1), np.uint8), np.zeros(0, np.int64)
        size = int(np.sum(cur.length[k0:stop]) + _TS_LEN * (stop - k0) + np.sum(flen) + _TS_LEN * at.size)
        out = np.empty(size, np.uint8)
        written = _splice(cur.data, cur.pos, cur.length, k0, stop, at, frames, flen, out)
        assert written == size
        self._out.write(out)
        last = int(cur.pos[stop - 1])
        self._last_ts = cur.data[last - _TS_LEN:last].tobytes()
        self._k = stop
        self._next = cur.first_record + stop
        self.records_written += stop - k0 + at.size

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        pass

    def close(self, summary: dict | None) -> None:
        if summary is not None and self._out is not None:
            try:
                while True:
                    cur = self._cur
                    if cur is not None and self._k < cur.pos.size:
                        self._copy_to(cur.pos.size)
                    self._cur, self._k = next(self._source, None), 0
                    if self._cur is None:
                        break
            except BaseException:
                self._out.discard()
                raise
        if self._source is not None:
            self._source.close()  # the input file
        self._source = self._cur = None
        finish_output(self._out, summary)


# --------------------------------------------------------------------------- onboard log → tlog

HEARTBEAT_PERIOD_USEC = 1_000_000
AUTOPILOT_BY_FORMAT = {"dataflash": dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, "ulog": dialect.MAV_AUTOPILOT_PX4}
_ONBOARD_BLOCK = 1 << 14  # samples packed at a time


@numba.njit(cache=True, nogil=True)
def _heartbeats(t_usec, period):  # pragma: no cover - compiled
    """(N,) bool: a heartbeat goes before sample k when a period of log time has passed since the
    last one, or time went back (a reboot) by more than a period."""
    out = np.zeros(t_usec.size, np.bool_)
    have = False
    next_hb = np.int64(0)
    for k in range(t_usec.size):
        tk = t_usec[k]
        if not have or tk >= next_hb or tk < next_hb - 2 * period:
            out[k] = True
            have = True
            next_hb = tk + period
    return out


@numba.njit(cache=True, nogil=True)
def _interleave(ts, frames, lengths, out):  # pragma: no cover - compiled
    """Records ``ts[k]`` + ``frames[k, m, :lengths[k, m]]`` for each sample k and slot m (length
    0: no record) into ``out``; returns the bytes written."""
    o = 0
    for k in range(frames.shape[0]):
        for m in range(frames.shape[1]):
            n = lengths[k, m]
            if n == 0:
                continue
            out[o:o + _TS_LEN] = ts[k]
            out[o + _TS_LEN:o + _TS_LEN + n] = frames[k, m, :n]
            o += _TS_LEN + n
    return o


class OnboardTlogSink:
    """``-o FILE.tlog`` for an onboard log: a tlog for tlog tools. Per accepted sample, the IMU
    sample *as logged* (before the calibration's bias and offset; re-read from the log at close)
    as HIGHRES_IMU (SI floats, mag in gauss; from the autopilot's component 1) and our
    ATTITUDE_QUATERNION (component 200), with a HEARTBEAT from each component once a second of
    log time.

    Record timestamps: the onboard log has boot time only, so the last sample is put at the
    input file's modification time and the others before it by their boot-time differences.
    While the replay streams, only time, record, q_nb and rate are kept (72 bytes a sample).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.records_written = 0
        self._out: OutputFile | None = None
        self._info: StreamInfo | None = None
        self._parts: list[tuple[np.ndarray, ...]] = []

    def start(self, info: StreamInfo) -> None:
        self._info = info
        self._out = OutputFile(self.path)

    def estimates(self, chunk: EstimateChunk) -> None:
        if len(chunk):
            self._parts.append((chunk.t_usec, chunk.record_index, chunk.q_nb, chunk.rate_rad_s))

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        pass

    def close(self, summary: dict | None) -> None:
        if summary is not None and self._out is not None:
            try:
                self._write()
            except BaseException:
                self._out.discard()
                raise
        self._parts = []
        finish_output(self._out, summary)

    def _write(self) -> None:
        if not self._parts:
            raise MavattError(f"cannot write {self.path}: no accepted sample")
        t, rec, q, rate = (np.concatenate(p) for p in zip(*self._parts, strict=True))
        self._parts = []
        gyro, accel, mag, has_mag = _as_logged(self._info, rec)
        base = int(os.path.getmtime(self._info.input_path) * 1e6) - int(t.max())
        hb = _heartbeats(t, HEARTBEAT_PERIOD_USEC)
        hb_before = np.cumsum(hb) - hb  # heartbeats before sample k (each component sends one)
        for b in range(0, t.size, _ONBOARD_BLOCK):
            s = slice(b, b + _ONBOARD_BLOCK)
            self._write_block(base, t[s], q[s], rate[s], gyro[s], accel[s], mag[s], has_mag, hb[s],
                              np.arange(b, b + t[s].size) + hb_before[s])

    def _write_block(self, base: int, t, q, rate, gyro, accel, mag, has_mag: bool, hb, seq0) -> None:
        """One block of samples: heartbeats (where ``hb``), HIGHRES_IMU, ATTITUDE_QUATERNION.
        ``seq0`` (B,): each component's messages before the sample's first one."""
        info = self._info
        sysid, imu = info.sysid, info.imu
        instance = int(imu[3:]) if imu.startswith("imu") and imu[3:].isdigit() else 0
        autopilot = AUTOPILOT_BY_FORMAT.get(info.log_format, dialect.MAV_AUTOPILOT_GENERIC)
        seq = seq0 + hb  # of each sample's own messages
        n = t.size
        packed = [  # in record order: each component's heartbeat, then the sample, then ours
            _heartbeat_frames(dialect.MAV_TYPE_GENERIC, autopilot, seq0, sysid, 1),
            _heartbeat_frames(dialect.MAV_TYPE_IMU, dialect.MAV_AUTOPILOT_INVALID, seq0, sysid, MAV_COMP_ID_IMU),
            _highres_imu_frames(t, gyro, accel, mag, has_mag, instance, seq, sysid),
            attitude_quaternion_frames(t, q, rate, seq, sysid)]
        frames = np.zeros((n, 4, max(f.shape[1] for f, _ in packed)), np.uint8)
        lengths = np.zeros((n, 4), np.int64)
        for slot, (frame, length) in enumerate(packed):
            frames[:, slot, :frame.shape[1]] = frame
            lengths[:, slot] = length if slot >= 2 else np.where(hb, length, 0)
        ts = np.maximum(base + t, 0).astype(">u8").view(np.uint8).reshape(n, _TS_LEN)
        out = np.empty(int(lengths.sum() + _TS_LEN * np.count_nonzero(lengths)), np.uint8)
        _interleave(ts, frames, lengths, out)
        self._out.write(out)
        self.records_written += int(np.count_nonzero(lengths))


def _as_logged(info: StreamInfo, record_index: NDArray[np.int64]
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], bool]:
    """Re-read the onboard log: gyro, accel, mag (N, 3) in SI as logged for each sample of
    ``record_index`` (the first sample of the stream from that record), and whether it has a mag."""
    from bridge.logs import imu_messages, logscan

    log = logscan.scan_any(info.input_path)
    stream = log.streams.get((info.sysid, info.imu))
    if stream is None:
        raise MavattError(f"cannot write a tlog of {info.input_path}: no {info.imu} of system {info.sysid} in it")
    samples = imu_messages.to_si(stream)
    _, _, rec = stream.arrays()
    records, first = np.unique(rec, return_index=True)  # the first sample of each record
    at = np.minimum(np.searchsorted(records, record_index), records.size - 1)
    if records.size == 0 or np.any(records[at] != record_index):
        raise MavattError(f"cannot write a tlog of {info.input_path}: its {info.imu} samples are not the ones replayed")
    pick = first[at]
    return samples.gyro_rad_s[pick], samples.accel_m_s2[pick], samples.mag_gauss[pick], samples.has_mag


def _heartbeat_frames(mav_type: int, autopilot: int, seq: NDArray[np.int64], sysid: int, compid: int
                      ) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """HEARTBEAT frames (active, MAVLink version 3) with sequence numbers ``seq``."""
    p = np.zeros(seq.size, fastscan.wire_dtype(_HEARTBEAT_ID))
    p["type"], p["autopilot"], p["system_status"], p["mavlink_version"] = mav_type, autopilot, \
        dialect.MAV_STATE_ACTIVE, 3
    return pack_frames(p, _HEARTBEAT_ID, seq, sysid, compid)


def _highres_imu_frames(t_usec, gyro, accel, mag, has_mag: bool, instance: int, seq, sysid: int
                        ) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """HIGHRES_IMU frames of the samples (SI, mag in gauss) from component 1."""
    fields = 0x3F | (0x1C0 if has_mag else 0)
    p = np.zeros(t_usec.size, fastscan.wire_dtype(_HIGHRES_ID))
    p["time_usec"] = t_usec
    with np.errstate(over="ignore"):  # such rows are packed by the codec (which refuses them)
        for j, axis in enumerate("xyz"):
            p[axis + "acc"], p[axis + "gyro"], p[axis + "mag"] = accel[:, j], gyro[:, j], mag[:, j]
    p["fields_updated"] = fields
    p["id"] = instance & 0xFF
    bad = (t_usec < 0) | _float32_overflow(np.column_stack([accel, gyro, mag]))
    if not 0 <= instance <= 255:
        bad[:] = True

    def message(k: int) -> dialect.MAVLink_message:
        return dialect.MAVLink_highres_imu_message(
            int(t_usec[k]), *(float(v) for v in accel[k]), *(float(v) for v in gyro[k]),
            *(float(v) for v in mag[k]), 0.0, 0.0, 0.0, 0.0, fields, instance)

    return pack_frames(p, _HIGHRES_ID, seq, sysid, 1, bad, message)


# --------------------------------------------------------------------------- choosing sinks


def open_sinks(input_path: str, log_format: str, out_paths: list[str], plot: str | None) -> list[Sink]:
    """The sinks of ``-o`` paths (by extension: .csv, .tlog, .mcap; .tlog is the annotated input
    for a tlog, a tlog made from the samples for a DataFlash or ULog ``log_format``) and of
    ``--plot`` (any matplotlib format). Nothing is written before ``start``; ConfigError for an
    unknown extension or an output that is the input log itself."""
    sinks: list[Sink] = []
    for out in out_paths:
        _not_the_input(input_path, out)
        ext = os.path.splitext(out)[1].lower()
        if ext == ".csv":
            sinks.append(CsvSink(out))
        elif ext == ".mcap":
            from bridge.replay.mcap_out import McapSink

            sinks.append(McapSink(out))
        elif ext == ".tlog":
            sinks.append(OnboardTlogSink(out) if log_format in AUTOPILOT_BY_FORMAT else AnnotatedTlogSink(out))
        else:
            raise ConfigError(f"-o {out}: unknown output format (use {', '.join(OUTPUT_FORMATS)})")
    if plot:
        _not_the_input(input_path, plot)
        from bridge.replay.plotting import PlotSink

        sinks.append(PlotSink(plot))
    return sinks


def _not_the_input(input_path: str, out: str) -> None:
    try:
        same = os.path.samefile(input_path, out)
    except OSError:
        same = False
    if same:
        raise ConfigError(f"{out}: is the input log; write the output elsewhere")
