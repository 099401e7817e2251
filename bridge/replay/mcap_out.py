"""``replay -o X.mcap``: one replay's estimate as an MCAP recording (SPEC §6), in the file layout
of :class:`bridge.logs.mcap_writer.McapRecorder` (the channels ``serve --record`` writes too).

Per accepted sample, in the CSV's order and with its values: ``/imu``, ``/attitude``,
``/attitude/euler``, ``/attitude/enu`` and ``/diagnostics`` (with ``--smooth``, then
``/attitude/smoothed``: non-causal, its own schema, registered after the recorder's); per vehicle ATTITUDE record,
``/vehicle/attitude``, placed among the samples by its record in the log; in aided mode, per
receiver fix the filter took, ``/gnss`` after the messages of the sample that took it. Log time = the
sample's own time (boot time, ns).

:class:`McapSink` streams: it holds one chunk of the replay (it places that chunk's vehicle
attitudes among its samples when the next chunk begins), so the file does not depend on how the
log was cut into chunks. The JSON of each message is formatted in bulk from templates, to the
bytes ``json.dumps`` gives the recorder's own dictionaries, and goes straight to the recorder's
MCAP file in batches (:class:`bridge.replay.mcap_bulk.BulkMcapWriter`: the file ``McapRecorder``'s
writer makes, without its ~10 µs a message for dictionaries and ``json.dumps`` and its
``add_message``'s as much again).
"""

from __future__ import annotations

import json
import os

import numpy as np
from numpy.typing import NDArray

from bridge.logs.mcap_writer import MAG_VERDICTS, SCHEMAS, SMOOTHED_ATTITUDE, SMOOTHED_TOPIC, TOPIC_SCHEMAS, VERDICTS
from bridge.logs.outfile import OutputFile, finish_output
from bridge.replay.chunks import EstimateChunk, ReferenceChunk, StreamInfo, concat_references
from bridge.replay.mcap_bulk import BulkMcapWriter
from estimator import quaternion as quat
from estimator.aided import heading_blind, split_status

SAMPLE_TOPICS = ("/imu", "/attitude", "/attitude/euler", "/attitude/enu", "/diagnostics")
VEHICLE_TOPIC = "/vehicle/attitude"
GNSS_TOPIC = "/gnss"
FORMAT_BLOCK = 8192  # samples formatted at a time (~2.5 MB of JSON)
_S = 0.5 ** 0.5
_STAMP = '{"timestamp": {"sec": %d, "nsec": %d}, '
_ZERO = '"translation": {"x": 0.0, "y": 0.0, "z": 0.0}, '


def _literal(s: str) -> str:
    """``s`` as literal text of a %-template."""
    return s.replace("%", "%%")


def _transform_template(parent: str, child: str) -> str:
    """A foxglove.FrameTransform as McapRecorder writes it; fields: sec, nsec, x, y, z, w."""
    return (_STAMP + _literal(f'"parent_frame_id": {json.dumps(parent)}, "child_frame_id": {json.dumps(child)}, ')
            + _ZERO + '"rotation": {"x": %s, "y": %s, "z": %s, "w": %s}}')


def _json_numbers(a: NDArray[np.float64]) -> list[str]:
    """The elements of ``a`` (flattened) as ``json.dumps`` writes floats."""
    flat = a.ravel().tolist()
    out = list(map(float.__repr__, flat))
    finite = np.isfinite(a.ravel())
    if not finite.all():
        for i in np.flatnonzero(~finite).tolist():
            out[i] = json.dumps(flat[i])
    return out


def _columns(*arrays: NDArray[np.float64]) -> list[list[str]]:
    """Per column of the (N, k) ``arrays`` side by side, its N numbers as JSON."""
    table = np.column_stack(arrays)
    strings = _json_numbers(table)
    width = table.shape[1]
    return [strings[j::width] for j in range(width)]


