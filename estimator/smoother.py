"""The fixed-interval smoother of aided mode: the filter's run again, backwards, with what came after.

A causal filter estimates each instant from the data before it. After the flight, the data
after an instant tells as much about it; the smoothed estimate uses both. This is the
modified Bryson–Frazier form of the Rauch–Tung–Striebel smoother (Bierman 1977, ch. X; Särkkä,
*Bayesian Filtering and Smoothing*, 2013, §8): the forward filter records, at each covariance
prediction (an *epoch*), the transition Φ and each scalar measurement's gain k, innovation
variance s and innovation ν; the backward pass carries an adjoint λ (N,) and its information
Λ (N, N) (N = ``aided.N_STATES``, 22), starting from zero after the last sample:

    through a scalar update (h, k, s, ν), latest first:
        λ ← (I − k·hᵀ)ᵀ·λ − h·ν/s
        Λ ← (I − k·hᵀ)ᵀ·Λ·(I − k·hᵀ) + h·hᵀ/s
    through a prediction:   λ ← Φᵀ·λ,   Λ ← Φᵀ·Λ·Φ

and the smoothed error state and covariance after epoch j's updates are

    δx_j = −P_j⁺·λ_j,     P_j^s = P_j⁺ − P_j⁺·Λ_j·P_j⁺.

Unlike the textbook RTS form it needs no inverse of the predicted covariance and no process
noise: only the gains and innovations, and P⁺'s attitude rows for the output (δθ and its 3×3
covariance). The error state is the filter's own (:mod:`estimator.aided`, a global attitude
error), so the smoothed attitude at an epoch is exp(δθ) ⊗ q_nb of the filter there; between
epochs the correction is interpolated in time from the epoch before (after its updates) to the
epoch after (before its updates, i.e. δθ plus what that epoch's updates injected).

Where the filter does something that is not a Kalman step — aiding lost (velocity and position
decoupled), aiding restarted from a fix, a position reset, the heading taken from the field
afresh, the declination changed — the recording marks a *cut*: the backward pass starts again
there (λ = 0, Λ = 0), so the smoother never carries information across a jump in the state.

Record layouts (float64 rows):

* epoch (``EPOCH_WIDTH``): the sample time (µs), T (s; 0 for an epoch opened without a
  prediction), whether the filter was aided, a cut before it, its number of updates, R_nb (9,
  row-major), the epoch's NED velocity increment Δv (3), P's attitude rows *before* the
  prediction (3 × N; P⁺ of the epoch before), the attitude part of the injected correction (3);
* update (``UPDATE_WIDTH``): the state index h selects (−1: the full row follows), s, ν, k (N), h (N).

The compiled recording (called from :mod:`estimator.aided_batch`) writes into preallocated
buffers with a small counter array ``rn``: epochs and updates held, a cut pending, the current
epoch's row (−1: none in the buffer), the current sample time.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from estimator import aided

N = aided.N_STATES
EP_T, EP_DT, EP_AIDED, EP_CUT, EP_N_UP, EP_R, EP_DV, EP_P = 0, 1, 2, 3, 4, 5, 14, 17
EP_DX = EP_P + 3 * N
EPOCH_WIDTH = EP_DX + 3
UP_IDX, UP_S, UP_NU, UP_K = 0, 1, 2, 3
UP_H = UP_K + N
UPDATE_WIDTH = UP_H + N
RN_EPOCHS, RN_UPDATES, RN_CUT, RN_CURRENT, RN_T = 0, 1, 2, 3, 4
RN_SIZE = 5
# A smoothed epoch (``backward``'s output): time (µs), δθ after its updates (3), before them (3),
# the smoothed attitude covariance (6, estimator.aided.ATTITUDE_COV layout).
SM_T, SM_POST, SM_PRE, SM_COV = 0, 1, 4, 7
SMOOTHED_WIDTH = 13
_COV_I = np.array([i for i, _ in aided.ATTITUDE_COV], np.int64)
_COV_J = np.array([j for _, j in aided.ATTITUDE_COV], np.int64)


def recorder(epochs: int, updates: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Empty recording buffers for at most ``epochs`` epochs and ``updates`` updates (0, 0: off)."""
    rn = np.zeros(RN_SIZE)
    rn[RN_CURRENT] = -1.0
    return np.zeros((epochs, EPOCH_WIDTH)), np.zeros((updates, UPDATE_WIDTH)), rn


# --------------------------------------------------------------------------- recording (compiled)


