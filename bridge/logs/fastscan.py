"""Compiled tlog scan: the records of :class:`bridge.logs.tlog.TlogReader`, found and decoded in bulk.

:func:`bridge.logs.logscan.scan` spends most of its time in Python per frame: the resynchronizing
reader builds a :class:`~bridge.logs.codec.Frame` per record and pymavlink decodes it. This module
does the same work on whole chunks:

1. **Framing** (:func:`_frame_buffer`, compiled with numba): the exact algorithm of
   :func:`bridge.logs.tlog._iter_records` — a record is accepted when a frame whose CRC
   (X.25/MCRF4XX over header and payload, then the message's ``crc_extra``) checks starts
   with 8 unaccounted bytes before it; on any failure the scan advances ONE byte, never the
   length a candidate claims. Every frame is CRC-checked, and the counters
   (``bytes_skipped``, ``bad_frames``, ``unknown_msgid``, ``truncated_tail``) come out equal,
   because the byte-level decisions are the same ones, in the same order. The file is read in
   chunks (default 8 MiB); at most one partial record (≤ 288 bytes) is carried over, so
   memory is bounded by the chunk size.
2. **Decoding** (:func:`payloads`): the payloads of one message type are gathered into an
   (M, L) byte array, zero-padded to the full length L (MAVLink 2 drops trailing zero bytes;
   a MAVLink 1 frame carries only the base fields), and viewed through a numpy structured
   dtype built from pymavlink's own wire format (fields sorted by type size), so the numbers
   are the ones pymavlink's ``decode`` unpacks.

Only the framing is compiled; it is pure byte arithmetic on a ``uint8`` array.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as _v20

from bridge.logs.codec import HEADER_LEN_V1, HEADER_LEN_V2, MAGIC_V1, MAGIC_V2, V1_INFO, V2_INFO
from bridge.logs.tlog import TlogStats, chunk_end, open_log, read_into

__all__ = ["Chunk", "field", "payloads", "records", "wire_dtype"]

DEFAULT_CHUNK_BYTES = 8 << 20
_TS_LEN = 8
# Statuses of _frame_at, as bridge.logs.codec.frame_status.
_OK, _NEED_MORE, _BAD_CRC, _BAD_HEADER, _UNKNOWN = 0, 1, 3, 4, 5


def _tables() -> tuple[NDArray[np.int64], ...]:
    """Per-msgid limits of bridge.logs.codec as arrays: v2 full length and crc_extra (−1: unknown
    msgid), v1 base/full length and crc_extra (msgid < 256)."""
    size = max(V2_INFO) + 1
    v2_full = np.full(size, -1, np.int64)
    v2_extra = np.zeros(size, np.int64)
    for msgid, (full, extra) in V2_INFO.items():
        v2_full[msgid] = full
        v2_extra[msgid] = extra[0]
    v1_base = np.full(256, -1, np.int64)
    v1_full = np.full(256, -1, np.int64)
    v1_extra = np.zeros(256, np.int64)
    for msgid, (base, full, extra) in V1_INFO.items():
        v1_base[msgid], v1_full[msgid], v1_extra[msgid] = base, full, extra[0]
    return v2_full, v2_extra, v1_base, v1_full, v1_extra


_TABLES = _tables()


def _crc_tables() -> NDArray[np.int64]:
    """Slicing-by-8 tables of the MCRF4XX (X.25) CRC, reflected polynomial 0x8408: row k maps a
    byte to its effect on the register after it and k more bytes."""
    t = np.zeros((8, 256), np.int64)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        t[0, i] = c
    for k in range(1, 8):
        t[k] = (t[k - 1] >> 8) ^ t[0, t[k - 1] & 0xFF]
    return t


_CRC = _crc_tables()


@numba.njit(cache=True, nogil=True)
def crc_x25(buf, start, end, extra):  # pragma: no cover - compiled
    """MCRF4XX (X.25) CRC of buf[start:end] then the byte ``extra``, from 0xFFFF.

    Eight bytes a step (slicing-by-8): the register meets only the first two, the other six
    index their tables directly, so the eight lookups run in parallel (≈4× byte by byte).
    """
    t = _CRC
    crc = np.int64(0xFFFF)
    j = start
    while j + 8 <= end:
        crc = (t[7, (crc ^ buf[j]) & 0xFF] ^ t[6, ((crc >> 8) ^ buf[j + 1]) & 0xFF] ^ t[5, buf[j + 2]]
               ^ t[4, buf[j + 3]] ^ t[3, buf[j + 4]] ^ t[2, buf[j + 5]] ^ t[1, buf[j + 6]] ^ t[0, buf[j + 7]])
        j += 8
    while j < end:
        crc = (crc >> 8) ^ t[0, (crc ^ buf[j]) & 0xFF]
        j += 1
    return (crc >> 8) ^ t[0, (crc ^ extra) & 0xFF]


@numba.njit(cache=True, nogil=True)
def _frame_at(buf, n, pos, v2_full, v2_extra, v1_base, v1_full, v1_extra):  # pragma: no cover - compiled
    """bridge.logs.codec.frame_status(buf, pos, keep_unknown=False) on a uint8 array: (status, total length)."""
    avail = n - pos
    magic = buf[pos]
    if magic == 0xFD:
        if avail < 10:
            if avail >= 3 and (buf[pos + 2] & 0xFE) != 0:
                return _BAD_HEADER, 0
            return _NEED_MORE, 0
        plen = np.int64(buf[pos + 1])
        incompat = buf[pos + 2]
        if (incompat & 0xFE) != 0:
            return _BAD_HEADER, 0
        total = 12 + plen + (13 if incompat != 0 else 0)
        msgid = np.int64(buf[pos + 7]) | (np.int64(buf[pos + 8]) << 8) | (np.int64(buf[pos + 9]) << 16)
        if msgid >= v2_full.size or v2_full[msgid] < 0:
            return _UNKNOWN, total
        if plen > v2_full[msgid]:
            return _BAD_HEADER, 0
        if avail < total:
            return _NEED_MORE, total
        end = pos + 10 + plen
        crc = crc_x25(buf, pos + 1, end, v2_extra[msgid])
        if crc != (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8)):
            return _BAD_CRC, 0
        return _OK, total
    if magic == 0xFE:
        if avail < 6:
            return _NEED_MORE, 0
        plen = np.int64(buf[pos + 1])
        total = 8 + plen
        msgid = np.int64(buf[pos + 5])
        if v1_full[msgid] < 0:
            return _UNKNOWN, total
        if plen < v1_base[msgid] or plen > v1_full[msgid]:
            return _BAD_HEADER, 0
        if avail < total:
            return _NEED_MORE, total
        end = pos + 6 + plen
        crc = crc_x25(buf, pos + 1, end, v1_extra[msgid])
        if crc != (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8)):
            return _BAD_CRC, 0
        return _OK, total
    return _BAD_HEADER, 0


@numba.njit(cache=True, nogil=True)
def _frame_exact(buf, i, expect, acc, eof, stop, v2_full, v2_extra, v1_base, v1_full, v1_extra, pos_out, len_out,
                 r, counts):  # pragma: no cover - compiled
    """bridge.logs.tlog._iter_records' inner loop over ``buf`` from ``i`` while ``i < stop``.

    Accepted records go to ``pos_out``/``len_out`` from slot ``r``; ``counts`` += skipped,
    bad, unknown, truncated. Returns (r, i, expect, acc, stopped for more bytes).
    """
    n = buf.size
    while i < stop:
        b = buf[i]
        if b != 0xFD and b != 0xFE:
            i += 1
            continue
        status, length = _frame_at(buf, n, i, v2_full, v2_extra, v1_base, v1_full, v1_extra)
        if status == _OK:
            counts[0] += i - 8 - acc
            pos_out[r] = i
            len_out[r] = length
            r += 1
            acc = i + length
            i = acc + 8
            expect = i
            continue
        if status == _NEED_MORE:
            if not eof:
                return r, i, expect, acc, True
            if i == expect or length != 0:
                counts[3] = 1
        elif status == _UNKNOWN:
            if i == expect:
                counts[2] += 1
        else:
            counts[1] += 1
        i += 1
    return r, i, expect, acc, False


@numba.njit(cache=True, nogil=True)
def _contiguous(buf, i, v2_full, v1_base, v1_full, pos_out, len_out, r, most):  # pragma: no cover - compiled
    """Up to ``most`` frame candidates that follow each other from ``i`` (each after its 8-byte
    timestamp), judged by their headers alone, into ``pos_out``/``len_out`` from slot ``r``:
    stops at the first position that does not hold a known, plausible, complete frame.
    Returns the end slot."""
    n = buf.size
    end = r + most
    while i + 10 <= n and r < end:
        magic = buf[i]
        plen = np.int64(buf[i + 1])
        if magic == 0xFD:
            incompat = buf[i + 2]
            if (incompat & 0xFE) != 0:
                break
            msgid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
            if msgid >= v2_full.size or v2_full[msgid] < 0 or plen > v2_full[msgid]:
                break
            total = 12 + plen + (13 if incompat != 0 else 0)
        elif magic == 0xFE:
            msgid = np.int64(buf[i + 5])
            if v1_full[msgid] < 0 or plen < v1_base[msgid] or plen > v1_full[msgid]:
                break
            total = 8 + plen
        else:
            break
        if i + total > n:
            break
        pos_out[r] = i
        len_out[r] = total
        r += 1
        i += total + 8
    return r


@numba.njit(cache=True, nogil=True)
def _first_bad_crc(buf, pos, r0, r1, v2_extra, v1_extra):  # pragma: no cover - compiled
    """Index of the first candidate in [r0, r1) whose CRC fails (r1 when none)."""
    for k in range(r0, r1):
        p = pos[k]
        plen = np.int64(buf[p + 1])
        if buf[p] == 0xFD:
            msgid = np.int64(buf[p + 7]) | (np.int64(buf[p + 8]) << 8) | (np.int64(buf[p + 9]) << 16)
            end, extra = p + 10 + plen, v2_extra[msgid]
        else:
            end, extra = p + 6 + plen, v1_extra[np.int64(buf[p + 5])]
        if crc_x25(buf, p + 1, end, extra) != (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8)):
            return k
    return r1


# After a frame that breaks the contiguous run, the exact scan takes this many bytes before the
# contiguous run is tried again, with this many candidates at first, doubling while they check.
_EXACT_WINDOW = 4096
_FIRST_RUN, _LONGEST_RUN = 64, 16384


def _frame_buffer(buf, i, expect, acc, eof, v2_full, v2_extra, v1_base, v1_full, v1_extra):
    """One pass of bridge.logs.tlog._iter_records' inner loop over ``buf`` (held bytes + a chunk).

    Returns (frame starts (R,), frame lengths (R,), i, expect, acc, skipped, bad, unknown,
    truncated) with positions relative to ``buf``.

    Fast path: where records follow each other with no byte between them (an intact log), the
    exact loop would accept each frame at once; so the run of header-plausible frames is
    found first (:func:`_contiguous`), then their CRCs checked (:func:`_first_bad_crc`).
    The frames before the first failing one are exactly what the exact loop accepts; from
    there :func:`_frame_exact` takes over for a window, and so on.
    """
    n = buf.size
    cap = n // 16 + 2  # a record is at least 8 + 8 bytes
    pos_out = np.empty(cap, np.int64)
    len_out = np.empty(cap, np.int64)
    counts = np.zeros(4, np.int64)
    r = 0
    run = _FIRST_RUN
    while i < n:
        if buf[i] == 0xFD or buf[i] == 0xFE:
            r1 = _contiguous(buf, i, v2_full, v1_base, v1_full, pos_out, len_out, r, min(run, cap - r))
            if r1 > r:
                f = _first_bad_crc(buf, pos_out, r, r1, v2_extra, v1_extra)
                run = min(2 * run, _LONGEST_RUN) if f == r1 else _FIRST_RUN
                if f > r:
                    counts[0] += int(pos_out[r]) - 8 - acc
                    acc = int(pos_out[f - 1] + len_out[f - 1])
                    i = expect = acc + 8
                    r = f
                    continue
        r, i, expect, acc, more = _frame_exact(buf, i, expect, acc, eof, min(n, i + _EXACT_WINDOW), v2_full, v2_extra,
                                               v1_base, v1_full, v1_extra, pos_out, len_out, r, counts)
        if more:
            break
    return pos_out[:r], len_out[:r], i, expect, acc, int(counts[0]), int(counts[1]), int(counts[2]), bool(counts[3])


@dataclass
class Chunk:
    """The records found in one buffer: ``data`` (uint8, held bytes + the chunk read), and per
    record its frame's start in ``data``, total length, header length, msgid and system id,
    and ``first_record``, the index in the file of its first record."""

    data: NDArray[np.uint8]
    pos: NDArray[np.int64]
    length: NDArray[np.int64]
    header_len: NDArray[np.int64]
    msgid: NDArray[np.int64]
    sysid: NDArray[np.int64]
    first_record: int

    def frame_bytes(self, k: int) -> bytes:
        """The exact bytes of record ``k``'s frame."""
        p = int(self.pos[k])
        return self.data[p:p + int(self.length[k])].tobytes()


