"""ArduPilot DataFlash onboard logs (``.bin``) → the same :class:`~bridge.logs.contents.LogContents` as a tlog.

Format (ArduPilot ``libraries/AP_Logger/LogStructure.h``; pymavlink ``DFReader.DFReader_binary``):
a sequence of messages ``A3 95 <type> <body>``, each of the fixed length its ``FMT`` message
(type 128, itself described by the first message of the file) gives; fields are little-endian
and packed, their types one character each (``FORMAT_CHARS``). ``FMT`` messages may also appear
later, before a type's first use.

:class:`DataFlashReader` is a vectorized reader: one pass in Python over the message *starts*
(a table look-up per message, nothing decoded), then each wanted type is decoded at once with a
numpy structured dtype over all its messages. It yields the same values as DFReader's message loop
(``tests/bridge/logs/test_dataflash.py`` checks it) many times faster. Damage handling: DFReader skips one
byte at a time until it sees ``A3 95`` and a known type; this reader does the same and, since the
format has no checksum, also requires the next message to start right after (or the file to end
there) or, just before damage, no message start hides inside its body, so a corrupted type byte
does not shift every later message. A message cut off by the end of the file (power lost in flight)
is the truncated tail.

Messages mavatt uses (units as logged, converted in :mod:`bridge.logs.units`):

* ``IMU`` (TimeUS, I = instance, GyrX/Y/Z rad/s, AccX/Y/Z m/s²) → streams ``imu0``, ``imu1``, ``imu2``;
  logs before ArduPilot 4.0 have no ``I`` but types ``IMU2``/``IMU3`` for the second and third.
* ``MAG`` (TimeUS, I, MagX/Y/Z milligauss) instance 0, held: each IMU sample gets the latest MAG
  sample at or before its time (zeros before the first), never a later one.
* ``ATT`` (Roll/Pitch/Yaw degrees, the autopilot's estimate, true heading) → the vehicle reference
  (kind ``ATT``); ``XKQ`` (EKF3 quaternion Q1..Q4, w first, NED; core ``C``) → kind ``XKQ``,
  also the vehicle reference when the log has no ATT.
* ``SIM`` (SITL's true attitude Q1..Q4, w first, and Roll/Pitch/Yaw) → truth (kind ``SIM``).
  ``SIM2`` holds only position and velocity and is not used.
* ``GPS`` (TimeUS, I = instance, Status = fix type, GMS/GWk = GPS time of week (ms) and week,
  Lat/Lng degrees, Alt m MSL, Spd m/s ground speed, GCrs degrees course, VZ m/s down) with the
  ``GPA`` of the same instance written right after it (HAcc/VAcc m, SAcc m/s, VV = vertical
  velocity valid, SMS = ms since boot when the receiver's data came in) → GNSS fixes
  (:func:`gnss_fixes`), receiver 0 (I = 0) and 1 (I = 1; older logs name it ``GPS2``/``GPA2``).
  ``I`` 2 is ArduPilot's blend of the two (GPS_AUTO_SWITCH 2), not a receiver: not used.
  Never ``POS``/``XKF*``, the autopilot's fused navigation output.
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

from bridge.errors import InputError
from bridge.logs import gnss_messages, units
from bridge.logs.contents import AUTOPILOT_ARDUPILOT, LogContents, ReferenceTrack
from bridge.logs.imu_messages import ONBOARD_BY_NAME, RawStream
from bridge.logs.tlog import TlogStats
from estimator.gnss import GnssFixes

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
WANTED = ("IMU", "IMU2", "IMU3", "MAG", "ATT", "XKQ", "SIM", "PARM", "GPS", "GPA", "GPS2", "GPA2")
# The columns mavatt reads of each wanted type, numbers (or, for PARM's Name, text); a FMT that
# describes a wanted type without them (a corrupted FMT message) is not used.
_IMU_COLUMNS = ("TimeUS", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ")
NEEDED = {"IMU": _IMU_COLUMNS, "IMU2": _IMU_COLUMNS, "IMU3": _IMU_COLUMNS, "MAG": ("TimeUS", "MagX", "MagY", "MagZ"),
          "ATT": ("TimeUS", "Roll", "Pitch", "Yaw"), "XKQ": ("TimeUS", "Q1", "Q2", "Q3", "Q4"),
          "SIM": ("TimeUS",), "PARM": ("Value",)}
_GPS_COLUMNS = ("TimeUS", "Status", "Lat", "Lng", "Alt")
NEEDED.update({"GPS": _GPS_COLUMNS, "GPS2": _GPS_COLUMNS, "GPA": ("TimeUS",), "GPA2": ("TimeUS",)})
# Columns read when there, which must then be numbers.
_OPTIONAL = ("I", "C", "Q1", "Q2", "Q3", "Q4")
_GPS_OPTIONAL = ("I", "GMS", "GWk", "Spd", "GCrs", "VZ")
_GPA_OPTIONAL = ("I", "HAcc", "VAcc", "SAcc", "SMS", "VV")
OPTIONAL = {"GPS": _GPS_OPTIONAL, "GPS2": _GPS_OPTIONAL, "GPA": _GPA_OPTIONAL, "GPA2": _GPA_OPTIONAL}
_TEXT = set("nNZa")


@dataclass
class MessageFormat:
    type_id: int
    name: str
    length: int  # whole message, header included
    format: str
    columns: list[str]

    def usable(self) -> bool:
        """The columns mavatt reads of this type (:data:`NEEDED`) are there, as numbers; and
        optional ones it reads (instance ``I``, core ``C``, SIM's quaternion) are numbers too."""
        kinds = dict(zip(self.columns, self.format, strict=False))
        needed = NEEDED.get(self.name, ())
        optional = OPTIONAL.get(self.name, _OPTIONAL)
        if any(kinds.get(c) in _TEXT or c not in kinds for c in needed):
            return False
        if any(kinds.get(c) in _TEXT for c in optional):
            return False
        if self.name == "SIM":  # the quaternion, else the Euler angles
            return all(c in kinds for c in ("Q1", "Q2", "Q3", "Q4")) or all(
                c in kinds and kinds[c] not in _TEXT for c in ("Roll", "Pitch", "Yaw"))
        return self.name != "PARM" or kinds.get("Name") in ("N", "n", "Z")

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


@dataclass
class Window:
    """The wanted messages indexed over one stretch of the log: per type id, their byte offsets
    and ordinals (positions among all accepted messages)."""

    offsets: dict[int, list[int]]
    ordinals: dict[int, list[int]]
    start: int = 0  # the byte where its indexing began


class DataFlashReader:
    """Index a DataFlash log; decode chosen message types into numpy arrays.

    The index is resumable: :meth:`index_to` goes on from where it stopped, and :meth:`take`
    hands over what was indexed since the last take (a :class:`Window`), so a log can be read
    stretch by stretch in bounded memory. By default the whole file is indexed at once.

    ``messages(name)`` → (ordinal (N,) int64: the message's position among all accepted messages,
    structured array (N,) with the FMT's column names; multipliers applied in :meth:`column`).
    """

    def __init__(self, path: str | os.PathLike[str], wanted: tuple[str, ...] = WANTED,
                 progress: Callable[[int], None] | None = None, *, index_all: bool = True) -> None:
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
        self._window = Window({}, {})
        self._progress = progress
        # Where the index stands: the next position, messages so far, start of a skipped run.
        self._lengths = [0] * 256
        self._lengths[FMT_TYPE] = FMT_LENGTH
        self._per_type = [0] * 256
        self.pos = 0
        self._count = 0
        self._skip_from = -1
        self._next_progress = 1 << 22
        self.done = False
        if index_all:
            self.index_to(len(self._buf))

    def _add_format(self, pos: int) -> None:
        body = self._buf[pos + 3:pos + FMT_LENGTH]
        try:
            type_id, length = body[0], body[1]
            name = body[2:6].rstrip(b"\x00").decode("ascii")
            fmt = body[6:22].rstrip(b"\x00").decode("ascii")
            columns = body[22:86].rstrip(b"\x00").decode("ascii").split(",")
            mf = MessageFormat(type_id, name, length, fmt, columns)
            if type_id != FMT_TYPE:
                mf.dtype()  # validates the field types against the length
            if name in self._wanted and not mf.usable():
                raise ValueError(f"FMT {name}: not the columns mavatt reads")
        except (UnicodeDecodeError, KeyError, ValueError, IndexError, TypeError):
            self.stats.bad_formats += 1
            return
        if type_id == FMT_TYPE:
            return
        self.formats[type_id] = mf
        self.by_name[name] = mf
        self._lengths[type_id] = length
        if name in self._wanted:
            self._window.offsets.setdefault(type_id, [])
            self._window.ordinals.setdefault(type_id, [])

    def take(self) -> Window:
        """What was indexed since the last take (or the start)."""
        window = self._window
        self._window = Window({t: [] for t in window.offsets}, {t: [] for t in window.ordinals}, self.pos)
        return window

    def index_to(self, limit: int) -> None:
        """Index the messages that start before byte ``limit`` (all of them once ``limit`` is the
        file's size; then :attr:`done` is set and :attr:`stats` complete)."""
        if self.done:
            return
        buf = self._buf
        n = len(buf)
        lengths = self._lengths
        offsets, ordinals = self._window.offsets, self._window.ordinals
        per_type = self._per_type
        stats = self.stats
        find = buf.find
        pos, count, skip_from = self.pos, self._count, self._skip_from
        progress = self._progress
        limit = min(limit, n)
        ended = False
        while pos < limit:
            if pos + 3 > n:
                ended = True
                break
            ok = False
            if buf[pos] == 0xA3 and buf[pos + 1] == 0x95:
                t = buf[pos + 2]
                length = lengths[t]
                if length:
                    end = pos + length
                    if end > n:
                        stats.truncated_tail = True
                        ended = True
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
                self._add_format(pos)
                offsets, ordinals = self._window.offsets, self._window.ordinals
            else:
                lst = offsets.get(t)
                if lst is not None:
                    lst.append(pos)
                    ordinals[t].append(count)
            per_type[t] += 1
            count += 1
            pos = end
            if progress is not None and pos >= self._next_progress:
                progress(pos)
                self._next_progress = pos + (1 << 22)
        self.pos, self._count, self._skip_from = pos, count, skip_from
        stats.messages = count
        if ended or pos >= n:
            self._finish()

    def _finish(self) -> None:
        buf, pos, stats = self._buf, self.pos, self.stats
        n = len(buf)
        self.done = True
        if self._skip_from >= 0:  # garbage up to the end: not a resync inside the file
            stats.bytes_skipped += pos - self._skip_from
        stats.bytes_skipped += n - pos if pos < n else 0
        if 0 < n - pos < 3 and pos < n and not stats.truncated_tail:
            stats.truncated_tail = buf[pos] == 0xA3
        names = {t: mf.name for t, mf in self.formats.items()}
        names[FMT_TYPE] = "FMT"
        stats.counts = Counter({names.get(t, f"type {t}"): c for t, c in enumerate(self._per_type) if c})
        if self._progress is not None:
            self._progress(n)

    def release(self, upto: int) -> None:
        """Let the OS drop the mapped pages before byte ``upto`` from this process (a log read
        stretch by stretch then stays small in memory; the file's pages stay cached)."""
        if isinstance(self._buf, mmap.mmap) and upto >= mmap.PAGESIZE and hasattr(mmap, "MADV_DONTNEED"):
            self._buf.madvise(mmap.MADV_DONTNEED, 0, upto - upto % mmap.PAGESIZE)

    def messages(self, name: str, window: Window | None = None) -> tuple[NDArray[np.int64], np.ndarray]:
        """The accepted messages of one type indexed in ``window`` (default: those not taken yet,
        all of them for a reader that indexed the whole file): (ordinals (N,), records (N,))."""
        window = self._window if window is None else window
        mf = self.by_name.get(name)
        if mf is None or mf.type_id not in window.offsets:
            return np.zeros(0, np.int64), np.zeros(0, np.dtype([("_head", "S3")]))
        dt = mf.dtype()
        offs = np.asarray(window.offsets[mf.type_id], dtype=np.int64)
        raw = np.frombuffer(self._buf, dtype=np.uint8)
        rows = raw[offs[:, None] + np.arange(mf.length)]
        recs = rows.reshape(-1).view(dt) if offs.size else np.zeros(0, dt)
        return np.asarray(window.ordinals[mf.type_id], dtype=np.int64), recs

    def column(self, name: str, recs: np.ndarray, col: str) -> NDArray:
        """One column of ``recs`` as DFReader gives it, bit for bit: multiplier applied as DFReader
        applies it — a multiplier below 1 as a division by its inverse (``L`` → ÷1e7, ``c`` → ÷100:
        the float nearest the decimal value), others as a product."""
        mf = self.by_name[name]
        ch = mf.format[mf.columns.index(col)]
        mult = FORMAT_CHARS[ch][1]
        values = recs[col]
        if mult is None:
            return values
        return values / (1 / mult) if 0.0 < mult < 1.0 else values * mult

    def close(self) -> None:
        if isinstance(self._buf, mmap.mmap):
            self._buf.close()


@dataclass(frozen=True)
class Choices:
    """What the decoding needs decided for the whole log: the system id (SYSID_THISMAV from PARM,
    else 1), the parameters, which message is the vehicle's attitude, and the XKQ core used."""

    sysid: int
    params: dict[str, float]
    vehicle_kind: str | None  # "ATT", else "XKQ", else None (neither seen)
    xkq_core: int | None  # the lowest core seen; None: no XKQ seen


def choose(reader: DataFlashReader, window: Window, warn: bool = True) -> Choices:
    """The :class:`Choices` from the messages of ``window`` (the whole log, or its first part)."""
    params: dict[str, float] = {}
    _, parm = reader.messages("PARM", window)
    if parm.size:
        for name, value in zip(parm["Name"], parm["Value"], strict=True):
            params[name.rstrip(b"\x00").decode("ascii", errors="replace")] = float(value)
    sysid = int(params.get("SYSID_THISMAV", 1)) or 1
    if params.get("COMPASS_AUTODEC") and params.get("COMPASS_DEC") == 0.0:
        # PARM holds the value at log start; with COMPASS_AUTODEC the autopilot then learns the
        # declination from its GPS position without logging it. 0 here is "not learned yet".
        del params["COMPASS_DEC"]
        if warn:  # the replay then takes the model's at the first fix, or warns that it has none
            logger.info("%s: COMPASS_DEC is 0 in the log while COMPASS_AUTODEC is on: the autopilot's learned "
                        "declination is not logged, so the log's is not used", reader.path)
    _, xkq = reader.messages("XKQ", window)
    core = (int(xkq["C"].min()) if "C" in xkq.dtype.names else 0) if xkq.size else None
    has = {name: reader.messages(name, window)[0].size > 0 for name in ("ATT", "XKQ")}
    vehicle = "ATT" if has["ATT"] else ("XKQ" if has["XKQ"] else None)
    return Choices(sysid, params, vehicle, core)


def mag_samples(reader: DataFlashReader, window: Window) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The primary magnetometer's (instance 0) samples in ``window``: t (M,) µs, field (M, 3) gauss."""
    _, mag = reader.messages("MAG", window)
    if not mag.size:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    primary = mag["I"] == 0 if "I" in mag.dtype.names else np.ones(mag.size, bool)
    mag = mag[primary]
    mgauss = np.column_stack([reader.column("MAG", mag, c) for c in ("MagX", "MagY", "MagZ")])
    gauss = units.dataflash_mag_to_gauss(mgauss)
    return mag["TimeUS"].astype(np.int64), gauss


def decode(reader: DataFlashReader, window: Window, choices: Choices, mag_t: NDArray[np.int64],
           mag_gauss: NDArray[np.float64], log_ignored: bool = True) -> tuple[dict, dict]:
    """The IMU streams and reference attitudes of ``window``'s messages, as arrays.

    Streams: (sysid, "imu0"/…) → (t (N,) µs, values (N, 9): accel, gyro, the held magnetometer
    sample (:func:`hold_latest` among ``mag_t``/``mag_gauss``, in log order), ordinals (N,)).
    References: (sysid, kind) → (ordinals (M,), t (M,) µs, q_nb (M, 4)) for ATT, XKQ (the chosen
    core) and SIM, and the vehicle's under (sysid, "ATTITUDE").
    """
    with np.errstate(invalid="ignore", over="ignore"):  # a damaged message's garbage converts quietly
        return _decode(reader, window, choices, mag_t, mag_gauss, log_ignored)


def _decode(reader: DataFlashReader, window: Window, choices: Choices, mag_t: NDArray[np.int64],
            mag_gauss: NDArray[np.float64], log_ignored: bool) -> tuple[dict, dict]:
    from estimator import quaternion as quat

    sysid = choices.sysid
    order = np.argsort(mag_t, kind="stable")  # for the hold look-up only
    mag_t, mag_gauss = mag_t[order], mag_gauss[order]
    streams: dict[tuple[int, str], tuple] = {}
    imu_ord, imu = reader.messages("IMU", window)
    # Instances: the I field (ArduPilot 4.0 on), or separate IMU2/IMU3 message types (older logs).
    parts = [("IMU", imu_ord, imu, imu["I"] if "I" in imu.dtype.names else np.zeros(imu.size, np.uint8))]
    for k, old_name in ((1, "IMU2"), (2, "IMU3")):
        o, r = reader.messages(old_name, window)
        if r.size:
            parts.append((old_name, o, r, np.full(r.size, k, np.uint8)))
    for msg_name, ordinal, recs, inst in parts:
        for i in np.unique(inst):
            name = f"imu{int(i)}"
            source = ONBOARD_BY_NAME.get(name)
            if source is None or (sysid, name) in streams:
                if log_ignored:
                    logger.info("IMU instance %d ignored (mavatt reads instances 0-2)", int(i))
                continue
            sel = inst == i
            rec = recs[sel]
            t = rec["TimeUS"].astype(np.int64)
            acc = np.column_stack([reader.column(msg_name, rec, c) for c in ("AccX", "AccY", "AccZ")])
            gyro = np.column_stack([reader.column(msg_name, rec, c) for c in ("GyrX", "GyrY", "GyrZ")])
            values = np.column_stack([acc, gyro, hold_latest(mag_t, mag_gauss, t)]).astype(float)
            streams[(sysid, name)] = (t, values, ordinal[sel])

    references: dict[tuple[int, str], tuple] = {}
    att_ord, att = reader.messages("ATT", window)
    if att.size:
        rpy = [np.radians(reader.column("ATT", att, c).astype(float)) for c in ("Roll", "Pitch", "Yaw")]
        references[(sysid, "ATT")] = (att_ord, att["TimeUS"].astype(np.int64), quat.from_euler(*rpy))
    xkq_ord, xkq = reader.messages("XKQ", window)
    if xkq.size:
        core = xkq["C"] if "C" in xkq.dtype.names else np.zeros(xkq.size, np.uint8)
        sel = core == choices.xkq_core  # the first core (the primary unless the EKF switched lanes)
        q = np.column_stack([xkq[c][sel].astype(float) for c in ("Q1", "Q2", "Q3", "Q4")])
        references[(sysid, "XKQ")] = (xkq_ord[sel], xkq["TimeUS"][sel].astype(np.int64), q)
    sim_ord, sim = reader.messages("SIM", window)
    if sim.size:
        quaternion = ("Q1", "Q2", "Q3", "Q4")
        if all(c in sim.dtype.names for c in quaternion):  # else the Euler angles (MessageFormat.usable)
            q = np.column_stack([sim[c].astype(float) for c in quaternion])
        else:
            q = quat.from_euler(*[np.radians(reader.column("SIM", sim, c).astype(float))
                                  for c in ("Roll", "Pitch", "Yaw")])
        references[(sysid, "SIM")] = (sim_ord, sim["TimeUS"].astype(np.int64), q)
    vehicle = references.get((sysid, choices.vehicle_kind)) if choices.vehicle_kind else None
    if vehicle is not None:
        references[(sysid, "ATTITUDE")] = vehicle  # the key replay compares as "vehicle"
    return streams, references


# ArduPilot writes a GPS message's GPA right after it (AP_GPS::Write_GPS); it is looked for among
# this many messages after the GPS (a streamed read's stretches hold at least as many).
GPA_WITHIN = 8


def gnss_fixes(reader: DataFlashReader, window: Window, lookahead: Window | None = None) -> GnssFixes:
    """The GNSS receiver fixes of ``window``'s GPS messages (instances 0 and 1), in log order.

    Times (µs, the boot clock of TimeUS): the sample time is the GPA's SMS (ms, when the
    receiver's data came in) when there is a GPA with a nonzero SMS, else the GPS's TimeUS; the
    arrival time is the GPS's TimeUS (when it was logged). ``utc_usec`` from GWk/GMS (0 while
    GWk is 0). Accuracies from the GPA (0 → NaN); without one, NaN. Velocity north/east from
    Spd and GCrs, down from VZ (NaN when the GPA's VV says it is not valid). Each GPS's GPA is
    the first one of the same instance and TimeUS among the :data:`GPA_WITHIN` messages after it,
    in ``window`` or ``lookahead`` (the next stretch of a streamed read).
    """
    with np.errstate(invalid="ignore", over="ignore"):  # a damaged message's garbage converts quietly
        parts = [p for gps, gpa, instance in (("GPS", "GPA", None), ("GPS2", "GPA2", 1))
                 if (p := _gnss_part(reader, window, lookahead, gps, gpa, instance)) is not None]
    if not parts:
        return GnssFixes.empty()
    if len(parts) == 1:
        return parts[0][1]
    ordinal = np.concatenate([o for o, _ in parts])
    return GnssFixes.concatenate([f for _, f in parts]).take(np.argsort(ordinal, kind="stable"))


def _gnss_part(reader: DataFlashReader, window: Window, lookahead: Window | None, gps_name: str, gpa_name: str,
               instance: int | None) -> tuple[NDArray[np.int64], GnssFixes] | None:
    """(ordinals (N,), fixes) of one GPS message type; ``instance``: the receiver of a type with no
    ``I`` column (GPS2), None for ``GPS`` (its ``I``, else 0)."""
    ordinal, gps = reader.messages(gps_name, window)
    if not gps.size:
        return None
    inst = _instance(gps, instance)
    ours = inst <= 1  # I = 2 is ArduPilot's blended solution, not a receiver
    ordinal, gps, inst = ordinal[ours], gps[ours], inst[ours]
    if not gps.size:
        return None
    logged_us = gps["TimeUS"].astype(np.int64)

    def col(recs: np.ndarray, name: str, column: str) -> NDArray[np.float64] | None:
        return reader.column(name, recs, column).astype(np.float64) if column in recs.dtype.names else None

    gpa_parts = [part for w in (window, lookahead) if w is not None
                 and (part := reader.messages(gpa_name, w))[0].size]
    gpa_ord = np.concatenate([o for o, _ in gpa_parts]) if gpa_parts else np.zeros(0, np.int64)
    gpa = np.concatenate([r for _, r in gpa_parts]) if gpa_parts else None
    n = gps.size
    h_acc, v_acc, s_acc = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    vz_valid, sample_us = np.ones(n, bool), logged_us
    if gpa is not None:
        k = _following(ordinal, inst, gps["TimeUS"], gpa_ord, _instance(gpa, instance), gpa["TimeUS"], GPA_WITHIN)
        have = k >= 0
        kk = np.maximum(k, 0)

        def matched(column: str) -> NDArray[np.float64]:
            v = col(gpa, gpa_name, column)
            return np.full(n, np.nan) if v is None else np.where(have & (v[kk] != 0), v[kk], np.nan)

        h_acc, v_acc, s_acc = matched("HAcc"), matched("VAcc"), matched("SAcc")
        if "VV" in gpa.dtype.names:
            vz_valid = ~have | (gpa["VV"][kk] != 0)
        if "SMS" in gpa.dtype.names:
            sms = gpa["SMS"][kk].astype(np.int64)
            sample_us = np.where(have & (sms != 0), sms * 1000, logged_us)

    speed, course, vz = col(gps, gps_name, "Spd"), col(gps, gps_name, "GCrs"), col(gps, gps_name, "VZ")
    vel = np.full((n, 3), np.nan)
    if speed is not None and course is not None:
        vel[:, 0] = speed * np.cos(np.radians(course))
        vel[:, 1] = speed * np.sin(np.radians(course))
    if vz is not None:
        vel[:, 2] = np.where(vz_valid, vz, np.nan)
    names = gps.dtype.names
    utc = (gnss_messages.gps_week_to_utc_usec(gps["GWk"], gps["GMS"]) if "GWk" in names and "GMS" in names
           else np.zeros(n, np.int64))
    fixes = GnssFixes(t_usec=sample_us, t_arrival_usec=logged_us, fix_type=gps["Status"].astype(np.int64),
                      lat_deg=col(gps, gps_name, "Lat"), lon_deg=col(gps, gps_name, "Lng"),
                      alt_m=col(gps, gps_name, "Alt"), vel_ned_m_s=vel, h_acc_m=h_acc, v_acc_m=v_acc,
                      speed_acc_m_s=s_acc, receiver=inst, utc_usec=utc)
    return ordinal, fixes


def _instance(recs: np.ndarray, instance: int | None) -> NDArray[np.int64]:
    if instance is None and "I" in recs.dtype.names:
        return recs["I"].astype(np.int64)
    return np.full(recs.size, instance or 0, np.int64)


def _following(ordinal: NDArray[np.int64], inst: NDArray[np.int64], time_us: np.ndarray, c_ord: NDArray[np.int64],
               c_inst: NDArray[np.int64], c_time_us: np.ndarray, within: int) -> NDArray[np.int64]:
    """For each record, the index of the first candidate (ordinals ``c_ord`` increasing) at most
    ``within`` messages after it with the same instance and time; −1 when none. A loop over the
    ``within`` steps, not over the records."""
    match = np.full(ordinal.size, -1, np.int64)
    if not c_ord.size:
        return match
    first = np.searchsorted(c_ord, ordinal, side="right")
    last = c_ord.size - 1
    for step in range(within):
        j = np.minimum(first + step, last)
        ok = ((match < 0) & (first + step <= last) & (c_ord[j] - ordinal <= within) & (c_inst[j] == inst)
              & (c_time_us[j] == time_us))
        match = np.where(ok, j, match)
    return match


def tlog_stats(st: ScanStats, into: TlogStats | None = None) -> TlogStats:
    """The reader's counts in the fields a tlog's stats has (filling ``into`` when given)."""
    into = into if into is not None else TlogStats()
    into.records, into.bytes_total, into.bytes_skipped = st.messages, st.bytes_total, st.bytes_skipped
    into.bad_frames, into.unknown_msgid, into.truncated_tail = st.resyncs, st.bad_formats, st.truncated_tail
    return into


def warn_damage(reader: DataFlashReader) -> None:
    st = reader.stats
    if st.resyncs or st.truncated_tail:
        logger.warning("%s: %d bytes skipped (%d corrupted block(s)%s)", reader.path, st.bytes_skipped,
                       st.resyncs, "; the last message cut off" if st.truncated_tail else "")


def contents(reader: DataFlashReader, window: Window, choices: Choices, streams: dict, references: dict,
             gnss: GnssFixes | None = None):
    """A :class:`~bridge.logs.contents.LogContents` of decoded arrays (:func:`decode`, :func:`gnss_fixes`)."""

    raw = {key: RawStream(key[0], ONBOARD_BY_NAME[key[1]], *arrays) for key, arrays in streams.items()}
    tracks: dict[tuple[int, str], ReferenceTrack] = {}
    for key, (ordinal, t, q) in references.items():
        if key[1] == "ATTITUDE":
            continue
        tracks[key] = ReferenceTrack(key[1], ordinal.tolist(), t.tolist(), list(np.asarray(q, dtype=float)))
    if (choices.sysid, "ATTITUDE") in references:
        tracks[(choices.sysid, "ATTITUDE")] = tracks[(choices.sysid, choices.vehicle_kind)]
    return LogContents(reader.path, tlog_stats(reader.stats), 0, reader.stats.counts, raw, tracks,
                       {(choices.sysid, k): v for k, v in choices.params.items()},
                       {choices.sysid: gnss} if gnss is not None and len(gnss) else {},
                       autopilots={choices.sysid: (AUTOPILOT_ARDUPILOT, 0)})


def scan(path: str | os.PathLike[str], progress: Callable[[int], None] | None = None):
    """Read a DataFlash ``.bin`` into a :class:`~bridge.logs.contents.LogContents` (see module docstring)."""
    reader = DataFlashReader(path, progress=progress)
    try:
        if reader.stats.messages == 0:
            raise InputError(f"{reader.path}: not a DataFlash log (no intact message found)")
        window = reader.take()
        choices = choose(reader, window)
        streams, references = decode(reader, window, choices, *mag_samples(reader, window))
        warn_damage(reader)
        return contents(reader, window, choices, streams, references, gnss_fixes(reader, window))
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
