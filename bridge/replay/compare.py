"""Differences between our attitude and a reference (the vehicle's own estimate, or truth)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat


@dataclass(frozen=True)
class Difference:
    """RMS and max of ours − reference, in degrees, over ``samples`` paired samples."""

    reference: str
    samples: int
    roll_rms_deg: float
    roll_max_deg: float
    pitch_rms_deg: float
    pitch_max_deg: float
    yaw_rms_deg: float | None  # None when our attitude has no absolute heading
    yaw_max_deg: float | None
    total_rms_deg: float | None
    total_max_deg: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def pair_by_time(
    est_t_usec: ArrayLike, ref_t_usec: ArrayLike, tolerance_usec: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices (i_est, i_ref) pairing each reference time with the nearest estimate within tolerance.

    ``est_t_usec`` must be increasing.
    """
    est = np.asarray(est_t_usec, dtype=np.int64)
    ref = np.asarray(ref_t_usec, dtype=np.int64)
    if est.size == 0 or ref.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    right = np.clip(np.searchsorted(est, ref), 0, est.size - 1)
    left = np.clip(right - 1, 0, est.size - 1)
    nearest = np.where(np.abs(est[left] - ref) <= np.abs(est[right] - ref), left, right)
    ok = np.abs(est[nearest] - ref) <= tolerance_usec
    return nearest[ok], np.flatnonzero(ok)


def _rms_max(err_rad: NDArray[np.float64]) -> tuple[float, float]:
    deg = np.rad2deg(np.abs(err_rad))
    return float(np.sqrt(np.mean(deg**2))), float(deg.max())


def difference(reference: str, q_est: ArrayLike, q_ref: ArrayLike, has_heading: bool) -> Difference | None:
    """Euler-angle and total differences between paired attitudes (N, 4); None when N = 0."""
    q_est = np.asarray(q_est, dtype=float)
    q_ref = np.asarray(q_ref, dtype=float)
    if q_est.shape[0] == 0:
        return None
    r1, p1, y1 = quat.to_euler(q_est)
    r2, p2, y2 = quat.to_euler(q_ref)
    roll = _rms_max(quat.wrap_angle(r1 - r2))
    pitch = _rms_max(p1 - p2)
    yaw = _rms_max(quat.wrap_angle(y1 - y2)) if has_heading else (None, None)
    total = _rms_max(quat.angle_between(q_est, q_ref)) if has_heading else (None, None)
    return Difference(reference, int(q_est.shape[0]), *roll, *pitch, *yaw, *total)


class DifferenceSums:
    """The sums behind :func:`difference`, added up over pieces of the paired attitudes (compiled:
    :func:`_add_pairs` computes what :func:`difference` does with numpy, pair by pair)."""

    def __init__(self, reference: str) -> None:
        self.reference = reference
        self.samples = 0
        self.sum_sq = np.zeros(4)  # roll, pitch, yaw, total: Σ deg²
        self.max = np.zeros(4)

    def add(self, q_est: NDArray[np.float64], q_ref: NDArray[np.float64]) -> None:
        if q_est.shape[0] == 0:
            return
        _add_pairs(np.ascontiguousarray(q_est, dtype=np.float64), np.ascontiguousarray(q_ref, dtype=np.float64),
                   self.sum_sq, self.max)
        self.samples += q_est.shape[0]

    def add_paired(self, est_t_usec: NDArray[np.int64], q_est: NDArray[np.float64], aligned: NDArray[np.bool_],
                   ref_t_usec: NDArray[np.int64], q_ref: NDArray[np.float64], tolerance_usec: float) -> None:
        """:meth:`add` of the pairs :func:`pair_by_time` finds whose estimate is ``aligned``
        (``est_t_usec`` increasing), in one compiled pass."""
        c = np.ascontiguousarray
        self.samples += _pair_and_add(c(est_t_usec, np.int64), c(q_est, np.float64), c(aligned, np.bool_),
                                      c(ref_t_usec, np.int64), c(q_ref, np.float64), float(tolerance_usec),
                                      self.sum_sq, self.max)

    def result(self, has_heading: bool) -> Difference | None:
        if self.samples == 0:
            return None
        rms = np.sqrt(self.sum_sq / self.samples)
        values = [(float(rms[j]), float(self.max[j])) if (j < 2 or has_heading) else (None, None) for j in range(4)]
        return Difference(self.reference, self.samples, *values[0], *values[1], *values[2], *values[3])


