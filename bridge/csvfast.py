"""Fast CSV formatting of a float table, byte for byte as ``numpy.savetxt`` with ``%d``,
``%.Nf`` and ``%.Ng`` formats writes it (Python's correctly rounded float formatting).

``np.savetxt`` formats row by row in Python (~7 µs a row of 11 numbers: 7 s for a 1 M-sample
replay). Here a compiled loop formats each number from its scaled value ``y = |x|·10^k``
(one rounding, relative error ≤ 2⁻⁵³): the printed digits are ``round(y)``, which is exact
unless the fraction of y lies within a margin of one half, where the exact decimal value might
round the other way. Such numbers, and non-finite or out-of-range ones, are formatted by
Python instead (their whole row), so the output is always exactly Python's.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import BinaryIO, TextIO

import numba
import numpy as np
from numpy.typing import NDArray

_KIND_INT, _KIND_FIXED, _KIND_GENERAL = 0, 1, 2
_ROWS_PER_BLOCK = 1 << 16
_MAX_FIELD = 48  # bytes: sign, up to 19 integer digits, point, decimals; %g uses 30 + 11 as scratch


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


@numba.njit(cache=True, nogil=True)
def _round_scaled(y):  # pragma: no cover - compiled
    """round(y) for 0 ≤ y < 1e12 and whether that is certain (fraction not within 1e-3 of ½)."""
    n = math.floor(y)
    frac = y - n
    if abs(frac - 0.5) < 1e-3:
        return np.int64(0), False
    return np.int64(n) + (1 if frac > 0.5 else 0), True


@numba.njit(cache=True, nogil=True)
def _put_int(out, pos, v):  # pragma: no cover - compiled
    """Decimal digits of v ≥ 0 at out[pos:]; returns the new position."""
    k = 1
    rest = v // 10
    while rest > 0:
        rest //= 10
        k += 1
    for j in range(k - 1, -1, -1):
        out[pos + j] = 48 + v % 10
        v //= 10
    return pos + k


@numba.njit(cache=True, nogil=True)
def _put_padded(out, pos, v, width):  # pragma: no cover - compiled
    for j in range(width - 1, -1, -1):
        out[pos + j] = 48 + v % 10
        v //= 10
    return pos + width


@numba.njit(cache=True, nogil=True)
def _fixed(out, pos, x, prec):  # pragma: no cover - compiled
    """'%.{prec}f' % x; returns (new position, ok)."""
    if not math.isfinite(x):
        return pos, False
    a = abs(x)
    scale = 10.0 ** prec
    y = a * scale
    if y >= 1e12:
        return pos, False
    n, ok = _round_scaled(y)
    if not ok:
        return pos, False
    if math.copysign(1.0, x) < 0.0:
        out[pos] = 45
        pos += 1
    p10 = np.int64(10) ** prec
    pos = _put_int(out, pos, n // p10)
    if prec > 0:
        out[pos] = 46
        pos = _put_padded(out, pos + 1, n % p10, prec)
    return pos, True


@numba.njit(cache=True, nogil=True)
def _general(out, pos, x, prec):  # pragma: no cover - compiled
    """'%.{prec}g' % x; returns (new position, ok)."""
    if not math.isfinite(x) or prec < 1 or prec > 11:
        return pos, False
    neg = math.copysign(1.0, x) < 0.0
    if neg:
        out[pos] = 45
        pos += 1
    if x == 0.0:
        out[pos] = 48
        return pos + 1, True
    a = abs(x)
    e = int(math.floor(math.log10(a)))
    lo = 10.0 ** (prec - 1)
    hi = 10.0 ** prec
    n = np.int64(0)
    found = False
    for _ in range(3):  # log10 may be off by one near powers of ten
        k = prec - 1 - e
        if k > 22 or k < -22:
            return pos, False
        y = a * 10.0 ** k if k >= 0 else a / 10.0 ** (-k)
        if y < lo:
            e -= 1
        elif y >= hi:
            e += 1
        else:
            found = True
            break
    if not found:
        return pos, False
    n, ok = _round_scaled(y)
    if not ok:
        return pos, False
    if n == np.int64(10) ** prec:  # rounding carried into a new digit
        n = np.int64(10) ** (prec - 1)
        e += 1
    digits = out[pos + 30:pos + 30 + prec]  # scratch space past this field's longest output
    _put_padded(digits, 0, n, prec)
    last = prec  # strip trailing zeros
    while last > 1 and digits[last - 1] == 48:
        last -= 1
    if -4 <= e < prec:
        if e >= 0:
            for j in range(e + 1):
                out[pos] = digits[j]
                pos += 1
            if last > e + 1:
                out[pos] = 46
                pos += 1
                for j in range(e + 1, last):
                    out[pos] = digits[j]
                    pos += 1
        else:
            out[pos] = 48
            out[pos + 1] = 46
            pos += 2
            for _ in range(-e - 1):
                out[pos] = 48
                pos += 1
            for j in range(last):
                out[pos] = digits[j]
                pos += 1
        return pos, True
    out[pos] = digits[0]
    pos += 1
    if last > 1:
        out[pos] = 46
        pos += 1
        for j in range(1, last):
            out[pos] = digits[j]
            pos += 1
    out[pos] = 101
    out[pos + 1] = 45 if e < 0 else 43
    pos += 2
    ae = abs(e)
    if ae < 10:
        out[pos] = 48
        pos += 1
    pos = _put_int(out, pos, ae)
    return pos, True


@numba.njit(cache=True, nogil=True)
def _format_rows(table, kinds, precs, out, row_end, fallback):  # pragma: no cover - compiled
    """Format every row into ``out``; row_end (N,) the end offset of each row; fallback (N,) rows
    that Python must format (their bytes in ``out`` are then left empty)."""
    pos = 0
    for r in range(table.shape[0]):
        start = pos
        ok = True
        for c in range(table.shape[1]):
            if c > 0:
                out[pos] = 44
                pos += 1
            x = table[r, c]
            kind = kinds[c]
            if kind == 0:
                if not math.isfinite(x) or abs(x) >= 9e18:
                    ok = False
                    break
                v = np.int64(x)  # %d truncates toward zero
                if v < 0:
                    out[pos] = 45
                    pos += 1
                    v = -v
                pos = _put_int(out, pos, v)
            elif kind == 1:
                pos, ok = _fixed(out, pos, x, precs[c])
            else:
                pos, ok = _general(out, pos, x, precs[c])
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
    py_fmt = fmt + "\n"
    for b in range(0, table.shape[0], _ROWS_PER_BLOCK):
        block = table[b:b + _ROWS_PER_BLOCK]
        out = np.empty(block.shape[0] * (_MAX_FIELD + 1) * block.shape[1] + 1, np.uint8)
        row_end = np.empty(block.shape[0], np.int64)
        fallback = np.zeros(block.shape[0], np.bool_)
        _format_rows(block, kinds, precs, out, row_end, fallback)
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
