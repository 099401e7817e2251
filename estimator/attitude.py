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

:class:`AttitudeEstimator` keeps the state of one run and is fed in time order,
a sample at a time (``update``, for a live link) or a chunk at a time
(``update_batch``, for logs), in any mix: any split of a run gives the same
numbers. :func:`estimate_batch` is one ``update_batch`` over a whole run.

Two engines do phase 2; phase 1 is common to both. ``compiled`` (the default)
runs the numba kernels (:class:`kalman.BatchFilter`,
:class:`fusion_batch.FusionState`, :mod:`integration_batch`) on state arrays
that each call advances in place (under 10 µs a sample through ``update``,
well under 1 µs a sample in chunks). ``reference`` steps filterpy's
:class:`kalman.AxisFilter`, :meth:`fusion.FusionFilter.update` and
:func:`integration.step` sample by sample: the independent check (tests hold
the two to 1e-9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import (
    aided,
    aided_batch,
    alignment,
    fusion,
    fusion_batch,
    integration,
    integration_batch,
    kalman,
    smoother,
)
from estimator import quaternion as quat
from estimator.ar_model import GyroAxisModel
from estimator.gnss import GnssFixes

MODES = ("aided", "fused", "paper", "paper-literal")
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

    mode: "aided" (GNSS-aided error-state filter, :mod:`estimator.aided`; unaided until the
        first fix), "fused" (drift-free: the paper's start plus accelerometer and magnetometer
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
    declination_known: False when ``declination_rad`` is only a placeholder: aided mode then
        takes the declination from the World Magnetic Model at the first fix.
    decimal_year: the date for the World Magnetic Model when a fix carries none.
    literal_tuning: the paper's "static" or "dynamic" tuning for paper-literal.
    rate_walk_rad_s_sqrt_s: paper mode's random walk of the true rate.
    max_dt_s: longest interval one sample's rate is integrated over; a longer gap
        integrates only this much (the motion inside a gap is unknown).
    gravity_m_s2: local gravity.
    fusion: tuning of fused mode.
    aided: tuning of aided mode.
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
    declination_known: bool = True
    decimal_year: float | None = None
    literal_tuning: str = "dynamic"
    rate_walk_rad_s_sqrt_s: float = kalman.DEFAULT_RATE_WALK_RAD_S_SQRT_S
    max_dt_s: float = 0.1
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    fusion: fusion.FusionParams = field(default_factory=fusion.FusionParams)
    aided: aided.AidedParams = field(default_factory=aided.AidedParams)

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


@numba.njit(cache=True, nogil=True)
def _maximum(a, b):  # pragma: no cover - compiled
    """np.maximum of two floats (a NaN propagates)."""
    return a if (a >= b or a != a) else b


@numba.njit(cache=True, nogil=True)
def _minimum(a, b):  # pragma: no cover - compiled
    """np.minimum of two floats (a NaN propagates)."""
    return a if (a <= b or a != a) else b


@numba.njit(cache=True, nogil=True)
def _window_kernel(rel_us, gyro, accel, accel_norm, mag, use_mag, prm, n, sums, after):  # pragma: no cover
    """Phase 1's decisions and running sums over a chunk's rows, in order (see
    :meth:`AttitudeEstimator._window`). ``n`` samples are in the window so far, with ``sums``
    (13,) (layout ``_SUM_*``), which each row taken adds to in place; ``after[k]`` = the sums
    after row k; ``accel_norm`` (rows,) = ‖f‖ (numpy's, as the batch path always had). Returns
    (rows taken, whether motion ended the window); fewer rows taken than given means the next
    row ended it.

    Row k (after the run's first) ends the window when stamped ``rel_us[k] ≥ align_window_s``
    after the first, or moving: ``|‖f‖ − g| > rest_accel``, or on some axis
    ``|ω − m| > threshold`` with the window's mean m = Σω/n and

        threshold = min(rest_gyro, max(floor, rest_sigmas·√max(Σω²/n − m², 0)))   if n ≥ min_rest_samples
                  = rest_gyro                                                     otherwise.

    A field sample counts (in Σm and the field count) when the field is used and the sample is
    present: finite and nonzero (zeros mean "no compass").
    """
    window_us, rest_gyro, sigmas, floor, min_rest, gravity, rest_accel = (prm[0], prm[1], prm[2], prm[3], prm[4],
                                                                           prm[5], prm[6])
    for k in range(rel_us.size):
        if n > 0:
            moving = abs(accel_norm[k] - gravity) > rest_accel
            for i in range(3):
                mean = sums[i] / n
                threshold = rest_gyro
                if n >= min_rest:
                    sd = math.sqrt(_maximum(sums[3 + i] / n - mean * mean, 0.0))
                    threshold = _minimum(rest_gyro, _maximum(floor, sigmas * sd))
                if abs(gyro[k, i] - mean) > threshold:
                    moving = True
            in_time = rel_us[k] < window_us
            if moving or not in_time:
                return k, moving and in_time
        m0, m1, m2 = mag[k, 0], mag[k, 1], mag[k, 2]
        has_mag = (use_mag and math.isfinite(m0) and math.isfinite(m1) and math.isfinite(m2)
                   and (m0 != 0.0 or m1 != 0.0 or m2 != 0.0))
        for i in range(3):
            g = gyro[k, i]
            sums[i] += g
            sums[3 + i] += g * g
            sums[6 + i] += accel[k, i]
            sums[9 + i] += mag[k, i] if has_mag else 0.0  # (+ 0.0, as the batch path always did)
        sums[12] += 1.0 if has_mag else 0.0
        after[k, :] = sums
        n += 1
    return rel_us.size, False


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


ENGINES = ("compiled", "reference")


class AttitudeEstimator:
    """The estimator over one continuous run: feed it in time order with :meth:`update` (one
    sample) or :meth:`update_batch` (the next chunk), in any mix.

    engine: "compiled" (numba kernels) or "reference" (filterpy, pure-Python fusion).
    record_smoother: aided mode, compiled engine: record what the smoother's backward pass needs
    (:mod:`estimator.smoother`; :meth:`take_smoother_records`).
    """

    def __init__(self, params: EstimatorParams | None = None, model: GyroModel | None = None,
                 engine: str = "compiled", record_smoother: bool = False) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, not {engine!r}")
        if record_smoother and (engine != "compiled" or (params or EstimatorParams()).mode != "aided"):
            raise ValueError("the smoother records the compiled aided filter only")
        self.record_smoother = record_smoother
        self.params = p = params or EstimatorParams()
        self.model = model or GyroModel()
        self.engine = engine
        # Phase 1: the run's first stamp, the last one seen, and the window's sample count and sums
        # (layout: ``_SUM_*``; see :func:`_window_kernel`).
        self._t0: int | None = None
        self._t_prev: int | None = None
        self._n = 0
        self._sums = np.full(_SUM_SIZE, -0.0)  # −0.0 + x is x, bit for bit: sums as a cumulative sum from row 0
        self._window_prm = np.array([p.align_window_s * 1e6, p.rest_gyro_rad_s, p.rest_sigmas, p.rest_gyro_floor_rad_s,
                                     p.min_rest_samples, p.gravity_m_s2, p.rest_accel_m_s2], dtype=np.float64)
        self.summary: AlignmentSummary | None = None
        # Aided mode: receiver fixes not yet applied (arrival order), the place (lat°, lon°, alt m,
        # UTC µs) of the first usable fix that can be dated, and the declination in use (from the
        # World Magnetic Model there when not given).
        self._pending = GnssFixes.empty()
        self._place: tuple[float, float, float, int] | None = None
        self.declination_rad = p.declination_rad
        self._declination_sigma_rad = 0.0  # the model's error in a declination from it (1σ); 0: given
        self.gnss_fixes_during_alignment = 0
        # Phase 2, from the end of the window.
        self._phase2: _CompiledPhase2 | _ReferencePhase2 | None = None
        self._one = _OneSample()
        self._imu_delay_s = 0.0

    @property
    def aligned(self) -> bool:
        return self.summary is not None

    def set_imu_delay(self, delay_s: float) -> None:
        """How late the state from the gyro and accelerometer is against their stamps
        (``SensorDelays.gyro_s``: an autopilot's low-pass less half the interval of its point
        samples; 0 by default), which the magnetometer is not: aided mode compares the field with
        the heading the vehicle had at the state's instant (:meth:`aided.AidedFilter.set_imu_delay`).
        The other modes take no note of it."""
        self._imu_delay_s = float(delay_s)
        if isinstance(self._phase2, _AidedPhase2):
            self._phase2.set_imu_delay(self._imu_delay_s)

    @property
    def bias_rad_s(self) -> NDArray[np.float64]:
        """The latest gyro bias (3,) rad/s: phase 2's; the window's mean rate; or the prior."""
        if self._phase2 is not None:
            return self._phase2.bias_rad_s.copy()
        return self._sums[_SUM_GYRO] / self._n if self._n else self.model.bias_rad_s

    @property
    def current_declination_rad(self) -> float:
        """The declination in use now (aided mode takes it from the first fix when not given)."""
        if self.params.mode == "aided" and self._phase2 is not None:
            return self._phase2.declination_rad
        return self.declination_rad

    @property
    def declination_sigma_rad(self) -> float:
        """1σ of the declination in use (rad): the World Magnetic Model's own error where it came from
        the model at the first fix (:attr:`geomag.EarthField.declination_sigma_deg`), 0 where it was
        given. The aided filter starts its declination error there (:data:`aided.DECL`)."""
        if self.params.mode == "aided" and self._phase2 is not None:
            return self._phase2.declination_sigma_rad
        return self._declination_sigma_rad

    @property
    def declination_correction_rad(self) -> float:
        """How far east of the declination in use the aided filter has found the true one (rad;
        :data:`aided.DECL`): 0 where the declination was given, or before the aided filter."""
        if self.params.mode == "aided" and self._phase2 is not None:
            return self._phase2.declination_correction_rad
        return 0.0

    @property
    def gnss_counts(self) -> aided.AidedCounts | None:
        """What aided mode did with the receiver's fixes (None in the other modes)."""
        if self.params.mode != "aided":
            return None
        if self._phase2 is None:
            return aided.AidedCounts()
        return self._phase2.counts

    @property
    def gnss_learned_noise(self) -> aided.LearnedNoise | None:
        """The noise aided mode has learned from the log so far (None before its filter has
        started, and in the other modes)."""
        if self.params.mode != "aided" or self._phase2 is None:
            return None
        return self._phase2.learned_noise

    @property
    def fused_state(self) -> fusion_batch.FusionState | None:
        """Fused mode, compiled engine: the fused filter's state now (None before the window ends)."""
        phase2 = self._phase2
        return phase2._fusion if isinstance(phase2, _CompiledPhase2) else None

    def take_smoother_records(self, final: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The smoother's epochs and updates recorded since the last call (none before the aided
        filter starts); ``final``: the run ends here (see :meth:`aided_batch.AidedState.take_records`)."""
        aided_state = self._phase2._aided if isinstance(self._phase2, _AidedPhase2) else None
        if aided_state is None:
            return np.zeros((0, smoother.EPOCH_WIDTH)), np.zeros((0, smoother.UPDATE_WIDTH))
        return aided_state.take_records(final)

    def update(
        self, t_usec: int, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, mag_gauss: ArrayLike | None = None,
        gnss: GnssFixes | None = None,
    ) -> Estimate:
        """One IMU sample (body FRD, SI; field in any unit, None or zeros for none) stamped
        ``t_usec`` (µs, increasing): :meth:`update_batch` on a one-sample chunk, through
        preallocated one-row arrays (after the window straight to the phase-2 kernels).
        ``gnss``: receiver fixes that arrived since the previous sample (aided mode)."""
        self._receive(gnss)
        one = self._one
        one.gyro[0] = gyro_rad_s
        one.accel[0] = accel_m_s2
        if mag_gauss is None:
            one.mag.fill(0.0)
        else:
            one.mag[0] = mag_gauss
        if self._phase2 is None:
            one.t[0] = t_usec
            aligned = self._run(one.t, one.gyro, one.accel, one.mag, one.q, one.rate, one.innov, one.bias) == 0
        else:
            aligned = True
            one.dt[0] = min((t_usec - self._t_prev) * 1e-6, self.params.max_dt_s)
            self._t_prev = t_usec
            one.t[0] = t_usec
            self._phase2.run_into(one.t, one.gyro, one.accel, one.mag, one.dt, one.q, one.rate, one.innov, one.bias)
        return Estimate(t_usec, one.q[0].copy(), one.rate[0].copy(), one.bias[0].copy(), one.innov[0].copy(), aligned)

    def update_batch(self, t_usec: ArrayLike, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike,
                     mag_gauss: ArrayLike | None = None, gnss: GnssFixes | None = None,
                     fused: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None) -> BatchResult:
        """The next N ≥ 0 samples of the run: t (N,) µs increasing, gyro/accel/mag (N, 3) SI (the
        field in any unit, zeros for none). Returns their outputs; ``bias_rad_s`` is the latest
        bias, ``summary`` None while the window lasts. Any split of a run into chunks gives the
        same numbers, bit for bit.

        ``gnss``: receiver fixes in arrival order (aided mode; ignored otherwise), those that
        arrived up to this chunk's last sample (later ones wait for the samples of their time).
        Each is applied after the first sample stamped after its arrival: a fix that arrived
        after the sample stamped t (its arrival time is t) is news for the next one, as on a live link.

        ``fused``: fused mode, compiled engine: the attitude (N, 4) and bias (N, 3) an estimator of
        the same parameters gave for these very samples of the run before (``q_nb`` and
        ``bias_per_sample_rad_s``; the filter is deterministic), taken instead of running the fused
        filter again (a smoother's second pass); the rate filter still runs. Given for one chunk,
        they must be given for every later one: the fused filter's state has not moved."""
        self._receive(gnss)
        t = np.asarray(t_usec, dtype=np.int64).reshape(-1)
        n = t.size
        gyro = np.ascontiguousarray(gyro_rad_s, dtype=np.float64)
        accel = np.ascontiguousarray(accel_m_s2, dtype=np.float64)
        mag = np.zeros((n, 3)) if mag_gauss is None else np.ascontiguousarray(mag_gauss, dtype=np.float64)
        if gyro.shape != (n, 3) or accel.shape != (n, 3) or mag.shape != (n, 3):
            raise ValueError("gyro, accel and mag must be (N, 3) for N time stamps")
        if fused is not None:
            if self.params.mode != "fused" or self.engine != "compiled":
                raise ValueError("given fused outputs need fused mode on the compiled engine")
            if np.shape(fused[0]) != (n, 4) or np.shape(fused[1]) != (n, 3):
                raise ValueError("given fused outputs must be an attitude (N, 4) and a bias (N, 3)")
        q = np.empty((n, 4))
        rate = np.empty((n, 3))
        innov = np.empty((n, 3))
        bias = np.empty((n, 3))
        k = self._run(t, gyro, accel, mag, q, rate, innov, bias, fused)
        result = BatchResult(q, rate, innov, np.arange(n) >= k, self.bias_rad_s, self.summary, bias)
        if self.params.mode == "aided":
            result.vel_n_m_s = np.full((n, 3), np.nan)
            result.accel_bias_m_s2 = np.full((n, 3), np.nan)
            result.gnss_events = aided.GnssEvents.concatenate([])
            result.status = np.zeros(n, np.int8)
            result.attitude_cov = np.full((n, 6), np.nan)
            if k < n:
                result.vel_n_m_s[k:] = self._phase2.vel_n_m_s
                result.accel_bias_m_s2[k:] = self._phase2.accel_bias_m_s2
                result.status[k:] = self._phase2.status
                result.attitude_cov[k:] = self._phase2.attitude_cov
                result.gnss_events = self._phase2.events
        return result

    def _run(self, t: NDArray[np.int64], gyro: NDArray[np.float64], accel: NDArray[np.float64],
             mag: NDArray[np.float64], q: NDArray[np.float64], rate: NDArray[np.float64],
             innov: NDArray[np.float64], bias: NDArray[np.float64],
             fused: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None) -> int:
        """A chunk (C-contiguous rows) → its outputs, written in place; returns how many of its
        rows were in the alignment window (they come first). ``fused``: see :meth:`update_batch`."""
        k = self._window(t, gyro, accel, mag, q, rate, innov, bias) if self._phase2 is None and t.size else 0
        if k < t.size:  # phase 2 (the window ended before or inside this chunk)
            dt = np.minimum(np.diff(t[k:], prepend=self._t_prev) * 1e-6, self.params.max_dt_s)
            self._t_prev = int(t[-1])
            if fused is not None:
                q[k:], bias[k:] = fused[0][k:], fused[1][k:]
                self._phase2.rates_into(gyro[k:], dt, rate[k:], innov[k:], bias[k:])
            else:
                self._phase2.run_into(t[k:], gyro[k:], accel[k:], mag[k:], dt, q[k:], rate[k:], innov[k:], bias[k:])
        return k

    def _receive(self, gnss: GnssFixes | None) -> None:
        """Queue the fixes of an update (aided mode); a phase-2 engine takes them from the queue."""
        if gnss is None or not len(gnss) or self.params.mode != "aided":
            return
        if self._phase2 is not None:
            self._phase2.receive(gnss)
        else:
            self._pending = GnssFixes.concatenate([self._pending, gnss])

    def _window_fixes(self, t_last: int) -> int | None:
        """Fixes that arrived during the window (up to ``t_last``): the first usable one places the
        vehicle (the declination from the World Magnetic Model there, unless given); the rest are
        counted. Returns the arrival time of a fix that changed the declination, else None."""
        pend = self._pending
        n = int(np.searchsorted(pend.t_arrival_usec, t_last, side="left")) if len(pend) else 0
        if not n:
            return None
        changed = None
        if self._place is None:
            datable = pend.usable()[:n] & ((pend.utc_usec[:n] > 0) | (self.params.decimal_year is not None))
            usable = np.flatnonzero(datable)
            if usable.size:
                i = int(usable[0])
                self._place = (float(pend.lat_deg[i]), float(pend.lon_deg[i]), float(pend.alt_m[i]),
                               int(pend.utc_usec[i]))
                ef = aided.earth_field_at(self._place, self.params.decimal_year)
                if ef is not None and not self.params.declination_known:
                    self.declination_rad = math.radians(ef.declination_deg)
                    self._declination_sigma_rad = math.radians(ef.declination_sigma_deg)
                    changed = int(pend.t_arrival_usec[i])
        self.gnss_fixes_during_alignment += n
        self._pending = pend.take(slice(n, None))
        return changed

    def _window(self, t: NDArray[np.int64], gyro: NDArray[np.float64], accel: NDArray[np.float64],
                mag: NDArray[np.float64], q: NDArray[np.float64], rate: NDArray[np.float64],
                innov: NDArray[np.float64], bias: NDArray[np.float64]) -> int:
        """Phase 1 on a chunk's first rows: returns how many are in the window (and ends the window
        when a later row of the chunk ended it), writing their outputs.

        The window takes the run's first sample, then each sample stamped less than
        ``align_window_s`` after it until one is moving (the decisions and running sums:
        :func:`_window_kernel`, compiled; the sums add in one order however the run is split).
        The outputs are the alignment of the window's mean specific force and field so far
        (:func:`running_alignment`), rate = gyro − mean gyro, bias = mean gyro, innovation 0.
        Only rows up to the first ones past ``align_window_s`` (the latest end; t increasing)
        are looked at, so the cost does not grow with the chunk.
        """
        p = self.params
        if self._t0 is None:
            self._t0 = int(t[0])
        rel = t - self._t0
        # The first row past the window in time ends it, unless it is the run's first sample: then the next does.
        limit = min(int(np.searchsorted(rel, p.align_window_s * 1e6, side="left")) + 2, t.size)
        after = np.empty((limit, _SUM_SIZE))
        end, by_motion = _window_kernel(rel[:limit], gyro[:limit], accel[:limit], np.linalg.norm(accel[:limit], axis=1),
                                        mag[:limit], p.use_mag, self._window_prm, self._n, self._sums, after)
        if end:
            after, cnt = after[:end], self._n + np.arange(1.0, end + 1.0)[:, None]
            n_mag = after[:, _SUM_N_MAG]
            gyro_mean = after[:, _SUM_GYRO] / cnt
            mag_mean = after[:, _SUM_MAG] / np.maximum(n_mag, 1.0)[:, None]
            # Aided mode: the declination may come from a fix that arrived in the window, for the rows from it on.
            old_declination = self.declination_rad
            placed_at = self._window_fixes(int(t[end - 1])) if p.mode == "aided" else None
            cut = end if placed_at is None else int(np.searchsorted(t[:end], placed_at, side="right"))
            accel_mean, has = after[:, _SUM_ACCEL] / cnt, n_mag > 0
            q[:cut] = running_alignment(accel_mean[:cut], mag_mean[:cut], has[:cut], old_declination)
            if cut < end:
                q[cut:end] = running_alignment(accel_mean[cut:], mag_mean[cut:], has[cut:], self.declination_rad)
            np.subtract(gyro[:end], gyro_mean, out=rate[:end])
            bias[:end] = gyro_mean
            innov[:end] = 0.0
            self._n += end
            self._t_prev = int(t[end - 1])
        if end < limit:  # row ``end`` is past the window or moving
            self._finish_alignment(ended_by_motion=by_motion)
        return end

    def _finish_alignment(self, ended_by_motion: bool) -> None:
        """End the window: bias = its mean rate (from ``min_rest_samples`` on, else the prior),
        attitude = the alignment of its means; start phase 2 from them."""
        p = self.params
        n, sums = self._n, self._sums
        from_rest = n >= p.min_rest_samples
        bias = sums[_SUM_GYRO] / n if from_rest else self.model.bias_rad_s
        mag_mean = sums[_SUM_MAG] / sums[_SUM_N_MAG] if sums[_SUM_N_MAG] else None
        al = alignment.align(sums[_SUM_ACCEL] / n, mag_mean, self.declination_rad)
        self.summary = AlignmentSummary(al, n, ended_by_motion, bias.copy(), from_rest)
        if p.mode == "aided":
            self._phase2 = _AidedPhase2(p, self.model, self.summary, mag_mean, self.declination_rad,
                                        p.declination_known or self._place is not None, self._place, self.engine,
                                        self.record_smoother, self._declination_sigma_rad)
            self._phase2.set_imu_delay(self._imu_delay_s)
            self._phase2.receive(self._pending)
            self._pending = GnssFixes.empty()
            return
        phase2 = _CompiledPhase2 if self.engine == "compiled" else _ReferencePhase2
        self._phase2 = phase2(p, self.model, self.summary, mag_mean)


# The alignment window's sums: Σ gyro, Σ gyro², Σ specific force (3 each), Σ field, samples with a field.
_SUM_GYRO, _SUM_SQ_GYRO, _SUM_ACCEL, _SUM_MAG, _SUM_N_MAG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), 12
_SUM_SIZE = 13


class _OneSample:
    """Preallocated one-row arrays for :meth:`AttitudeEstimator.update`."""

    __slots__ = ("t", "gyro", "accel", "mag", "dt", "q", "rate", "innov", "bias")

    def __init__(self) -> None:
        self.t = np.zeros(1, dtype=np.int64)
        self.gyro, self.accel, self.mag = np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3))
        self.dt = np.zeros(1)
        self.q = np.zeros((1, 4))
        self.rate, self.innov, self.bias = np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3))


