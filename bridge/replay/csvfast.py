"""Fast CSV formatting of a float table, byte for byte as ``numpy.savetxt`` with ``%d``,
``%.Nf`` and ``%.Ng`` formats writes it (Python's correctly rounded float formatting).

``np.savetxt`` formats row by row in Python (~7 µs a row of 11 numbers: 7 s for a 1 M-sample
replay). Here a compiled loop (~0.2 µs a row) formats each number from a scaled value computed
with one rounding from exact doubles: ``f·10^N`` for ``%.Nf`` (f the fraction of |x|, its
integer part printed as is), ``|x|·10^k`` in [10^(N-1), 10^N) for ``%.Ng`` (10^k an exact
power, |k| ≤ 22). The printed digits are ``round(y)``, which is exact unless the fraction of y
lies within a margin (4 times y's rounding error bound, 10^N·2⁻⁵³) of one half, where the exact
decimal value might round the other way (an exact tie is rounded to even by Python). Such
numbers, non-finite or out-of-range ones, and precisions N > 13, are formatted by Python
instead (their whole row), so the output is always exactly Python's.

Speed: digits are written two at a time from a "00".."99" table with unsigned arithmetic, digit
counts are found by comparisons, signs without branches; the helpers are inlined into the row
loop and those writing to ``out`` have a single exit, so that numba drops its (atomic)
reference counting of ``out`` around each of them.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import BinaryIO, TextIO

import numba
import numpy as np
from numpy.typing import NDArray

_KIND_INT, _KIND_FIXED, _KIND_GENERAL, _KIND_PYTHON = 0, 1, 2, 3
_MAX_PREC = 13  # beyond, the margin 10^prec·2⁻⁵¹ (≥ 0.04) would send many numbers to Python
_ROWS_PER_BLOCK = 1 << 13
_MAX_FIELD = 48  # bytes: sign, up to 19 integer digits, point, 13 decimals (%g: at most 24 bytes)

_P10I = np.array([10**k for k in range(19)], np.int64)
_P10F = np.array([10.0**k for k in range(23)])  # all exact
_P10ALL_ZERO = 309
_P10ALL = np.array([float(f"1e{k}") for k in range(-_P10ALL_ZERO, _P10ALL_ZERO + 1)])  # 1e309 = inf
# "00" "01" .. "99": the ASCII of 100·2 digits, written two at a time
_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode("ascii"), np.uint8).copy()


def parse_format(fmt: str) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Kinds and precisions of a comma-joined ``%d`` / ``%.Nf`` / ``%.Ng`` row format."""
    kinds, precisions = [], []
    for spec in fmt.split(","):
        if spec == "%d":
            kinds.append(_KIND_INT)
            precisions.append(0)
        elif spec.startswith("%.") and spec[-1] in "fg" and spec[2:-1].isdigit():
            kinds.append(_KIND_FIXED if spec[-1] == "f" else _KIND_GENERAL)
            precisions.append(int(spec[2:-1]))
        else:
            raise ValueError(f"unsupported format {spec!r} (only %d, %.Nf, %.Ng)")
    return np.array(kinds, np.int64), np.array(precisions, np.int64)


def compiled_kinds(kinds: NDArray[np.int64], precs: NDArray[np.int64]) -> NDArray[np.int64]:
    """The kinds the compiled loop handles: precisions it cannot (``%.Nf``/``%.Ng`` with N > 13,
    ``%.0g``) become :data:`_KIND_PYTHON`, whose rows Python formats."""
    out = kinds.copy()
    out[(kinds != _KIND_INT) & (precs > _MAX_PREC)] = _KIND_PYTHON
    out[(kinds == _KIND_GENERAL) & (precs < 1)] = _KIND_PYTHON
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _put_digits(out, end, v, width):  # pragma: no cover - compiled
    """The last ``width`` decimal digits of v ≥ 0 (zero-padded) at out[end - width:end], two at a
    time; unsigned arithmetic (no floor-division fix-ups, no negative-index checks)."""
    p = np.uint64(end)
    u = np.uint64(v)
    w = np.uint64(width)
    one = np.uint64(1)
    two = np.uint64(2)
    while w >= two:
        q = u // np.uint64(100)
        r = (u - q * np.uint64(100)) * two
        out[p - one] = _PAIRS[r + one]
        out[p - two] = _PAIRS[r]
        p -= two
        w -= two
        u = q
    if w:
        out[p - one] = np.uint8(48) + np.uint8(u % np.uint64(10))


