"""PX4 ULog onboard logs (``.ulg``) → the same :class:`~bridge.logs.contents.LogContents` as a tlog.

Read with pyulog (PX4's own parser); topics used (all timestamps µs since boot):

* ``sensor_combined`` (gyro_rad rad/s, accelerometer_m_s2 m/s², FRD; logs of 2016 also
  magnetometer_ga gauss) → stream ``sensor_combined``.
* magnetometer for newer logs: ``vehicle_magnetometer`` (magnetometer_ga), else ``sensor_mag``
  (x, y, z gauss), instance 0, held: each IMU sample gets the latest sample published at or before
  its time (zeros before the first), never a later one.
* ``vehicle_attitude`` (q, w first, body FRD → NED) → the vehicle reference (kind
  ``vehicle_attitude``); ``vehicle_attitude_groundtruth`` (PX4 SITL) → truth.
* GNSS receiver fixes (:func:`gnss_fixes`): ``sensor_gps`` or ``vehicle_gps_position``, instance 0
  — whichever the log holds more messages of (``sensor_gps`` on a tie). ``sensor_gps`` is the
  receiver driver's output; ``vehicle_gps_position`` is PX4's copy of the selected receiver's
  (or, with several receivers and blending on, their blend; in logs before v1.14 the driver's
  own topic) — receiver data either way, never the EKF's ``vehicle_global_position`` /
  ``vehicle_local_position``. PX4's default logger profile writes ``sensor_gps`` at 1 Hz and
  ``vehicle_gps_position`` at 5 Hz: in the shared v1.15 logs the latter holds every sample of
  the former, bit for bit, and five times as many.
* parameters (initial values, then changes): ``EKF2_MAG_DECL`` (degrees in PX4 v1.15), ``MAV_SYS_ID``.

A sample's record index is its timestamp (ULog data are written in time order); it orders
references against runs.

Damage: pyulog stops at a message cut off by the end of the file and resynchronizes on ULog's
sync marker after corruption. pyulog does not say how many bytes it dropped, so :func:`walk`
goes over the message headers once (no decoding) to count them: records, bytes skipped,
corrupted blocks (``bad_frames``), truncated tail.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import struct
from collections import Counter
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from bridge.errors import InputError
from bridge.logs import units
from bridge.logs.contents import AUTOPILOT_PX4, LogContents, ReferenceTrack
from bridge.logs.dataflash import hold_latest
from bridge.logs.imu_messages import ONBOARD_BY_NAME, RawStream
from bridge.logs.tlog import TlogStats
from estimator.gnss import GnssFixes

logger = logging.getLogger(__name__)

HEADER_LEN = 16
SYNC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
MESSAGE_TYPES = frozenset(b"BFIMPQARDLCSO")
MAX_MESSAGE_SIZE = 10000  # pyulog's bound
GNSS_TOPICS = ("sensor_gps", "vehicle_gps_position")
TOPICS = ["sensor_combined", "vehicle_magnetometer", "sensor_mag", "vehicle_attitude",
          "vehicle_attitude_groundtruth", *GNSS_TOPICS]


_DEFINITIONS = frozenset(b"IMFPQB")  # what pyulog's definitions loop parses
_DATA_START = frozenset(b"ALC")  # the first of these ends the definitions


def cut_in_definitions(buf: bytes) -> bool:
    """True when a corrupted message header in ``buf``'s definitions claims a message that runs
    past the end of the file. pyulog's definitions loop steps back over a corrupted header to go
    on one byte further; from the end of the file that step lands before the header, and the
    loop may go round forever (a fuzz test found such a log). The walk below follows the
    positions that loop takes until it meets the first data message."""
    n = len(buf)
    pos = HEADER_LEN
    while pos + 3 <= n:
        size, mtype = struct.unpack_from("<HB", buf, pos)
        if mtype in _DATA_START:
            return False
        corrupt = mtype not in _DEFINITIONS and (mtype == 0 or size == 0 or size > MAX_MESSAGE_SIZE)
        if corrupt:
            if pos + 3 + size > n:
                return True
            pos += 1
        else:
            pos += 3 + size
    return False


def walk(path: str | os.PathLike[str], buf: bytes | None = None) -> TlogStats:
    """Count a ULog's messages and damage by walking the message headers (nothing decoded);
    ``buf``: the file's bytes when already read."""
    if buf is None:
        with open(path, "rb") as f:
            buf = f.read()
    n = len(buf)
    stats = TlogStats(bytes_total=n)
    if n < HEADER_LEN:
        stats.truncated_tail = n > 0
        stats.bytes_skipped = n
        return stats
    unpack = struct.Struct("<HB").unpack_from
    has_sync = SYNC in buf
    pos = HEADER_LEN
    skip_from = -1
    while pos + 3 <= n:
        size, mtype = unpack(buf, pos)
        # As pyulog: an unknown type with an impossible size is corruption (advance a byte, or to
        # the next sync marker); an unknown type otherwise is a newer message kind, skipped whole.
        if mtype not in MESSAGE_TYPES and (mtype == 0 or size == 0 or size > MAX_MESSAGE_SIZE):
            if skip_from < 0:
                skip_from = pos
            nxt = buf.find(SYNC, pos + 1) if has_sync else pos
            pos = nxt + len(SYNC) if nxt > pos else pos + 1
            continue
        end = pos + 3 + size
        if end > n:
            stats.truncated_tail = True
            break
        if skip_from >= 0:
            stats.bytes_skipped += pos - skip_from
            stats.bad_frames += 1
            skip_from = -1
        stats.records += 1
        pos = end
    if skip_from >= 0:
        stats.bytes_skipped += min(pos, n) - skip_from
        stats.bad_frames += 1
        pos = n
    if pos < n:
        stats.bytes_skipped += n - pos
        stats.truncated_tail = True
    return stats