class _CompiledPhase2:
    """Phase 2 on the compiled kernels; the state (Kalman x, P; fused state or the paper-mode
    quaternion) lives in arrays that each call advances in place."""

    def __init__(self, p: EstimatorParams, model: GyroModel, summary: AlignmentSummary,
                 mag_mean: NDArray[np.float64] | None) -> None:
        self._kalman = kalman.BatchFilter(p.designs(model))
        self._fusion = fusion_batch.FusionState(_start_fusion(p, summary, mag_mean)) if p.mode == "fused" else None
        self._q = np.array(summary.alignment.q_nb, dtype=np.float64)
        self._bias = summary.bias_rad_s.copy()
        self._given_bias: NDArray[np.float64] | None = None  # the last bias of fused outputs given instead

    @property
    def bias_rad_s(self) -> NDArray[np.float64]:
        if self._given_bias is not None:
            return self._given_bias
        return self._fusion.bias if self._fusion is not None else self._bias

    def rates_into(self, gyro: NDArray[np.float64], dt: NDArray[np.float64], rate: NDArray[np.float64],
                   innov: NDArray[np.float64], bias: NDArray[np.float64]) -> None:
        """Fused mode with its attitude and ``bias`` (M, 3) given (not run): the rate filter only."""
        self._kalman.run_into(gyro - bias, dt, rate, innov)
        if dt.size:
            self._given_bias = bias[-1].copy()

    def run_into(self, t: NDArray[np.int64], gyro: NDArray[np.float64], accel: NDArray[np.float64],
                 mag: NDArray[np.float64], dt: NDArray[np.float64], q: NDArray[np.float64], rate: NDArray[np.float64],
                 innov: NDArray[np.float64], bias: NDArray[np.float64]) -> None:
        """M samples (C-contiguous rows) → q_nb (M, 4), filtered rate, innovation, bias (M, 3), in place."""
        if self._given_bias is not None:
            raise ValueError("this estimator's fused outputs were given before: its filter has no state to go on from")
        if self._fusion is not None:
            # Fused: the drift-corrected attitude; the rate filter smooths the output rates.
            self._fusion.run_into(gyro, accel, mag, dt, q, bias)
            self._kalman.run_into(gyro - bias, dt, rate, innov)
            return
        # Paper: filter the bias-corrected rates and integrate from the alignment.
        bias[:] = self._bias
        self._kalman.run_into(gyro - self._bias, dt, rate, innov)
        if dt.size:
            integration_batch.integrate_into(self._q, rate, dt, q)
            self._q[:] = q[-1]


