"""Random damage for the readers' fuzz tests: overwrites, inserted and deleted bytes, a cut."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

# (what, where — taken modulo the length, how many bytes)
OPS = st.lists(st.tuples(st.sampled_from(["overwrite", "insert", "delete"]), st.integers(0, 10**6),
                         st.integers(1, 500)), max_size=6)


def mangle(data: bytes, ops: list[tuple[str, int, int]], seed: int, cut: int | None) -> bytes:
    """``data`` after ``ops`` with random bytes (``seed``), then cut at ``cut`` (None: not cut)."""
    rng = np.random.default_rng(seed)
    out = bytearray(data)
    for op, at, n in ops:
        at %= len(out) + 1
        noise = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if op == "overwrite":
            out[at:at + n] = noise[:len(out) - at]
        elif op == "insert":
            out[at:at] = noise
        else:
            del out[at:at + n]
    return bytes(out[:cut] if cut is not None else out)
