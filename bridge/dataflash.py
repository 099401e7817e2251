"""ArduPilot DataFlash onboard logs (``.bin``) → the same :class:`~bridge.logscan.LogContents` as a tlog.

Format (ArduPilot ``libraries/AP_Logger/LogStructure.h``; pymavlink ``DFReader.DFReader_binary``):
a sequence of messages ``A3 95 <type> <body>``, each of the fixed length its ``FMT`` message
(type 128, itself described by the first message of the file) gives; fields are little-endian
and packed, their types one character each (``FORMAT_CHARS``). ``FMT`` messages may also appear
later, before a type's first use.

:class:`DataFlashReader` is a vectorized reader: one pass in Python over the message *starts*
(a table look-up per message, nothing decoded), then each wanted type is decoded at once with a
numpy structured dtype over all its messages. It yields the same values as DFReader's message loop
(``tests/bridge/test_dataflash.py`` checks it) many times faster. Damage handling: DFReader skips one
byte at a time until it sees ``A3 95`` and a known type; this reader does the same and, since the
format has no checksum, also requires the next message to start right after (or the file to end
there) or, just before damage, no message start hides inside its body, so a corrupted type byte
does not shift every later message. A message cut off by the end of the file (power lost in flight)
is the truncated tail.

Messages mavatt uses (units as logged, converted in :mod:`bridge.units`):

* ``IMU`` (TimeUS, I = instance, GyrX/Y/Z rad/s, AccX/Y/Z m/s²) → streams ``imu0``, ``imu1``, ``imu2``;
  logs before ArduPilot 4.0 have no ``I`` but types ``IMU2``/``IMU3`` for the second and third.
* ``MAG`` (TimeUS, I, MagX/Y/Z milligauss) instance 0, held: each IMU sample gets the latest MAG
  sample at or before its time (zeros before the first), never a later one.
* ``ATT`` (Roll/Pitch/Yaw degrees, the autopilot's estimate, true heading) → the vehicle reference
  (kind ``ATT``); ``XKQ`` (EKF3 quaternion Q1..Q4, w first, NED; core ``C``) → kind ``XKQ``,
  also the vehicle reference when the log has no ATT.
* ``SIM`` (SITL's true attitude Q1..Q4, w first, and Roll/Pitch/Yaw) → truth (kind ``SIM``).
  ``SIM2`` holds only position and velocity and is not used.
* ``PARM`` (Name, Value) → params, e.g. COMPASS_DEC (radians); the last value of each name.
  With COMPASS_AUTODEC on, a logged COMPASS_DEC of exactly 0 is the value before the autopilot
  learned it from its position (it does not log the learned one): it is dropped, so replay says
  "no declination known" rather than "COMPASS_DEC 0".

The log has no system id: SYSID_THISMAV from PARM, else 1.
"""

from __future__ import annotations

import logging
import mmap
import os
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridge import units
from bridge.errors import InputError
from bridge.imu_messages import ONBOARD_BY_NAME, RawStream
from bridge.tlog import TlogStats

logger = logging.getLogger(__name__)

HEAD = b"\xa3\x95"
FMT_TYPE = 128
FMT_LENGTH = 89
# DataFlash field type → (numpy dtype, multiplier DFReader applies or None). As in DFReader.FORMAT_TO_STRUCT.
FORMAT_CHARS: dict[str, tuple[str, float | None]] = {
    "a": ("(32,)<i2", None), "b": ("i1", None), "B": ("u1", None), "g": ("<f2", None), "h": ("<i2", None),
    "H": ("<u2", None), "i": ("<i4", None), "I": ("<u4", None), "f": ("<f4", None), "n": ("S4", None),
    "N": ("S16", None), "Z": ("S64", None), "c": ("<i2", 0.01), "C": ("<u2", 0.01), "e": ("<i4", 0.01),
    "E": ("<u4", 0.01), "L": ("<i4", 1e-7), "d": ("<f8", None), "M": ("i1", None), "q": ("<i8", None),
    "Q": ("<u8", None),
}
WANTED = ("IMU", "IMU2", "IMU3", "MAG", "ATT", "XKQ", "SIM", "PARM")