@numba.njit(cache=True, nogil=True)
def _add_pairs(q_est, q_ref, sum_sq, max_abs):  # pragma: no cover - compiled
    """Per pair: |Δroll|, |Δpitch|, |Δyaw| (wrapped) and the rotation angle of p ⊗ q*, in degrees,
    into ``sum_sq`` (4,) (squares) and ``max_abs`` (4,)."""
    for k in range(q_est.shape[0]):
        _add_pair(q_est, k, q_ref, k, sum_sq, max_abs)


@numba.njit(cache=True, nogil=True)
def _pair_and_add(est_t, est_q, aligned, ref_t, ref_q, tolerance_usec, sum_sq, max_abs):  # pragma: no cover
    """:func:`pair_by_time` of ``ref_t`` among ``est_t``, then :func:`_add_pairs` of the pairs
    whose estimate is aligned, in the references' order, without the intermediate arrays.
    Returns the number of pairs added."""
    n = est_t.size
    if n == 0:
        return 0
    right = np.searchsorted(est_t, ref_t)
    added = 0
    for j in range(ref_t.size):
        r = min(right[j], n - 1)
        left = max(r - 1, 0)
        t = ref_t[j]
        i = left if abs(est_t[left] - t) <= abs(est_t[r] - t) else r
        if abs(est_t[i] - t) <= tolerance_usec and aligned[i]:
            _add_pair(est_q, i, ref_q, j, sum_sq, max_abs)
            added += 1
    return added


@numba.njit(cache=True, nogil=True, inline="always")
def _add_pair(q_est, i, q_ref, j, sum_sq, max_abs):  # pragma: no cover - compiled
    """One pair of :func:`_add_pairs`: row ``i`` of ``q_est`` against row ``j`` of ``q_ref``."""
    deg = 180.0 / math.pi
    pw, px, py, pz = q_est[i, 0], q_est[i, 1], q_est[i, 2], q_est[i, 3]
    qw, qx, qy, qz = q_ref[j, 0], q_ref[j, 1], q_ref[j, 2], q_ref[j, 3]
    r1, p1, y1 = quat.to_euler_scalar(pw, px, py, pz)
    r2, p2, y2 = quat.to_euler_scalar(qw, qx, qy, qz)
    pn = math.sqrt(pw * pw + px * px + py * py + pz * pz)
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    pw, px, py, pz = pw / pn, px / pn, py / pn, pz / pn
    qw, qx, qy, qz = qw / qn, -qx / qn, -qy / qn, -qz / qn  # conjugate
    dw = pw * qw - px * qx - py * qy - pz * qz
    dx = pw * qx + px * qw + py * qz - pz * qy
    dy = pw * qy - px * qz + py * qw + pz * qx
    dz = pw * qz + px * qy - py * qx + pz * qw
    errors = (abs(quat.wrap_angle_scalar(r1 - r2)), abs(p1 - p2), abs(quat.wrap_angle_scalar(y1 - y2)),
              abs(2.0 * math.atan2(math.sqrt(dx * dx + dy * dy + dz * dz), abs(dw))))
    for k in range(4):
        e = errors[k] * deg
        sum_sq[k] += e * e
        if e > max_abs[k]:
            max_abs[k] = e


@dataclass
class _Run:
    first_record: int
    t: NDArray[np.int64]
    q: NDArray[np.float64]
    aligned: NDArray[np.bool_]
    closed: bool = False
    pending: list[tuple[NDArray[np.int64], NDArray[np.float64]]] | None = None

    @classmethod
    def empty(cls, first_record: int) -> _Run:
        return cls(first_record, np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0, bool))