@numba.njit(cache=True, nogil=True, inline="always")
def _put_uint(out, pos, v):  # pragma: no cover - compiled
    """Decimal digits of 0 ≤ v < 10¹⁹ at out[pos:]; returns the new position."""
    if v < 10000:  # without branches on the digit count: each leading zero is overwritten
        u = np.uint64(v)
        hi = u // np.uint64(100) * np.uint64(2)
        lo = (u % np.uint64(100)) * np.uint64(2)
        out[pos] = _PAIRS[hi]
        pos += v >= 1000
        out[pos] = _PAIRS[hi + np.uint64(1)]
        pos += v >= 100
        out[pos] = _PAIRS[lo]
        pos += v >= 10
        out[pos] = _PAIRS[lo + np.uint64(1)]
        return pos + 1
    if v < 100000000:
        if v < 1000000:
            nd = 5 if v < 100000 else 6
        else:
            nd = 7 if v < 10000000 else 8
    elif v < 1000000000000:
        if v < 10000000000:
            nd = 9 if v < 1000000000 else 10
        else:
            nd = 11 if v < 100000000000 else 12
    else:
        nd = 13
        while nd < 19 and v >= _P10I[nd]:
            nd += 1
    _put_digits(out, pos + nd, v, nd)
    return pos + nd


@numba.njit(cache=True, nogil=True, inline="always")
def _round_half(y, margin):  # pragma: no cover - compiled
    """round(y) for 0 ≤ y < 2⁵³, and whether that is certain: the fraction of y is not within
    ``margin`` (more than y's rounding error) of ½, where the exact value might round otherwise."""
    n = np.int64(y)  # truncation = floor (y ≥ 0)
    frac = y - n  # exact
    if abs(frac - 0.5) < margin:
        return n, False
    return n + (frac > 0.5), True


@numba.njit(cache=True, nogil=True, inline="always")
def _put_sign(out, pos, x):  # pragma: no cover - compiled
    """'-' if x has its sign bit set (-0.0 too); branch-free (signs are random)."""
    out[pos] = 45
    return pos + (math.copysign(1.0, x) < 0.0)


# The digits are found by scalar functions and written by others taking ``out`` with a single
# exit: numba then elides the reference counting of ``out`` (atomic, 2 a number otherwise).


@numba.njit(cache=True, nogil=True, inline="always")
def _fixed_digits(x, prec, margin):  # pragma: no cover - compiled
    """'%.{prec}f' % x (prec ≤ 13) as (integer part, decimals, ok) of |x|.

    Integer part and fraction f of |x| are exact doubles; the decimals are round(f·10^prec),
    f·10^prec < 10^prec computed with one rounding (error ≤ 10^prec·2⁻⁵³ < margin)."""
    a = abs(x)
    if not a < 9.2e18:  # also NaN
        return np.int64(0), np.int64(0), False
    ip = np.int64(a)
    n, ok = _round_half((a - ip) * _P10F[prec], margin)
    if n == _P10I[prec]:  # the decimals carried into the integer part
        ip += 1
        n = 0
    return ip, n, ok


@numba.njit(cache=True, nogil=True, inline="always")
def _put_fixed(out, pos, x, ip, n, prec):  # pragma: no cover - compiled
    """Sign, integer part ip, point and the prec decimals n; returns the new position."""
    pos = _put_uint(out, _put_sign(out, pos, x), ip)
    end = pos + (prec > 0) + prec
    _put_digits(out, end, n, prec)
    out[pos] = 46  # for prec = 0 the next byte written replaces it
    return end


