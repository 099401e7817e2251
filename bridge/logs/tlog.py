"""Telemetry log (.tlog) reading and writing.

A .tlog is a sequence of records: an 8-byte big-endian uint64 (Unix µs, host receive time)
followed by one raw MAVLink 1 or 2 frame.

The reader resynchronises the same way as :mod:`bridge.logs.codec`: a record is accepted when a
valid frame (CRC checked) starts at position ``j`` with at least 8 unaccounted bytes before
it; those 8 bytes are its timestamp.  On failure the reader advances ONE byte, never the
length a failed candidate claims, so intact records after corruption or a false frame start
are still found.  Timestamps are not checked at all (resets and reordering are handled
downstream): the CRC decides.  The file is streamed in chunks; memory use is bounded by the
chunk size regardless of the file size.
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, BinaryIO

from bridge.errors import InputError
from bridge.logs.codec import (
    BAD_CRC,
    BAD_HEADER,
    MAGIC_V1,
    MAGIC_V2,
    NEED_MORE,
    OK,
    START_RE,
    UNKNOWN,
    Frame,
    frame_status,
    make_frame,
)
from bridge.logs.outfile import OutputFile

if TYPE_CHECKING:
    import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["TlogReader", "TlogRecord", "TlogStats", "TlogWriter", "is_probably_tlog"]

_TS_LEN = 8
_TS_STRUCT = struct.Struct(">Q")
_SNIFF_LEN = 4096
# Plausible host timestamps for sniffing only: 2000-01-01 .. 2100-01-01 in Unix µs.
_TS_MIN = 946_684_800 * 1_000_000
_TS_MAX = 4_102_444_800 * 1_000_000


@dataclass(frozen=True, slots=True)
class TlogRecord:
    """One tlog record: host timestamp and the frame that followed it."""

    t_usec: int  # the record's 8-byte timestamp
    frame: Frame


@dataclass
class TlogStats:
    """Counters of one pass of a :class:`TlogReader`."""

    records: int = 0
    bytes_total: int = 0
    bytes_skipped: int = 0  # bytes not part of any accepted record
    bad_frames: int = 0  # CRC failures / impossible headers seen while resynchronizing
    unknown_msgid: int = 0  # in-sync frames whose msgid is not in the dialect (dropped)
    truncated_tail: bool = False  # the data ends inside a plausible record


def _iter_records(chunks: Iterable[bytes], stats: TlogStats) -> Iterator[TlogRecord]:
    """Parse tlog records out of consecutive chunks of one stream, updating ``stats``."""
    search = START_RE.search
    scan = frame_status
    from_bytes = int.from_bytes
    held = b""
    i = _TS_LEN  # next candidate frame start, relative to the current buffer
    expect = _TS_LEN  # where the next frame is expected if in sync
    acc = 0  # bytes before acc are accounted for
    for chunk in _with_eof(iter(chunks)):
        eof = not chunk
        stats.bytes_total += len(chunk)
        buf = held + chunk if held else chunk
        n = len(buf)
        while i < n:
            b = buf[i]
            if b != MAGIC_V2 and b != MAGIC_V1:
                m = search(buf, i)
                if m is None:
                    i = n
                    break
                i = m.start()
            status, length = scan(buf, i, False)
            if status == OK:
                r = i - _TS_LEN
                stats.bytes_skipped += r - acc
                stats.records += 1
                yield TlogRecord(from_bytes(buf[r:i], "big"), make_frame(buf, i, length, True))
                acc = i + length
                i = expect = acc + _TS_LEN
                continue
            if status == NEED_MORE:
                if not eof:
                    break
                if i == expect or length:
                    stats.truncated_tail = True
            elif status == UNKNOWN:
                if i == expect:
                    stats.unknown_msgid += 1
            elif status == BAD_CRC or status == BAD_HEADER:
                stats.bad_frames += 1
            i += 1
        k = chunk_end(stats, n, acc, i, expect, eof)
        if k is None:
            return
        held = buf[k:]
        i -= k
        expect -= k
        acc = 0


def chunk_end(stats: TlogStats, n: int, acc: int, i: int, expect: int, eof: bool) -> int | None:
    """Bookkeeping at the end of a buffer of ``n`` bytes, shared by both tlog scanners.

    ``acc``: end of the last accepted record; ``i``: the next search position; ``expect``:
    where the next record's frame would start. At end of file the rest is skipped (and a
    partial record marks a truncated tail) and None is returned; otherwise the offset of the
    bytes to keep, which may still belong to a record: the pending candidate (or the next
    search position) and the 8 bytes before it.
    """
    if eof:
        rest = n - acc
        if 0 < rest <= _TS_LEN and acc + _TS_LEN == expect:
            stats.truncated_tail = True
        stats.bytes_skipped += rest
        return None
    k = max(acc, i - _TS_LEN)
    stats.bytes_skipped += k - acc
    return k


def _with_eof(chunks: Iterator[bytes]) -> Iterator[bytes]:
    """Yield the non-empty chunks, then one empty chunk marking the end of the stream."""
    for chunk in chunks:
        if chunk:
            yield chunk
    yield b""


def open_log(name: str) -> BinaryIO:
    """The log opened for reading, unbuffered; OS errors as :class:`InputError`."""
    try:
        return open(name, "rb", buffering=0)
    except OSError as exc:
        raise InputError(f"cannot open tlog {name}: {exc.strerror or exc}") from exc


def read_into(f: BinaryIO, out: np.ndarray) -> int:
    """Fill ``out`` (uint8) from ``f`` as far as the file goes: the bytes read (0 at the end)."""
    view = memoryview(out).cast("B")
    done = 0
    while done < len(view):
        try:
            n = f.readinto(view[done:])
        except OSError as exc:
            raise InputError(f"cannot read tlog {f.name}: {exc.strerror or exc}") from exc
        if not n:
            break
        done += n
    return done


def read_chunks(path: str | os.PathLike[str], chunk_size: int) -> Iterator[bytes]:
    """The file's bytes in chunks, mapping OS errors to :class:`InputError`."""
    name = os.fspath(path)
    with open_log(name) as f:
        while True:
            try:
                chunk = f.read(chunk_size)
            except OSError as exc:
                raise InputError(f"cannot read tlog {name}: {exc.strerror or exc}") from exc
            if not chunk:
                return
            yield chunk