def records(path: str | os.PathLike[str], stats: TlogStats, chunk_bytes: int = DEFAULT_CHUNK_BYTES
            ) -> Iterator[Chunk]:
    """Stream the tlog's records chunk by chunk, filling ``stats`` as TlogReader does.

    The chunks share one buffer: a :class:`Chunk`'s ``data`` is valid until the next chunk is
    asked for (its decoded payloads are copies and stay valid).
    """
    if chunk_bytes < 1:
        raise ValueError(f"chunk_bytes must be >= 1, got {chunk_bytes}")
    held = np.zeros(0, np.uint8)
    i = expect = _TS_LEN
    acc = 0
    first = 0
    store = np.empty(0, np.uint8)
    with open_log(os.fspath(path)) as f:
        while True:
            # The bytes held over from the last chunk, then the next chunk_bytes of the file.
            if store.size < held.size + chunk_bytes:
                store = np.empty(held.size + chunk_bytes, np.uint8)
            store[:held.size] = held
            got = read_into(f, store[held.size:held.size + chunk_bytes])
            eof = got == 0
            stats.bytes_total += got
            buf = store[:held.size + got]
            pos, length, i, expect, acc, skipped, bad, unknown, truncated = _frame_buffer(
                buf, i, expect, acc, eof, *_TABLES)
            stats.bytes_skipped += skipped
            stats.bad_frames += bad
            stats.unknown_msgid += unknown
            stats.truncated_tail |= truncated
            stats.records += pos.size
            if pos.size:
                msgid, sysid, header = _headers(buf, pos)
                yield Chunk(buf, pos, length, header, msgid, sysid, first)
                first += pos.size
            k = chunk_end(stats, buf.size, acc, i, expect, eof)
            if k is None:
                return
            held = buf[k:].copy()
            i -= k
            expect -= k
            acc = 0