@numba.njit(cache=True, nogil=True)
def open_epoch(ep, rn, T, aided, R, dv, P):  # pragma: no cover - compiled
    """A new epoch row: a prediction over T (0: none) with R, Δv, from P (before it)."""
    e = int(rn[RN_EPOCHS])
    row = ep[e]
    row[EP_T] = rn[RN_T]
    row[EP_DT] = T
    row[EP_AIDED] = aided
    row[EP_CUT] = rn[RN_CUT]
    row[EP_N_UP] = 0.0
    for i in range(3):
        for j in range(3):
            row[EP_R + 3 * i + j] = R[i, j]
        row[EP_DV + i] = dv[i]
        row[EP_DX + i] = 0.0
        for c in range(N):
            row[EP_P + N * i + c] = P[i, c]
    rn[RN_EPOCHS] = e + 1
    rn[RN_CUT] = 0.0
    rn[RN_CURRENT] = e


@numba.njit(cache=True, nogil=True)
def record_update(ep, up, rn, P, idx, h, s, nu, k):  # pragma: no cover - compiled
    """One scalar update (P: before it); opens an epoch without a prediction when none is
    current in the buffer or a cut is pending."""
    if rn[RN_CURRENT] < 0.0 or rn[RN_CUT] != 0.0:
        eye = np.eye(3)
        open_epoch(ep, rn, 0.0, 0.0, eye, np.zeros(3), P)
    u = int(rn[RN_UPDATES])
    row = up[u]
    row[UP_IDX] = idx
    row[UP_S] = s
    row[UP_NU] = nu
    for i in range(N):
        row[UP_K + i] = k[i]
        row[UP_H + i] = h[i] if idx < 0 else 0.0
    rn[RN_UPDATES] = u + 1
    ep[int(rn[RN_CURRENT]), EP_N_UP] += 1.0


@numba.njit(cache=True, nogil=True)
def record_injection(ep, rn, d0, d1, d2):  # pragma: no cover - compiled
    """The attitude correction folded into the nominal state after the current epoch's prediction."""
    if rn[RN_CURRENT] >= 0.0:
        e = int(rn[RN_CURRENT])
        ep[e, EP_DX] += d0
        ep[e, EP_DX + 1] += d1
        ep[e, EP_DX + 2] += d2


# --------------------------------------------------------------------------- the backward pass


@numba.njit(cache=True, nogil=True)
def phi_t_left(M, R, dv, T, aided):  # pragma: no cover - compiled
    """M ← Φᵀ·M in place for the Φ of :func:`estimator.aided_batch.phi_left` (old rows on the right):
    rows of δθ gain [Δv]×·M_v (aided); δv gains T·M_p (aided); δḃ_g gains T·M_bg; δb_g loses
    T·Rᵀ·M_θ; δb_a loses T·Rᵀ·M_v (aided)."""
    for c in range(M.shape[1]):
        th0, th1, th2 = M[0, c], M[1, c], M[2, c]
        M[18, c] += T * M[9, c]
        M[19, c] += T * M[10, c]
        M[20, c] += T * M[11, c]
        M[9, c] -= T * (R[0, 0] * th0 + R[1, 0] * th1 + R[2, 0] * th2)
        M[10, c] -= T * (R[0, 1] * th0 + R[1, 1] * th1 + R[2, 1] * th2)
        M[11, c] -= T * (R[0, 2] * th0 + R[1, 2] * th1 + R[2, 2] * th2)
        if aided:
            v0, v1, v2 = M[3, c], M[4, c], M[5, c]
            M[0, c] = th0 + (dv[1] * v2 - dv[2] * v1)
            M[1, c] = th1 + (dv[2] * v0 - dv[0] * v2)
            M[2, c] = th2 + (dv[0] * v1 - dv[1] * v0)
            M[3, c] = v0 + T * M[6, c]
            M[4, c] = v1 + T * M[7, c]
            M[5, c] = v2 + T * M[8, c]
            M[12, c] -= T * (R[0, 0] * v0 + R[1, 0] * v1 + R[2, 0] * v2)
            M[13, c] -= T * (R[0, 1] * v0 + R[1, 1] * v1 + R[2, 1] * v2)
            M[14, c] -= T * (R[0, 2] * v0 + R[1, 2] * v1 + R[2, 2] * v2)


