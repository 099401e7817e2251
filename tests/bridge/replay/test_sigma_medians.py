"""The summary's median σ, kept as histograms: within a bin (1.2 %) of numpy's median, however
the replay's chunks cut the samples, NaN rows (no covariance yet) left out."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.replay.stream import SigmaMedians


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 3000), st.integers(0, 2**32 - 1), st.lists(st.integers(0, 3000), max_size=4))
def test_median_within_a_bin_however_chunked(n: int, seed: int, cuts: list[int]) -> None:
    rng = np.random.default_rng(seed)
    sigma = np.radians(np.exp(rng.normal(-1.0, 2.0, (n, 3))))
    sigma[rng.random(n) < 0.2] = np.nan
    m = SigmaMedians()
    for part in np.split(sigma, sorted(c % (n + 1) for c in cuts)):
        m.add(part)
    known = np.isfinite(sigma).all(axis=1)
    got = m.as_dict()
    assert got["samples"] == int(known.sum())
    for j, axis in enumerate(("roll", "pitch", "yaw")):
        if not known.any():
            assert got[axis] is None
            continue
        values = np.sort(np.degrees(sigma[known, j]))
        lower = values[(values.size - 1) // 2]  # the lower median: what the histogram finds
        assert abs(got[axis] / lower - 1.0) < 0.013
