"""MCAP recordings of the estimate (SPEC §6), shared by ``serve --record`` and ``replay -o X.mcap``.

JSON-encoded channels with JSON schemas, readable by any MCAP reader (Foxglove, the ``mcap``
package); log time and publish time are the sample's own time (the vehicle's boot time, ns):

=====================  =======================  ==============================================
topic                  schema                   content
=====================  =======================  ==============================================
``/imu``               ``mavatt.Imu``           each accepted sample in SI: ``gyro_rad_s``,
                                                ``accel_m_s2``, ``mag_gauss`` (body FRD)
``/attitude``          ``foxglove.FrameTransform``  ours: parent ``ned``, child ``body_frd``,
                                                rotation = ``q_nb`` (Foxglove's x, y, z, w);
                                                one message per CSV row
``/vehicle/attitude``  ``foxglove.FrameTransform``  the vehicle's own (ATTITUDE or
                                                ATTITUDE_QUATERNION): child ``vehicle_body_frd``
``/diagnostics``       ``mavatt.Diagnostics``   alignment state, gyro bias, innovations and
                                                filtered rates (rad/s)
``/attitude/euler``    ``mavatt.Euler``         ours as ZYX Euler angles (deg), as the CSV's
                                                ``roll_deg``, ``pitch_deg``, ``yaw_deg``
``/attitude/enu``      ``foxglove.FrameTransform``  ours for z-up viewers (Foxglove's 3D panel):
                                                parent ``enu``, child ``body_flu``
``/gnss``              ``mavatt.GnssFix``       aided mode: each receiver fix the filter took,
                                                at the sample that took it: its verdict and
                                                position/velocity innovations (NED)
=====================  =======================  ==============================================

In aided mode ``/diagnostics`` also carries the velocity ``vel_n_m_s`` (NED) and the
accelerometer bias ``accel_bias_m_s2`` (null before aiding starts), whether the receiver aids
velocity and position at that sample (``gnss_aiding``), the latest magnetometer check's
verdict (``magnetometer``: none, used, disturbed, rejected) and the filter's 1σ of roll, pitch
and yaw (``sigma_deg``, null before aiding starts).

The first vehicle (system id) recorded gets these topics; any other vehicle gets them under
``/sysN`` (``/sys2/imu``, ...) with child frames ``body_frd_sysN`` and
``vehicle_body_frd_sysN``; ``/imu`` and ``/diagnostics`` also carry ``sysid``.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from types import TracebackType

from mcap.writer import CompressionType, Writer

from bridge.errors import MavattError
from estimator import aided

logger = logging.getLogger(__name__)

__all__ = ["McapRecorder", "SCHEMAS"]

_VECTOR3 = {"type": "object", "properties": {k: {"type": "number"} for k in ("x", "y", "z")}}
_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
_TRIPLE = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}

FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": {**_VECTOR3, "title": "foxglove.Vector3",
                        "description": "Translation component of the transform"},
        "rotation": {"title": "foxglove.Quaternion", "description": "Rotation component of the transform",
                     "type": "object",
                     "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")}},
    },
}
IMU = {
    "title": "mavatt.Imu",
    "description": "One accepted IMU sample in SI units, body frame FRD",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "sysid": {"type": "integer"},
        "source": {"type": "string", "description": "the MAVLink message it came from"},
        "gyro_rad_s": _TRIPLE,
        "accel_m_s2": _TRIPLE,
        "mag_gauss": _TRIPLE,
    },
}
DIAGNOSTICS = {
    "title": "mavatt.Diagnostics",
    "description": "Estimator state per sample: rad/s, body frame FRD",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "sysid": {"type": "integer"},
        "aligned": {"type": "boolean", "description": "false while the start-up window fills"},
        "bias_rad_s": _TRIPLE,
        "innovation_rad_s": _TRIPLE,
        "rate_rad_s": _TRIPLE,
        "vel_n_m_s": {"type": ["array", "null"], "items": {"type": "number"},
                      "description": "aided mode: velocity north, east, down (m/s); null before aiding starts"},
        "accel_bias_m_s2": {"type": ["array", "null"], "items": {"type": "number"},
                            "description": "aided mode: accelerometer bias, body FRD (m/s²)"},
        "gnss_aiding": {"type": "boolean",
                        "description": "aided mode: the receiver's fixes aid velocity and position now (false "
                                       "before the first, and after an outage's timeout until the next)"},
        "magnetometer": {"type": "string", "enum": ["none", "used", "disturbed", "rejected"],
                         "description": "aided mode: the latest magnetometer check's verdict"},
        "heading_observable": {"type": "boolean",
                               "description": "aided mode: something measures the heading (a heading update "
                                              "within the last second, or the receiver aiding through a "
                                              "horizontal acceleration); false: its σ grows with the gyro's drift"},
        "sigma_deg": {"type": ["array", "null"], "items": {"type": "number"},
                      "description": "aided mode: the filter's 1σ of roll, pitch and yaw (deg); null before "
                                     "aiding starts"},
    },
}
_NULLABLE_TRIPLE = {"type": ["array", "null"], "items": {"type": ["number", "null"]}, "minItems": 3, "maxItems": 3}
GNSS_FIX = {
    "title": "mavatt.GnssFix",
    "description": "A receiver fix the aided filter took: what it did with it, and the innovations against "
                   "its state at the fix's own time (NED; null where not formed)",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "sysid": {"type": "integer"},
        "verdict": {"type": "string", "enum": ["used", "partial", "gated", "no_fix", "stale", "restart", "before_start",
                                                    "repeated"]},
        "pos_innovation_m": _NULLABLE_TRIPLE,
        "vel_innovation_m_s": _NULLABLE_TRIPLE,
    },
}
EULER = {
    "title": "mavatt.Euler",
    "description": "ZYX Euler angles of q_nb (MAVLink ATTITUDE's convention), degrees",
    "type": "object",
    "properties": {"timestamp": _TIME, "sysid": {"type": "integer"},
                   **{k: {"type": "number"} for k in ("roll_deg", "pitch_deg", "yaw_deg")}},
}
SMOOTHED_ATTITUDE = {
    "title": "mavatt.SmoothedAttitude",
    "description": "replay --smooth: the smoothed attitude, NON-CAUSAL (estimated from the whole run, before and "
                   "after this sample, by a backward pass over the aided filter); NED → body FRD",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "sysid": {"type": "integer"},
        "non_causal": {"type": "boolean", "const": True},
        "rotation": FRAME_TRANSFORM["properties"]["rotation"],
        **{k: {"type": "number"} for k in ("roll_deg", "pitch_deg", "yaw_deg")},
        "sigma_deg": {"type": ["array", "null"], "items": {"type": "number"},
                      "description": "the smoother's 1σ of roll, pitch and yaw (deg); null (and the causal "
                                     "attitude) before aiding starts"},
    },
}
SMOOTHED_TOPIC = "/attitude/smoothed"
SCHEMAS = {"foxglove.FrameTransform": FRAME_TRANSFORM, "mavatt.Imu": IMU, "mavatt.Diagnostics": DIAGNOSTICS,
           "mavatt.Euler": EULER, "mavatt.GnssFix": GNSS_FIX}
TOPIC_SCHEMAS = {"/imu": "mavatt.Imu", "/attitude": "foxglove.FrameTransform",
           "/vehicle/attitude": "foxglove.FrameTransform", "/diagnostics": "mavatt.Diagnostics",
           "/attitude/euler": "mavatt.Euler", "/attitude/enu": "foxglove.FrameTransform", "/gnss": "mavatt.GnssFix"}
VERDICTS = ("used", "partial", "gated", "no_fix", "stale", "restart", "before_start", "repeated")  # by FixVerdict
MAG_VERDICTS = ("none", "used", "disturbed", "rejected")  # by estimator.aided.MagVerdict


def json_triple(v: Sequence[float] | None, whole: bool = True) -> list | None:
    """A 3-vector for JSON (which has no NaN): None for none, or when all elements are NaN (or,
    ``whole``, any); else its floats, NaN elements as None."""
    if v is None:
        return None
    f = _floats(v)
    nan = [x != x for x in f]
    if any(nan):
        return None if whole or all(nan) else [None if x != x else x for x in f]
    return f
_ZERO = {"x": 0.0, "y": 0.0, "z": 0.0}
_S = 0.5 ** 0.5


def ned_to_enu(q_nb: Sequence[float]) -> list[float]:
    """q_nb (body FRD → NED, [w, x, y, z]) as the rotation body FLU → ENU, [w, x, y, z]:
    q_enu_ned ⊗ q_nb ⊗ q_frd_flu, with q_enu_ned = 180° about (1, 1, 0)/√2 and q_frd_flu = 180° about x."""
    w, x, y, z = _floats(q_nb)
    a, b, c, d = -x, w, z, -y  # q_nb ⊗ (0, 1, 0, 0)
    out = [-_S * (b + c), _S * (a + d), _S * (a - d), _S * (c - b)]  # (0, s, s, 0) ⊗ that
    return out if out[0] >= 0 else [-v for v in out]


def _stamp(t_usec: int) -> dict:
    return {"sec": int(t_usec) // 1_000_000, "nsec": (int(t_usec) % 1_000_000) * 1000}


def _floats(v: Sequence[float]) -> list[float]:
    return [float(x) for x in v]


class McapRecorder:
    """Write the channels above to ``path``; a context manager. ``close`` finishes the file."""

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = 64 * 1024) -> None:
        self.path = os.fspath(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise MavattError(f"cannot write {self.path}: {exc.strerror or exc}") from exc
        # Small chunks: each is compressed when full, and a live service should not stall long.
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="mavatt")
        self._schema_ids = {name: self._writer.register_schema(name, "jsonschema", json.dumps(s).encode())
                            for name, s in SCHEMAS.items()}
        self._channels: dict[tuple[int, str], int] = {}
        self._sequence: dict[int, int] = {}
        self._first_sysid: int | None = None
        self.messages = 0
        self._closed = False

    def _prefix(self, sysid: int) -> str:
        if self._first_sysid is None:
            self._first_sysid = sysid
        return "" if sysid == self._first_sysid else f"/sys{sysid}"

    def _suffix(self, sysid: int) -> str:
        return "" if sysid == self._first_sysid else f"_sys{sysid}"

    def _channel(self, sysid: int, topic: str) -> int:
        key = (sysid, topic)
        cid = self._channels.get(key)
        if cid is None:
            cid = self._writer.register_channel(self._prefix(sysid) + topic, "json",
                                                self._schema_ids[TOPIC_SCHEMAS[topic]])
            self._channels[key] = cid
        return cid

    def _add(self, sysid: int, topic: str, t_usec: int, doc: dict) -> None:
        if self._closed:
            raise ValueError("write to a closed McapRecorder")
        cid = self._channel(sysid, topic)
        seq = self._sequence.get(cid, 0)
        self._sequence[cid] = seq + 1
        t_ns = max(int(t_usec), 0) * 1000
        try:
            self._writer.add_message(cid, log_time=t_ns, data=json.dumps(doc).encode(), publish_time=t_ns,
                                     sequence=seq & 0xFFFFFFFF)
        except OSError as exc:
            raise MavattError(f"cannot write {self.path}: {exc.strerror or exc}") from exc
        self.messages += 1

    def imu(self, sysid: int, t_usec: int, source: str, gyro_rad_s: Sequence[float], accel_m_s2: Sequence[float],
            mag_gauss: Sequence[float]) -> None:
        """An accepted IMU sample (SI, body FRD)."""
        self._add(sysid, "/imu", t_usec, {
            "timestamp": _stamp(t_usec), "sysid": sysid, "source": source, "gyro_rad_s": _floats(gyro_rad_s),
            "accel_m_s2": _floats(accel_m_s2), "mag_gauss": _floats(mag_gauss)})

    def _transform(self, sysid: int, topic: str, child: str, t_usec: int, q_nb: Sequence[float]) -> None:
        w, x, y, z = _floats(q_nb)
        self._prefix(sysid)
        self._add(sysid, topic, t_usec, {
            "timestamp": _stamp(t_usec), "parent_frame_id": "ned", "child_frame_id": child + self._suffix(sysid),
            "translation": _ZERO, "rotation": {"x": x, "y": y, "z": z, "w": w}})

    def attitude(self, sysid: int, t_usec: int, q_nb: Sequence[float]) -> None:
        """Our attitude for the sample stamped ``t_usec``: q_nb = [w, x, y, z] (body FRD → NED)."""
        self._transform(sysid, "/attitude", "body_frd", t_usec, q_nb)

    def attitude_euler(self, sysid: int, t_usec: int, roll_deg: float, pitch_deg: float, yaw_deg: float) -> None:
        """Our attitude for the sample stamped ``t_usec`` as ZYX Euler angles (deg)."""
        self._add(sysid, "/attitude/euler", t_usec, {
            "timestamp": _stamp(t_usec), "sysid": sysid, "roll_deg": float(roll_deg),
            "pitch_deg": float(pitch_deg), "yaw_deg": float(yaw_deg)})

    def attitude_enu(self, sysid: int, t_usec: int, q_nb: Sequence[float]) -> None:
        """Our attitude re-expressed for z-up viewers: parent ``enu``, child ``body_flu``."""
        w, x, y, z = ned_to_enu(q_nb)
        self._prefix(sysid)
        self._add(sysid, "/attitude/enu", t_usec, {
            "timestamp": _stamp(t_usec), "parent_frame_id": "enu", "child_frame_id": "body_flu" + self._suffix(sysid),
            "translation": _ZERO, "rotation": {"x": x, "y": y, "z": z, "w": w}})

    def vehicle_attitude(self, sysid: int, t_usec: int, q_nb: Sequence[float]) -> None:
        """The vehicle's own attitude (from its ATTITUDE or ATTITUDE_QUATERNION), q_nb = [w, x, y, z]."""
        self._transform(sysid, "/vehicle/attitude", "vehicle_body_frd", t_usec, q_nb)

    def diagnostics(self, sysid: int, t_usec: int, aligned: bool, bias_rad_s: Sequence[float],
                    innovation_rad_s: Sequence[float], rate_rad_s: Sequence[float],
                    navigation: tuple[Sequence[float], Sequence[float], int, Sequence[float]] | None = None
                    ) -> None:
        """The estimator's state after the sample stamped ``t_usec``; ``navigation`` (aided mode):
        velocity NED (m/s) and accelerometer bias (m/s²), NaN before aiding starts, the sample's
        status (estimator.aided.status) and the 1σ of roll, pitch and yaw (deg, NaN before aiding)."""
        doc = {"timestamp": _stamp(t_usec), "sysid": sysid, "aligned": bool(aligned),
               "bias_rad_s": _floats(bias_rad_s), "innovation_rad_s": _floats(innovation_rad_s),
               "rate_rad_s": _floats(rate_rad_s)}
        if navigation is not None:
            vel, accel_bias, status, sigma_deg = navigation
            doc["vel_n_m_s"], doc["accel_bias_m_s2"] = json_triple(vel), json_triple(accel_bias)
            aiding, verdict = aided.split_status(status)
            doc["gnss_aiding"], doc["magnetometer"] = bool(aiding), MAG_VERDICTS[int(verdict)]
            doc["heading_observable"] = not bool(aided.heading_blind(status))
            doc["sigma_deg"] = json_triple(sigma_deg)
        self._add(sysid, "/diagnostics", t_usec, doc)

    def gnss_fix(self, sysid: int, t_usec: int, verdict: int, pos_innovation_m: Sequence[float],
                 vel_innovation_m_s: Sequence[float]) -> None:
        """A receiver fix the aided filter took at the sample stamped ``t_usec``
        (verdict: estimator.aided.FixVerdict)."""
        self._add(sysid, "/gnss", t_usec, {
            "timestamp": _stamp(t_usec), "sysid": sysid, "verdict": VERDICTS[int(verdict)],
            "pos_innovation_m": json_triple(pos_innovation_m, whole=False),
            "vel_innovation_m_s": json_triple(vel_innovation_m_s, whole=False)})

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._file.close()
        except OSError as exc:
            raise MavattError(f"cannot write {self.path}: {exc.strerror or exc}") from exc

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