@numba.njit(cache=True, nogil=True)
def _through_update(lam, Lam, row, a):  # pragma: no cover - compiled
    """λ, Λ back through one recorded scalar update (see the module docstring)."""
    idx = int(row[UP_IDX])
    s, nu = row[UP_S], row[UP_NU]
    kl = 0.0
    for i in range(N):
        kl += row[UP_K + i] * lam[i]
    kak = 0.0
    for i in range(N):
        acc = 0.0
        for j in range(N):
            acc += Lam[i, j] * row[UP_K + j]
        a[i] = acc
    for i in range(N):
        kak += row[UP_K + i] * a[i]
    c = kak + 1.0 / s
    if idx >= 0:
        lam[idx] -= kl + nu / s
        for i in range(N):
            Lam[idx, i] -= a[i]
            Lam[i, idx] -= a[i]
        Lam[idx, idx] += c
        return
    for i in range(N):
        hi = row[UP_H + i]
        lam[i] -= hi * (kl + nu / s)
        for j in range(N):
            hj = row[UP_H + j]
            Lam[i, j] += c * hi * hj - hi * a[j] - a[i] * hj


@numba.njit(cache=True, nogil=True)
def backward(ep, up, lam, Lam, pnext, state, out):  # pragma: no cover - compiled
    """The backward pass over a block of epochs ``ep`` (E, EPOCH_WIDTH) in forward order, last
    first, with exactly their updates ``up`` (U, UPDATE_WIDTH). λ (N,), Λ (N, N) and
    ``pnext`` (3, N; P⁺'s attitude rows of the epoch after the block) carry from the block
    after this one; ``state[0]`` is 0 before the run's last epoch has been seen (then P⁺ of it is
    its own recorded P: nothing follows it). Writes the smoothed epochs to ``out`` (E, SMOOTHED_WIDTH)."""
    R = np.empty((3, 3))
    dv = np.empty(3)
    a = np.empty(N)
    work = np.empty((N, N))
    u = up.shape[0]
    for e in range(ep.shape[0] - 1, -1, -1):
        row = ep[e]
        if state[0] == 0.0:
            for i in range(3):
                for c in range(N):
                    pnext[i, c] = row[EP_P + N * i + c]
            state[0] = 1.0
        o = out[e]
        o[SM_T] = row[EP_T]
        for i in range(3):
            acc = 0.0
            for c in range(N):
                acc += pnext[i, c] * lam[c]
            o[SM_POST + i] = -acc
            o[SM_PRE + i] = -acc + row[EP_DX + i]
        # P⁺_θθ − (P⁺·Λ·P⁺)_θθ from P⁺'s attitude rows W: W[:, θ] − W·Λ·Wᵀ
        for m in range(6):
            i, j = _COV_I[m], _COV_J[m]
            acc = 0.0
            for c in range(N):
                wl = 0.0
                for d in range(N):
                    wl += pnext[i, d] * Lam[d, c]
                acc += wl * pnext[j, c]
            o[SM_COV + m] = pnext[i, j] - acc
        n_up = int(row[EP_N_UP])
        for m in range(u - 1, u - n_up - 1, -1):
            _through_update(lam, Lam, up[m], a)
        u -= n_up
        T = row[EP_DT]
        if T > 0.0:
            for i in range(3):
                for j in range(3):
                    R[i, j] = row[EP_R + 3 * i + j]
                dv[i] = row[EP_DV + i]
            aided = row[EP_AIDED] != 0.0
            lam2 = lam.reshape((N, 1))
            phi_t_left(lam2, R, dv, T, aided)
            phi_t_left(Lam, R, dv, T, aided)  # Φᵀ·Λ
            for i in range(N):
                for j in range(N):
                    work[i, j] = Lam[j, i]
            phi_t_left(work, R, dv, T, aided)  # Φᵀ·(Φᵀ·Λ)ᵀ = Φᵀ·Λ·Φ
            for i in range(N):
                for j in range(N):
                    Lam[i, j] = 0.5 * (work[i, j] + work[j, i])
        if row[EP_CUT] != 0.0:
            lam[:] = 0.0
            Lam[:, :] = 0.0
        for i in range(3):
            for c in range(N):
                pnext[i, c] = row[EP_P + N * i + c]