def _vector(data: dict, names: tuple[str, ...]) -> NDArray[np.float64] | None:
    """(N, 3) from the first of ``names`` present as ``name[0..2]`` (or ``x, y, z`` for name '')."""
    for name in names:
        keys = ["x", "y", "z"] if name == "" else [f"{name}[{i}]" for i in range(3)]
        if all(k in data for k in keys):
            return np.column_stack([np.asarray(data[k], dtype=float) for k in keys])
    return None


def _quaternion(data: dict) -> NDArray[np.float64] | None:
    keys = [f"q[{i}]" for i in range(4)]
    if not all(k in data for k in keys):
        return None
    return np.column_stack([np.asarray(data[k], dtype=float) for k in keys])


def scan(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None):
    """Read a PX4 ``.ulg`` into a :class:`~bridge.logs.contents.LogContents` (see module docstring)."""
    from pyulog import ULog


    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            buf = f.read()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    stats = walk(path, buf)
    if cut_in_definitions(buf):
        raise InputError(f"{path}: unreadable ULog (a damaged message header in its definitions runs past the "
                         "end of the file)")
    del buf
    chatter = io.StringIO()  # pyulog prints its corruption notes; keep stdout for the summary
    try:
        with contextlib.redirect_stdout(chatter):
            ulog = ULog(path, TOPICS, disable_str_exceptions=True)
    except Exception as exc:  # pyulog meets damage with many kinds (ULogException, OSError, struct.error, …)
        first = (str(exc).splitlines() or [""])[0]
        raise InputError(f"{path}: unreadable ULog ({type(exc).__name__}: {first})") from exc
    for line in chatter.getvalue().splitlines():
        logger.debug("pyulog: %s", line)
    if progress is not None:
        progress(stats.bytes_total)
    params = dict(ulog.initial_parameters)
    for _, name, value in ulog.changed_parameters:
        params[name] = value
    sysid = int(params.get("MAV_SYS_ID", 1) or 1)
    topics = {(d.name, d.multi_id): d.data for d in ulog.data_list}
    counts = Counter({name: int(len(d["timestamp"])) for (name, _), d in topics.items()})

    streams: dict[tuple[int, str], RawStream] = {}
    sc = topics.get(("sensor_combined", 0))
    if sc is not None and len(sc["timestamp"]):
        t = np.asarray(sc["timestamp"], dtype=np.int64)
        gyro = _vector(sc, ("gyro_rad", "gyro_rad_s"))
        acc = _vector(sc, ("accelerometer_m_s2",))
        if gyro is not None and acc is not None:
            mag = _vector(sc, ("magnetometer_ga",))
            if mag is None or not np.any(np.nan_to_num(mag)):
                mag = _held_mag(topics, t)
            else:
                mag = units.ulog_mag_to_gauss(mag)
            source = ONBOARD_BY_NAME["sensor_combined"]
            streams[(sysid, source.name)] = RawStream(sysid, source, t, np.column_stack([acc, gyro, mag]), t.copy())

    references: dict[tuple[int, str], ReferenceTrack] = {}
    for topic, key in (("vehicle_attitude", "ATTITUDE"), ("vehicle_attitude_groundtruth",
                                                          "vehicle_attitude_groundtruth")):
        d = topics.get((topic, 0))
        q = _quaternion(d) if d is not None else None
        if q is None or not len(q):
            continue
        t = np.asarray(d["timestamp"], dtype=np.int64)
        ok = np.all(np.isfinite(q), axis=1) & (np.linalg.norm(q, axis=1) > 0.5)
        references[(sysid, key)] = ReferenceTrack(topic, t[ok].tolist(), t[ok].tolist(), list(q[ok]))

    if ulog.file_corruption and not stats.bad_frames:
        stats.bad_frames = 1
    if stats.bad_frames or stats.truncated_tail:
        logger.warning("%s: %d bytes skipped (%d corrupted block(s)%s)", path, stats.bytes_skipped,
                       stats.bad_frames, "; the last message cut off" if stats.truncated_tail else "")
    if ulog.dropouts:
        logger.info("%s: the logger dropped data %d times (%d ms in all)", path, len(ulog.dropouts),
                    sum(d.duration for d in ulog.dropouts))
    numeric = {(sysid, k): float(v) for k, v in params.items() if isinstance(v, int | float)}
    fixes = gnss_fixes(topics, params.get("EKF2_GPS_DELAY"))
    gnss = {sysid: fixes} if fixes is not None and len(fixes) else {}
    return LogContents(path, stats, 0, counts, streams, references, numeric, gnss,
                       autopilots={sysid: (AUTOPILOT_PX4, 0)})


