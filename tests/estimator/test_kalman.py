"""The per-axis Kalman filters: filterpy online vs the batch recursion, gains, noise removal."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from estimator import kalman
from estimator.ar_model import GyroAxisModel

MODEL = GyroAxisModel()
DT = 0.005


def ar_noise(model, n, seed):
    rng = np.random.default_rng(seed)
    e = lfilter([1.0], np.r_[1.0, -np.asarray(model.ar)], rng.normal(0, np.sqrt(model.noise_var), n))
    return e + rng.normal(0, np.sqrt(model.meas_var), n)


def literal_by_hand(coeffs, tuning, z_deg_s):
    """Eqs. 27–32 written out independently of filterpy and of run_batch."""
    phi1, phi2 = coeffs
    f = np.array([[phi1, phi2], [1.0, 0.0]])
    h = np.array([1.0, 0.0])
    q = np.diag([tuning.q_first, tuning.q_rest])
    x, p, out = np.zeros(2), np.eye(2), []
    for z in z_deg_s:
        x = f @ x
        p = f @ p @ f.T + q
        k = p @ h / (h @ p @ h + tuning.r)
        x = x + k * (z - h @ x)
        p = (np.eye(2) - np.outer(k, h)) @ p
        out.append(x[0])
    return np.array(out)


@pytest.mark.parametrize("tuning", [kalman.STATIC_TUNING, kalman.DYNAMIC_TUNING])
def test_paper_literal_is_the_papers_equations(tuning):
    z = np.deg2rad(5.0) + ar_noise(MODEL, 500, 1)
    design = kalman.paper_literal(MODEL.ar, tuning)
    f = kalman.AxisFilter(design)
    online = np.array([f.step(v, DT) for v in z])
    expected = np.deg2rad(literal_by_hand(MODEL.ar, tuning, np.rad2deg(z)))
    np.testing.assert_allclose(online, expected, rtol=1e-9, atol=1e-15)


@settings(max_examples=10, deadline=None)
@given(st.sampled_from(["augmented", "static", "dynamic"]), st.integers(0, 1000))
def test_batch_equals_filterpy_online(kind, seed):
    rng = np.random.default_rng(seed)
    n = 300
    if kind == "augmented":
        designs = [kalman.rate_augmented(GyroAxisModel(ar=(0.3 * a, 0.1)), 0.01) for a in (1, 2, -1)]
    else:
        designs = [kalman.paper_literal(MODEL.ar, kalman.PAPER_TUNINGS[kind])] * 3
    z = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0) + rng.normal(0, 1e-3, (n, 3))
    dt = rng.uniform(0.002, 0.01, n)
    batch, innov = kalman.run_batch(designs, z, dt)
    for a, d in enumerate(designs):
        f = kalman.AxisFilter(d)
        for k in range(n):
            assert abs(f.step(z[k, a], dt[k]) - batch[k, a]) < 1e-12
            assert abs(f.innovation - innov[k, a]) < 1e-12


@pytest.mark.parametrize("rate_walk", [0.001, 0.003, 0.03])
def test_constant_rate_passes_with_unit_gain(rate_walk):
    design = kalman.rate_augmented(MODEL, rate_walk)
    assert abs(kalman.dc_gain(design, DT) - 1.0) < 1e-9
    omega = np.deg2rad(-10.0)
    out, _ = kalman.run_batch([design], np.full((4000, 1), omega), np.full(4000, DT))
    assert abs(out[-1, 0] / omega - 1.0) < 1e-9


def test_turn_from_the_first_sample_keeps_its_angle():
    """Started in steady state, the filter is LTI with unit DC gain, so ∫ω̂ = ∫z between rests."""
    z = np.zeros((3000, 1))
    z[:1000] = np.deg2rad(-10.0)  # the turn begins with the very first filtered sample
    dt = np.full(3000, DT)
    design = kalman.rate_augmented(MODEL)
    out, _ = kalman.run_batch([design], z, dt)
    assert abs(out.sum() / z.sum() - 1.0) < 1e-9
    # Started from P0 instead, the transient gains lose part of the angle.
    transient, _ = kalman.run_batch([dataclasses.replace(design, steady_start=False)], z, dt)
    assert abs(transient.sum() / z.sum() - 1.0) > 1e-4


def test_steady_state_covariance_is_a_fixed_point():
    design = kalman.rate_augmented(MODEL)
    p = kalman.steady_state_covariance(design, DT)
    f = kalman.AxisFilter(dataclasses.replace(design, steady_start=False, p0=p))
    f.step(0.0, DT)
    np.testing.assert_allclose(f._kf.P, p, rtol=1e-8, atol=1e-20)


def test_paper_literal_shrinks_a_constant_rate():
    """The erratum SPEC §2.4 describes: the literal filter's gain for a constant rate is far below 1."""
    omega = np.deg2rad(-10.0)
    for tuning, bound in ((kalman.STATIC_TUNING, 0.7), (kalman.DYNAMIC_TUNING, 0.1)):
        design = kalman.paper_literal(MODEL.ar, tuning)
        gain = kalman.dc_gain(design, DT)
        assert gain < bound
        out, _ = kalman.run_batch([design], np.full((2000, 1), omega), np.full(2000, DT))
        assert abs(out[-1, 0] / omega - gain) < 1e-9


