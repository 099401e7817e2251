"""Sans-I/O MAVLink 1/2 codec: a resynchronising stream parser, decoding and packing.

The parser turns an arbitrary byte stream into complete, CRC-checked frames.  Its one rule
is the point of the module: when a candidate frame at position ``i`` fails (bad CRC,
impossible header, or a stray start byte whose length field claims bytes that run over the
following real frames) the parser advances by ONE byte and looks for the next start byte.
It never skips the length a failed candidate claims, so every intact frame after garbage or
after a false frame start is still found.

A candidate that is incomplete at the tail of the buffer waits for more data (bounded by
``max_buffer`` and by the 280/263-byte maximum frame length).  When the extra data shows the
candidate to be false, the parser advances one byte and re-scans the bytes it already held,
which may contain a real frame that started inside the false candidate's claimed span.

No I/O happens here; callers feed bytes in and get :class:`Frame` objects out.
"""

from __future__ import annotations

import logging
import re
import struct
from dataclasses import dataclass
from typing import Final

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v10 import ardupilotmega as _v10
from pymavlink.dialects.v20 import ardupilotmega as _v20

logger = logging.getLogger(__name__)

__all__ = [
    "BAD",
    "MAX_FRAME_LEN_V1",
    "MAX_FRAME_LEN_V2",
    "NEED_MORE",
    "OK",
    "CodecStats",
    "Frame",
    "MavlinkCodec",
    "scan_frame",
    "frame_status",
    "make_frame",
    "BAD_CRC",
    "BAD_HEADER",
    "UNKNOWN",
    "START_RE",
    "V1_INFO",
    "V2_INFO",
]

# Public scan statuses.
OK: Final = 0
NEED_MORE: Final = 1
BAD: Final = 2
# Refinements of BAD that frame_status gives the readers (scan_frame maps them to BAD).
BAD_CRC: Final = 3  # plausible header, complete frame, CRC mismatch
BAD_HEADER: Final = 4  # impossible header: reserved incompat bit, length impossible for msgid
UNKNOWN: Final = 5  # msgid not in the dialect: plausible, but cannot be CRC-checked

MAGIC_V1: Final = 0xFE
MAGIC_V2: Final = 0xFD
HEADER_LEN_V1: Final = 6
HEADER_LEN_V2: Final = 10
SIGNATURE_LEN: Final = 13
IFLAG_SIGNED: Final = 0x01
MAX_FRAME_LEN_V1: Final = HEADER_LEN_V1 + 255 + 2  # 263
MAX_FRAME_LEN_V2: Final = HEADER_LEN_V2 + 255 + 2 + SIGNATURE_LEN  # 280

START_RE: Final = re.compile(b"[\xfd\xfe]")


def _build_tables() -> tuple[dict[int, tuple[int, bytes]], dict[int, tuple[int, int, bytes]]]:
    """Per-msgid length limits and crc_extra (as a 1-byte bytes object) for v2 and v1."""
    extras = [bytes((k,)) for k in range(256)]
    v2: dict[int, tuple[int, bytes]] = {}
    v1: dict[int, tuple[int, int, bytes]] = {}
    for msgid, cls in _v20.mavlink_map.items():
        full = cls.unpacker.size
        extra = extras[cls.crc_extra]
        v2[msgid] = (full, extra)
        if msgid < 256:
            # A v1 frame carries the base (non-extension) fields; pymavlink's force_mavlink1
            # also sends the extensions.  The v1.0 dialect has exactly the base fields.
            base_cls = _v10.mavlink_map.get(msgid)
            base = base_cls.unpacker.size if base_cls is not None else full
            v1[msgid] = (min(base, full), full, extra)
    return v2, v1


V2_INFO, V1_INFO = _build_tables()