def _triples(a: NDArray[np.float64], whole: bool) -> list[str]:
    """Each row (N, 3) as :func:`bridge.logs.mcap_writer.json_triple` gives it to ``json.dumps``."""
    strings = _json_numbers(a)
    nan = np.isnan(a)
    out = []
    for k, row_nan in enumerate(nan.tolist()):
        x, y, z = strings[3 * k: 3 * k + 3]
        if not any(row_nan):
            out.append(f"[{x}, {y}, {z}]")
        elif whole or all(row_nan):
            out.append("null")
        else:
            x, y, z = ("null" if n else v for n, v in zip(row_nan, (x, y, z), strict=True))
            out.append(f"[{x}, {y}, {z}]")
    return out


def _stamps(t_usec: NDArray[np.int64]) -> tuple[list[int], list[int], list[int]]:
    """Seconds, nanoseconds of the timestamp fields, and the log time (ns, ≥ 0) of each time (µs)."""
    t = np.asarray(t_usec, np.int64)
    return (t // 1_000_000).tolist(), ((t % 1_000_000) * 1000).tolist(), (np.maximum(t, 0) * 1000).tolist()


def ned_to_enu_rows(q_nb: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`bridge.logs.mcap_writer.ned_to_enu` of each row (N, 4), with the same float operations."""
    w, x, y, z = (q_nb[:, j] for j in range(4))
    a, b, c, d = -x, w, z, -y
    out = np.column_stack([-_S * (b + c), _S * (a + d), _S * (a - d), _S * (c - b)])
    flip = ~(out[:, 0] >= 0)
    out[flip] = -out[flip]
    return out


class SampleMessages:
    """The five messages of each sample of a chunk, as the JSON bytes McapRecorder writes."""

    def __init__(self, sysid: int, source: str) -> None:
        head = _STAMP + _literal(f'"sysid": {int(sysid)}, ')
        triple = "[%s, %s, %s]"
        self.imu = (head + _literal(f'"source": {json.dumps(source)}, ') + f'"gyro_rad_s": {triple}, '
                    f'"accel_m_s2": {triple}, "mag_gauss": {triple}}}')
        self.attitude = _transform_template("ned", "body_frd")
        self.euler = head + '"roll_deg": %s, "pitch_deg": %s, "yaw_deg": %s}'
        self.enu = _transform_template("enu", "body_flu")
        self.diagnostics = (head + f'"aligned": %s, "bias_rad_s": {triple}, "innovation_rad_s": {triple}, '
                            f'"rate_rad_s": {triple}}}')
        self.diagnostics_aided = (self.diagnostics[:-1] + ', "vel_n_m_s": %s, "accel_bias_m_s2": %s, '
                                  '"gnss_aiding": %s, "magnetometer": "%s", "heading_observable": %s, '
                                  '"sigma_deg": %s}')
        self.gnss = head + '"verdict": "%s", "pos_innovation_m": %s, "vel_innovation_m_s": %s}'
        self.smoothed = (head + '"non_causal": true, "rotation": {"x": %s, "y": %s, "z": %s, "w": %s}, '
                         '"roll_deg": %s, "pitch_deg": %s, "yaw_deg": %s, "sigma_deg": %s}')

    def gnss_fixes(self, c: EstimateChunk) -> tuple[NDArray[np.int64], list[int], list[bytes]]:
        """(index of the sample that took each fix, log times in ns, data) of ``/gnss``."""
        if not c.aided:
            return np.zeros(0, np.int64), [], []
        at = np.flatnonzero(c.gnss_verdict >= 0)
        sec, nsec, t_ns = _stamps(c.t_usec[at])
        verdicts = [VERDICTS[v] for v in c.gnss_verdict[at].tolist()]
        innov = c.gnss_innovation[at]
        return at, t_ns, _fill(self.gnss, sec, nsec, verdicts, _triples(innov[:, :3], False),
                               _triples(innov[:, 3:], False))

    def format(self, c: EstimateChunk) -> tuple[list[int], list[list[bytes]]]:
        """(log times in ns, the data of each topic of :data:`SAMPLE_TOPICS`), N each."""
        sec, nsec, t_ns = _stamps(c.t_usec)
        roll, pitch, yaw = (np.rad2deg(a) for a in quat.to_euler(c.q_nb))
        g = _columns(c.gyro_rad_s, c.accel_m_s2, c.mag_gauss)
        q = _columns(c.q_nb[:, 1:], c.q_nb[:, :1])  # Foxglove's order: x, y, z, w
        e = _columns(roll, pitch, yaw)
        enu = ned_to_enu_rows(c.q_nb)
        qe = _columns(enu[:, 1:], enu[:, :1])
        aligned = ["true" if a else "false" for a in c.aligned.tolist()]
        d = _columns(c.bias_rad_s, c.innovation_rad_s, c.rate_rad_s)
        if c.aided:
            aiding, verdict = split_status(c.aided_status)
            aiding = ["true" if a else "false" for a in aiding.tolist()]
            magnetometer = [MAG_VERDICTS[v] for v in verdict.tolist()]
            observable = ["false" if b else "true" for b in heading_blind(c.aided_status).tolist()]
            diagnostics = _fill(self.diagnostics_aided, sec, nsec, aligned, *d, _triples(c.vel_n_m_s, True),
                                _triples(c.accel_bias_m_s2, True), aiding, magnetometer, observable,
                                _triples(np.rad2deg(c.sigma_rad), True))
        else:
            diagnostics = _fill(self.diagnostics, sec, nsec, aligned, *d)
        topics = [
            _fill(self.imu, sec, nsec, *g),
            _fill(self.attitude, sec, nsec, *q),
            _fill(self.euler, sec, nsec, *e),
            _fill(self.enu, sec, nsec, *qe),
            diagnostics,
        ]
        if c.smoothed_q_nb is not None:
            qs = c.smoothed_q_nb
            topics.append(_fill(self.smoothed, sec, nsec, *_columns(qs[:, 1:], qs[:, :1],
                                                                    *(np.rad2deg(a) for a in quat.to_euler(qs))),
                                _triples(np.rad2deg(c.smoothed_sigma_rad), True)))
        return t_ns, topics


def _fill(template: str, *columns: list) -> list[bytes]:
    """``template % row`` for each row of the columns, encoded."""
    return [(template % row).encode() for row in zip(*columns, strict=True)]


def vehicle_messages(track: ReferenceChunk) -> tuple[list[int], list[bytes]]:
    """(log times in ns, data) of ``/vehicle/attitude`` for each reference attitude."""
    sec, nsec, t_ns = _stamps(track.t_usec)
    q = np.asarray(track.q_nb, dtype=float).reshape(-1, 4)
    return t_ns, _fill(_transform_template("ned", "vehicle_body_frd"), sec, nsec, *_columns(q[:, 1:], q[:, :1]))


class McapSink:
    """``-o FILE.mcap``: the channels above, written as the replay streams (see module docstring)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.messages = 0
        self._file: OutputFile | None = None
        self._writer: BulkMcapWriter | None = None
        self._pending: EstimateChunk | None = None
        self._pending_refs: list[ReferenceChunk] = []
        self._samples = 0  # sequence number of the next sample's messages
        self._vehicle = 0  # and of the next vehicle attitude
        self._gnss = 0  # and of the next receiver fix

    def start(self, info: StreamInfo) -> None:
        self._file = OutputFile(self.path)  # every OS error a one-line MavattError
        # McapRecorder's file: its schemas, in its order; its channels (one vehicle: no /sysN prefix).
        self._writer = w = BulkMcapWriter(self._file, chunk_size=1 << 20)
        schema = {name: w.register_schema(name, "jsonschema", json.dumps(doc).encode())
                  for name, doc in SCHEMAS.items()}
        self._channel = lambda topic: w.register_channel(topic, "json", schema[TOPIC_SCHEMAS[topic]])
        sample_channels = [self._channel(topic) for topic in SAMPLE_TOPICS]
        if info.has_smoothed:
            smoothed = w.register_schema(SMOOTHED_ATTITUDE["title"], "jsonschema",
                                         json.dumps(SMOOTHED_ATTITUDE).encode())
            sample_channels.append(w.register_channel(SMOOTHED_TOPIC, "json", smoothed))
        self._sample_channels = np.array(sample_channels, np.uint16)
        self._vehicle_channel: int | None = None
        self._gnss_channel: int | None = None
        self._format = SampleMessages(info.sysid, info.imu)

    def estimates(self, chunk: EstimateChunk) -> None:
        self._flush()
        self._pending = chunk

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        if name == "vehicle" and len(chunk.t_usec):
            self._pending_refs.append(chunk)

    def close(self, summary: dict | None) -> None:
        f, self._file = self._file, None
        try:
            if f is not None and summary is not None:
                self._flush()
                self._writer.finish()
        except BaseException:
            f.discard()  # no partial file
            raise
        finally:
            self._pending, self._pending_refs, self._writer = None, [], None
        finish_output(f, summary)

    def _flush(self) -> None:
        """Write the held chunk: its samples, and its vehicle attitudes among them by record."""
        chunk, refs = self._pending, self._pending_refs
        self._pending, self._pending_refs = None, []
        n = len(chunk) if chunk is not None else 0
        if refs:
            track = concat_references(refs)
            v_t, v_data = vehicle_messages(track)
            before = (np.searchsorted(chunk.record_index, track.record_index, side="right") if n
                      else np.zeros(len(v_t), np.int64))  # samples before each
            if self._vehicle_channel is None:
                self._vehicle_channel = self._channel(VEHICLE_TOPIC)
        else:
            v_t, v_data, before = [], [], np.zeros(0, np.int64)
        m = 0
        for b0 in range(0, n, FORMAT_BLOCK):  # formatted a block at a time: bounded memory
            b1 = min(n, b0 + FORMAT_BLOCK)
            m1 = int(np.searchsorted(before, b1, side="left")) if b1 < n else len(v_t)
            self._write_block(_rows(chunk, slice(b0, b1)), before[m:m1] - b0, v_t[m:m1], v_data[m:m1])
            m = m1
        if m < len(v_t):  # a chunk without samples
            self._write_block(None, before[m:] * 0, v_t[m:], v_data[m:])

    def _write_block(self, rows: EstimateChunk | None, before: NDArray[np.int64], v_t: list[int],
                     v_data: list[bytes]) -> None:
        """Five messages per sample of ``rows`` (six with --smooth), the vehicle's after ``before`` samples each."""
        k = len(rows) if rows is not None else 0
        per = self._sample_channels.size
        channel = np.tile(self._sample_channels, k)
        seq = np.repeat(self._samples + np.arange(k, dtype=np.int64), per)
        if k:
            t_ns, data = self._format.format(rows)
            times = np.repeat(np.asarray(t_ns, np.uint64), per)
            payload = [d for row in zip(*data, strict=True) for d in row]
        else:
            times, payload = np.zeros(0, np.uint64), []
        g_at, g_t, g_data = self._format.gnss_fixes(rows) if k else (np.zeros(0, np.int64), [], [])
        if len(g_t) and self._gnss_channel is None:
            self._gnss_channel = self._channel(GNSS_TOPIC)
        if v_t or g_t:
            # after the messages of the sample that took it, a fix; before the sample messages whose
            # record follows it, a vehicle attitude (a fix first where both fall)
            at = np.concatenate([per * (g_at + 1), per * before]).astype(np.int64)
            extra_channel = np.concatenate([np.full(len(g_t), self._gnss_channel or 0), np.full(len(v_t),
                                            self._vehicle_channel or 0)]).astype(channel.dtype)
            extra_seq = np.concatenate([self._gnss + np.arange(len(g_t)), self._vehicle + np.arange(len(v_t))])
            channel = np.insert(channel, at, extra_channel)
            seq = np.insert(seq, at, extra_seq)
            times = np.insert(times, at, np.asarray([*g_t, *v_t], np.uint64))
            objects = np.empty(len(payload), object)
            objects[:] = payload
            extra = np.empty(len(g_t) + len(v_t), object)
            extra[:] = [*g_data, *v_data]
            payload = np.insert(objects, at, extra).tolist()
            self._vehicle += len(v_t)
            self._gnss += len(g_t)
        self._writer.add_messages(channel, times, times, seq, payload)
        self._samples += k
        self.messages += len(payload)


def _rows(chunk: EstimateChunk, s: slice) -> EstimateChunk:
    """Rows ``s`` of every field of ``chunk``."""
    return chunk.rows(s)