def test_rate_augmented_removes_most_of_the_noise_variance():
    noise = ar_noise(MODEL, 40_000, 5)
    omega = np.deg2rad(3.0)
    design = kalman.rate_augmented(MODEL)
    out, _ = kalman.run_batch([design], (omega + noise)[:, None], np.full(noise.size, DT))
    residual = out[2000:, 0] - omega
    ratio = residual.var() / noise[2000:].var()
    # The default tuning removes about three quarters of the error variance at 200 Hz.
    assert ratio < 0.35
    assert abs(residual.mean()) < 3 * residual.std() / np.sqrt(residual.size / 50)


def test_rate_augmented_tracks_a_rate_step_with_short_lag():
    n = 1000
    z = np.zeros(n)
    z[200:] = np.deg2rad(10.0)
    out, _ = kalman.run_batch([kalman.rate_augmented(MODEL)], z[:, None], np.full(n, DT))
    # Within 0.1 s (20 samples) of the step the filtered rate is within 1 % of the new rate.
    assert abs(out[220, 0] / z[220] - 1) < 0.01


def test_run_batch_checks_shapes():
    with pytest.raises(ValueError):
        kalman.run_batch([kalman.rate_augmented(MODEL)] * 3, np.zeros((10, 2)), np.zeros(10))


@settings(max_examples=15, deadline=None)
@given(st.sampled_from(["augmented", "static", "dynamic"]), st.integers(0, 1000),
       st.lists(st.integers(0, 300), max_size=6))
def test_batch_filter_in_chunks_equals_one_run(kind, seed, cuts):
    """BatchFilter keeps x and P between calls: any split (empty chunks too, even first) gives the
    numbers of one run bit for bit; P starts at the steady state for the first sample's Δt."""
    rng = np.random.default_rng(seed)
    if kind == "augmented":
        designs = [kalman.rate_augmented(GyroAxisModel(ar=(0.3 * a, 0.1)), 0.01) for a in (1, 2, -1)]
    else:
        designs = [kalman.paper_literal(MODEL.ar, kalman.PAPER_TUNINGS[kind])] * 3
    z = np.cumsum(rng.normal(0, 0.01, (300, 3)), axis=0)
    dt = rng.uniform(0.002, 0.01, 300)
    whole, whole_innov = kalman.run_batch(designs, z, dt)
    f = kalman.BatchFilter(designs)
    bounds = [0, *sorted(cuts), 300]
    parts = [f.run(z[a:b], dt[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    np.testing.assert_array_equal(np.concatenate([r for r, _ in parts]), whole)
    np.testing.assert_array_equal(np.concatenate([i for _, i in parts]), whole_innov)


def test_batch_filter_starts_from_the_steady_state_of_the_first_dt():
    design = kalman.rate_augmented(MODEL)
    f = kalman.BatchFilter([design])
    f.run(np.zeros((0, 1)), np.zeros(0))
    assert f.p is None  # no sample yet
    online = kalman.AxisFilter(design)
    for k, dt in enumerate((0.004, 0.005, 0.006)):
        rate, _ = f.run(np.array([[0.01 * k]]), np.array([dt]))
        assert abs(online.step(0.01 * k, dt) - rate[0, 0]) < 1e-15
    np.testing.assert_allclose(f.p[0], online._kf.P, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(f.x[0], online.state, rtol=1e-9, atol=1e-20)


def test_batch_filter_checks_dimensions():
    with pytest.raises(ValueError, match="one dimension"):
        kalman.BatchFilter([kalman.rate_augmented(MODEL), kalman.paper_literal(MODEL.ar)])
