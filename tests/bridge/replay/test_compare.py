"""Differences to a reference: the compiled running sums against the numpy ``difference``, and the
streamed pairing against ``pair_by_time`` over whole runs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.replay import compare
from estimator import quaternion as quat


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def near(q: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    return quat.normalize(quat.multiply(q, quat.exp(rng.normal(scale=scale, size=(q.shape[0], 3)))))


def locked(n: int) -> np.ndarray:
    """Attitudes at pitch exactly ±90° (the gimbal-lock branch of to_euler)."""
    yaw = np.linspace(-3, 3, n)
    return quat.from_euler(np.zeros(n), np.where(np.arange(n) % 2, np.pi / 2, -np.pi / 2), yaw)


@pytest.mark.parametrize("has_heading", [True, False])
def test_sums_equal_numpy_difference(has_heading: bool) -> None:
    rng = np.random.default_rng(3)
    est = np.concatenate([random_quaternions(rng, 500), locked(20)])
    ref = np.concatenate([near(est[:500], rng, 0.05), near(locked(20), rng, 1e-3)])
    ref[:50] = -ref[:50]  # the same attitudes with the other sign
    expected = compare.difference("X", est, ref, has_heading)
    sums = compare.DifferenceSums("X")
    for piece in np.array_split(np.arange(est.shape[0]), 7):
        sums.add(est[piece], ref[piece])
    got = sums.result(has_heading)
    assert got.samples == expected.samples
    for name, value in expected.as_dict().items():
        if isinstance(value, float):
            assert getattr(got, name) == pytest.approx(value, rel=1e-9, abs=1e-9), name
        else:
            assert getattr(got, name) == value, name


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_est=st.integers(0, 60), n_ref=st.integers(0, 60),
       tolerance=st.sampled_from([0.0, 400.0, 1500.0, 1e9]))
def test_compiled_pairing_adds_what_pair_by_time_pairs(seed: int, n_est: int, n_ref: int, tolerance: float) -> None:
    rng = np.random.default_rng(seed)
    est_t = np.sort(rng.integers(0, 20_000, n_est)).astype(np.int64)  # increasing, ties allowed
    ref_t = rng.integers(-2_000, 22_000, n_ref).astype(np.int64)  # any order
    q_est, q_ref = random_quaternions(rng, n_est), random_quaternions(rng, n_ref)
    aligned = rng.random(n_est) < 0.8
    i_est, i_ref = compare.pair_by_time(est_t, ref_t, tolerance)
    keep = aligned[i_est]
    expected = compare.DifferenceSums("X")
    expected.add(q_est[i_est[keep]], q_ref[i_ref[keep]])
    got = compare.DifferenceSums("X")
    got.add_paired(est_t, q_est, aligned, ref_t, q_ref, tolerance)
    assert got.samples == expected.samples
    assert got.sum_sq.tobytes() == expected.sum_sq.tobytes() and got.max.tobytes() == expected.max.tobytes()


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cuts=st.lists(st.integers(0, 400), max_size=6))
def test_streamed_pairing_equals_whole_runs(seed: int, cuts: list[int]) -> None:
    """Two runs of estimates and jittered references, fed in pieces: the same pairs as
    pair_by_time over each whole run, with references assigned to runs by record index."""
    rng = np.random.default_rng(seed)
    n = 400
    t = np.concatenate([1_000_000 + 5000 * np.arange(250), 200_000 + 5000 * np.arange(n - 250)])
    rec = 2 * np.arange(n)  # estimates on even records, references on odd ones
    q = random_quaternions(rng, n)
    aligned = rng.random(n) > 0.1
    ref_rec = rec + 1
    ref_t = t + rng.integers(-4000, 4000, n)
    ref_q = near(q, rng, 0.02)
    tol = 3000.0
    expected = compare.DifferenceSums("R")
    for run in (slice(0, 250), slice(250, n)):
        sel = np.arange(n)[run]
        i_est, i_ref = compare.pair_by_time(t[run], ref_t[sel], tol)
        keep = aligned[run][i_est]
        expected.add(q[run][i_est[keep]], ref_q[sel][i_ref[keep]])

    pairing = compare.StreamPairing(tol)
    bounds = sorted({0, n, *cuts[:6]})
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        for run_start, run_end in ((0, 250), (250, n)):
            lo, hi = max(a, run_start), min(b, run_end)
            if lo >= hi:
                continue
            if lo == run_start:
                pairing.start_run(int(rec[lo]))
            pairing.estimates(t[lo:hi], q[lo:hi], aligned[lo:hi])
        pairing.references("R", ref_rec[a:b], ref_t[a:b], ref_q[a:b])
        pairing.chunk_done()
    got = pairing.finish(True)
    want = expected.result(True)
    assert (got is None) == (want is None)
    if want is not None:
        assert got.samples == want.samples
        assert got.total_rms_deg == pytest.approx(want.total_rms_deg, rel=1e-12)
        assert got.roll_max_deg == want.roll_max_deg


def test_a_reference_that_never_comes_keeps_no_run_but_the_current() -> None:
    """A log without this kind of reference (no ATTITUDE, say) through many reboots: the
    estimates of the runs before the current one are let go chunk by chunk."""
    pairing = compare.StreamPairing(3000.0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (1000, 1))
    for run in range(20):
        pairing.start_run(1000 * run)
        pairing.estimates(1_000_000 + 5000 * np.arange(1000), q, np.ones(1000, bool))
        pairing.chunk_done()
        assert len(pairing._runs) == 1
    assert pairing.finish(True) is None
