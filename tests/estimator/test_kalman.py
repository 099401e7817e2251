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


# --- The kernel's shortcut (a repeating posterior reuses the gains of its cycle) and its specialised
# loops give the bits of the full recursion: checked against the kernel with the shortcut off and
# against the original kernel transcribed in plain Python (float for float, in the same order).


def kernel_by_hand(designs, z, dt):
    """The original _kalman_kernel (the full recursion at every sample, loops over n) in Python floats."""
    n_steps, n_axes = z.shape
    rates, innov = np.empty((n_steps, n_axes)), np.empty((n_steps, n_axes))
    for a, d in enumerate(designs):
        n = d.dim
        f, h, o = d.f.tolist(), d.h[0].tolist(), d.out.tolist()
        qc, qr, r, sc = d.q_const.tolist(), d.q_rate.tolist(), float(d.r), float(d.scale)
        p = (kalman.steady_state_covariance(d, dt[0]) if d.steady_start else d.p0).tolist()
        x = d.x0.tolist()
        for k in range(n_steps):
            xp = []
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += f[i][j] * x[j]
                xp.append(acc)
            fp = [[0.0] * n for _ in range(n)]
            for i in range(n):
                for j in range(n):
                    acc = 0.0
                    for m in range(n):
                        acc += f[i][m] * p[m][j]
                    fp[i][j] = acc
            pp = [[0.0] * n for _ in range(n)]
            for i in range(n):
                for j in range(n):
                    acc = 0.0
                    for m in range(n):
                        acc += fp[i][m] * f[j][m]
                    pp[i][j] = acc + qc[i][j] + qr[i][j] * float(dt[k])
            hx, ph = 0.0, []
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += pp[i][j] * h[j]
                ph.append(acc)
                hx += h[i] * xp[i]
            hph = 0.0
            for i in range(n):
                hph += h[i] * ph[i]
            s = hph + r
            y = float(z[k, a]) * sc - hx
            gain = [ph[i] / s for i in range(n)]
            x = [xp[i] + gain[i] * y for i in range(n)]
            p = [[pp[i][j] - gain[i] * ph[j] - ph[i] * gain[j] + s * gain[i] * gain[j] for j in range(n)]
                 for i in range(n)]
            out = 0.0
            for i in range(n):
                out += o[i] * x[i]
            rates[k, a] = out / sc
            innov[k, a] = y / sc
    return rates, innov


def bits(a):
    return np.ascontiguousarray(a).view(np.int64)  # ±0 and NaN payloads count


def assert_same_bits(got, expected):
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_array_equal(bits(g), bits(e))


DESIGNS = {
    "rate_augmented AR(2), n=3": [kalman.rate_augmented(MODEL)] * 3,
    "rate_augmented per axis, n=3": [kalman.rate_augmented(GyroAxisModel(ar=(0.3 * a, 0.1)), 0.01) for a in (1, 2, -1)],
    "paper_literal AR(2), n=2": [kalman.paper_literal(MODEL.ar, kalman.DYNAMIC_TUNING)] * 3,
    "rate_augmented AR(1), n=2": [kalman.rate_augmented(GyroAxisModel(ar=(0.4,)))] * 2,
    "rate_augmented AR(3), n=4": [kalman.rate_augmented(GyroAxisModel(ar=(0.18, 0.08, 0.02)))] * 3,
    "rate_augmented AR(4), n=5": [kalman.rate_augmented(GyroAxisModel(ar=(0.2, 0.1, 0.05, 0.02)), 0.01)] * 2,
    "paper_literal AR(1), n=1": [kalman.paper_literal((0.5,), kalman.STATIC_TUNING)],
}
# Process noise on ω at Δt = 0 too, so that a run of Δt = ±0 has a fixed point (the shortcut compares
# Δt = −0 with +0 there: equal, and 0·Δt adds ±0 to a sum that is never −0, the same bits).
_NOISY = kalman.rate_augmented(MODEL)
DESIGNS["rate_augmented + Q_const on ω, n=3"] = [
    dataclasses.replace(_NOISY, q_const=_NOISY.q_const + np.diag([1e-8, 0.0, 0.0]))] * 3
N_SHORT = 2000


