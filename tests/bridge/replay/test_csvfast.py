"""bridge.replay.csvfast writes exactly what numpy.savetxt writes with replay's CSV format."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bridge.replay import csvfast
from bridge.replay.outputs import CSV_FORMAT, CSV_SIGMA_FORMAT


def savetxt(table: np.ndarray, fmt: str) -> str:
    f = io.StringIO()
    np.savetxt(f, table, fmt=fmt, delimiter=",")
    return f.getvalue()


def fast(table: np.ndarray, fmt: str) -> str:
    f = io.StringIO()
    csvfast.write_table(f, table, fmt)
    return f.getvalue()


def test_random_rows_like_replay() -> None:
    rng = np.random.default_rng(0)
    n = 70_000  # more than one block
    t = 1_767_225_600_000_000 + np.cumsum(rng.integers(900, 1100, n))
    q = rng.normal(0, 1, (n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    euler = rng.uniform(-180, 180, (n, 3))
    rates = rng.normal(0, 1, (n, 3)) * 10.0 ** rng.integers(-9, 4, (n, 3))
    table = np.column_stack([t.astype(float), q, euler, rates])
    assert fast(table, CSV_FORMAT) == savetxt(table, CSV_FORMAT)


def test_sigma_columns_with_nan_stay_compiled() -> None:
    # aided mode's σ columns: "nan" before aiding starts, written without the Python fallback
    rng = np.random.default_rng(1)
    n = 9000
    base = np.column_stack([np.arange(n, dtype=float), rng.normal(0, 1, (n, 10))])
    sigma = rng.uniform(0, 5, (n, 3))
    sigma[: n // 3] = np.nan
    table = np.column_stack([base, sigma])
    fmt = CSV_FORMAT + CSV_SIGMA_FORMAT
    kinds, precs = csvfast.parse_format(fmt)
    out = np.empty(n * 49 * 14 + 1, np.uint8)
    row_end = np.empty(n, np.int64)
    fallback = np.zeros(n, np.bool_)
    csvfast.format_rows(table, csvfast.compiled_kinds(kinds, precs), precs, out, row_end, fallback)
    assert not fallback[: n // 3].any()
    assert fast(table, fmt) == savetxt(table, fmt)


TRICKY = [0.0, -0.0, 1.0, -1.0, 0.5, 0.0009765625, -0.0009765625, 1e-12, -1e-12, 0.1, 0.123456789,
          0.9999999995, 0.99999999949, 1e-4, 9.99999999e-5, 1e-5, 123456789.0, 999999999.5, 1e9, 1.5e-300,
          2.5e-7, 5e-10, 179.9999995, -179.9999995, 1e15, 3e20, np.nan, np.inf, -np.inf, 12.0, 100.0]


@pytest.mark.parametrize("spec", ["%d", "%.9f", "%.6f", "%.9g", "%.3g", "%.0f"])
def test_tricky_values(spec: str) -> None:
    table = np.array(TRICKY)[:, None]
    if spec == "%d":
        table = table[np.isfinite(table[:, 0])]
    assert fast(table, spec) == savetxt(table, spec)


def test_ties_and_boundaries_fall_back_exactly() -> None:
    """Dyadic values on a rounding boundary (x·10⁹ = k + ½ exactly) and near-carries."""
    k = np.arange(1, 3000)
    table = np.concatenate([k / 1024.0, k / 2.0**20, 1.0 - k * 1e-10, k * 1e-9 + 4e-10])[:, None]
    for spec in ("%.9f", "%.6f", "%.9g"):
        assert fast(table, spec) == savetxt(table, spec)


def test_bad_format() -> None:
    with pytest.raises(ValueError, match="unsupported"):
        csvfast.parse_format("%s,%.3f")


def test_bytes_writer_matches_text_writer() -> None:
    rng = np.random.default_rng(2)
    table = np.column_stack([rng.integers(0, 2**40, 300).astype(float), rng.normal(size=(300, 10))])
    table[5, 3], table[9, 9] = np.nan, np.inf  # rows Python formats
    text, raw = io.StringIO(), io.BytesIO()
    csvfast.write_table(text, table, CSV_FORMAT)
    csvfast.write_table_bytes(raw, table, CSV_FORMAT)
    assert raw.getvalue() == text.getvalue().encode()
    saved = io.StringIO()
    np.savetxt(saved, table, fmt=CSV_FORMAT, delimiter=",")
    assert text.getvalue() == saved.getvalue()
    empty = io.BytesIO()
    csvfast.write_table_bytes(empty, table[:0], CSV_FORMAT)
    assert empty.getvalue() == b""


# --------------------------------------------------------------------------- properties
# Each compiled path against Python's formatting ('%' on a float, what np.savetxt does).

FIXED_SPECS = [f"%.{p}f" for p in range(0, 15)]  # %.14f: beyond the compiled precisions
GENERAL_SPECS = [f"%.{p}g" for p in range(0, 15)]  # %.0g, %.14g: likewise
ALL_SPECS = ["%d", *FIXED_SPECS, *GENERAL_SPECS]


def python_rows(table: np.ndarray, fmt: str) -> str:
    return "".join((fmt + "\n") % tuple(row) for row in table.tolist())


def check(values, spec: str) -> None:
    """Each value alone in a row, and all of them in one row (the columns' dispatch)."""
    column = np.array(values, dtype=np.float64)[:, None]
    if spec == "%d":
        column = column[np.isfinite(column[:, 0])]
    assert fast(column, spec) == python_rows(column, spec)
    row = column.T
    if row.size:
        assert fast(row, ",".join([spec] * row.shape[1])) == python_rows(row, ",".join([spec] * row.shape[1]))


def neighbours(x: float, k: int = 2) -> list[float]:
    """x and the k doubles either side of it."""
    out, lo, hi = [x], x, x
    for _ in range(k):
        lo, hi = np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf)
        out += [float(lo), float(hi)]
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=8), st.sampled_from(ALL_SPECS))
@example([-0.0, 0.0, 5e-324, -2.2250738585072014e-308, 1.7976931348623157e308, -1.7976931348623157e308], "%.9g")
@example([-0.0, 0.0, 5e-324, 1.7976931348623157e308, 9.2e18, -9.1e18, 9.3e18], "%.9f")
@example([-0.0, 0.0, -0.4, 0.99, 8.99e18, -8.99e18, 9e18, -9e18], "%d")
def test_any_float_matches_python(values: list[float], spec: str) -> None:
    check(values, spec)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10**13), st.integers(0, 13), st.sampled_from([-1.0, 1.0]), st.integers(-1, 1))
