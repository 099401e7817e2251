"""The paper's estimator end to end (SPEC §2 steps 1–5), online and in batch.

One continuous run of IMU samples (the caller splits at flight-controller
resets and drops duplicates and reordered samples) goes through two phases:

1. **Alignment window** — from the first sample until ``align_window_s`` has
   passed or motion is detected. The gyro bias is the window's mean rate (the
   turn-on bias differs between power-ups, so this re-estimate replaces the
   calibration file's bias, which is only the prior used when the window is too
   short to trust); the attitude is the alignment of the window's mean
   specific force and field. While the window fills, each output is the
   alignment of the samples so far (causal).
2. **Filter and integrate** — each later sample's bias-corrected rate goes
   through the per-axis Kalman filter of the mode (``paper``: rate-augmented;
   ``paper-literal``: the paper's eqs. 31–32 as printed) and is integrated into
   the attitude from the alignment.

:class:`AttitudeEstimator` is the online API (``update`` per sample, for a live
link); :func:`estimate_batch` the batch API over arrays (for logs). They give
the same numbers (a test holds them to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import alignment, fusion, fusion_batch, integration, integration_batch, kalman
from estimator import quaternion as quat
from estimator.ar_model import GyroAxisModel

MODES = ("fused", "paper", "paper-literal")
STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class GyroModel:
    """Error models of the x, y, z gyro axes (from a calibration file, or defaults)."""

    x: GyroAxisModel = field(default_factory=GyroAxisModel)
    y: GyroAxisModel = field(default_factory=GyroAxisModel)
    z: GyroAxisModel = field(default_factory=GyroAxisModel)

    @property
    def axes(self) -> tuple[GyroAxisModel, GyroAxisModel, GyroAxisModel]:
        return (self.x, self.y, self.z)

    @property
    def bias_rad_s(self) -> NDArray[np.float64]:
        return np.array([a.bias_rad_s for a in self.axes])


@dataclass(frozen=True)
class EstimatorParams:
    """Tuning of the paper-mode estimator. SI units.

    mode: "fused" (drift-free: the paper's start plus accelerometer and magnetometer
        corrections and online bias, :mod:`estimator.fusion`), "paper" (steps 1–5 with
        the rate-augmented filter) or "paper-literal" (the paper's filter as printed).
    align_window_s: longest start-up rest window (s); motion ends it earlier. A long
        window averages the turn-on bias better (its error integrates into the angle).
    rest_gyro_rad_s: motion threshold on a gyro sample's distance from the window's
        mean so far (any axis), used as is for the first ``min_rest_samples``; after
        that the threshold tightens to ``rest_sigmas`` standard deviations of the
        window's gyro noise, but not below ``rest_gyro_floor_rad_s``. A tight
        threshold matters: samples taken as rest while the turn has begun bias the
        bias estimate and drop a little rotation.
    rest_accel_m_s2: likewise for the specific force's norm against gravity.
    min_rest_samples: fewer rest samples than this and the bias stays the prior.
    use_mag: use the magnetometer for the initial heading.
    declination_rad: magnetic declination (east positive) added to the heading.
    literal_tuning: the paper's "static" or "dynamic" tuning for paper-literal.
    rate_walk_rad_s_sqrt_s: paper mode's random walk of the true rate.
    max_dt_s: longest interval one sample's rate is integrated over; a longer gap
        integrates only this much (the motion inside a gap is unknown).
    gravity_m_s2: local gravity.
    fusion: tuning of fused mode.
    """

    mode: str = "fused"
    align_window_s: float = 10.0
    rest_gyro_rad_s: float = 0.05
    rest_sigmas: float = 6.0
    rest_gyro_floor_rad_s: float = 0.002
    rest_accel_m_s2: float = 1.0
    min_rest_samples: int = 20
    use_mag: bool = True
    declination_rad: float = 0.0
    literal_tuning: str = "dynamic"
    rate_walk_rad_s_sqrt_s: float = kalman.DEFAULT_RATE_WALK_RAD_S_SQRT_S
    max_dt_s: float = 0.1
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    fusion: fusion.FusionParams = field(default_factory=fusion.FusionParams)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {self.mode!r}")
        if self.literal_tuning not in kalman.PAPER_TUNINGS:
            raise ValueError(f"literal_tuning must be one of {sorted(kalman.PAPER_TUNINGS)}")
        if self.align_window_s < 0 or self.max_dt_s <= 0:
            raise ValueError("align_window_s must be ≥ 0 and max_dt_s > 0")

    def designs(self, model: GyroModel) -> list[kalman.FilterDesign]:
        """The per-axis rate filters. In fused mode they only smooth the reported rates:
        their lag would cost attitude accuracy in fast motion, so fusion integrates the
        bias-corrected gyro itself."""
        if self.mode == "paper-literal":
            tuning = kalman.PAPER_TUNINGS[self.literal_tuning]
            return [kalman.paper_literal(a.ar, tuning) for a in model.axes]
        return [kalman.rate_augmented(a, self.rate_walk_rad_s_sqrt_s) for a in model.axes]


def rest_threshold(
    n: ArrayLike, sum_gyro: ArrayLike, sum_sq_gyro: ArrayLike, p: EstimatorParams
) -> NDArray[np.float64]:
    """Per-axis motion threshold (rad/s) after ``n`` window samples with these sums (…, 3).

    Shared by the online and batch paths so that both decide alike, bit for bit.
    """
    n = np.asarray(n, dtype=float)
    mean = np.asarray(sum_gyro) / n
    var = np.maximum(np.asarray(sum_sq_gyro) / n - mean * mean, 0.0)
    adaptive = np.minimum(p.rest_gyro_rad_s, np.maximum(p.rest_gyro_floor_rad_s, p.rest_sigmas * np.sqrt(var)))
    return np.where(n >= p.min_rest_samples, adaptive, p.rest_gyro_rad_s)


@dataclass(frozen=True)
class Estimate:
    """One output, for the sample stamped ``t_usec``. q_nb (4,); rates and bias (3,) rad/s."""

    t_usec: int
    q_nb: NDArray[np.float64]
    rate_rad_s: NDArray[np.float64]
    bias_rad_s: NDArray[np.float64]
    innovation_rad_s: NDArray[np.float64]
    aligned: bool


@dataclass(frozen=True)
class AlignmentSummary:
    """How the start-up window ended: after its full length, or early at motion."""

    alignment: alignment.Alignment
    samples: int
    ended_by_motion: bool
    bias_rad_s: NDArray[np.float64]
    bias_from_rest: bool


def _valid_mag(mag: NDArray[np.float64]) -> NDArray[np.bool_]:
    """A magnetometer sample is present when finite and nonzero (zeros mean "no compass")."""
    return np.all(np.isfinite(mag), axis=-1) & np.any(mag != 0.0, axis=-1)


class AttitudeEstimator:
    """Online estimator: feed samples in time order with :meth:`update`."""

    def __init__(self, params: EstimatorParams | None = None, model: GyroModel | None = None) -> None:
        self.params = params or EstimatorParams()
        self.model = model or GyroModel()
        self._filters = [kalman.AxisFilter(d) for d in self.params.designs(self.model)]
        self._t0: int | None = None
        self._t_prev: int | None = None
        self._n = 0
        self._sum_gyro = np.zeros(3)
        self._sum_sq_gyro = np.zeros(3)
        self._sum_accel = np.zeros(3)
        self._sum_mag = np.zeros(3)
        self._n_mag = 0
        self._ended_by_motion = False
        self.summary: AlignmentSummary | None = None
        self._q = quat.IDENTITY.copy()
        self._bias = self.model.bias_rad_s
        self._fusion: fusion.FusionFilter | None = None

    @property
    def aligned(self) -> bool:
        return self.summary is not None

    def _window_alignment(self) -> alignment.Alignment:
        mag = self._sum_mag / self._n_mag if (self.params.use_mag and self._n_mag) else None
        return alignment.align(self._sum_accel / self._n, mag, self.params.declination_rad)

    def _finish_alignment(self) -> None:
        from_rest = self._n >= self.params.min_rest_samples
        if from_rest:
            self._bias = self._sum_gyro / self._n
        al = self._window_alignment()
        self._q = al.q_nb.copy()
        self.summary = AlignmentSummary(al, self._n, self._ended_by_motion, self._bias.copy(), from_rest)
        if self.params.mode == "fused":
            mag = self._sum_mag / self._n_mag if (self.params.use_mag and self._n_mag) else None
            self._fusion = _start_fusion(self.params, self.summary, mag)

    def _moving(self, gyro: NDArray[np.float64], accel: NDArray[np.float64]) -> bool:
        p = self.params
        if abs(np.linalg.norm(accel) - p.gravity_m_s2) > p.rest_accel_m_s2:
            return True
        if self._n == 0:
            return False
        threshold = rest_threshold(self._n, self._sum_gyro, self._sum_sq_gyro, p)
        return bool(np.any(np.abs(gyro - self._sum_gyro / self._n) > threshold))

    def update(
        self, t_usec: int, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, mag_gauss: ArrayLike | None = None
    ) -> Estimate:
        """One IMU sample (body FRD, SI) stamped ``t_usec`` (µs, increasing)."""
        gyro = np.asarray(gyro_rad_s, dtype=float)
        accel = np.asarray(accel_m_s2, dtype=float)
        mag = np.zeros(3) if mag_gauss is None else np.asarray(mag_gauss, dtype=float)
        if self._t0 is None:
            self._t0 = t_usec
        innovation = np.zeros(3)
        if not self.aligned:
            in_window = (t_usec - self._t0) < self.params.align_window_s * 1e6
            if in_window and self._n > 0 and self._moving(gyro, accel):
                self._ended_by_motion = True
                in_window = False
            if in_window or self._n == 0:
                self._n += 1
                self._sum_gyro += gyro
                self._sum_sq_gyro += gyro * gyro
                self._sum_accel += accel
                if _valid_mag(mag):
                    self._sum_mag += mag
                    self._n_mag += 1
                self._t_prev = t_usec
                al = self._window_alignment()
                return Estimate(t_usec, al.q_nb, gyro - self._sum_gyro / self._n,
                                self._sum_gyro / self._n, innovation, False)
            self._finish_alignment()
        dt = min((t_usec - self._t_prev) * 1e-6, self.params.max_dt_s)
        self._t_prev = t_usec
        if self._fusion is not None:
            self._fusion.update(gyro, accel, mag if self.params.use_mag else None, dt)
            self._bias = np.array(self._fusion.bias)
            self._q = self._fusion.q_nb
        rate = np.array([f.step(z, dt) for f, z in zip(self._filters, gyro - self._bias, strict=True)])
        innovation = np.array([f.innovation for f in self._filters])
        if self._fusion is None:
            self._q = integration.step(self._q, rate, dt)
        return Estimate(t_usec, self._q.copy(), rate, self._bias.copy(), innovation, True)


def _start_fusion(p: EstimatorParams, summary: AlignmentSummary, mag_mean: NDArray[np.float64] | None
                  ) -> fusion.FusionFilter:
    """The fused filter, started from the window's alignment, bias and field."""
    f = fusion.FusionFilter(p.fusion, declination_rad=p.declination_rad, use_mag=p.use_mag)
    sigma = p.fusion.bias_sigma_rest_deg_s if summary.bias_from_rest else p.fusion.bias_sigma_init_deg_s
    f.start(summary.alignment.q_nb, summary.bias_rad_s, summary.alignment.has_heading,
            bias_sigma_rad_s=np.deg2rad(sigma), mag_ref_gauss=mag_mean)
    return f


def _run_fused(f: fusion.FusionFilter, gyro: NDArray[np.float64], accel: NDArray[np.float64],
               mag: NDArray[np.float64] | None, dt: NDArray[np.float64]
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The fused filter over arrays, compiled (:mod:`estimator.fusion_batch`): (q_nb (N, 4), bias (N, 3))."""
    return fusion_batch.run(f, gyro, accel, mag, dt)


def _running_alignment(accel_mean: NDArray[np.float64], mag_mean: NDArray[np.float64], has_mag: NDArray[np.bool_],
                       declination_rad: float) -> NDArray[np.float64]:
    """q_nb (N, 4) of :func:`alignment.align` for each row of the running means, vectorized.

    Row k is ``align(accel_mean[k], mag_mean[k] if has_mag[k] else None, declination)``: roll and
    pitch from the specific force (corrected eqs. 2–3), yaw from the tilt-compensated field
    (corrected eqs. 8–9) when the field is present and its horizontal part exceeds
    ``MIN_HORIZONTAL_FIELD_FRACTION`` of its norm, else 0. Rows that ``align`` would reject
    (non-finite or zero specific force) raise its ValueError.
    """
    f_norm = np.linalg.norm(accel_mean, axis=1)
    bad = ~np.all(np.isfinite(accel_mean), axis=1) | (f_norm == 0.0)
    if np.any(bad):
        alignment.align(accel_mean[int(np.argmax(bad))])  # raises the one-line error
    roll, pitch = alignment.roll_pitch_from_accel(accel_mean)
    m_norm = np.linalg.norm(mag_mean, axis=1)
    usable = has_mag & np.all(np.isfinite(mag_mean), axis=1) & (m_norm > 0.0)
    m_hx, m_hy = alignment.horizontal_field(mag_mean, roll, pitch)
    usable &= np.hypot(m_hx, m_hy) > alignment.MIN_HORIZONTAL_FIELD_FRACTION * m_norm
    yaw = np.where(usable, alignment.yaw_from_mag(mag_mean, roll, pitch, declination_rad), 0.0)
    return quat.normalize(quat.from_euler(roll, pitch, yaw))


@dataclass
class BatchResult:
    """Outputs for N samples: q_nb (N, 4), rates, innovations (N, 3) rad/s; ``aligned`` (N,) bool."""

    q_nb: NDArray[np.float64]
    rate_rad_s: NDArray[np.float64]
    innovation_rad_s: NDArray[np.float64]
    aligned: NDArray[np.bool_]
    bias_rad_s: NDArray[np.float64]
    summary: AlignmentSummary | None
    bias_per_sample_rad_s: NDArray[np.float64] | None = None  # (N, 3): the bias removed at each sample


def _window_end(t_usec: NDArray[np.int64], gyro: NDArray[np.float64], accel: NDArray[np.float64],
                p: EstimatorParams) -> tuple[int, bool]:
    """Index of the first sample after the alignment window, and whether motion ended it.

    Only the samples up to the first one past ``align_window_s`` are looked at (the window
    ends there at the latest), so the cost does not grow with the log.
    """
    limit = int(np.searchsorted(t_usec - t_usec[0], p.align_window_s * 1e6, side="left")) + 1  # t increasing
    t_usec, gyro, accel = t_usec[:limit], gyro[:limit], accel[:limit]
    n = t_usec.size
    in_time = (t_usec - t_usec[0]) < p.align_window_s * 1e6
    counts = np.arange(1, n + 1)[:, None]
    sums = np.cumsum(gyro, axis=0)
    prev_mean = sums / counts
    threshold = rest_threshold(counts, sums, np.cumsum(gyro * gyro, axis=0), p)
    moving = np.zeros(n, dtype=bool)
    moving[1:] = np.any(np.abs(gyro[1:] - prev_mean[:-1]) > threshold[:-1], axis=1)
    moving |= np.abs(np.linalg.norm(accel, axis=1) - p.gravity_m_s2) > p.rest_accel_m_s2
    moving[0] = False
    stop = ~in_time | moving
    stop[0] = False
    end = int(np.argmax(stop)) if np.any(stop) else n
    return end, bool(end < n and moving[end] and in_time[end])


def estimate_batch(
    t_usec: ArrayLike,
    gyro_rad_s: ArrayLike,
    accel_m_s2: ArrayLike,
    mag_gauss: ArrayLike | None = None,
    params: EstimatorParams | None = None,
    model: GyroModel | None = None,
) -> BatchResult:
    """The estimator over one continuous run: t (N,) µs increasing, gyro/accel/mag (N, 3) SI."""
    p = params or EstimatorParams()
    model = model or GyroModel()
    t = np.asarray(t_usec, dtype=np.int64)
    gyro = np.asarray(gyro_rad_s, dtype=float)
    accel = np.asarray(accel_m_s2, dtype=float)
    n = t.size
    mag = np.zeros((n, 3)) if mag_gauss is None else np.asarray(mag_gauss, dtype=float)
    q_out = np.empty((n, 4))
    rate_out = np.empty((n, 3))
    innov = np.zeros((n, 3))
    if n == 0:
        return BatchResult(q_out, rate_out, innov, np.zeros(0, bool), model.bias_rad_s, None, np.zeros((0, 3)))

    end, ended_by_motion = _window_end(t, gyro, accel, p)
    # Phase 1: the alignment of the samples so far, sample by sample (cumulative means).
    counts = np.arange(1, end + 1)[:, None]
    gyro_mean = np.cumsum(gyro[:end], axis=0) / counts
    accel_mean = np.cumsum(accel[:end], axis=0) / counts
    has_mag = _valid_mag(mag[:end]) & p.use_mag
    n_mag = np.cumsum(has_mag)
    mag_mean = np.cumsum(np.where(has_mag[:, None], mag[:end], 0.0), axis=0) / np.maximum(n_mag, 1)[:, None]
    q_out[:end] = _running_alignment(accel_mean, mag_mean, n_mag > 0, p.declination_rad)
    rate_out[:end] = gyro[:end] - gyro_mean
    aligned = np.arange(n) >= end
    if end == n:
        return BatchResult(q_out, rate_out, innov, aligned, gyro_mean[-1], None, gyro_mean)

    from_rest = end >= p.min_rest_samples
    bias = gyro_mean[-1] if from_rest else model.bias_rad_s
    al = alignment.align(accel_mean[-1], mag_mean[-1] if n_mag[-1] else None, p.declination_rad)
    summary = AlignmentSummary(al, end, ended_by_motion, bias.copy(), from_rest)

    dt = np.minimum(np.diff(t)[end - 1:] * 1e-6, p.max_dt_s)
    if p.mode == "fused":
        # Phase 2 (fused): the drift-corrected attitude; the rate filter smooths the output rates.
        f = _start_fusion(p, summary, mag_mean[-1] if n_mag[-1] else None)
        q_out[end:], bias_series = _run_fused(f, gyro[end:], accel[end:], mag[end:] if p.use_mag else None, dt)
        rate_out[end:], innov[end:] = kalman.run_batch(p.designs(model), gyro[end:] - bias_series, dt)
        return BatchResult(q_out, rate_out, innov, aligned, bias_series[-1], summary,
                           np.concatenate([gyro_mean, bias_series]))
    # Phase 2 (paper): filter the bias-corrected rates and integrate from the alignment.
    rates, innov[end:] = kalman.run_batch(p.designs(model), gyro[end:] - bias, dt)
    rate_out[end:] = rates
    q_out[end:] = integration_batch.integrate(al.q_nb, rates, dt)
    return BatchResult(q_out, rate_out, innov, aligned, bias, summary,
                       np.concatenate([gyro_mean, np.broadcast_to(bias, (n - end, 3))]))