@dataclass
class MessageFormat:
    type_id: int
    name: str
    length: int  # whole message, header included
    format: str
    columns: list[str]

    def dtype(self) -> np.dtype:
        """Structured dtype of one whole message (3 header bytes, then the fields), packed."""
        names = ["_head"] + [c if c else f"_col{i}" for i, c in enumerate(self.columns)]
        types = ["S3"] + [FORMAT_CHARS[ch][0] for ch in self.format]
        dt = np.dtype({"names": names, "formats": types})
        if dt.itemsize != self.length:
            raise ValueError(f"FMT {self.name}: fields take {dt.itemsize} bytes, message {self.length}")
        return dt


@dataclass
class ScanStats:
    """What one pass found: messages, bytes and damage."""

    messages: int = 0
    bytes_total: int = 0
    bytes_skipped: int = 0  # bytes in no accepted message (corruption, garbage, the cut tail)
    resyncs: int = 0  # runs of skipped bytes inside the file (corrupted blocks)
    truncated_tail: bool = False  # the file ends inside a message
    bad_formats: int = 0  # FMT messages that could not be used
    counts: Counter = field(default_factory=Counter)  # by type name


class DataFlashReader:
    """Index a DataFlash log once; decode chosen message types into numpy arrays.

    ``messages(name)`` → (ordinal (N,) int64: the message's position among all accepted messages,
    structured array (N,) with the FMT's column names; multipliers applied in :meth:`column`).
    """

    def __init__(self, path: str | os.PathLike[str], wanted: tuple[str, ...] = WANTED,
                 progress: Callable[[int], None] | None = None) -> None:
        self.path = os.fspath(path)
        try:
            with open(self.path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                self._buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        except OSError as exc:
            raise InputError(f"{self.path}: cannot read ({exc.strerror or exc})") from exc
        self.formats: dict[int, MessageFormat] = {}
        self.by_name: dict[str, MessageFormat] = {}
        self.stats = ScanStats(bytes_total=len(self._buf))
        self._wanted = set(wanted)
        self._offsets: dict[int, list[int]] = {}
        self._ordinals: dict[int, list[int]] = {}
        self._index(progress)

    def _add_format(self, pos: int, lengths: list[int]) -> None:
        body = self._buf[pos + 3:pos + FMT_LENGTH]
        try:
            type_id, length = body[0], body[1]
            name = body[2:6].rstrip(b"\x00").decode("ascii")
            fmt = body[6:22].rstrip(b"\x00").decode("ascii")
            columns = body[22:86].rstrip(b"\x00").decode("ascii").split(",")
            mf = MessageFormat(type_id, name, length, fmt, columns)
            if type_id != FMT_TYPE:
                mf.dtype()  # validates the field types against the length
        except (UnicodeDecodeError, KeyError, ValueError, IndexError, TypeError):
            self.stats.bad_formats += 1
            return
        if type_id == FMT_TYPE:
            return
        self.formats[type_id] = mf
        self.by_name[name] = mf
        lengths[type_id] = length
        if name in self._wanted:
            self._offsets.setdefault(type_id, [])
            self._ordinals.setdefault(type_id, [])

    def _index(self, progress: Callable[[int], None] | None) -> None:
        buf = self._buf
        n = len(buf)
        lengths = [0] * 256
        lengths[FMT_TYPE] = FMT_LENGTH
        offsets, ordinals = self._offsets, self._ordinals
        per_type = [0] * 256
        stats = self.stats
        find = buf.find
        pos = 0
        count = 0
        skip_from = -1
        next_progress = 1 << 22
        while pos + 3 <= n:
            ok = False
            if buf[pos] == 0xA3 and buf[pos + 1] == 0x95:
                t = buf[pos + 2]
                length = lengths[t]
                if length:
                    end = pos + length
                    if end > n:
                        stats.truncated_tail = True
                        break
                    # No checksum in DataFlash: accept when the next message starts right after (or the
                    # file ends there); before damage, when no message start hides in this one's body
                    # (a corrupted type byte claiming a longer message would swallow the next header).
                    ok = (end + 2 > n or (buf[end] == 0xA3 and buf[end + 1] == 0x95)
                          or find(HEAD, pos + 3, end) < 0)
            if not ok:
                if skip_from < 0:
                    skip_from = pos
                nxt = find(HEAD, pos + 1)
                pos = nxt if nxt >= 0 else n
                continue
            if skip_from >= 0:
                stats.bytes_skipped += pos - skip_from
                stats.resyncs += 1
                skip_from = -1
            if t == FMT_TYPE:
                self._add_format(pos, lengths)
            else:
                lst = offsets.get(t)
                if lst is not None:
                    lst.append(pos)
                    ordinals[t].append(count)
            per_type[t] += 1
            count += 1
            pos = end
            if progress is not None and pos >= next_progress:
                progress(pos)
                next_progress = pos + (1 << 22)
        if skip_from >= 0:  # garbage up to the end: not a resync inside the file
            stats.bytes_skipped += pos - skip_from
        stats.bytes_skipped += n - pos if pos < n else 0
        if 0 < n - pos < 3 and pos < n and not stats.truncated_tail:
            stats.truncated_tail = buf[pos] == 0xA3
        stats.messages = count
        names = {t: mf.name for t, mf in self.formats.items()}
        names[FMT_TYPE] = "FMT"
        stats.counts = Counter({names.get(t, f"type {t}"): c for t, c in enumerate(per_type) if c})
        if progress is not None:
            progress(n)

    def messages(self, name: str) -> tuple[NDArray[np.int64], np.ndarray]:
        """All accepted messages of one type: (ordinals (N,), structured records (N,))."""
        mf = self.by_name.get(name)
        if mf is None or mf.type_id not in self._offsets:
            return np.zeros(0, np.int64), np.zeros(0, np.dtype([("_head", "S3")]))
        dt = mf.dtype()
        offs = np.asarray(self._offsets[mf.type_id], dtype=np.int64)
        raw = np.frombuffer(self._buf, dtype=np.uint8)
        rows = raw[offs[:, None] + np.arange(mf.length)]
        recs = rows.reshape(-1).view(dt) if offs.size else np.zeros(0, dt)
        return np.asarray(self._ordinals[mf.type_id], dtype=np.int64), recs

    def column(self, name: str, recs: np.ndarray, col: str) -> NDArray:
        """One column of ``recs`` as DFReader gives it (multiplier applied, e.g. ``c`` → ×0.01)."""
        mf = self.by_name[name]
        ch = mf.format[mf.columns.index(col)]
        mult = FORMAT_CHARS[ch][1]
        values = recs[col]
        return values * mult if mult is not None else values

    def close(self) -> None:
        if isinstance(self._buf, mmap.mmap):
            self._buf.close()


def is_dataflash(head: bytes) -> bool:
    """True when ``head`` (the first bytes of a file) starts with DataFlash's FMT-of-FMT message."""
    return len(head) >= 5 and head[:3] == b"\xa3\x95\x80" and head[3] == FMT_TYPE and head[4] == FMT_LENGTH


def scan(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None):
    """Read a DataFlash ``.bin`` into a :class:`~bridge.logscan.LogContents` (see module docstring)."""
    from bridge.logscan import LogContents, ReferenceTrack
    from estimator import quaternion as quat

    reader = DataFlashReader(path, progress=progress)
    try:
        st = reader.stats
        if st.messages == 0:
            raise InputError(f"{reader.path}: not a DataFlash log (no intact message found)")
        params: dict[str, float] = {}
        _, parm = reader.messages("PARM")
        if parm.size:
            for name, value in zip(parm["Name"], parm["Value"], strict=True):
                params[name.rstrip(b"\x00").decode("ascii", errors="replace")] = float(value)
        sysid = int(params.get("SYSID_THISMAV", 1)) or 1
        if params.get("COMPASS_AUTODEC") and params.get("COMPASS_DEC") == 0.0:
            # PARM holds the value at log start; with COMPASS_AUTODEC the autopilot then learns the
            # declination from its GPS position without logging it. 0 here is "not learned yet".
            del params["COMPASS_DEC"]
            logger.warning("%s: COMPASS_DEC is 0 in the log while COMPASS_AUTODEC is on (the autopilot's "
                           "learned value is not logged): give --declination-deg for true heading", reader.path)

        streams: dict[tuple[int, str], RawStream] = {}
        imu_ord, imu = reader.messages("IMU")
        mag_t = np.zeros(0, np.int64)
        mag_gauss = np.zeros((0, 3))
        _, mag = reader.messages("MAG")
        if mag.size:
            primary = mag["I"] == 0 if "I" in mag.dtype.names else np.ones(mag.size, bool)
            mag = mag[primary]
            mag_t = mag["TimeUS"].astype(np.int64)
            mag_gauss = units.dataflash_mag_to_gauss(
                np.column_stack([reader.column("MAG", mag, c) for c in ("MagX", "MagY", "MagZ")]))
            order = np.argsort(mag_t, kind="stable")  # for the hold look-up only
            mag_t, mag_gauss = mag_t[order], mag_gauss[order]
        # Instances: the I field (ArduPilot 4.0 on), or separate IMU2/IMU3 message types (older logs).
        parts = [("IMU", imu_ord, imu, imu["I"] if "I" in imu.dtype.names else np.zeros(imu.size, np.uint8))]
        for k, old_name in ((1, "IMU2"), (2, "IMU3")):
            o, r = reader.messages(old_name)
            if r.size:
                parts.append((old_name, o, r, np.full(r.size, k, np.uint8)))
        for msg_name, ordinal, recs, inst in parts:
            for i in np.unique(inst):
                name = f"imu{int(i)}"
                source = ONBOARD_BY_NAME.get(name)
                if source is None or (sysid, name) in streams:
                    logger.info("IMU instance %d ignored (mavatt reads instances 0-2)", int(i))
                    continue
                sel = inst == i
                rec = recs[sel]
                t = rec["TimeUS"].astype(np.int64)
                acc = np.column_stack([reader.column(msg_name, rec, c) for c in ("AccX", "AccY", "AccZ")])
                gyro = np.column_stack([reader.column(msg_name, rec, c) for c in ("GyrX", "GyrY", "GyrZ")])
                values = np.column_stack([acc, gyro, hold_latest(mag_t, mag_gauss, t)]).astype(float)
                streams[(sysid, name)] = RawStream(sysid, source, t, values, ordinal[sel])

        references: dict[tuple[int, str], ReferenceTrack] = {}

        def add_track(kind: str, ordinal: NDArray[np.int64], t: NDArray[np.int64], q: NDArray) -> None:
            track = ReferenceTrack(kind, ordinal.tolist(), t.tolist(), list(np.asarray(q, dtype=float)))
            references[(sysid, kind)] = track

        att_ord, att = reader.messages("ATT")
        if att.size:
            rpy = [np.radians(reader.column("ATT", att, c).astype(float)) for c in ("Roll", "Pitch", "Yaw")]
            add_track("ATT", att_ord, att["TimeUS"].astype(np.int64), quat.from_euler(*rpy))
        xkq_ord, xkq = reader.messages("XKQ")
        if xkq.size:
            core = xkq["C"] if "C" in xkq.dtype.names else np.zeros(xkq.size, np.uint8)
            sel = core == core.min()  # the first core (the primary unless the EKF switched lanes)
            q = np.column_stack([xkq[c][sel].astype(float) for c in ("Q1", "Q2", "Q3", "Q4")])
            add_track("XKQ", xkq_ord[sel], xkq["TimeUS"][sel].astype(np.int64), q)
        sim_ord, sim = reader.messages("SIM")
        if sim.size:
            if "Q1" in sim.dtype.names:
                q = np.column_stack([sim[c].astype(float) for c in ("Q1", "Q2", "Q3", "Q4")])
            else:
                q = quat.from_euler(*[np.radians(reader.column("SIM", sim, c).astype(float))
                                      for c in ("Roll", "Pitch", "Yaw")])
            add_track("SIM", sim_ord, sim["TimeUS"].astype(np.int64), q)
        vehicle = references.get((sysid, "ATT")) or references.get((sysid, "XKQ"))
        if vehicle is not None:
            references[(sysid, "ATTITUDE")] = vehicle  # the key replay compares as "vehicle"

        stats = TlogStats(records=st.messages, bytes_total=st.bytes_total, bytes_skipped=st.bytes_skipped,
                          bad_frames=st.resyncs, unknown_msgid=st.bad_formats, truncated_tail=st.truncated_tail)
        if st.resyncs or st.truncated_tail:
            logger.warning("%s: %d bytes skipped (%d corrupted block(s)%s)", reader.path, st.bytes_skipped,
                       st.resyncs, "; the last message cut off" if st.truncated_tail else "")
        return LogContents(reader.path, stats, 0, st.counts, streams, references,
                           {(sysid, k): v for k, v in params.items()})
    finally:
        reader.close()


def hold_latest(t_src: NDArray[np.int64], v_src: NDArray[np.float64],
                t_query: NDArray[np.int64]) -> NDArray[np.float64]:
    """For each query time, the latest source sample at or before it (zeros before the first): (N, 3).

    ``t_src`` increasing. Never a later sample: an estimate at t uses nothing after t (SPEC §3).
    """
    out = np.zeros((t_query.size, v_src.shape[1] if v_src.ndim == 2 else 3))
    if t_src.size == 0:
        return out
    k = np.searchsorted(t_src, t_query, side="right") - 1
    have = k >= 0
    out[have] = v_src[k[have]]
    return out