def dt_series(kind, n=N_SHORT, seed=3):
    rng = np.random.default_rng(seed)
    if kind == "constant":
        return np.full(n, 1e-3)
    if kind == "constant, jitter in the middle":
        dt = np.full(n, 1e-3)
        dt[n // 2: n // 2 + 5] = rng.uniform(0.9e-3, 1.1e-3, 5)
        return dt
    if kind == "alternating":  # 400 Hz stamped in ms
        return np.resize([2e-3, 3e-3], n)
    if kind == "period 3":  # 300 Hz stamped in ms
        return np.resize([3e-3, 3e-3, 4e-3], n)
    if kind == "random":
        return rng.uniform(0.9e-3, 1.1e-3, n)
    if kind == "odd values":  # runs of +0 and −0 (equal, not the same bits), a huge and an infinite Δt
        dt = np.full(n, 1e-3)
        dt[3 * n // 20: 7 * n // 20] = 0.0
        dt[5 * n // 20: 7 * n // 20: 2] = -0.0
        dt[9 * n // 20] = 1e300
        dt[n - 50] = np.inf
        return dt
    raise ValueError(kind)


DT_KINDS = ["constant", "constant, jitter in the middle", "alternating", "period 3", "random", "odd values"]


def measurements(n_axes, n=N_SHORT, seed=4):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.01, (n, n_axes)), axis=0) + rng.normal(0, 1e-3, (n, n_axes))


@pytest.mark.parametrize("kind", DT_KINDS)
@pytest.mark.parametrize("name", list(DESIGNS))
def test_shortcut_gives_the_bits_of_the_full_recursion(name, kind):
    designs = DESIGNS[name]
    z = measurements(len(designs))
    if kind != "odd values":
        # A NaN measurement late in the series (x stays NaN after it). Not with the infinite Δt:
        # where a NaN from z meets one from ∞ − ∞ IEEE 754 leaves open which one (sign, payload)
        # comes out, and the compiled loops and the scalars do not pick alike.
        z[N_SHORT - 20, 0] = np.nan
    dt = dt_series(kind)
    fast = kalman.BatchFilter(designs).run(z, dt)
    full_filter = kalman.BatchFilter(designs, shortcut=False)
    full = full_filter.run(z, dt)
    assert_same_bits(fast, full)
    assert_same_bits(full, kernel_by_hand(designs, z, dt))
    assert not full_filter.cycle_state[:, kalman.ST_PERIOD].any()


def shortcut_on(f):
    return f.cycle_state[:, kalman.ST_PERIOD] != 0


@pytest.mark.parametrize("name", ["rate_augmented AR(2), n=3", "rate_augmented per axis, n=3",
                                  "rate_augmented AR(3), n=4", "rate_augmented AR(4), n=5"])
def test_shortcut_turns_off_at_jitter_and_on_again(name):
    designs = DESIGNS[name]
    z, dt = measurements(len(designs)), dt_series("constant, jitter in the middle")
    f = kalman.BatchFilter(designs)
    m = N_SHORT // 2
    first = f.run(z[:m], dt[:m])
    assert shortcut_on(f).all()  # reached within m samples of a constant Δt
    p_before = f.p.copy()
    jitter = f.run(z[m:m + 5], dt[m:m + 5])
    assert not shortcut_on(f).any()
    assert not np.array_equal(f.p, p_before)
    rest = f.run(z[m + 5:], dt[m + 5:])
    assert shortcut_on(f).all()
    whole = kalman.BatchFilter(designs, shortcut=False).run(z, dt)
    assert_same_bits([np.concatenate(c) for c in zip(first, jitter, rest, strict=True)], whole)


@pytest.mark.parametrize(("kind", "period"), [("alternating", 2), ("period 3", 3)])
def test_periodic_dt_gives_a_cycle_of_its_period(kind, period):
    designs = DESIGNS["rate_augmented AR(2), n=3"]
    f = kalman.BatchFilter(designs)
    f.run(measurements(3), dt_series(kind))
    assert (f.cycle_state[:, kalman.ST_PERIOD] == period).all()


def test_without_rate_noise_the_cycle_holds_for_any_finite_dt():
    """paper_literal has Q_rate = 0: Δt does not enter P (for finite Δt), so jitter keeps its fixed point."""
    designs = DESIGNS["paper_literal AR(2), n=2"]
    z, dt = measurements(3), dt_series("random")
    f = kalman.BatchFilter(designs)
    fast = f.run(z, dt)
    assert shortcut_on(f).all()
    assert_same_bits(fast, kalman.BatchFilter(designs, shortcut=False).run(z, dt))


def test_setting_p_restarts_the_recursion_from_it():
    designs = DESIGNS["rate_augmented AR(2), n=3"]
    z, dt = measurements(3), dt_series("constant")
    f, g = kalman.BatchFilter(designs), kalman.BatchFilter(designs, shortcut=False)
    f.run(z[:1000], dt[:1000])
    g.run(z[:1000], dt[:1000])
    assert shortcut_on(f).all()
    f.p = f.p * 1.5
    g.p = g.p * 1.5
    assert_same_bits(f.run(z[1000:], dt[1000:]), g.run(z[1000:], dt[1000:]))
    assert_same_bits([f.p, f.x], [g.p, g.x])


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(list(DESIGNS)), st.sampled_from(DT_KINDS), st.lists(st.integers(0, 600), max_size=8))
def test_shortcut_in_chunks_equals_the_full_recursion(name, kind, cuts):
    """Chunk splits anywhere (before, inside or after a cycle) carry the shortcut's state, bit for bit."""
    designs = DESIGNS[name]
    n = 600
    z, dt = measurements(len(designs), n), dt_series(kind, n)
    whole = kalman.BatchFilter(designs, shortcut=False).run(z, dt)
    f = kalman.BatchFilter(designs)
    bounds = [0, *sorted(cuts), n]
    parts = [f.run(z[a:b], dt[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    assert_same_bits([np.concatenate([p[i] for p in parts]) for i in (0, 1)], whole)
