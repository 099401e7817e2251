"""bridge.csvfast writes exactly what numpy.savetxt writes with replay's CSV format."""

from __future__ import annotations

import io

import numpy as np
import pytest

from bridge import csvfast
from bridge.outputs import CSV_FORMAT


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