class TlogReader:
    """Iterate over the records of a .tlog file, resynchronising over corrupt data.

    Each ``iter()`` re-reads the file from the start and resets :attr:`stats`.
    """

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = 1 << 20) -> None:
        """Check that ``path`` can be opened; raise :class:`InputError` if not."""
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.path = os.fspath(path)
        self.chunk_size = chunk_size
        self.stats = TlogStats()
        self._open().close()

    def _open(self) -> BinaryIO:
        """Open the file for reading, mapping OS errors to :class:`InputError`."""
        try:
            return open(self.path, "rb")
        except OSError as exc:
            raise InputError(f"cannot open tlog {self.path}: {exc.strerror or exc}") from exc

    def __iter__(self) -> Iterator[TlogRecord]:
        """Stream the file's records in order."""
        self.stats = stats = TlogStats()
        yield from _iter_records(read_chunks(self.path, self.chunk_size), stats)
        # Only for a log: a file with no record at all is reported once, by the caller.
        if stats.records and (stats.bytes_skipped or stats.truncated_tail):
            logger.info(
                "%s: %d records, %d of %d bytes skipped, %d bad frames, %d unknown msgids%s",
                self.path,
                stats.records,
                stats.bytes_skipped,
                stats.bytes_total,
                stats.bad_frames,
                stats.unknown_msgid,
                ", truncated tail" if stats.truncated_tail else "",
            )


class TlogWriter:
    """Write tlog records; a context manager.  The file is created or truncated."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        """Open ``path`` for writing; raise :class:`MavattError` if that fails."""
        self._out = OutputFile(path)
        self.path = self._out.path

    def write(self, t_usec: int, frame_bytes: bytes | bytearray | memoryview) -> None:
        """Append one record: ``t_usec`` (Unix µs, 0 .. 2**64-1) and the raw frame bytes."""
        if not 0 <= t_usec < 1 << 64:
            raise ValueError(f"t_usec out of range: {t_usec}")
        self._out.write(_TS_STRUCT.pack(t_usec) + bytes(frame_bytes))

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        self._out.close()

    def __enter__(self) -> TlogWriter:
        """Return self."""
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close the file."""
        self.close()


def is_probably_tlog(path: str | os.PathLike[str]) -> bool:
    """Sniff the first few KB: is this a tlog rather than a raw MAVLink stream or other file?

    True when, within the first 4 KB, a valid frame is preceded by a plausible timestamp
    (years 2000..2100) and the bytes after it are either another plausible timestamp and
    frame start, or run past the sniffed data.  Returns False for unreadable files.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(_SNIFF_LEN)
    except OSError:
        return False
    n = len(head)
    for m in START_RE.finditer(head, _TS_LEN):
        j = m.start()
        status, length = frame_status(head, j, False)
        if status != OK or not _plausible_ts(head, j - _TS_LEN):
            continue
        nxt = j + length + _TS_LEN
        if nxt >= n:
            return True
        if head[nxt] in (MAGIC_V1, MAGIC_V2) and _plausible_ts(head, nxt - _TS_LEN):
            status, _ = frame_status(head, nxt, False)
            if status == OK or status == NEED_MORE:
                return True
    return False


def _plausible_ts(buf: bytes, pos: int) -> bool:
    """True if the 8 bytes at ``pos`` are a Unix µs time in 2000..2100."""
    return _TS_MIN <= _TS_STRUCT.unpack_from(buf, pos)[0] <= _TS_MAX