def gnss_fixes(topics: dict, receiver_delay_ms: float | None = None) -> GnssFixes | None:
    """The receiver's fixes from ``sensor_gps`` or ``vehicle_gps_position`` (instance 0; the one
    with more messages), in log order; None when the log has neither.

    Fields (PX4 ``msg/SensorGps.msg``): position as ``latitude_deg``/``longitude_deg`` (float64
    deg)/``altitude_msl_m`` (float64 m) in logs from v1.14 on, ``lat``/``lon`` (int 1e-7 deg) and
    ``alt`` (int mm) before; ``vel_n_m_s``/``vel_e_m_s``/``vel_d_m_s`` (NaN where ``vel_ned_valid``
    is false); ``eph``/``epv`` (m, 1σ-like accuracies) → h_acc/v_acc; ``s_variance_m_s`` (the
    speed accuracy in m/s, despite its name) → speed_acc; an accuracy of 0 is NaN. Times (µs
    since boot): arrival = ``timestamp`` (when published), sample = ``timestamp_sample`` where the
    topic has it and it is nonzero (the shared logs log 0), else ``timestamp`` less the
    receiver's delay the autopilot was configured with (``receiver_delay_ms``: EKF2_GPS_DELAY,
    PX4's default 110 ms, the time from the receiver's measurement to its publication);
    ``time_utc_usec`` → utc_usec (0 = unknown).
    """
    candidates = [(len(d["timestamp"]), -k, d) for k, name in enumerate(GNSS_TOPICS)
                  if (d := topics.get((name, 0))) is not None and len(d["timestamp"])]
    if not candidates:
        return None
    d = max(candidates, key=lambda c: c[:2])[2]
    n = len(d["timestamp"])

    def floats(name: str, per_unit: float = 1.0) -> NDArray[np.float64] | None:
        return np.asarray(d[name]).astype(np.float64) / per_unit if name in d else None

    def nonzero(name: str) -> NDArray[np.float64]:
        v = floats(name)
        return np.full(n, np.nan) if v is None else np.where(v != 0, v, np.nan)

    lat = _first(n, floats("latitude_deg"), floats("lat", 1e7))
    lon = _first(n, floats("longitude_deg"), floats("lon", 1e7))
    alt = _first(n, floats("altitude_msl_m"), floats("alt", 1e3))
    vel = np.column_stack([_first(n, floats(f"vel_{c}_m_s")) for c in "ned"])
    if "vel_ned_valid" in d:
        vel[np.asarray(d["vel_ned_valid"]) == 0] = np.nan
    arrival = np.asarray(d["timestamp"]).astype(np.int64)
    sample = np.asarray(d["timestamp_sample"]).astype(np.int64) if "timestamp_sample" in d else np.zeros(n, np.int64)
    utc = np.asarray(d["time_utc_usec"]).astype(np.int64) if "time_utc_usec" in d else np.zeros(n, np.int64)
    fix_type = np.asarray(d["fix_type"]).astype(np.int64) if "fix_type" in d else np.zeros(n, np.int64)
    delay_usec = (int(round(receiver_delay_ms * 1000.0)) if receiver_delay_ms is not None
                  and np.isfinite(receiver_delay_ms) and 0.0 <= receiver_delay_ms <= 1000.0 else 0)
    return GnssFixes(t_usec=np.where(sample != 0, sample, arrival - delay_usec), t_arrival_usec=arrival,
                     fix_type=fix_type,
                     lat_deg=lat, lon_deg=lon, alt_m=alt, vel_ned_m_s=vel, h_acc_m=nonzero("eph"),
                     v_acc_m=nonzero("epv"), speed_acc_m_s=nonzero("s_variance_m_s"),
                     receiver=np.zeros(n, np.int64), utc_usec=utc)


def _first(n: int, *arrays: NDArray[np.float64] | None) -> NDArray[np.float64]:
    """The first of ``arrays`` that is there, else (n,) NaN."""
    for a in arrays:
        if a is not None:
            return a
    return np.full(n, np.nan)


def _held_mag(topics: dict, t_query: NDArray[np.int64]) -> NDArray[np.float64]:
    for topic, names in (("vehicle_magnetometer", ("magnetometer_ga",)), ("sensor_mag", ("",))):
        d = topics.get((topic, 0))
        if d is None or not len(d["timestamp"]):
            continue
        v = _vector(d, names)
        if v is None:
            continue
        t = np.asarray(d["timestamp"], dtype=np.int64)
        order = np.argsort(t, kind="stable")
        return hold_latest(t[order], units.ulog_mag_to_gauss(v[order]), t_query)
    return np.zeros((t_query.size, 3))