def test_near_rounding_ties_fixed(k: int, prec: int, sign: float, scale: int) -> None:
    """Values at and a few ulps around (k + ½)·10^-prec (also ·10^±1), where the last decimal's
    rounding is decided by the exact binary value."""
    x = sign * (k + 0.5) / 10.0**prec * 10.0**scale
    check(neighbours(x, 3), f"%.{prec}f")


@settings(max_examples=200, deadline=None)
@given(st.integers(10**12, 10**13 - 1), st.integers(1, 13), st.integers(-30, 30), st.sampled_from([-1.0, 1.0]))
def test_near_rounding_ties_general(m: int, prec: int, e: int, sign: float) -> None:
    """Values around d.ddd5·10^e: the significant digit after the prec-th is a 5."""
    digits = str(m)[:prec] + "5"
    x = sign * float(f"{digits[0]}.{digits[1:]}e{e}")
    check(neighbours(x, 3), f"%.{prec}g")


@pytest.mark.parametrize("prec", range(1, 15))
def test_powers_of_ten_general(prec: int) -> None:
    """Around 10^e, and around the carries 9.99…95·10^e, for every e from -30 to 30 (where %g
    switches between 0.000ddd, ddd.ddd and d.ddde±XX at e = -5/-4 and prec - 1/prec)."""
    values = []
    for e in range(-30, 31):
        values += neighbours(float(f"1e{e}"))
        values += neighbours(float(f"9.{'9' * (prec - 1)}5e{e - 1}"))
        values += neighbours(float(f"9.{'9' * (prec - 1)}4e{e - 1}"), 1)
    check(values + [-v for v in values], f"%.{prec}g")


@pytest.mark.parametrize("spec", ["%d", "%.0f", "%.3f", "%.9f", "%.13f", "%.9g", "%.13g"])
def test_integers_near_digit_counts_and_2_pow_53(spec: str) -> None:
    """Integers at every digit count (10^k - 1, 10^k), around 2^53, 2^63 and the compiled limits."""
    values = [0.0, 1.0, 9.0]
    for k in range(1, 19):
        values += [10.0**k - 1, 10.0**k, 10.0**k + 1]
    for p in (52, 53, 54, 62, 63, 64):
        values += neighbours(2.0**p, 3)
    values += neighbours(9e18) + neighbours(9.2e18) + [2.0**53 + 0.5 * i for i in range(-8, 9)]
    check(values + [-v for v in values], spec)


@settings(max_examples=100, deadline=None)
@given(st.integers(-(2**63) + 1024, 2**63 - 1024), st.sampled_from(["%d", "%.2f", "%.6g"]))
def test_any_integer_matches_python(v: int, spec: str) -> None:
    check([float(v), float(v) + 0.5, float(-v)], spec)


def test_replay_rows_are_compiled_except_exact_ties() -> None:
    """The margin is the rounding error's bound (not a fixed 10⁻³): ordinary rows never go to
    Python, rows with an exact tie always do."""
    rng = np.random.default_rng(3)
    n = 20_000
    t = np.sort(rng.uniform(1e6, 2e9, n)).round()
    q = rng.normal(0, 1, (n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    table = np.column_stack([t, q, rng.uniform(-180, 180, (n, 3)), rng.normal(0, 0.5, (n, 3))])
    table[7, 2] = 1 / 1024  # 0.0009765625: x·10⁹ = 976562.5, a tie for %.9f
    table[11, 9] = 0.125  # %.9g: not a tie (0.125000000), stays compiled
    kinds, precs = csvfast.parse_format(CSV_FORMAT)
    out = np.empty(n * 49 * 11 + 1, np.uint8)
    row_end = np.empty(n, np.int64)
    fallback = np.zeros(n, np.bool_)
    csvfast.format_rows(table, csvfast.compiled_kinds(kinds, precs), precs, out, row_end, fallback)
    assert np.flatnonzero(fallback).tolist() == [7]
    assert fast(table, CSV_FORMAT) == savetxt(table, CSV_FORMAT)


def test_unsupported_precisions_fall_back_to_python() -> None:
    table = np.array([[1.25, 0.1, 3.0], [-2.5, 1e-7, 0.0]])
    for fmt in ("%.14f,%.3f,%.0g", "%.20f,%.14g,%.1g"):
        assert fast(table, fmt) == savetxt(table, fmt)
