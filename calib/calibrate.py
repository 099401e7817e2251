"""The whole calibration of one IMU recording: rest segments → per-axis gyro model, Allan, accel, mag.

Pure computation over arrays (SI units, body frame): ``t_s`` (N,) seconds, ``gyro_rad_s``,
``accel_m_s2`` (N, 3), ``mag_gauss`` (N, 3) or None. Steps, per gyro axis (paper §2):

1. rest segments (:mod:`calib.segments`), found or given;
2. bias, trend and periodic lines removed (:mod:`calib.detrend`);
3. stationarity of the residual checked, ADF and KPSS (:func:`calib.fit.stationarity`) —
   a non-stationary verdict is reported in the result, not raised;
4. AR(p)+white fitted for p = 1…max_order, p chosen by AIC/BIC, φ by eq. 17 with the
   white-noise bias compensated, Q and R with standard errors (:mod:`calib.fit`);
5. whiteness of the model's innovations (Ljung–Box);
6. Allan deviation of the raw rate and its ARW / bias instability (:mod:`calib.allan`).

Then the accelerometer bias where the orientations make it identifiable, and the field
norm and inclination (:mod:`calib.sensors`). Bad data raise :class:`CalibrationError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import allan, fit, sensors
from calib.detrend import Cleaned, DetrendParams, clean_axis
from calib.errors import CalibrationError
from calib.segments import RestParams, RestSearch, find_rest, given_segments
from estimator.ar_model import GyroAxisModel
from estimator.attitude import GyroModel

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class CalibParams:
    """Settings of a calibration run; ``order`` None chooses it by ``criterion`` over 1…max_order."""

    rest: RestParams = field(default_factory=RestParams)
    detrend: DetrendParams = field(default_factory=DetrendParams)
    max_order: int = 6
    order: int | None = None
    criterion: str = "bic"
    alpha: float = 0.05
    ljung_box_lags: int = 20
    acf_lags: int = 40

    def __post_init__(self) -> None:
        if not 1 <= self.max_order <= 30:
            raise ValueError("max_order must be in 1..30")
        if self.order is not None and not 1 <= self.order <= self.max_order:
            raise ValueError(f"order must be in 1..max_order ({self.max_order})")
        if self.criterion not in ("aic", "bic"):
            raise ValueError("criterion must be 'aic' or 'bic'")


@dataclass(frozen=True, eq=False)
class AxisResult:
    """Everything fitted for one gyro axis."""

    axis: str
    cleaned: Cleaned
    stationarity: fit.Stationarity
    fit: fit.AxisFit
    whiteness: fit.Whiteness
    allan: allan.AllanCurve
    allan_read: allan.AllanReadOff
    acf: NDArray[np.float64]
    pacf: NDArray[np.float64]
    bias_stderr_rad_s: float  # √(S(0)/n): the long-run variance of the fitted model over the samples used

    def model(self) -> GyroAxisModel:
        """The calibration file's ``[gyro.<axis>]``."""
        f = self.fit
        return GyroAxisModel(bias_rad_s=self.cleaned.bias, ar=f.coeffs, noise_var=f.noise_var, meas_var=f.meas_var)


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """The calibration of one recording."""

    rate_hz: float
    n_samples: int
    span_s: float
    search: RestSearch
    axes: tuple[AxisResult, AxisResult, AxisResult]
    accel: sensors.AccelBias
    mag: sensors.MagField | None
    notes: tuple[str, ...]

    def gyro_model(self) -> GyroModel:
        return GyroModel(*(a.model() for a in self.axes))

    @property
    def samples_used(self) -> int:
        return sum(s.samples for s in self.search.segments)