class _ReferencePhase2:
    """Phase 2 sample by sample on the reference implementations: filterpy's
    :class:`kalman.AxisFilter` per axis, :meth:`fusion.FusionFilter.update`, :func:`integration.step`."""

    def __init__(self, p: EstimatorParams, model: GyroModel, summary: AlignmentSummary,
                 mag_mean: NDArray[np.float64] | None) -> None:
        self._filters = [kalman.AxisFilter(d) for d in p.designs(model)]
        self._fusion = _start_fusion(p, summary, mag_mean) if p.mode == "fused" else None
        self._use_mag = p.use_mag
        self._q = summary.alignment.q_nb.copy()
        self.bias_rad_s = summary.bias_rad_s.copy()

    def run_into(self, t: NDArray[np.int64], gyro: NDArray[np.float64], accel: NDArray[np.float64],
                 mag: NDArray[np.float64], dt: NDArray[np.float64], q: NDArray[np.float64], rate: NDArray[np.float64],
                 innov: NDArray[np.float64], bias: NDArray[np.float64]) -> None:
        for k in range(dt.size):
            dt_s = float(dt[k])
            if self._fusion is not None:
                self._fusion.update(gyro[k], accel[k], mag[k] if self._use_mag else None, dt_s)
                self.bias_rad_s = np.array(self._fusion.bias)
                self._q = self._fusion.q_nb
            rate[k] = [f.step(z, dt_s) for f, z in zip(self._filters, gyro[k] - self.bias_rad_s, strict=True)]
            innov[k] = [f.innovation for f in self._filters]
            if self._fusion is None:
                self._q = integration.step(self._q, rate[k], dt_s)
            q[k] = self._q
            bias[k] = self.bias_rad_s