@numba.njit(cache=True, nogil=True, inline="always")
def _general_digits(x, bits, prec, margin):  # pragma: no cover - compiled
    """'%.{prec}g' % x (1 ≤ prec ≤ 13; ``bits`` x's IEEE bits) as (digits n, decimal exponent e,
    ok): n = e = 0 for ±0, else n in [10^(prec-1), 10^prec), |x| rounded to n·10^(e+1-prec).

    n = round(|x|·10^k), k = prec-1-e, 10^k an exact double (|k| ≤ 22, else not ok)."""
    a = abs(x)
    if not a <= 1.7976931348623157e308:  # NaN, ±inf
        return np.int64(0), 0, False
    if a == 0.0:  # written as the digits 000… with exponent 0
        return np.int64(0), 0, True
    # decimal exponent: 10^e ≤ 2^e2 ≤ a < 2^(e2+1) < 10^(e+2) for e = floor(e2·log10 2), so a's
    # is e or e + 1 (subnormals: an e too low, whose k > 22). _P10ALL's inexact powers could
    # still give a wrong one, which the check of y corrects
    e = (((bits >> 52) & 0x7FF) - 1023) * 78913 >> 18
    e += a >= _P10ALL[e + 1 + _P10ALL_ZERO]
    lo = _P10F[prec - 1]
    hi = _P10F[prec]
    y = 0.0
    found = False
    for _ in range(3):
        k = prec - 1 - e
        if k > 22 or k < -22:
            break
        y = a * _P10F[k] if k >= 0 else a / _P10F[-k]  # one rounding
        if y < lo:
            e -= 1
        elif y >= hi:
            e += 1
        else:
            found = True
            break
    if not found:
        return np.int64(0), 0, False
    n, ok = _round_half(y, margin)
    if n == _P10I[prec]:  # rounding carried into a new digit
        n = _P10I[prec - 1]
        e += 1
    return n, e, ok


@numba.njit(cache=True, nogil=True, inline="always")
def _put_general(out, pos, x, n, e, prec):  # pragma: no cover - compiled
    """The prec digits n (0 for ±0, with e = 0) with a point, then their trailing zeros (and a
    bare point) stripped, then the exponent if any. Bytes past the returned end are scratch."""
    pos = _put_sign(out, pos, x)
    sci = e < -4 or e >= prec
    if sci:  # d.ddde±XX
        end = pos + 1 + prec
        _put_digits(out, end, n, prec)
        out[pos] = out[pos + 1]
        out[pos + 1] = 46
    elif e < 0:  # 0.000ddd: four zeros written, -e-1 of them kept
        out[pos] = 48
        out[pos + 1] = 46
        out[pos + 2] = 48
        out[pos + 3] = 48
        out[pos + 4] = 48
        end = pos + 1 - e + prec
        _put_digits(out, end, n, prec)
    else:  # ddd.ddd: the digits one byte on, the first e+1 moved back before the point
        end = pos + 1 + prec
        _put_digits(out, end, n, prec)
        for j in range(pos, pos + e + 1):
            out[j] = out[j + 1]
        out[pos + e + 1] = 46
    while out[end - 1] == 48:  # stops at the point at the latest
        end -= 1
    end -= out[end - 1] == 46
    # the exponent, written always (fewer branches), kept if sci
    out[end] = 101
    out[end + 1] = 45 if e < 0 else 43
    _put_digits(out, end + 4, abs(e), 2)  # |e| < 40 (|k| ≤ 22)
    return end + sci * 4