def frame_status(buf: bytes | bytearray | memoryview, pos: int, keep_unknown: bool) -> tuple[int, int]:
    """Classify the candidate frame at ``buf[pos]``; return (status, total length), BAD refined.

    The length is meaningful for OK, NEED_MORE (when the header is complete; else 0) and
    UNKNOWN.  ``buf[pos]`` is assumed to exist.
    """
    avail = len(buf) - pos
    magic = buf[pos]
    if magic == MAGIC_V2:
        if avail < HEADER_LEN_V2:
            if avail >= 3 and buf[pos + 2] & ~IFLAG_SIGNED:
                return BAD_HEADER, 0
            return NEED_MORE, 0
        plen = buf[pos + 1]
        incompat = buf[pos + 2]
        if incompat & ~IFLAG_SIGNED:
            return BAD_HEADER, 0
        total = HEADER_LEN_V2 + 2 + plen + (SIGNATURE_LEN if incompat else 0)
        info = V2_INFO.get(buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16))
        if info is None:
            if keep_unknown and avail < total:
                return NEED_MORE, total
            return UNKNOWN, total
        if plen > info[0]:
            return BAD_HEADER, 0
        if avail < total:
            return NEED_MORE, total
        end = pos + HEADER_LEN_V2 + plen
        crc = mcrf4xx(info[1], mcrf4xx(buf[pos + 1 : end], 0xFFFF))
        if crc != buf[end] | (buf[end + 1] << 8):
            return BAD_CRC, 0
        return OK, total
    if magic == MAGIC_V1:
        if avail < HEADER_LEN_V1:
            return NEED_MORE, 0
        plen = buf[pos + 1]
        total = HEADER_LEN_V1 + 2 + plen
        info1 = V1_INFO.get(buf[pos + 5])
        if info1 is None:
            if keep_unknown and avail < total:
                return NEED_MORE, total
            return UNKNOWN, total
        if plen < info1[0] or plen > info1[1]:
            return BAD_HEADER, 0
        if avail < total:
            return NEED_MORE, total
        end = pos + HEADER_LEN_V1 + plen
        crc = mcrf4xx(info1[2], mcrf4xx(buf[pos + 1 : end], 0xFFFF))
        if crc != buf[end] | (buf[end + 1] << 8):
            return BAD_CRC, 0
        return OK, total
    return BAD_HEADER, 0


def scan_frame(
    buf: bytes | bytearray | memoryview, pos: int, *, keep_unknown: bool = False
) -> tuple[int, int]:
    """Look at the candidate frame starting at ``buf[pos]`` (0xFE or 0xFD).

    Returns ``(status, length)``:

    * ``OK``: ``length`` is the total frame length and the CRC is valid (or, only with
      ``keep_unknown=True``, the msgid is not in the dialect and the frame is complete);
    * ``NEED_MORE``: not enough bytes yet; ``length`` is the total length the header claims,
      or 0 if the header itself is incomplete;
    * ``BAD``: not a valid frame here (bad CRC, impossible header, a msgid not in the
      dialect when not keeping unknowns, or ``buf[pos]`` is not a start byte); length 0.
    """
    if pos >= len(buf):
        return NEED_MORE, 0
    status, length = frame_status(buf, pos, keep_unknown)
    if status == OK or status == NEED_MORE:
        return status, length
    if status == UNKNOWN and keep_unknown:
        return OK, length
    return BAD, 0


@dataclass(frozen=True, slots=True)
class Frame:
    """One complete, valid MAVLink frame as it appeared on the wire."""

    buf: bytes  # the exact frame bytes (header .. CRC .. signature if any)
    version: int  # 1 or 2
    seq: int
    sysid: int
    compid: int
    msgid: int
    signed: bool
    known: bool  # msgid is in the dialect (CRC was checked against its crc_extra)


@dataclass
class CodecStats:
    """Counters of a :class:`MavlinkCodec`."""

    frames: int = 0  # valid frames returned
    bytes_skipped: int = 0  # bytes that were not part of any valid frame
    bad_crc: int = 0  # candidate frames (a start byte + plausible header) whose CRC failed
    unknown_msgid: int = 0  # in-sync frames with a msgid not in the dialect
    decode_errors: int = 0  # known frames that pymavlink could not decode (decode() -> None)