class _AidedPhase2:
    """Aided phase 2: the fused filter until the first usable fix has arrived, then the GNSS-aided
    filter (:mod:`estimator.aided`), started from the fused state — its attitude, gyro bias and
    the bias covariance — after the first sample stamped after that fix's arrival; the
    fixes received so far go to it then. Without a fix the output is fused mode's, bit for bit.
    The output rates go through the per-axis rate filters, as in fused mode.

    engine "compiled": :class:`fusion_batch.FusionState`, :class:`aided_batch.AidedState`, the
    batch rate filter; "reference": :class:`fusion.FusionFilter`, :class:`aided.AidedFilter`,
    filterpy per axis, sample by sample.
    """

    def __init__(self, p: EstimatorParams, model: GyroModel, summary: AlignmentSummary,
                 mag_mean: NDArray[np.float64] | None, declination_rad: float, declination_known: bool,
                 place: tuple[float, float, float, int] | None, engine: str, record: bool = False,
                 declination_sigma_rad: float = 0.0) -> None:
        self._p = p
        self._record = record
        self._compiled = engine == "compiled"
        f = _start_fusion(p, summary, mag_mean, declination_rad)
        self._fusion: fusion.FusionFilter | fusion_batch.FusionState = (fusion_batch.FusionState(f) if self._compiled
                                                                         else f)
        if self._compiled:
            self._kalman = kalman.BatchFilter(p.designs(model))
        else:
            self._filters = [kalman.AxisFilter(d) for d in p.designs(model)]
        self._declination = declination_rad
        self._declination_known = declination_known
        self._declination_sigma = declination_sigma_rad
        self._place = place
        self._bias_from_rest = summary.bias_from_rest
        al = summary.alignment
        self._mag_norm_dip = (aided.field_norm_dip(quat.rotate(al.q_nb, mag_mean))
                              if mag_mean is not None and np.any(mag_mean) else None)
        self._aided: aided.AidedFilter | aided_batch.AidedState | None = None
        self._imu_delay_s = 0.0
        self._pending: list[GnssFixes] = []  # fixes received while fused, from the first usable one on
        self._no_fix_while_fused = 0
        self._alignment_at_rest = summary.bias_from_rest and not summary.ended_by_motion
        self._t_first: int | None = None  # the stamp of phase 2's first sample
        # The last run_into's extra outputs: velocity, accelerometer bias (M, 3; NaN while fused), the
        # status (M,; aided.status, 0 while fused), the attitude covariance (M, 6; aided.ATTITUDE_COV,
        # NaN while fused), fix events.
        self.vel_n_m_s = np.zeros((0, 3))
        self.accel_bias_m_s2 = np.zeros((0, 3))
        self.status = np.zeros(0, np.int8)
        self.attitude_cov = np.zeros((0, 6))
        self.events = aided.GnssEvents.concatenate([])

    @property
    def bias_rad_s(self) -> NDArray[np.float64]:
        if self._aided is not None:
            return self._aided.bias_rad_s if self._compiled else self._aided.bg.copy()
        return np.array(self._fusion.bias, dtype=np.float64)

    @property
    def learned_noise(self) -> aided.LearnedNoise | None:
        return None if self._aided is None else self._aided.learned_noise

    @property
    def counts(self) -> aided.AidedCounts:
        counts = aided.AidedCounts() if self._aided is None else self._aided.counts
        counts.fixes_no_fix += self._no_fix_while_fused
        return counts

    @property
    def declination_rad(self) -> float:
        if self._aided is None:
            return self._declination
        return self._aided.declination_rad if self._compiled else self._aided.declination

    @property
    def declination_sigma_rad(self) -> float:
        return self._declination_sigma if self._aided is None else self._aided.declination_sigma

    @property
    def declination_correction_rad(self) -> float:
        return 0.0 if self._aided is None else self._aided.declination_correction

    def set_imu_delay(self, delay_s: float) -> None:
        """As :meth:`AttitudeEstimator.set_imu_delay`: now, or when the aided filter starts."""
        self._imu_delay_s = float(delay_s)
        if self._aided is not None:
            self._aided.set_imu_delay(delay_s)

    def receive(self, gnss: GnssFixes) -> None:
        if not len(gnss):
            return
        if self._aided is None:
            if not self._pending:  # only from the first usable fix on: a receiver without a fix costs nothing
                usable = np.flatnonzero(gnss.usable())
                first = int(usable[0]) if usable.size else len(gnss)
                self._no_fix_while_fused += first
                gnss = gnss.take(slice(first, None))
                if not len(gnss):
                    return
            self._pending.append(gnss)
        elif self._compiled:
            self._aided.receive(gnss)
        else:
            self._pending.append(gnss)

    def run_into(self, t: NDArray[np.int64], gyro: NDArray[np.float64], accel: NDArray[np.float64],
                 mag: NDArray[np.float64], dt: NDArray[np.float64], q: NDArray[np.float64], rate: NDArray[np.float64],
                 innov: NDArray[np.float64], bias: NDArray[np.float64]) -> None:
        n = t.size
        k = 0
        self.vel_n_m_s = vel = np.full((n, 3), np.nan)
        self.accel_bias_m_s2 = ba = np.full((n, 3), np.nan)
        self.status = st = np.zeros(n, np.int8)  # aided.status; 0 while the fused filter runs
        self.attitude_cov = cov = np.full((n, 6), np.nan)
        events = []
        if self._t_first is None and n:
            self._t_first = int(t[0])
        if self._aided is None:
            cut = self._handover_row(t)
            k = min(cut + 1, n)
            self._run_fused(gyro[:k], accel[:k], mag[:k], dt[:k], q[:k], bias[:k])
            if cut < n:
                self._hand_over(int(t[cut]), q[cut], bias[cut])
        if k < n:
            events.append(self._run_aided(t[k:], gyro[k:], accel[k:], mag[k:], dt[k:], q[k:], bias[k:], vel[k:],
                                          ba[k:], st[k:], cov[k:]))
        self.events = aided.GnssEvents.concatenate(events)
        if self._compiled:
            self._kalman.run_into(gyro - bias, dt, rate, innov)
        else:
            for i in range(n):
                rate[i] = [a.step(z, float(dt[i])) for a, z in zip(self._filters, gyro[i] - bias[i], strict=True)]
                innov[i] = [a.innovation for a in self._filters]

    def _handover_row(self, t: NDArray[np.int64]) -> int:
        """The first row stamped after the arrival of the first usable fix received (t.size: none);
        the pending fixes start with it."""
        if not self._pending:
            return t.size
        return int(np.searchsorted(t, self._pending[0].t_arrival_usec[0], side="right"))

    def _run_fused(self, gyro, accel, mag, dt, q, bias) -> None:
        if not dt.size:
            return
        f = self._fusion
        if self._compiled:
            f.run_into(gyro, accel, mag, dt, q, bias)
            return
        use_mag = self._p.use_mag
        for i in range(dt.size):
            f.update(gyro[i], accel[i], mag[i] if use_mag else None, float(dt[i]))
            q[i] = f.q_nb
            bias[i] = f.bias

    def _hand_over(self, t_usec: int, q_nb: NDArray[np.float64], bias_rad_s: NDArray[np.float64]) -> None:
        """Start the aided filter from the fused state after the sample stamped ``t_usec``."""
        p = self._p
        f = self._fusion
        bias_cov = np.array(f.p if self._compiled else f.bias_p, dtype=np.float64)
        heading_known = bool(f.scal[2]) if self._compiled else f.heading_known
        # At rest: the fused filter's rest detector says so, or it has seen rest on every sample
        # since an alignment at rest, too few yet to say so itself.
        rest_s = f.scal[1] if self._compiled else f.rest_time
        elapsed_s = (t_usec - self._t_first) * 1e-6
        at_rest = rest_s >= min(p.fusion.rest_min_s, elapsed_s) and (elapsed_s >= p.fusion.rest_min_s
                                                                       or self._alignment_at_rest)
        start = aided.Start(q_nb.copy(), bias_rad_s.copy(), heading_known, self._bias_from_rest, self._mag_norm_dip,
                            self._declination, self._declination_known, self._declination_sigma, bias_cov,
                            bool(at_rest))
        if self._compiled:
            self._aided = aided_batch.AidedState(p.aided, p.use_mag, p.gravity_m_s2, p.decimal_year, start, t_usec)
            if self._record:
                self._aided.record()
        else:
            self._aided = aided.AidedFilter(p.aided, p.use_mag, p.gravity_m_s2, p.decimal_year)
            self._aided.start(start, t_usec)
        self._aided.set_imu_delay(self._imu_delay_s)
        if self._place is not None:
            self._aided.place(*self._place)
        if self._compiled:
            for part in self._pending:
                self._aided.receive(part)
            self._pending = []

    def _run_aided(self, t, gyro, accel, mag, dt, q, bias, vel, ba, st, cov) -> aided.GnssEvents:
        if self._compiled:
            return self._aided.run_into(t, gyro, accel, mag, dt, q, bias, vel, ba, st, cov)
        f = self._aided
        fixes = GnssFixes.concatenate(self._pending)
        records = []
        use_mag = self._p.use_mag
        for i in range(dt.size):
            f.update(int(t[i]), gyro[i], accel[i], mag[i] if use_mag else None, float(dt[i]))
            while len(records) < len(fixes) and fixes.t_arrival_usec[len(records)] < t[i]:
                records.append(f.fix(fixes, len(records)))
            q[i], bias[i], vel[i], ba[i], st[i] = f.q, f.bg, f.v, f.ba, f.status
            cov[i] = aided.attitude_cov(f.P)
        j = len(records)
        self._pending = [fixes.take(slice(j, None))] if j < len(fixes) else []
        return aided.GnssEvents.of(fixes.take(slice(0, j)), np.array(records).reshape(-1, aided.FIX_RECORD))