@numba.njit(cache=True, nogil=True)
def format_rows(table, kinds, precs, out, row_end, fallback):  # pragma: no cover - compiled
    """Format every row into ``out``; row_end (N,) the end offset of each row; fallback (N,) rows
    that Python must format (their bytes in ``out`` are then left empty). ``kinds`` as
    :func:`compiled_kinds` gives them."""
    bits = table.view(np.int64)
    ncol = table.shape[1]
    margins = np.empty(ncol)
    for c in range(ncol):
        # y < 10^prec (f·10^prec or |x|·10^k) has a rounding error ≤ 10^prec·2⁻⁵³: 4 times that
        margins[c] = _P10F[min(precs[c], 22)] * 2.0**-51
    pos = 0
    for r in range(table.shape[0]):
        start = pos
        ok = True
        for c in range(ncol):
            if c > 0:
                out[pos] = 44
                pos += 1
            x = table[r, c]
            kind = kinds[c]
            if x != x and (kind == 1 or kind == 2):  # NaN: '%f' and '%g' both print "nan"
                out[pos], out[pos + 1], out[pos + 2] = 110, 97, 110
                pos += 3
            elif kind == 0:
                if not abs(x) < 9e18:  # also NaN
                    ok = False
                    break
                v = np.int64(x)  # %d truncates toward zero
                out[pos] = 45
                pos += v < 0
                pos = _put_uint(out, pos, abs(v))
            elif kind == 1:
                ip, n, ok = _fixed_digits(x, precs[c], margins[c])
                if ok:
                    pos = _put_fixed(out, pos, x, ip, n, precs[c])
            elif kind == 2:
                n, e, ok = _general_digits(x, bits[r, c], precs[c], margins[c])
                if ok:
                    pos = _put_general(out, pos, x, n, e, precs[c])
            else:
                ok = False
            if not ok:
                break
        if ok:
            out[pos] = 10
            pos += 1
        else:
            pos = start
            fallback[r] = True
        row_end[r] = pos


def table_blocks(table: NDArray[np.float64], fmt: str) -> Iterator[bytes | memoryview]:
    """The ASCII bytes of ``np.savetxt(f, table, fmt=fmt, delimiter=",")`` for ``table`` (N, C),
    as consecutive pieces (views of a block buffer: write each before asking for the next)."""
    table = np.ascontiguousarray(table, dtype=np.float64)
    if table.ndim != 2:
        raise ValueError("table must be (N, C)")
    kinds, precs = parse_format(fmt)
    if kinds.size != table.shape[1]:
        raise ValueError(f"format has {kinds.size} fields, table {table.shape[1]} columns")
    kinds = compiled_kinds(kinds, precs)
    py_fmt = fmt + "\n"
    for b in range(0, table.shape[0], _ROWS_PER_BLOCK):
        block = table[b:b + _ROWS_PER_BLOCK]
        out = np.empty(block.shape[0] * (_MAX_FIELD + 1) * block.shape[1] + 1, np.uint8)
        row_end = np.empty(block.shape[0], np.int64)
        fallback = np.zeros(block.shape[0], np.bool_)
        format_rows(block, kinds, precs, out, row_end, fallback)
        view = memoryview(out)
        start = 0
        for r in np.flatnonzero(fallback).tolist():
            yield view[start:row_end[r]]
            yield (py_fmt % tuple(block[r])).encode("ascii")
            start = int(row_end[r])
        yield view[start:row_end[-1]]


def write_table_bytes(f: BinaryIO, table: NDArray[np.float64], fmt: str) -> None:
    """Write ``table`` (N, C) to the binary file ``f`` as ``np.savetxt(f, table, fmt=fmt,
    delimiter=",")`` would, without decoding to text."""
    for piece in table_blocks(table, fmt):
        f.write(piece)


def write_table(f: TextIO, table: NDArray[np.float64], fmt: str) -> None:
    """Write ``table`` (N, C) to the text file ``f`` as ``np.savetxt(f, table, fmt=fmt, delimiter=",")`` would."""
    for piece in table_blocks(table, fmt):
        f.write(bytes(piece).decode("ascii"))