@numba.njit(cache=True, nogil=True)
def _headers(buf, pos):  # pragma: no cover - compiled
    """msgid, sysid and header length (R,) of the frames starting at ``pos``."""
    msgid = np.empty(pos.size, np.int64)
    sysid = np.empty(pos.size, np.int64)
    header = np.empty(pos.size, np.int64)
    for k in range(pos.size):
        p = pos[k]
        if buf[p] == 0xFD:
            msgid[k] = np.int64(buf[p + 7]) | (np.int64(buf[p + 8]) << 8) | (np.int64(buf[p + 9]) << 16)
            sysid[k] = buf[p + 5]
            header[k] = HEADER_LEN_V2
        else:
            msgid[k] = buf[p + 5]
            sysid[k] = buf[p + 3]
            header[k] = HEADER_LEN_V1
    return msgid, sysid, header


_FORMAT_DTYPES = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "q": "<i8", "Q": "<u8",
                  "f": "<f4", "d": "<f8", "c": "S1", "s": "S"}
_DTYPE_CACHE: dict[int, np.dtype] = {}


def wire_dtype(msgid: int) -> np.dtype:
    """The packed numpy dtype of a message's full payload, fields in wire order (pymavlink's
    ``unpacker.format``, e.g. ``<QhhhhhhhhhBh`` for RAW_IMU), named as pymavlink names them."""
    dt = _DTYPE_CACHE.get(msgid)
    if dt is not None:
        return dt
    cls = _v20.mavlink_map[msgid]
    fmt = cls.unpacker.format.lstrip("<")
    names = list(cls.ordered_fieldnames)
    fields = []
    k = 0
    j = 0
    while j < len(fmt):
        count = ""
        while fmt[j].isdigit():
            count += fmt[j]
            j += 1
        code = fmt[j]
        j += 1
        n = int(count) if count else 1
        if code == "s":
            fields.append((names[k], f"S{n}"))
        elif n > 1:
            fields.append((names[k], _FORMAT_DTYPES[code], (n,)))
        else:
            fields.append((names[k], _FORMAT_DTYPES[code]))
        k += 1
    dt = np.dtype(fields)
    if dt.itemsize != cls.unpacker.size:
        raise AssertionError(f"wire dtype of {cls.msgname} is {dt.itemsize} bytes, pymavlink's {cls.unpacker.size}")
    _DTYPE_CACHE[msgid] = dt
    return dt


