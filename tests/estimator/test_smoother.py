"""The aided smoother (estimator.smoother): the backward pass against an independent dense
Rauch–Tung–Striebel smoother on the reference filter's own matrices, and on a linear system
against the batch least-squares solution it must equal."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator import aided, aided_batch, smoother
from estimator import quaternion as quat
from estimator.attitude import AttitudeEstimator
from tests.estimator.test_aided import flight, inclination_heading_rms_deg, params

TH = aided.TH
NS = aided.N_STATES




@given(st.integers(0, 2**31), st.floats(1e-3, 0.2), st.booleans())
@settings(max_examples=30, deadline=None)
def test_transposed_transition_is_the_transpose(seed: int, T: float, is_aided: bool) -> None:
    rng = np.random.default_rng(seed)
    R = quat.to_dcm(quat.normalize(rng.normal(size=4)))
    dv = rng.normal(size=3)
    M = rng.normal(size=(NS, 7))
    out = M.copy()
    smoother.phi_t_left(out, R, dv, T, is_aided)
    np.testing.assert_allclose(out, aided.transition(R, dv, T, is_aided).T @ M, rtol=1e-12, atol=1e-12)
    # and the forward transition it is the transpose of
    fwd = np.eye(NS)
    aided_batch.phi_left(fwd, R, dv, T, is_aided)
    np.testing.assert_allclose(fwd, aided.transition(R, dv, T, is_aided), atol=1e-15)


class LoggedFilter(aided.AidedFilter):
    """The reference filter, keeping per prediction P before and after it, Φ, and the error state
    folded in after it: what a textbook RTS smoother needs."""

    def start(self, s, t_usec):
        super().start(s, t_usec)
        self.log: list[dict] = []

    def _predict(self):
        T = self.epoch_dt
        if T <= 0.0:
            return super()._predict()
        entry = {"t": self.t_usec, "P_before": self.P.copy(),
                 "Phi": aided.transition(quat.to_dcm(self.q), self.epoch_dv.copy(), T, self.aided), "dx": np.zeros(NS)}
        super()._predict()
        entry["P_after"] = self.P.copy()
        self.log.append(entry)

    def _inject(self, dx):
        super()._inject(dx)
        if self.log:
            self.log[-1]["dx"] += dx


def rts(log: list[dict], P_final: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """δθ (after each prediction's updates) and its covariance, textbook RTS on the error state:
    C = P⁺_k·Φᵀ·(P⁻_{k+1})⁻¹, δx_k = C·(δx_{k+1} + dx_{k+1}), P_k^s = P⁺_k + C·(P_{k+1}^s − P⁻_{k+1})·Cᵀ;
    a state without variance (the error of a given declination) has none smoothed either."""
    n = len(log)
    dth, cov = np.zeros((n, 3)), np.zeros((n, 3, 3))
    x, Ps = np.zeros(NS), P_final.copy()
    dth[-1], cov[-1] = x[TH], Ps[TH, TH]
    for k in range(n - 2, -1, -1):
        nxt = log[k + 1]
        P_plus = nxt["P_before"]
        live = np.ix_(*(np.diag(nxt["P_after"]) > 0.0,) * 2)
        C = np.zeros((NS, NS))
        C[live] = np.linalg.solve(nxt["P_after"][live], (P_plus @ nxt["Phi"].T)[live].T).T
        x = C @ (x + nxt["dx"])
        Ps = P_plus + C @ (Ps - nxt["P_after"]) @ C.T
        dth[k], cov[k] = x[TH], Ps[TH, TH]
    return dth, cov


def compiled_smoothed(f, fixes=None, declination_known: bool = True):
    est = AttitudeEstimator(params(f, declination_known=declination_known), record_smoother=True)
    m = f.meas
    res = est.update_batch(m.t_usec, m.gyro_rad_s, m.accel_m_s2, m.mag_gauss, f.fixes if fixes is None else fixes)
    epochs, updates = est.take_smoother_records(final=True)
    return est, res, epochs, smoother.Backward().run(epochs, updates)


@pytest.mark.parametrize("declination_known", [True, False])
def test_backward_pass_equals_a_dense_rts_smoother_on_the_reference_filter(declination_known: bool) -> None:
    """The compiled backward pass against a textbook RTS smoother over the reference filter's own
    predictions, with a given declination (its error no state) and the model's (its error learned)."""
    f = flight(duration_s=40.0)
    est = AttitudeEstimator(params(f, declination_known=declination_known), engine="reference")
    m = f.meas
    # the reference engine's aided filter, logged: swap its class before it starts
    import estimator.attitude as attitude_mod

    original = attitude_mod.aided.AidedFilter
    attitude_mod.aided.AidedFilter = LoggedFilter
    try:
        est.update_batch(m.t_usec, m.gyro_rad_s, m.accel_m_s2, m.mag_gauss, f.fixes)
    finally:
        attitude_mod.aided.AidedFilter = original
    ref = est._phase2._aided
    _, _, epochs, sm = compiled_smoothed(f, declination_known=declination_known)
    # the compiled records: one epoch per prediction, plus those opened at cuts; compare after the last cut
    last_cut_t = epochs[epochs[:, smoother.EP_CUT] != 0, smoother.EP_T].max()
    predicted = (epochs[:, smoother.EP_DT] > 0) & (epochs[:, smoother.EP_T] > last_cut_t)
    log = [e for e in ref.log if e["t"] > last_cut_t]
    assert len(log) == int(predicted.sum()) > 1000
    np.testing.assert_array_equal([e["t"] for e in log], epochs[predicted, smoother.EP_T])
    dth, cov = rts(log, ref.P)
    got = sm[predicted]
    # (the compiled forward pass equals the reference to ~1e-9, hence the tolerances)
    np.testing.assert_allclose(got[:, smoother.SM_POST:smoother.SM_POST + 3], dth, atol=2e-7)
    idx = [(i, j) for i, j in aided.ATTITUDE_COV]
    want_cov = np.stack([cov[:, i, j] for i, j in idx], axis=1)
    np.testing.assert_allclose(got[:, smoother.SM_COV:smoother.SM_COV + 6], want_cov, rtol=1e-5, atol=1e-12)
    assert np.abs(dth).max() > 1e-4  # the smoother does move the estimate


@given(st.integers(0, 2**31))
@settings(max_examples=20, deadline=None)
def test_backward_pass_is_the_batch_least_squares_solution(seed: int) -> None:
    """A linear system with the filter's structure (Φ of the aided form, scalar measurements of
    single states and of full rows): the forward Kalman filter recorded as the aided kernel records
    it, then the backward pass, against the minimum of the whole problem's quadratic cost."""
    rng = np.random.default_rng(seed)
    n_epochs = 12
    P0 = np.diag(rng.uniform(0.5, 2.0, NS)) ** 2
    Qd = np.diag(rng.uniform(0.01, 0.1, NS)) ** 2
    x_true = [rng.multivariate_normal(np.zeros(NS), P0)]
    phis, meas = [], []
    for _ in range(n_epochs):
        R = quat.to_dcm(quat.normalize(rng.normal(size=4)))
        dv, T, is_aided = rng.normal(size=3), float(rng.uniform(0.01, 0.5)), bool(rng.integers(2))
        phis.append((R, dv, T, is_aided))
        x_true.append(aided.transition(R, dv, T, is_aided) @ x_true[-1] + rng.multivariate_normal(np.zeros(NS), Qd))
        rows = []
        for _ in range(int(rng.integers(0, 4))):
            if rng.integers(2):
                idx, h = int(rng.integers(NS)), None
            else:
                idx, h = -1, rng.normal(size=NS)
            hv = np.eye(NS)[idx] if idx >= 0 else h
            r = float(rng.uniform(0.05, 1.0))
            rows.append((idx, hv, r, float(hv @ x_true[-1] + rng.normal() * np.sqrt(r))))
        meas.append(rows)
    # forward: Kalman filter on the total state, recorded in the smoother's layouts
    epochs, updates = [], []
    x, P = np.zeros(NS), P0.copy()
    filtered = []
    for (R, dv, T, is_aided), rows in zip(phis, meas, strict=True):
        row = np.zeros(smoother.EPOCH_WIDTH)
        row[smoother.EP_DT], row[smoother.EP_AIDED], row[smoother.EP_N_UP] = T, is_aided, len(rows)
        row[smoother.EP_R:smoother.EP_R + 9] = R.ravel()
        row[smoother.EP_DV:smoother.EP_DV + 3] = dv
        row[smoother.EP_P:smoother.EP_P + 3 * NS] = P[0:3].ravel()
        F = aided.transition(R, dv, T, is_aided)
        x, P = F @ x, F @ P @ F.T + Qd
        x_pred = x.copy()
        for idx, hv, r, z in rows:
            s = float(hv @ P @ hv) + r
            k = P @ hv / s
            nu = z - float(hv @ x)
            u = np.zeros(smoother.UPDATE_WIDTH)
            u[smoother.UP_IDX], u[smoother.UP_S], u[smoother.UP_NU] = idx, s, nu
            u[smoother.UP_K:smoother.UP_K + NS] = k
            if idx < 0:
                u[smoother.UP_H:smoother.UP_H + NS] = hv
            updates.append(u)
            x = x + k * nu
            P = P - np.outer(k, hv @ P)
        row[smoother.EP_DX:smoother.EP_DX + 3] = (x - x_pred)[TH]
        epochs.append(row)
        filtered.append(x.copy())
    final = np.zeros(smoother.EPOCH_WIDTH)
    final[smoother.EP_P:smoother.EP_P + 3 * NS] = P[0:3].ravel()
    epochs.append(final)
    sm = smoother.Backward().run(np.array(epochs), np.array(updates).reshape(-1, smoother.UPDATE_WIDTH))
    # batch: minimize |x0|²_P0⁻¹ + Σ|x_k+1 − Φ x_k|²_Q⁻¹ + Σ (z − h·x_k)²/r over all states, in one solve
    n = NS * (n_epochs + 1)
    H = np.zeros((n, n))
    b = np.zeros(n)
    blk = lambda k: slice(NS * k, NS * (k + 1))  # noqa: E731
    H[blk(0), blk(0)] += np.linalg.inv(P0)
    Qi = np.linalg.inv(Qd)
    for k, ((R, dv, T, is_aided), rows) in enumerate(zip(phis, meas, strict=True)):
        F = aided.transition(R, dv, T, is_aided)
        A = np.zeros((NS, n))
        A[:, blk(k + 1)] = np.eye(NS)
        A[:, blk(k)] = -F
        H += A.T @ Qi @ A
        for _, hv, r, z in rows:
            a = np.zeros(n)
            a[blk(k + 1)] = hv
            H += np.outer(a, a) / r
            b += a * z / r
    x_batch = np.linalg.solve(H, b).reshape(n_epochs + 1, NS)
    cov_batch = np.linalg.inv(H)
    # smoothed epoch k (after its updates) is state k + 1 of the batch problem; δθ relative to the filtered
    for _ in range(n_epochs):
        np.testing.assert_allclose(sm[k, smoother.SM_POST:smoother.SM_POST + 3], (x_batch[k + 1] - filtered[k])[TH],
                                   atol=1e-8)
        c = cov_batch[blk(k + 1), blk(k + 1)][TH, TH]
        np.testing.assert_allclose(sm[k, smoother.SM_COV:smoother.SM_COV + 6],
                                   [c[i, j] for i, j in aided.ATTITUDE_COV], atol=1e-8)


def test_smoothed_attitude_is_closer_to_the_truth_and_surer() -> None:
    f = flight()
    _, res, _, sm = compiled_smoothed(f)
    m = f.meas
    q_s, cov_s, _ = smoother.smoothed_samples(m.t_usec, res.q_nb, res.attitude_cov, sm)
    causal = inclination_heading_rms_deg(f, res.q_nb)
    smoothed = inclination_heading_rms_deg(f, q_s)
    print("causal", causal, "smoothed", smoothed)
    assert smoothed[0] < 0.9 * causal[0]
    known = np.isfinite(res.attitude_cov[:, 0])
    # (between epochs the filter holds P⁺ while the smoothed covariance moves on towards the next epoch)
    assert np.all(cov_s[known, :3] <= res.attitude_cov[known, :3] * 1.01)
    assert np.all(np.isnan(cov_s[~known])) and np.array_equal(q_s[~known], res.q_nb[~known])


@pytest.mark.parametrize("cut", [1, 777, 4096, 5000])
def test_records_do_not_depend_on_how_the_run_is_split(cut: int) -> None:
    """(The whole run is recorded in pieces of RECORD_PIECE samples: the split crosses them.)"""
    f = flight()
    m = f.meas
    whole = compiled_smoothed(f)[2]
    est = AttitudeEstimator(params(f), record_smoother=True)
    parts = []
    for a, b in ((0, cut), (cut, m.t_usec.size)):
        fx = f.fixes.take((f.fixes.t_arrival_usec >= (m.t_usec[a - 1] if a else 0)) &
                          (f.fixes.t_arrival_usec < (m.t_usec[b - 1] if b < m.t_usec.size else 2**62)))
        est.update_batch(m.t_usec[a:b], m.gyro_rad_s[a:b], m.accel_m_s2[a:b], m.mag_gauss[a:b], fx)
        parts.append(est.take_smoother_records(final=b == m.t_usec.size))
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), whole)


def test_a_messy_receiver_cuts_the_backward_pass_and_it_still_helps() -> None:
    """An outage (aiding lost, then restarted), a repeated fix, a lost one and a 50 m jump: the
    backward pass starts again at each jump of the state and stays finite and sure of less."""
    from tests.estimator.test_aided import messy_receiver

    f = flight()
    _, res, epochs, sm = compiled_smoothed(f, messy_receiver(f))
    assert int((epochs[:, smoother.EP_CUT] != 0).sum()) >= 3  # the first restart, the outage, the restart after it
    m = f.meas
    q_s, cov_s, _ = smoother.smoothed_samples(m.t_usec, res.q_nb, res.attitude_cov, sm)
    known = np.isfinite(res.attitude_cov[:, 0])
    assert np.all(np.isfinite(q_s)) and np.allclose(np.linalg.norm(q_s, axis=1), 1.0)
    assert np.all(np.isfinite(cov_s[known])) and np.all(cov_s[known, :3] > 0.0)
    assert inclination_heading_rms_deg(f, q_s)[0] < inclination_heading_rms_deg(f, res.q_nb)[0]