class Backward:
    """The backward pass's state across blocks of one run (last block first): feed it each
    block with :meth:`run`."""

    def __init__(self) -> None:
        self.lam = np.zeros(N)
        self.Lam = np.zeros((N, N))
        self.pnext = np.zeros((3, N))
        self.state = np.zeros(1)

    def run(self, epochs: NDArray[np.float64], updates: NDArray[np.float64]) -> NDArray[np.float64]:
        """The smoothed epochs (E, SMOOTHED_WIDTH) of a block of epochs and exactly their updates."""
        out = np.empty((epochs.shape[0], SMOOTHED_WIDTH))
        if int(epochs[:, EP_N_UP].sum()) != updates.shape[0]:
            raise ValueError("the updates given are not those of the epochs given")
        backward(np.ascontiguousarray(epochs), np.ascontiguousarray(updates), self.lam, self.Lam, self.pnext,
                 self.state, out)
        return out


# --------------------------------------------------------------------------- the smoothed samples


@numba.njit(cache=True, nogil=True)
def _apply(t, q, cov, sm, first, q_out, cov_out):  # pragma: no cover - compiled
    """q_out, cov_out per sample from the smoothed epochs ``sm`` (see :func:`smoothed_samples`);
    ``first`` the index in ``sm`` to start looking from. Returns the index reached."""
    m = sm.shape[0]
    j = first
    for k in range(t.size):
        if not math.isfinite(cov[k, 0]) or m == 0:
            for i in range(4):
                q_out[k, i] = q[k, i]
            for i in range(6):
                cov_out[k, i] = math.nan
            continue
        tk = float(t[k])
        while j + 1 < m and sm[j + 1, SM_T] <= tk:
            j += 1
        if sm[j, SM_T] > tk:  # before the first epoch: the first's correction before its updates
            d0, d1, d2 = sm[j, SM_PRE], sm[j, SM_PRE + 1], sm[j, SM_PRE + 2]
            for i in range(6):
                cov_out[k, i] = sm[j, SM_COV + i]
        elif sm[j, SM_T] == tk or j + 1 == m:
            d0, d1, d2 = sm[j, SM_POST], sm[j, SM_POST + 1], sm[j, SM_POST + 2]
            for i in range(6):
                cov_out[k, i] = sm[j, SM_COV + i]
        else:
            w = (tk - sm[j, SM_T]) / (sm[j + 1, SM_T] - sm[j, SM_T])
            d0 = (1.0 - w) * sm[j, SM_POST] + w * sm[j + 1, SM_PRE]
            d1 = (1.0 - w) * sm[j, SM_POST + 1] + w * sm[j + 1, SM_PRE + 1]
            d2 = (1.0 - w) * sm[j, SM_POST + 2] + w * sm[j + 1, SM_PRE + 2]
            for i in range(6):
                cov_out[k, i] = (1.0 - w) * sm[j, SM_COV + i] + w * sm[j + 1, SM_COV + i]
        # q ← normalize(exp(δθ) ⊗ q), w ≥ 0
        angle = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        half = 0.5 * angle
        s = math.sin(half) / angle if angle > 0.0 else 0.5
        pw, px, py, pz = math.cos(half), s * d0, s * d1, s * d2
        qw, qx, qy, qz = q[k, 0], q[k, 1], q[k, 2], q[k, 3]
        rw = pw * qw - px * qx - py * qy - pz * qz
        rx = pw * qx + px * qw + py * qz - pz * qy
        ry = pw * qy - px * qz + py * qw + pz * qx
        rz = pw * qz + px * qy - py * qx + pz * qw
        n = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
        if rw < 0.0:
            n = -n
        q_out[k, 0], q_out[k, 1], q_out[k, 2], q_out[k, 3] = rw / n, rx / n, ry / n, rz / n
    return j


def smoothed_samples(t_usec: NDArray[np.int64], q_nb: NDArray[np.float64], attitude_cov: NDArray[np.float64],
                     smoothed: NDArray[np.float64], first: int = 0
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """The smoothed attitude (N, 4) and its covariance (N, 6) of consecutive samples of one run,
    from the filter's q_nb and attitude covariance (NaN: the aided filter had not started; those
    samples keep the filter's attitude and get NaN) and the run's smoothed epochs (time order),
    looked up from row ``first`` on. Returns them and the row reached (for the next samples)."""
    n = t_usec.size
    q_out, cov_out = np.empty((n, 4)), np.empty((n, 6))
    j = _apply(np.ascontiguousarray(t_usec, np.int64), np.ascontiguousarray(q_nb), np.ascontiguousarray(attitude_cov),
               np.ascontiguousarray(smoothed), first, q_out, cov_out)
    return q_out, cov_out, int(j)