def payloads(chunk: Chunk, sel: NDArray[np.int64], msgid: int) -> np.ndarray:
    """Decode records ``sel`` (indices into ``chunk``, all of ``msgid``) as a structured array (M,).

    Each payload is zero-padded to the full length, as pymavlink's ``decode`` pads it.
    """
    dt = wire_dtype(msgid)
    raw = _gather(chunk.data, chunk.pos[sel], chunk.header_len[sel], dt.itemsize)
    return raw.view(dt).reshape(-1)


def field(chunk: Chunk, sel: NDArray[np.int64], msgid: int, name: str) -> np.ndarray:
    """One field of records ``sel`` (all of ``msgid``), decoded as :func:`payloads` decodes it,
    gathering only the payload bytes up to the field's end."""
    kind, offset = wire_dtype(msgid).fields[name][:2]
    raw = _gather(chunk.data, chunk.pos[sel], chunk.header_len[sel], offset + kind.itemsize)
    return np.ascontiguousarray(raw[:, offset:]).view(kind).reshape(-1)


@numba.njit(cache=True, nogil=True)
def _gather(data, pos, header_len, full):  # pragma: no cover - compiled
    """(M, full) uint8: each frame's payload (length byte at pos + 1) zero-padded to ``full``."""
    out = np.zeros((pos.size, full), np.uint8)
    for k in range(pos.size):
        start = pos[k] + header_len[k]
        plen = min(np.int64(data[pos[k] + 1]), full)
        for j in range(plen):
            out[k, j] = data[start + j]
    return out


assert MAGIC_V1 == 0xFE and MAGIC_V2 == 0xFD  # the compiled scan spells them out