def make_frame(buf: bytes, pos: int, length: int, known: bool) -> Frame:
    """Build a :class:`Frame` for the validated frame at ``buf[pos:pos+length]``."""
    if buf[pos] == MAGIC_V2:
        return Frame(
            buf[pos : pos + length],
            2,
            buf[pos + 4],
            buf[pos + 5],
            buf[pos + 6],
            buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16),
            bool(buf[pos + 2] & IFLAG_SIGNED),
            known,
        )
    return Frame(
        buf[pos : pos + length],
        1,
        buf[pos + 2],
        buf[pos + 3],
        buf[pos + 4],
        buf[pos + 5],
        False,
        known,
    )


class MavlinkCodec:
    """Stream parser (bytes in, frames out), decoder and packer for the ardupilotmega dialect.

    ``keep_unknown``: also return frames whose msgid is not in the dialect (``known=False``).
    Such frames cannot be CRC-checked, so they are only trusted when they start exactly where
    the previous valid frame ended (or at the start of the stream) and are followed by a start
    byte (or the end of the stream, see :meth:`finish`).  Otherwise they count as skipped
    bytes.  With ``keep_unknown=False`` (default) their bytes count as skipped and, when in
    sync, ``stats.unknown_msgid`` is incremented.

    ``max_buffer``: a candidate frame that is incomplete while more than this many bytes are
    buffered from its start is treated as BAD instead of waiting.
    """

    def __init__(self, *, keep_unknown: bool = False, max_buffer: int = 1 << 16) -> None:
        """Create a codec with empty buffer and zeroed stats."""
        if max_buffer < 1:
            raise ValueError(f"max_buffer must be >= 1, got {max_buffer}")
        self.keep_unknown = keep_unknown
        self.max_buffer = max_buffer
        self.stats = CodecStats()
        self._held = b""  # unresolved bytes, starting at a pending candidate
        self._in_sync = True  # _held[0] is where the previous valid frame ended
        self._seq: dict[tuple[int, int], int] = {}
        self._mav = _v20.MAVLink(None, srcSystem=0, srcComponent=0)
        self._mav.robust_parsing = True
        # We forward signed frames unchanged and do not check signatures: with no secret key
        # pymavlink's decode() does not verify them.
        self._mav.signing.secret_key = None
        self._mav.signing.sign_outgoing = False
        self._mav.signing.allow_unsigned_callback = None

    # ------------------------------------------------------------------ parsing
    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add stream bytes; return the complete valid frames now available, in order."""
        if not data and not self._held:
            return []
        buf = self._held + bytes(data) if self._held else bytes(data)
        return self._run(buf, eof=False)

    def finish(self) -> list[Frame]:
        """Declare end of stream and return any frames still recoverable from the buffer.

        Pending incomplete candidates are resolved as BAD (advance one byte, re-scan), so a
        valid frame held behind a false start is still returned.  Bytes left over count as
        skipped.  The codec is then ready for a new stream.
        """
        buf = self._held
        if not buf:
            self._in_sync = True
            return []
        frames = self._run(buf, eof=True)
        self._in_sync = True
        return frames

    def flush(self) -> int:
        """Declare end of stream: the buffered bytes count as skipped; return that count.

        Unlike :meth:`finish` this does not re-scan the held bytes for frames.
        """
        n = len(self._held)
        self.stats.bytes_skipped += n
        self._held = b""
        self._in_sync = True
        return n

    @property
    def buffered(self) -> int:
        """Number of bytes currently held while waiting for more data."""
        return len(self._held)

    def _run(self, buf: bytes, eof: bool) -> list[Frame]:
        """Scan ``buf`` (held bytes + new data) and return the frames; update state."""
        stats = self.stats
        keep_unknown = self.keep_unknown
        max_buffer = self.max_buffer
        search = START_RE.search
        scan = frame_status
        frames: list[Frame] = []
        n = len(buf)
        i = 0  # next position to examine
        acc = 0  # bytes before acc are accounted for (skipped or in a frame)
        sync = 0 if self._in_sync else -1  # where the next frame is expected
        while i < n:
            if buf[i] != MAGIC_V2 and buf[i] != MAGIC_V1:
                m = search(buf, i)
                if m is None:
                    i = n
                    break
                i = m.start()
            in_sync = i == sync
            status, length = scan(buf, i, keep_unknown and in_sync)
            if status == OK:
                stats.bytes_skipped += i - acc
                frames.append(make_frame(buf, i, length, True))
                i += length
                acc = sync = i
                continue
            if status == NEED_MORE:
                if not eof and n - i <= max_buffer:
                    break
                i += 1
                continue
            if status == UNKNOWN:
                if in_sync:
                    if keep_unknown:
                        end = i + length
                        if end < n or eof:
                            if end == n or buf[end] == MAGIC_V2 or buf[end] == MAGIC_V1:
                                stats.unknown_msgid += 1
                                stats.bytes_skipped += i - acc
                                frames.append(make_frame(buf, i, length, False))
                                i = acc = sync = end
                                continue
                        elif n - i <= max_buffer:
                            break  # wait for the byte after the frame
                    else:
                        stats.unknown_msgid += 1
            elif status == BAD_CRC:
                stats.bad_crc += 1
            i += 1
        stats.bytes_skipped += i - acc
        stats.frames += len(frames)
        self._in_sync = i == sync
        self._held = b"" if eof else buf[i:]
        if eof:
            stats.bytes_skipped += n - i
        return frames

    # ------------------------------------------------------------------ decode / encode
    def decode(self, frame: Frame) -> _v20.MAVLink_message | None:
        """Return the pymavlink message for a known frame; None for unknown or undecodable.

        Decode errors (pymavlink's MAVError or struct.error) are counted in
        ``stats.decode_errors``.  Signatures are not verified.
        """
        if not frame.known:
            return None
        try:
            return self._mav.decode(bytearray(frame.buf))
        except (_v20.MAVError, struct.error) as exc:
            self.stats.decode_errors += 1
            logger.debug("cannot decode msgid %d: %s", frame.msgid, exc)
            return None

    def pack(
        self, msg: _v20.MAVLink_message, *, sysid: int, compid: int, seq: int | None = None
    ) -> bytes:
        """Encode a v2.0 ardupilotmega message as an unsigned MAVLink 2 frame.

        ``seq`` defaults to a counter kept per (sysid, compid) that starts at 0; an explicit
        ``seq`` also sets that counter to ``seq + 1``.  Raises TypeError for a message that is
        not from ``pymavlink.dialects.v20.ardupilotmega`` and ValueError for out-of-range ids
        or field values that cannot be packed.
        """
        if not isinstance(msg, _v20.MAVLink_message):
            raise TypeError(f"not a v2.0 ardupilotmega message: {type(msg).__name__}")
        for name, value in (("sysid", sysid), ("compid", compid)):
            if not 0 <= value <= 255:
                raise ValueError(f"{name} must be in 0..255, got {value}")
        key = (sysid, compid)
        if seq is None:
            seq = self._seq.get(key, 0)
        elif not 0 <= seq <= 255:
            raise ValueError(f"seq must be in 0..255, got {seq}")
        mav = self._mav
        mav.seq = seq
        mav.srcSystem = sysid
        mav.srcComponent = compid
        try:
            out = msg.pack(mav)
        except struct.error as exc:
            raise ValueError(f"cannot pack {msg.get_type()}: {exc}") from exc
        self._seq[key] = (seq + 1) & 0xFF
        return out