def sample_rate_hz(t_s: ArrayLike) -> float:
    """The rate of the median sample interval."""
    t = np.asarray(t_s, dtype=float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if not dt > 0:
        raise CalibrationError("sample times do not increase")
    return 1.0 / dt


def calibrate(t_s: ArrayLike, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, mag_gauss: ArrayLike | None = None,
              params: CalibParams | None = None, ranges: list[tuple[float, float]] | None = None
              ) -> CalibrationResult:
    """Calibrate from a recording (module docstring). ``ranges``: segments given by hand (s, on ``t_s``)."""
    p = params or CalibParams()
    t = np.asarray(t_s, dtype=float)
    gyro = np.asarray(gyro_rad_s, dtype=float)
    accel = np.asarray(accel_m_s2, dtype=float)
    if t.ndim != 1 or gyro.shape != (t.size, 3) or accel.shape != (t.size, 3):
        raise ValueError("t_s must be (N,), gyro and accel (N, 3)")
    if t.size < 10:
        raise CalibrationError(f"only {t.size} IMU samples")
    if not np.any(gyro != 0.0):
        raise CalibrationError("the gyro reads all zeros: no gyro data to calibrate from")
    rate = sample_rate_hz(t)
    search = (given_segments(t, gyro, accel, ranges, p.rest) if ranges
              else find_rest(t, gyro, accel, p.rest))
    if not search.segments:
        th = search.thresholds
        failed = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in search.failed.items() if v)
        longest = max((b - a for a, b in search.skipped_short), default=0.0)
        raise CalibrationError(
            f"no stationary segment of at least {p.rest.min_segment_s:g} s "
            f"(windows failing: {failed or 'none'} of {len(search.windows)}; longest rest {longest:.1f} s; "
            f"gyro std limit {np.sqrt(max(th.gyro_var_max)):.2g} rad/s); try --segment START:END")
    segs = search.segments
    notes = []
    need = 2 * (2 * p.max_order + 1) + 8
    short = [s for s in segs if s.samples <= need]
    if short:
        raise CalibrationError(f"segment {short[0].t_start_s:.2f}–{short[0].t_end_s:.2f} s has only "
                               f"{short[0].samples} samples; AR up to order {p.max_order} needs more than {need}")
    for s in segs:
        if s.source == "given" and np.isfinite(s.rest_fraction) and s.rest_fraction < 0.9:
            notes.append(f"segment {s.t_start_s:.2f}–{s.t_end_s:.2f} s: only {100 * s.rest_fraction:.0f}% of "
                         "its windows pass the rest test (motion or vibration in it?)")
    t_segs = [t[s.start:s.stop] for s in segs]
    axes = []
    for j, name in enumerate(AXES):
        y_segs = [gyro[s.start:s.stop, j] for s in segs]
        if min(np.ptp(y) for y in y_segs) == 0.0:
            raise CalibrationError(f"gyro {name} is constant over a rest segment (quantized below its "
                                   "resolution?): no noise to model; use HIGHRES_IMU if the log has it")
        cleaned = clean_axis(t_segs, y_segs, rate, p.detrend)
        resid = list(cleaned.residual)
        st = fit.stationarity(resid, p.alpha)
        try:
            axis_fit = fit.fit_ar_white(resid, p.max_order, p.criterion, p.order)
        except CalibrationError as exc:
            raise CalibrationError(f"gyro {name}: {exc}") from exc
        innov = [fit.innovations(r, axis_fit.coeffs, axis_fit.noise_var, axis_fit.meas_var) for r in resid]
        white = fit.ljung_box(innov, p.ljung_box_lags, axis_fit.order, p.alpha)
        curve = allan.allan_deviation(y_segs, rate)
        rho, _ = fit.pooled_acf(resid, p.acf_lags)
        s0 = float(fit.model_spectrum(axis_fit.coeffs, axis_fit.noise_var, axis_fit.meas_var, [0.0])[0])
        axes.append(AxisResult(name, cleaned, st, axis_fit, white, curve, allan.read_off(curve), rho,
                               fit.pacf_from_acf(rho), float(np.sqrt(s0 / sum(r.size for r in resid)))))
        if not st.stationary:
            notes.append(f"gyro {name}: {st.verdict}")
        if axis_fit.order == p.max_order and p.order is None:
            notes.append(f"gyro {name}: the criterion chose the largest order allowed ({p.max_order}); "
                         "a low-pass filter in the autopilot colours the noise — try a larger --max-order")
        if not white.white:
            notes.append(f"gyro {name}: the innovations are not white (Ljung–Box p = {white.p_value:.2g})")
    weights = np.array([s.samples for s in segs], dtype=float)
    accel_means = np.array([accel[s.start:s.stop].mean(axis=0) for s in segs])
    accel_fit = sensors.accel_bias(accel_means, weights, p.rest.gravity_m_s2)
    mag = None
    if mag_gauss is not None:
        m = np.asarray(mag_gauss, dtype=float)
        mag_means = np.array([m[s.start:s.stop].mean(axis=0) for s in segs])
        if np.all(np.linalg.norm(mag_means, axis=1) > 0):
            mag = sensors.mag_field(accel_means, mag_means, weights)
    return CalibrationResult(rate, int(t.size), float(t[-1] - t[0]), search, tuple(axes),  # type: ignore[arg-type]
                             accel_fit, mag, tuple(notes))
