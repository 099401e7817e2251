"""The compiled time rules (bridge.logs.timeline_batch) give timeline.classify's verdicts and counts."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.logs import timeline, timeline_batch


def messy_times(seed: int, n: int = 6000) -> np.ndarray:
    """A 200 Hz stream with jitter, duplicates, reordering, gaps and flight-controller resets."""
    rng = np.random.default_rng(seed)
    steps = rng.integers(4900, 5100, n).astype(np.int64)
    t = np.cumsum(steps)
    kind = rng.random(n)
    t = np.where(kind < 0.02, np.roll(t, 1), t)  # duplicates
    t = np.where((kind > 0.02) & (kind < 0.04), t - rng.integers(1, 50_000, n), t)  # reordering
    t = t + np.cumsum(np.where((kind > 0.04) & (kind < 0.05), rng.integers(20_000, 400_000, n), 0))  # gaps
    for k in rng.choice(n, 3, replace=False):  # reboots: time starts again
        t[k:] -= t[k] - rng.integers(0, 1000)
    return t


@pytest.mark.parametrize("seed", range(6))
def test_equals_sample_clock(seed: int) -> None:
    t = messy_times(seed)
    expected, expected_stats = timeline.classify(t)
    verdicts, stats = timeline_batch.classify(t)
    np.testing.assert_array_equal(verdicts, expected)
    assert stats == expected_stats
    assert stats.duplicates and stats.reordered and stats.gaps and stats.resets


def test_empty_and_single() -> None:
    for t in (np.zeros(0, np.int64), np.array([5], np.int64)):
        verdicts, stats = timeline_batch.classify(t)
        expected, expected_stats = timeline.classify(t)
        np.testing.assert_array_equal(verdicts, expected)
        assert stats == expected_stats


@pytest.mark.parametrize("seed", range(4))
def test_pieces_equal_whole(seed: int) -> None:
    """A stream classified piece by piece (any split, empty pieces too) gives the whole's verdicts."""
    t = messy_times(seed)
    expected, expected_stats = timeline_batch.classify(t)
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.integers(0, t.size, 12))
    clf = timeline_batch.StreamClassifier()
    pieces = [clf.classify(p) for p in np.split(t, cuts)]
    np.testing.assert_array_equal(np.concatenate(pieces), expected)
    assert clf.stats == expected_stats