class StreamPairing:
    """:func:`pair_by_time` and :func:`difference` for a replay that streams, run by run.

    A reference belongs to the run among whose records it lies (run k spans the records from
    its first sample's to the next run's first sample's; references before the first run go
    to the first run); it pairs with the nearest of that run's estimates within
    ``tolerance_usec`` and counts when that estimate is aligned. Estimates of the current run
    come in order (:meth:`estimates`), references as the log gives them (:meth:`references`).
    A reference waits until an estimate at or after its time exists (then later estimates
    cannot be nearer) or its run ends. A run keeps its last ``tail`` estimates before the
    current chunk, so a reference older than that (never in a sane log) pairs among the kept ones.
    """

    MAX_PENDING = 1 << 18

    def __init__(self, tolerance_usec: float, tail: int = 1 << 15) -> None:
        self.tolerance_usec = tolerance_usec
        self.tail = tail
        self.sums: DifferenceSums | None = None
        self._runs: list[_Run] = []
        self._first_run_started = False

    def start_run(self, first_record: int) -> None:
        """The next estimates begin a run at input record ``first_record``."""
        if not self._first_run_started:  # the first run also owns every record before it
            self._first_run_started = True
            if not self._runs:
                self._runs.append(_Run.empty(0))
            return
        self._runs[-1].closed = True
        self._runs.append(_Run.empty(first_record))

    def estimates(self, t_usec: NDArray[np.int64], q_nb: NDArray[np.float64], aligned: NDArray[np.bool_]) -> None:
        run = self._runs[-1]
        # The last ``tail`` of the earlier estimates, and all of this chunk's (its references follow).
        run.t = np.concatenate([run.t[-self.tail:], t_usec])
        run.q = np.concatenate([run.q[-self.tail:], q_nb])
        run.aligned = np.concatenate([run.aligned[-self.tail:], aligned])
        self._settle(run)

    def references(self, kind: str, record_index: NDArray[np.int64], t_usec: NDArray[np.int64],
                   q_nb: NDArray[np.float64]) -> None:
        if self.sums is None:
            self.sums = DifferenceSums(kind)
        if not self._runs:
            self._runs.append(_Run.empty(0))  # no estimate yet: these go to the first run
        last = self._runs[-1]
        if record_index.size and int(record_index.min()) >= last.first_record:
            # All in the current run (the usual case: no reset in this chunk).
            last.pending = (last.pending or []) + [(t_usec, q_nb)]
            self._settle(last)
        else:
            firsts = np.array([r.first_record for r in self._runs])
            owner = np.maximum(np.searchsorted(firsts, record_index, side="right") - 1, 0)
            for k in np.unique(owner):
                run = self._runs[int(k)]
                sel = owner == k
                run.pending = (run.pending or []) + [(t_usec[sel], q_nb[sel])]
                self._settle(run)

    def chunk_done(self) -> None:
        """Every reference of the chunk has been given: the runs before the current one are
        complete (their references were recorded before the current run's first record, so
        never in a later chunk) and are let go — also when this kind of reference never comes,
        so that memory does not grow with the number of runs."""
        for run in self._runs[:-1]:
            self._settle(run)
        self._runs = self._runs[-1:]

    def finish(self, has_heading: bool) -> Difference | None:
        for run in self._runs:
            run.closed = True
            self._settle(run)
        self._runs = []
        return self.sums.result(has_heading) if self.sums is not None else None

    def _settle(self, run: _Run) -> None:
        """Pair the run's waiting references whose nearest estimate is known."""
        if not run.pending:
            return
        t_ref = np.concatenate([p[0] for p in run.pending])
        q_ref = np.concatenate([p[1] for p in run.pending])
        latest = int(run.t[-1]) if run.t.size else None
        ready = np.ones(t_ref.size, bool) if run.closed or t_ref.size > self.MAX_PENDING else (
            t_ref <= latest if latest is not None else np.zeros(t_ref.size, bool))
        if ready.all():
            self.sums.add_paired(run.t, run.q, run.aligned, t_ref, q_ref, self.tolerance_usec)
            run.pending = None
        else:
            self.sums.add_paired(run.t, run.q, run.aligned, t_ref[ready], q_ref[ready], self.tolerance_usec)
            run.pending = [(t_ref[~ready], q_ref[~ready])]