def _start_fusion(p: EstimatorParams, summary: AlignmentSummary, mag_mean: NDArray[np.float64] | None,
                  declination_rad: float | None = None) -> fusion.FusionFilter:
    """The fused filter, started from the window's alignment, bias and field (declination: the
    parameter's unless given)."""
    f = fusion.FusionFilter(p.fusion, declination_rad=p.declination_rad if declination_rad is None else declination_rad,
                            use_mag=p.use_mag)
    sigma = p.fusion.bias_sigma_rest_deg_s if summary.bias_from_rest else p.fusion.bias_sigma_init_deg_s
    f.start(summary.alignment.q_nb, summary.bias_rad_s, summary.alignment.has_heading,
            bias_sigma_rad_s=np.deg2rad(sigma), mag_ref_gauss=mag_mean)
    return f


def running_alignment(accel_mean: NDArray[np.float64], mag_mean: NDArray[np.float64], has_mag: NDArray[np.bool_],
                       declination_rad: float) -> NDArray[np.float64]:
    """q_nb (N, 4) of :func:`alignment.align` for each row of the running means, vectorized.

    Row k is ``align(accel_mean[k], mag_mean[k] if has_mag[k] else None, declination)``: roll and
    pitch from the specific force (corrected eqs. 2–3), yaw from the tilt-compensated field
    (corrected eqs. 8–9) when the field is present and its horizontal part exceeds
    ``MIN_HORIZONTAL_FIELD_FRACTION`` of its norm, else 0. Rows that ``align`` would reject
    (non-finite or zero specific force) raise its ValueError.
    """
    f_norm = np.linalg.norm(accel_mean, axis=1)
    if not (np.isfinite(accel_mean).all() and f_norm.all()):
        bad = ~np.all(np.isfinite(accel_mean), axis=1) | (f_norm == 0.0)
        alignment.align(accel_mean[int(np.argmax(bad))])  # raises the one-line error
    roll, pitch = alignment.roll_pitch_from_accel(accel_mean)
    m_norm = np.linalg.norm(mag_mean, axis=1)
    usable = has_mag & np.all(np.isfinite(mag_mean), axis=1) & (m_norm > 0.0)
    m_hx, m_hy = alignment.horizontal_field(mag_mean, roll, pitch)
    usable &= np.hypot(m_hx, m_hy) > alignment.MIN_HORIZONTAL_FIELD_FRACTION * m_norm
    yaw = np.where(usable, quat.wrap_angle(np.arctan2(-m_hy, m_hx) + declination_rad), 0.0)  # yaw_from_mag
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
    # Aided mode (None in the others): velocity NED (m/s) and accelerometer bias (m/s²) after each
    # sample (N, 3; NaN while the fused filter runs, before the first fix), and the fixes the update took.
    vel_n_m_s: NDArray[np.float64] | None = None
    accel_bias_m_s2: NDArray[np.float64] | None = None
    gnss_events: aided.GnssEvents | None = None
    status: NDArray[np.int8] | None = None  # (N,) aided.status: GNSS aiding, the magnetometer's verdict
    # (N, 6) the attitude error's covariance (aided.ATTITUDE_COV; rad², NED), NaN while fused
    attitude_cov: NDArray[np.float64] | None = None


def estimate_batch(
    t_usec: ArrayLike,
    gyro_rad_s: ArrayLike,
    accel_m_s2: ArrayLike,
    mag_gauss: ArrayLike | None = None,
    params: EstimatorParams | None = None,
    model: GyroModel | None = None,
) -> BatchResult:
    """The estimator over one continuous run: t (N,) µs increasing, gyro/accel/mag (N, 3) SI."""
    return AttitudeEstimator(params, model).update_batch(t_usec, gyro_rad_s, accel_m_s2, mag_gauss)
