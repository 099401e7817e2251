"""``replay -o X.mcap``: one replay's estimate as an MCAP recording (SPEC §6), in the file layout
of :class:`bridge.mcap_writer.McapRecorder` (the channels ``serve --record`` writes too).

Per accepted sample, in the CSV's order and with its values: ``/imu``, ``/attitude``,
``/attitude/euler``, ``/attitude/enu`` and ``/diagnostics``; per vehicle ATTITUDE record,
``/vehicle/attitude``, placed among the samples by its record in the log. Log time = the
sample's own time (boot time, ns).

:class:`McapSink` streams: it holds one chunk of the replay (it places that chunk's vehicle
attitudes among its samples when the next chunk begins), so the file does not depend on how the
log was cut into chunks. The JSON of each message is formatted in bulk from templates, to the
bytes ``json.dumps`` gives the recorder's own dictionaries, and goes straight to the recorder's
MCAP writer (its per-message dictionaries and ``json.dumps`` cost ~10 µs a message).
"""

from __future__ import annotations

import json
import os
from dataclasses import fields

import numpy as np
from numpy.typing import NDArray

from bridge.errors import MavattError
from bridge.mcap_writer import McapRecorder
from bridge.outputs import remove_partial
from bridge.replay_chunks import EstimateChunk, ReferenceChunk, StreamInfo, concat_references
from estimator import quaternion as quat

SAMPLE_TOPICS = ("/imu", "/attitude", "/attitude/euler", "/attitude/enu", "/diagnostics")
VEHICLE_TOPIC = "/vehicle/attitude"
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


def _stamps(t_usec: NDArray[np.int64]) -> tuple[list[int], list[int], list[int]]:
    """Seconds, nanoseconds of the timestamp fields, and the log time (ns, ≥ 0) of each time (µs)."""
    t = np.asarray(t_usec, np.int64)
    return (t // 1_000_000).tolist(), ((t % 1_000_000) * 1000).tolist(), (np.maximum(t, 0) * 1000).tolist()


def ned_to_enu_rows(q_nb: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`bridge.mcap_writer.ned_to_enu` of each row (N, 4), with the same float operations."""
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
        return t_ns, [
            _fill(self.imu, sec, nsec, *g),
            _fill(self.attitude, sec, nsec, *q),
            _fill(self.euler, sec, nsec, *e),
            _fill(self.enu, sec, nsec, *qe),
            _fill(self.diagnostics, sec, nsec, aligned, *d),
        ]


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
        self._rec: McapRecorder | None = None
        self._pending: EstimateChunk | None = None
        self._pending_refs: list[ReferenceChunk] = []
        self._samples = 0  # sequence number of the next sample's messages
        self._vehicle = 0  # and of the next vehicle attitude

    def start(self, info: StreamInfo) -> None:
        self._rec = rec = McapRecorder(self.path, chunk_size=1 << 20)  # a file, not a live link: larger chunks
        self._format = SampleMessages(info.sysid, info.imu)
        # The recorder's own channels, straight to its writer (see the module docstring).
        self._sample_channels = [rec._channel(info.sysid, topic) for topic in SAMPLE_TOPICS]
        self._vehicle_channel = lambda: rec._channel(info.sysid, VEHICLE_TOPIC)

    def estimates(self, chunk: EstimateChunk) -> None:
        self._flush()
        self._pending = chunk

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        if name == "vehicle" and len(chunk.t_usec):
            self._pending_refs.append(chunk)

    def close(self, summary: dict | None) -> None:
        rec, self._rec = self._rec, None
        if rec is None:
            return
        done = False
        try:
            if summary is not None:
                self._flush(rec)
                rec.close()
                done = True
        finally:
            self._pending, self._pending_refs = None, []
            if not done:  # the replay or this file failed: no partial file
                try:
                    rec.close()
                except MavattError:
                    pass
                remove_partial(self.path)

    def _flush(self, rec: McapRecorder | None = None) -> None:
        """Write the held chunk: its samples, and its vehicle attitudes among them by record."""
        rec = rec or self._rec
        chunk, refs = self._pending, self._pending_refs
        self._pending, self._pending_refs = None, []
        n = len(chunk) if chunk is not None else 0
        if refs:
            track = concat_references(refs)
            v_t, v_data = vehicle_messages(track)
            before = (np.searchsorted(chunk.record_index, track.record_index, side="right") if n
                      else np.zeros(len(v_t), np.int64)).tolist()  # samples before each
        else:
            v_t, v_data, before = [], [], []
        add = rec._writer.add_message
        m = 0
        try:
            for b0 in range(0, n, FORMAT_BLOCK):  # formatted a block at a time: bounded memory
                b1 = min(n, b0 + FORMAT_BLOCK)
                t_ns, data = self._format.format(_rows(chunk, slice(b0, b1)))
                k = b0
                while m < len(v_t) and before[m] < b1:
                    self._add_samples(add, t_ns, data, k - b0, before[m] - b0)
                    k = before[m]
                    self._add_vehicle(add, v_t[m], v_data[m])
                    m += 1
                self._add_samples(add, t_ns, data, k - b0, b1 - b0)
            for j in range(m, len(v_t)):
                self._add_vehicle(add, v_t[j], v_data[j])
        except OSError as exc:
            raise MavattError(f"cannot write {self.path}: {exc.strerror or exc}") from exc

    def _add_vehicle(self, add, t_ns: int, data: bytes) -> None:
        add(self._vehicle_channel(), t_ns, data, t_ns, self._vehicle & 0xFFFFFFFF)
        self._vehicle += 1
        self.messages += 1

    def _add_samples(self, add, t_ns: list[int], data: list[list[bytes]], k0: int, k1: int) -> None:
        """Rows k0..k1-1 of a formatted block, five messages each."""
        c_imu, c_att, c_euler, c_enu, c_diag = self._sample_channels
        d_imu, d_att, d_euler, d_enu, d_diag = data
        seq0 = self._samples - k0
        for k in range(k0, k1):
            t = t_ns[k]
            s = (seq0 + k) & 0xFFFFFFFF
            add(c_imu, t, d_imu[k], t, s)
            add(c_att, t, d_att[k], t, s)
            add(c_euler, t, d_euler[k], t, s)
            add(c_enu, t, d_enu[k], t, s)
            add(c_diag, t, d_diag[k], t, s)
        self._samples += k1 - k0
        self.messages += 5 * (k1 - k0)


def _rows(chunk: EstimateChunk, s: slice) -> EstimateChunk:
    """Rows ``s`` of every field of ``chunk``."""
    return EstimateChunk(**{f.name: getattr(chunk, f.name)[s] for f in fields(EstimateChunk)})
