"""GNSS-aided attitude (SPEC §2.7, mode ``aided``): a loosely coupled error-state Kalman filter.

A multicopter's accelerometer measures its own acceleration plus gravity, so no
accelerometer-only "down" survives turns and velocity changes. With the receiver's velocity
and position the two separate: the strapdown navigation (attitude, velocity, position)
predicts where the vehicle goes, and every fix corrects the whole state through the
correlations a tilt error builds up (a tilt δθ makes the velocity drift at g·δθ).

Nominal state: q_nb (body FRD → NED), v_n (m/s), p_n (m, north-east-down of the first fix),
gyro bias b_g (rad/s) and its rate of change ḃ_g (rad/s²), accelerometer bias b_a (m/s²), the
magnetometer's residual hard-iron offset b_m (body FRD, as a fraction of the reference field's
norm) and the declination's error d (rad: the true declination less the one in use). Error state
(22,), in this order:

    δx = [δθ (3, NED), δv (3), δp (3), δb_g (3), δb_a (3), δb_m (3), δḃ_g (3), δd],   R_true = (I + [δθ]×)·R_nb

(a "global" attitude error, Groves 2013 §14.2; Solà 2017 §7). Continuous error dynamics:

    δθ' = −R_nb·δb_g − R_nb·n_g
    δv' = −[R_nb·f_b]×·δθ − R_nb·δb_a − R_nb·n_a
    δp' = δv,   δb_g' = δḃ_g + n_bg,   δḃ_g' = n_ḃg,   δb_a' = n_ba,   δb_m' = n_bm,   δd' = 0

A gyro's bias moves mostly with its temperature, smoothly, for minutes after power-on and as the
motors warm the board: a drift at a rate that itself changes slowly. ḃ_g carries that rate (the
nominal bias moves by it every sample), so the random walk n_bg is left with what is not smooth.

The nominal state moves with every IMU sample (exact quaternion exponential, trapezoidal
velocity and position); the covariance moves once per *epoch* (``cov_epoch_s``, and always
before a measurement) on the accumulated Δt and NED velocity increment — as EKF3 predicts on
accumulated delta angles and velocities — first order: Φ = I + F·T (:func:`transition`) with
F_vθ·T = −[Δv_n]×, and Q = diag(λ·σ_g², λ·σ_a², 0, μ·σ_bg², σ_ba², σ_bm², σ_ḃg²)·T, λ the IMU white noise
scale and μ the gyro bias walk's, both learned from the log by maximum likelihood
(``AidedParams.process_noise_window_s``).

Measurements, each as sequential scalar updates (diagonal R), Joseph form:

* **GNSS position and velocity**: z = fix − state *at the fix's sample time* (a short history
  of the nominal state is kept, ``max_fix_age_s``): a receiver's solution is 0.1–0.3 s old
  when it arrives, and comparing it with the current state would read every acceleration as
  a tilt. H selects δp / δv (the error is taken as unchanged over the delay). The velocity's
  R is learned from successive fixes (``AidedParams.gnss_vel_noise_window_s``). A fix is gated
  component-wise at ``gnss_gate_sigmas``; a position rejected for ``gnss_reset_s`` in a row
  resets the position to the receiver's (a receiver that re-initialized).
* **Magnetometer heading**: the field, less the offset, rotated into NED with the current
  attitude should point at the declination: m_n = R_nb·(m_b − |m_ref|·b_m),
  z = wrap(declination + d − atan2(m_n,y, m_n,x) + ω_h·(τ_m + t_h − τ_imu)), the heading when the field
  was measured (τ_m the compass's own lag, learned; t_h how long the field has been given
  unchanged; τ_imu how late the state is; ω_h the field's heading rate, h_θ·ω_n: see
  ``AidedParams.mag_lag_s``). H on δθ
  is e_z and the tilt's share, −m_n,z·(m_n,x, m_n,y)/(m_n,x² + m_n,y²) on δθ_x, δθ_y: the field
  dips (65° at mid latitudes), and a tilt about the horizontal turns its vertical part into the
  heading, tan(dip) ≈ 2 times the tilt; on δb_m, the heading's change with the offset:
  −|m_ref|·(m_n,x·R_nb[1, :] − m_n,y·R_nb[0, :]) / (m_n,x² + m_n,y²); on δd, −1. A declination from
  the World Magnetic Model is off by the crustal field the model leaves out (its report's 1σ, 0.3–0.4°
  at mid latitudes: ``geomag.EarthField.declination_sigma_deg``): d starts there with that variance,
  and the receiver's accelerations, which measure true heading, tell it from the compass's as the
  vehicle manoeuvres (P's δθ_z then carries what they have not told). A given declination is exact:
  δd's variance stays 0. A calibrated
  compass keeps an offset of a percent or two of the field, a heading error of a degree or more
  that turns with the vehicle (it is fixed in the body); turns and the receiver's accelerations
  tell it from the heading. Used at
  ``mag_rate_hz``, when the field's norm and dip match the reference (norm learned at the
  start, dip from the World Magnetic Model once a fix has placed the vehicle) and the
  innovation passes its gate.
* **Unaided** (after ``gnss_timeout_s`` without an accepted fix; the estimator runs the
  ``fused`` filter before the first fix and starts this one from it):
  velocity and position are frozen and decoupled, and once per epoch the mean specific force
  measures the tilt as an attitude-and-heading filter would: z = (−g_n − f̄_n)_xy =
  (−[f̄_n]×·δθ − R_nb·δb_a)_xy. When a fix returns, velocity and position restart from it.

:class:`AidedFilter` is the reference form (numpy, one sample at a time): the independent
check of the compiled engine (:mod:`estimator.aided_batch`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import gnss as gnss_mod
from estimator import quaternion as quat

DEG = math.pi / 180.0
DEG_S_PER_MIN = DEG / 60.0  # one °/s per minute in rad/s² (the gyro bias rate's unit in AidedParams)
N_STATES = 22
HISTORY_MAX = 4096  # samples of state history at most (the compiled engine's ring)
LEARN_STEP_MAX_S = 1.0  # the noise learns from at most this much time per fix (a gap is no information)
N_SCALES = 2  # the learned process noise scales θ = (ln λ, ln μ): the IMU white noise's, the gyro bias walk's
PRIOR_INFO = 1.0  # the information on each θ_j before the first fix (1/ln-units²)
SCALE_STEP_MAX = 0.5  # the largest change of a θ_j one fix may make
XI_COMPASS = N_SCALES + 2  # ξ's row by the compass's lag τ_m (after the two receivers')
MAG_HOLD_MAX_S = 0.25  # a field held longer than this counts as this old (a compass that reads the same, at rest)
LAG_STEP_MAX_S = 0.01  # the largest change of a learned lag (a receiver's, the compass's) one measurement may make
TH, VEL, POS, BG, BA, BM, RG = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18),
                                slice(18, 21))
DECL = 21  # the declination's error δd


@dataclass(frozen=True)
class AidedParams:
    """Tuning of ``aided`` mode; one set for every vehicle and log. SI units unless named.

    gyro_noise_rad_s_sqrt_hz, accel_noise_m_s2_sqrt_hz: white noise densities of the rate and
        the specific force as the filter models them (vibration and unmodelled errors
        included, so well above a datasheet's).
    gyro_bias_walk_rad_s_sqrt_s, accel_bias_walk_m_s2_sqrt_s: random walk of the biases.
    gyro_bias_rate_sigma_deg_s_min, gyro_bias_rate_walk_rad_s2_sqrt_s, gyro_bias_rate_clip_deg_s_min:
        the gyro bias's rate of change ḃ_g (a thermal drift): 1σ at the start (°/s per minute;
        0.1: a MEMS gyro's 0.01–0.05 °/s per °C as its board warms by a few °C a minute), its
        random walk (rad/s²/√s: a warm-up that slows over minutes), and its bound (°/s per minute).
    cov_epoch_s: longest interval between covariance predictions.
    tilt_sigma_init_deg, yaw_sigma_init_deg: 1σ of the alignment's attitude (yaw without a
        magnetometer: ``yaw_sigma_no_heading_deg``). A start at rest (the fused filter it starts
        from at rest, ``Start.at_rest``) knows its tilt better: there the tilt is the
        accelerometer's, so its error is the horizontal accelerometer bias over g, δθ_x =
        (R_nb·b_a)_y/g, δθ_y = −(R_nb·b_a)_x/g, and P starts with that tilt variance and its
        correlation with the bias state (``accel_bias_sigma_m_s2``), plus
        ``tilt_sigma_rest_deg`` of the filter's own (its noise and vibration on the ground).
    gyro_bias_sigma_rest_deg_s / _init_deg_s: 1σ of the start-up bias from a rest window / a prior.
    accel_bias_sigma_m_s2: 1σ of the accelerometer bias at the start; ``accel_bias_clip_m_s2``
        and ``gyro_bias_clip_deg_s`` bound the estimates.
    mag_offset_sigma, mag_offset_walk_sqrt_s, mag_offset_clip: the magnetometer's residual offset
        as a fraction of the field's norm: 1σ at the start, random walk, bound.
    declination_sigma_scale, declination_error_clip_deg: the declination's error d starts with the
        World Magnetic Model's own 1σ there times this (0: the model's declination taken as exact),
        at most the bound, which also bounds d.
    gnss_pos_sigma_floor_m / _default_m, gnss_alt_sigma_floor_m / _default_m,
    gnss_vel_sigma_floor_m_s / _default_m_s: 1σ of a fix's horizontal position, altitude and
        velocity: the receiver's reported accuracy when it gives one, never below the floor;
        the default when it gives none. ``gnss_vel_d_extra_sigma_m_s`` is added (in quadrature)
        to a receiver's vertical velocity.
    gnss_gate_sigmas: innovation gate (each component, in σ of the innovation).
    gnss_reset_s: a position rejected this long in a row resets the position to the fix.
    gnss_timeout_s: without an accepted fix this long, the filter goes unaided.
    max_fix_age_s: the state history kept for late fixes; an older fix is dropped as stale.
    mag_rate_hz: heading updates per second at most.
    mag_heading_sigma_deg, mag_heading_sigma_min_deg, mag_noise_window_s: 1σ of one heading
        measurement: learned from the heading innovations ν as the filter goes (covariance
        matching, Mehra 1970; Mohamed & Schwarz 1999): R̂ = ⟨ν² − H·P·Hᵀ⟩, the mean over about
        ``mag_noise_window_s`` of updates (an exponential window; each ν² at most
        ``mag_gate_sigmas`` times the largest σ, squared), bounded to [min, max]², starting at the
        largest. A clean compass earns its weight; a disturbed one (its innovations large, gated
        ones too) keeps the cautious 10°. In quadrature the field's heading rate ω_h (below)
        times the field's age beyond what is known of it below: ``mag_age_s``, its spread (a
        compass's own timing, which varies), and a learned τ_m's own 1σ.
    mag_lag_s, mag_lag_sigma_s, mag_lag_max_s: how much older the field is than the sample it is
        first given with, τ_m — a compass's own filtering and bus: ArduPilot SITL's field is 50 ms
        old in both its telemetry and its onboard log (bench/compass_lag.py measures it against the
        simulator's truth), and EKF3 assumes 60 ms for any compass. A stream that carries a slower
        compass repeats its field over several samples (a 10 Hz MAG held over 40 samples of a
        400 Hz DataFlash log, HIGHRES_IMU over 20), and the filter notes when it changes: a field
        given t_h ago and not since is t_h older again (at most ``MAG_HOLD_MAX_S``). The IMU is
        late too, by its low-pass (:meth:`AidedFilter.set_imu_delay`), and the state with it, so
        the field is compared with the heading τ_m + t_h − that delay before the state's: ν gains
        ω_h·(τ_m + t_h − delay). ω_h = h_θ·ω_n,
        the heading row's attitude part (below) times the vehicle's rate (NED): how fast the
        rotation moves the field's heading — the turn rate about the vertical, and, through the
        tilt's share, a roll or pitch rate too (a vehicle rolling at 50 °/s, its state 9 ms late,
        reads its field dipping at 65° about 1° off in heading). τ_m is learned like a receiver's lag
        (:func:`lag_step`): ∂ν/∂τ_m = ω_h − hᵀξ_τ, ξ_τ = ∂x̂/∂τ_m the estimate's sensitivity to it
        (ξ's row ``XI_COMPASS``, moved as the receivers' rows are: what the heading state has
        already taken of a lag error, in a sustained turn all of it, is no evidence of the lag),
        a Gauss–Newton step per heading update on the information fading over
        ``process_noise_window_s`` beside the prior 1/``mag_lag_sigma_s``² (0: not learned), from
        ``mag_lag_s``, |τ_m| at most ``mag_lag_max_s``. Without rotation nothing is learned, and
        nothing is needed. It learns 53 and 49 ms on the SITL telemetry and onboard logs, 3 ms on
        the bundled sample flight and −3 to 3 ms on simulated ones, whose compasses are on time.
    mag_norm_th, mag_dip_th_deg: a field whose norm differs from the reference by more than
        this fraction, or its dip by more than this, is disturbed and not used.
    mag_gate_sigmas: heading innovation gate; ``mag_reset_s``: rejected this long in a row,
        the heading is taken from the field again (a start from a wrong heading).
    tilt_accel_sigma_m_s2, tilt_corr_s: unaided tilt measurement: 1σ of the specific force's
        deviation from gravity, correlated over ``tilt_corr_s``; plus its norm's distance
        from g (an acceleration) in quadrature.
    gnss_vel_noise_window_s: the receiver's velocity noise as the filter uses it is learned from
        the log, horizontal and vertical apart: R̂ = ½·⟨(ν_k − ε_{k−1})²⟩, the mean over about
        ``gnss_vel_noise_window_s`` (an exponential window) of half the squared difference between
        a fix's velocity innovation ν_k and the previous fix's post-update residual ε_{k−1} (the
        same receiver's, both used; each receiver learns its own). That difference is the change
        of the measured velocity between two fixes less the change the IMU predicted: twice the
        receiver's white noise, plus the little the inertial prediction errs over one interval,
        so a receiver whose error wanders slowly is not mistaken for a noisy one. R̂ starts from
        the configured variance (the reported accuracy, floor, default above), never goes below
        the floor's (horizontal ``gnss_vel_sigma_floor_m_s``², vertical with
        ``gnss_vel_d_extra_sigma_m_s`` added), and each term is at most ``gnss_gate_sigmas``²
        times R̂. A fix that reports its accuracy is
        weighted by the larger of R̂ and its own configured variance (a receiver knows at once
        when its solution degrades; a mean over seconds does not); one that reports none by R̂
        (in place of the default). So R̂ catches a receiver noisier than it says. Below the floor
        the tilt follows a receiver's slow errors (ArduPilot SITL's onboard log: pitch 0.05° →
        0.09° RMS with a 0.02 m/s floor).
    imu_noise_scale_min, gyro_bias_walk_scale_min, process_noise_window_s: the IMU's white
        noise densities (gyro and accelerometer) and the gyro bias walk above are cautious
        ceilings (a vibrating vehicle, a drifting MEMS gyro); how large they really are differs
        by orders of magnitude between vehicles (a simulator's bias may not wander at all), and
        the tilt's σ follows them. The filter scales the white noise variances by λ ∈
        [``imu_noise_scale_min``, 1] and the walk's by μ ∈ [``gyro_bias_walk_scale_min``, 1],
        both learned from the velocity innovations by maximum likelihood: a recursive
        Gauss–Newton step on θ = (ln λ, ln μ) per fix (Mehra 1970; Ljung & Söderström,
        *Theory and Practice of Recursive Identification*, 1983, ch. 3). For each θ_j the filter
        carries the derivatives of its covariance and its estimate, M_j = ∂P/∂θ_j and
        ξ_j = ∂x̂/∂θ_j, moved with P and x̂ (:func:`scale_scores`). A scalar velocity innovation ν
        of variance s scores ½·(ν²/s − 1)·hᵀM_jh/s − ν·∂ν_j/s, ∂ν_j = −hᵀξ_j, and informs
        ½·(hᵀM_ih/s)·(hᵀM_jh/s) + ∂ν_i·∂ν_j/s; θ moves by the fix's score over the information
        gathered, which fades over about ``process_noise_window_s`` (Δt the time since the last
        fix it learned from, of any receiver, at most ``LEARN_STEP_MAX_S``, none across an
        outage), beside a ``PRIOR_INFO`` that does not fade: it bounds the step where the log
        tells little, and on a short flight (a minute of fixes adds 0.2–2) sets the pace. A scale
        held at its bound by a slope pushing past it does not move the other's step.
        ``imu_noise_scale_start``, ``gyro_bias_walk_scale_start``: λ and μ at the start (within
        their bounds); 1, cautious until the log shows otherwise, unless a vehicle's calibration
        file carries what an earlier flight of it learned (``[aided]``, SPEC §6). The
        innovations' size alone cannot tell the three noises apart (a mean ν²/S below 1 says
        only that the filter expected more error than it met); how each would change the
        innovations, in size and in the estimate they come from, can.
    gnss_lag_sigma_s, gnss_lag_max_s, gnss_lag_slope_s: how much older a fix is than its stamp
        says — the receiver's lag, which the replay takes from the log or the driver's figure
        (``--gnss-delay-ms``; bridge.logs.delays) and a log often gets wrong — is learned as a
        correction δ per receiver: each fix is compared with the state at its stamp less δ. A
        fix that is e older than that reads its velocity innovation as ν ≈ −a·e, a the
        vehicle's acceleration then (the velocity's slope over ± ``gnss_lag_slope_s`` in the
        state history); but the filter's earlier corrections took some of that error into the
        state already (into the tilt and the accelerometer bias, through every fix and heading
        update since), so the innovation moves with δ by ∂ν/∂δ = a − hᵀξ_δ, ξ_δ = ∂x̂/∂δ the
        estimate's sensitivity to the lag, carried with the state as the noise scales' ξ_j are
        (moved by Φ, and by each update: ξ_δ ← ξ_δ + k·∂ν/∂δ, a position innovation's direct
        term the velocity). δ takes a Gauss–Newton step per fix on the likelihood,
        δ ← δ − Σ(ν_i·d_i/s_i) / I with d_i = ∂ν_i/∂δ, the information I = Σ d_i²/s_i fading
        over ``process_noise_window_s`` (gated fixes add none, but their intervals count)
        beside a prior 1/``gnss_lag_sigma_s``² that does not fade (0: δ is not learned); each
        step at most ``LAG_STEP_MAX_S``, |δ| at most ``gnss_lag_max_s``; the prior damps the
        steps (it does not pull δ back to 0). Without ξ_δ the steps would end where the
        innovations stop correlating with the acceleration, not at the likelihood's peak:
        ArduPilot's SITL onboard log says GPS1_DELAY_MS 0, so 120 ms is assumed, while its fixes
        match the simulator's true velocity 83 ms before their stamps (bench/receiver_lag.py),
        and the likelihood peaks there too; with ξ_δ the filter learns 84 ms, without it 102.
    heading_blind_s, heading_accel_m_s2: the heading is flagged unobservable while no heading
        update has come for ``heading_blind_s`` and the receiver does not aid with a horizontal
        acceleration (the last epoch's mean specific force, horizontal part) of at least
        ``heading_accel_m_s2``: then nothing measures it, and its σ grows with the gyro's drift.
    """

    gyro_noise_rad_s_sqrt_hz: float = 1e-3
    accel_noise_m_s2_sqrt_hz: float = 0.08
    gyro_bias_walk_rad_s_sqrt_s: float = 1.5e-4
    accel_bias_walk_m_s2_sqrt_s: float = 1e-3
    gyro_bias_rate_sigma_deg_s_min: float = 0.1
    gyro_bias_rate_walk_rad_s2_sqrt_s: float = 1e-6
    gyro_bias_rate_clip_deg_s_min: float = 1.0
    cov_epoch_s: float = 0.02
    tilt_sigma_init_deg: float = 2.0
    tilt_sigma_rest_deg: float = 0.1
    yaw_sigma_init_deg: float = 10.0
    yaw_sigma_no_heading_deg: float = 180.0
    gyro_bias_sigma_rest_deg_s: float = 0.05
    gyro_bias_sigma_init_deg_s: float = 0.5
    accel_bias_sigma_m_s2: float = 0.1
    gyro_bias_clip_deg_s: float = 5.0
    accel_bias_clip_m_s2: float = 2.0
    mag_offset_sigma: float = 0.01
    mag_offset_walk_sqrt_s: float = 1e-4
    mag_offset_clip: float = 0.3
    declination_sigma_scale: float = 1.0
    declination_error_clip_deg: float = 5.0
    gnss_pos_sigma_floor_m: float = 0.5
    gnss_pos_sigma_default_m: float = 2.0
    gnss_alt_sigma_floor_m: float = 1.0
    gnss_alt_sigma_default_m: float = 4.0
    gnss_vel_sigma_floor_m_s: float = 0.15
    gnss_vel_sigma_default_m_s: float = 0.3
    gnss_vel_d_extra_sigma_m_s: float = 0.2
    gnss_gate_sigmas: float = 5.0
    gnss_reset_s: float = 5.0
    gnss_timeout_s: float = 2.5
    max_fix_age_s: float = 0.6
    mag_rate_hz: float = 10.0
    mag_heading_sigma_deg: float = 10.0
    mag_heading_sigma_min_deg: float = 2.0
    mag_noise_window_s: float = 20.0
    mag_age_s: float = 0.05
    mag_lag_s: float = 0.0
    mag_lag_sigma_s: float = 0.1
    mag_lag_max_s: float = 0.25
    mag_norm_th: float = 0.15
    mag_dip_th_deg: float = 8.0
    mag_gate_sigmas: float = 5.0
    mag_reset_s: float = 10.0
    tilt_accel_sigma_m_s2: float = 0.5
    tilt_corr_s: float = 1.0
    gnss_vel_noise_window_s: float = 5.0
    imu_noise_scale_min: float = 0.01
    gyro_bias_walk_scale_min: float = 0.001
    imu_noise_scale_start: float = 1.0
    gyro_bias_walk_scale_start: float = 1.0
    process_noise_window_s: float = 60.0
    gnss_lag_sigma_s: float = 0.05
    gnss_lag_max_s: float = 0.15
    gnss_lag_slope_s: float = 0.05
    heading_blind_s: float = 1.0
    heading_accel_m_s2: float = 0.5


@dataclass(frozen=True)
class LearnedNoise:
    """The noise the filter has learned from the log so far (see ``AidedParams``): the IMU noise
    scale λ (on the variances); the first receiver's velocity noise 1σ (m/s), horizontal and
    vertical, NaN before two of its successive fixes have been used (a second receiver learns
    its own); the gyro bias walk (rad/s/√s); the first receiver's learned lag correction δ (s:
    its fixes are that much older than the lag they were stamped with says); the compass's
    learned lag τ_m (s; NaN: not learned, ``AidedParams.mag_lag_sigma_s`` 0)."""

    imu_noise_scale: float
    vel_sigma_m_s: float
    vel_d_sigma_m_s: float
    gyro_bias_walk_rad_s_sqrt_s: float
    receiver_lag_correction_s: float
    compass_lag_s: float

    @staticmethod
    def of(log_scales: ArrayLike, vel_var: ArrayLike, lag_s: float, compass_lag_s: float,
           p: AidedParams) -> LearnedNoise:
        imu, walk = np.exp(np.asarray(log_scales, dtype=float))
        h, v = np.sqrt(np.asarray(vel_var, dtype=float))
        return LearnedNoise(float(imu), float(h), float(v), p.gyro_bias_walk_rad_s_sqrt_s * math.sqrt(walk),
                            float(lag_s), float(compass_lag_s) if p.mag_lag_sigma_s > 0.0 else math.nan)


@dataclass
class AidedCounts:
    """What the filter did with its inputs, for the summary."""

    fixes_used: int = 0
    fixes_rejected: int = 0  # gated out (position or velocity)
    fixes_no_fix: int = 0  # not a usable 3-D fix
    fixes_stale: int = 0  # older than the state history
    fixes_repeated: int = 0  # the same receiver's previous fix again (a stream faster than the receiver)
    position_resets: int = 0
    gnss_restarts: int = 0  # unaided → aided (the first fix included)
    mag_used: int = 0
    mag_disturbed: int = 0
    mag_rejected: int = 0


class MagVerdict(IntEnum):
    """The latest magnetometer check's outcome (at ``mag_rate_hz``)."""

    NONE = 0  # no check yet, or no field
    USED = 1  # a heading update (or the first heading)
    DISTURBED = 2  # the field's norm or dip is off the reference, or it points (nearly) down
    REJECTED = 3  # the heading innovation is outside its gate


# The per-sample status of aided mode (an int8): bit 0 set while the receiver aids velocity and
# position; bits 1–2 the latest :class:`MagVerdict`; bit 3 set while the heading is unobservable
# (see ``AidedParams.heading_blind_s``).
STATUS_GNSS_AIDING = 1
STATUS_MAG_SHIFT = 1
STATUS_MAG_MASK = 3
STATUS_HEADING_BLIND = 8


# The attitude error's covariance per sample, (N, 6): the entries (row, column) of P's δθ block
# (NED, rad²) in this order.
ATTITUDE_COV = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def attitude_cov(P: NDArray[np.float64]) -> NDArray[np.float64]:
    """The :data:`ATTITUDE_COV` row (6,) of a covariance P (N_STATES, N_STATES)."""
    return np.array([P[i, j] for i, j in ATTITUDE_COV])


def status(gnss_aiding: bool, mag_verdict: int, heading_blind: bool = False) -> int:
    """The status code of a sample (see ``STATUS_GNSS_AIDING``)."""
    return int(gnss_aiding) | (int(mag_verdict) << STATUS_MAG_SHIFT) | (STATUS_HEADING_BLIND if heading_blind else 0)


def split_status(codes: ArrayLike) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """Status codes (any shape) → (the receiver aids, the :class:`MagVerdict`)."""
    c = np.asarray(codes, dtype=np.int64)
    return (c & STATUS_GNSS_AIDING) != 0, (c >> STATUS_MAG_SHIFT) & STATUS_MAG_MASK


def heading_blind(codes: ArrayLike) -> NDArray[np.bool_]:
    """Status codes (any shape) → whether the heading was unobservable there."""
    return (np.asarray(codes, dtype=np.int64) & STATUS_HEADING_BLIND) != 0


@dataclass(frozen=True)
class Lapses:
    """Per sample of a run: the receiver not aiding after it had begun (``gnss_lost``), the
    magnetometer check disturbed or rejected, the heading unobservable."""

    gnss_lost: NDArray[np.bool_]
    magnetometer_disturbed: NDArray[np.bool_]
    magnetometer_rejected: NDArray[np.bool_]
    heading_unobservable: NDArray[np.bool_]
    aiding_started: bool  # at the last sample: for the run's next samples


def lapses(codes: ArrayLike, aiding_started: bool = False) -> Lapses:
    """The :class:`Lapses` of consecutive samples of one run (``aiding_started``: the receiver
    aided an earlier sample of it)."""
    aiding, verdict = split_status(codes)
    started = np.logical_or.accumulate(aiding) | aiding_started
    return Lapses(started & ~aiding, verdict == MagVerdict.DISTURBED, verdict == MagVerdict.REJECTED,
                  heading_blind(codes), bool(started[-1]) if started.size else aiding_started)


class FixVerdict(IntEnum):
    """What became of one receiver fix (a :class:`GnssEvents` row)."""

    USED = 0  # position and velocity updated the state
    PARTIAL = 1  # one of position and velocity passed its gate, the other not
    GATED = 2  # both gated out
    NO_FIX = 3  # not a usable 3-D fix
    STALE = 4  # older than the state history
    RESTART = 5  # started (or restarted) aiding: velocity and position taken from it
    BEFORE_START = 6  # arrived before the filter started (the alignment window, or while fused)
    REPEATED = 7  # the same receiver's previous fix again


# One fix's row: verdict, position innovation (3, m), velocity innovation (3, m/s), and the variance
# the filter predicted for the velocity innovation (3, m²/s²): H·P·Hᵀ + R before the update.
FIX_RECORD = 10


@dataclass(frozen=True)
class GnssEvents:
    """The fixes an update took, one row each: sample and arrival time (µs), verdict
    (:class:`FixVerdict`), innovations against the state at the fix's time — position (K, 3) m
    and velocity (K, 3) m/s, NED, NaN where not formed — and the variance the filter predicted
    for each velocity innovation (K, 3) m²/s² (see :func:`velocity_nis`)."""

    t_usec: NDArray[np.int64]
    t_arrival_usec: NDArray[np.int64]
    verdict: NDArray[np.int64]
    pos_innovation_m: NDArray[np.float64]
    vel_innovation_m_s: NDArray[np.float64]
    vel_innovation_var: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.t_usec.size)

    @staticmethod
    def of(fixes: gnss_mod.GnssFixes, records: NDArray[np.float64]) -> GnssEvents:
        """From the fixes taken and their records (K, FIX_RECORD)."""
        return GnssEvents(fixes.t_usec.astype(np.int64), fixes.t_arrival_usec.astype(np.int64),
                          records[:, 0].astype(np.int64), records[:, 1:4].copy(), records[:, 4:7].copy(),
                          records[:, 7:10].copy())

    def select(self, rows: NDArray[np.bool_]) -> GnssEvents:
        """The events of the fixes where ``rows`` is True."""
        return GnssEvents(*(getattr(self, f.name)[rows] for f in fields(GnssEvents)))

    @staticmethod
    def concatenate(parts: list[GnssEvents]) -> GnssEvents:
        if not parts:
            i, f = np.zeros(0, np.int64), np.zeros((0, 3))
            return GnssEvents(i, i, i, f, f, f)
        return GnssEvents(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(GnssEvents)))


def fix_record(verdict: FixVerdict, y_pos=None, y_vel=None, s_vel=None) -> NDArray[np.float64]:
    rec = np.full(FIX_RECORD, np.nan)
    rec[0] = verdict
    if y_pos is not None:
        rec[1:4] = y_pos
    if y_vel is not None:
        rec[4:7] = y_vel
    if s_vel is not None:
        rec[7:10] = s_vel
    return rec


def velocity_nis(events: GnssEvents) -> tuple[float, int]:
    """The filter's own consistency check: the sum of the normalized innovation squares ν²/S of the
    velocity components of the fixes it used, and their number (Bar-Shalom, Li & Kirubarajan,
    *Estimation with Applications to Tracking and Navigation*, §5.4: each term is χ²(1) when the
    noise the filter assumes is the noise there is, so the mean is 1). A mean well below 1 says
    the filter expected more error than it met — its σ is conservative on this log — and above
    1 that it is overconfident. Against the state at the fix's time, with the variance before
    the update."""
    used = events.verdict == FixVerdict.USED
    nis = events.vel_innovation_m_s[used] ** 2 / events.vel_innovation_var[used]
    nis = nis[np.isfinite(nis)]
    return float(nis.sum()), int(nis.size)


@dataclass
class AidedDiagnostics:
    """Latest innovations and flags."""

    aided: bool = False
    pos_innovation_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    vel_innovation_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    heading_innovation_rad: float = 0.0
    mag_disturbed: bool = False
    mag_verdict: int = 0  # MagVerdict


def transition(R: NDArray[np.float64], dv: NDArray[np.float64], T: float, aided: bool) -> NDArray[np.float64]:
    """Φ = I + F·T over an epoch of length T (s) with the NED velocity increment dv (m/s), R = R_nb
    (see the module docstring); aided, velocity and position move with the attitude."""
    F = np.eye(N_STATES)
    F[TH, BG] = -R * T
    F[BG, RG] = np.eye(3) * T
    if aided:
        F[VEL, TH] = -skew(dv)
        F[VEL, BA] = -R * T
        F[POS, VEL] = np.eye(3) * T
    return F


def skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """[v]×, the matrix of v × (·)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def field_norm_dip(m_n: NDArray[np.float64]) -> tuple[float, float]:
    """Norm and dip (rad, positive down) of a field in NED."""
    norm = float(np.linalg.norm(m_n))
    return norm, (math.asin(max(-1.0, min(1.0, m_n[2] / norm))) if norm > 0.0 else 0.0)


@dataclass
class Start:
    """Where the filter starts: the alignment's attitude, bias and field (see :meth:`AidedFilter.start`)."""

    q_nb: NDArray[np.float64]
    gyro_bias_rad_s: NDArray[np.float64]
    has_heading: bool
    bias_from_rest: bool
    mag_norm_dip: tuple[float, float] | None  # the reference field's norm (any unit) and dip (rad)
    declination_rad: float
    declination_known: bool  # False: take it from the World Magnetic Model at the first fix
    declination_sigma_rad: float = 0.0  # the model's error in a declination it gave (0: given, exact)
    bias_cov: NDArray[np.float64] | None = None  # (3, 3) (rad/s)² of the bias, when known (else from the params)
    at_rest: bool = False  # the vehicle is at rest: the tilt is the accelerometer's (AidedParams.tilt_sigma_rest_deg)


class AidedFilter:
    """The reference aided filter: :meth:`start`, then :meth:`update` per IMU sample and
    :meth:`fix` per receiver fix once its arrival time has come (before the next sample)."""

    def __init__(self, params: AidedParams | None = None, use_mag: bool = True,
                 gravity_m_s2: float = 9.80665, decimal_year: float | None = None) -> None:
        self.params = params or AidedParams()
        self.use_mag = use_mag
        self.g_n = np.array([0.0, 0.0, gravity_m_s2])
        self.fallback_decimal_year = decimal_year
        self.counts = AidedCounts()
        self.diag = AidedDiagnostics()
        self.imu_delay_s = 0.0  # how late the IMU is against its stamps (:meth:`set_imu_delay`)

    # ------------------------------------------------------------------ start
    def start(self, s: Start, t_usec: int) -> None:
        p = self.params
        self.q = quat.normalize(s.q_nb)
        self.v = np.zeros(3)
        self.pos = np.zeros(3)
        self.bg = np.array(s.gyro_bias_rad_s, dtype=float)
        self.ba = np.zeros(3)
        self.bm = np.zeros(3)
        yaw_sigma = (p.yaw_sigma_init_deg if s.has_heading else p.yaw_sigma_no_heading_deg) * DEG
        bias_sigma = (p.gyro_bias_sigma_rest_deg_s if s.bias_from_rest else p.gyro_bias_sigma_init_deg_s) * DEG
        P = np.zeros((N_STATES, N_STATES))
        P[0, 0] = P[1, 1] = ((p.tilt_sigma_rest_deg if s.at_rest else p.tilt_sigma_init_deg) * DEG) ** 2
        P[2, 2] = yaw_sigma**2
        P[BG, BG] = np.eye(3) * bias_sigma**2 if s.bias_cov is None else s.bias_cov
        P[BA, BA] = np.eye(3) * p.accel_bias_sigma_m_s2**2
        if s.at_rest:  # the tilt error is the horizontal accelerometer bias over g: δθ_xy = A·δb_a
            R = quat.to_dcm(self.q)
            A = np.vstack([R[1], -R[0]]) / self.g_n[2]
            tilt = A @ P[BA, BA] @ A.T
            P[0:2, 0:2] += 0.5 * (tilt + tilt.T)
            P[0:2, BA] = A @ P[BA, BA]
            P[BA, 0:2] = P[0:2, BA].T
        P[BM, BM] = np.eye(3) * p.mag_offset_sigma**2
        P[RG, RG] = np.eye(3) * (p.gyro_bias_rate_sigma_deg_s_min * DEG_S_PER_MIN) ** 2
        P[DECL, DECL] = declination_error_var(s.declination_sigma_rad, p)
        self.rg = np.zeros(3)
        self.decl_error = 0.0  # d (the declination_correction)
        self.P = P
        # the learned process noise scales θ = (ln λ, ln μ), the information on them, and the
        # derivatives of P and of the estimate (error-state coordinates) by each
        self.log_scales = start_log_scales(p)
        self.scale_info = np.eye(N_SCALES) * PRIOR_INFO
        self.M = np.zeros((N_SCALES, N_STATES, N_STATES))
        # and, rows N_SCALES + r, by receiver r's lag correction δ; row XI_COMPASS by the compass's lag
        self.xi = np.zeros((XI_COMPASS + 1, N_STATES))
        self.t_usec = t_usec
        self.aided = False
        self.origin: tuple[float, float, float] | None = None
        self.last_fix_usec = [-1, -1]  # sample time of each receiver's last fix (receivers 0 and 1+)
        self.field_known = False
        self.declination = s.declination_rad
        self.declination_known = s.declination_known
        self.declination_sigma = s.declination_sigma_rad  # the model's error (1σ) in its declination; 0: given
        self.expected_dip: float | None = None
        self.mag_norm_ref: float | None = None
        if s.mag_norm_dip is not None:
            self.mag_norm_ref, self.expected_dip = s.mag_norm_dip
        self.heading_known = s.has_heading
        self.last_accept_usec = t_usec
        self.pos_reject_since: int | None = None
        self.mag_reject_since: int | None = None
        self.mag_noise_var = (self.params.mag_heading_sigma_deg * DEG) ** 2  # R̂, the learned heading noise (rad²)
        # per receiver (0 and 1+): the velocity R̂, horizontal and vertical (NaN: not yet); the last
        # post-update velocity residual ε; the sample time of the last fix the noise learned from
        self.vel_noise_var = np.full((2, 2), np.nan)
        self.vel_residual = np.full((2, 3), np.nan)
        self.last_learn_usec: list[int | None] = [None, None]
        self.last_scale_usec: int | None = None  # the sample time of the last fix the process noise learned from
        self.receiver_lag = np.zeros(2)  # per receiver: the learned lag correction δ (s), and the information on it
        self.lag_info = np.full(2, lag_prior_info(p))
        self.compass_lag = p.mag_lag_s  # how much older the field is than its sample (s), and the information on it
        self.compass_lag_info = compass_lag_prior_info(p)
        self.last_mag_usec: int | None = None
        self.mag_last: NDArray[np.float64] | None = None  # the field as last given, and since when (µs)
        self.mag_changed_usec = t_usec
        self.last_heading_usec = t_usec if s.has_heading else None  # the last heading update (or the alignment's)
        self.horizontal_accel = 0.0  # the last epoch's mean specific force, horizontal part (m/s²)
        self.epoch_dt = 0.0
        self.epoch_dv = np.zeros(3)
        self.history: deque[tuple[int, NDArray[np.float64], NDArray[np.float64]]] = deque()
        self.history.append((t_usec, self.pos.copy(), self.v.copy()))

    # ------------------------------------------------------------------ one IMU sample
    def update(self, t_usec: int, gyro_rad_s, accel_m_s2, mag, dt_s: float) -> None:
        """One IMU sample stamped ``t_usec``: body FRD gyro (rad/s, raw) and specific force
        (m/s²), field (any unit; None or zeros for none), Δt (s) since the previous sample."""
        p = self.params
        gyro = np.asarray(gyro_rad_s, dtype=float)
        f_b = np.asarray(accel_m_s2, dtype=float) - self.ba
        q0 = self.q
        self.q = quat.normalize(quat.multiply(q0, quat.exp((gyro - self.bg) * dt_s)))
        clip_g = p.gyro_bias_clip_deg_s * DEG
        self.bg = np.clip(self.bg + self.rg * dt_s, -clip_g, clip_g)  # the drift, after this sample's rate
        f_n = 0.5 * (quat.rotate(q0, f_b) + quat.rotate(self.q, f_b))
        if self.aided:
            v0 = self.v
            self.v = v0 + (f_n + self.g_n) * dt_s
            self.pos = self.pos + 0.5 * (v0 + self.v) * dt_s
        self.epoch_dt += dt_s
        self.epoch_dv += f_n * dt_s
        self.t_usec = t_usec
        self.history.append((t_usec, self.pos.copy(), self.v.copy()))
        if len(self.history) > HISTORY_MAX:
            self.history.popleft()
        horizon = t_usec - p.max_fix_age_s * 1e6
        while len(self.history) > 2 and self.history[1][0] <= horizon:
            self.history.popleft()
        if self.aided and t_usec - self.last_accept_usec > p.gnss_timeout_s * 1e6:
            self._go_unaided()
        if self.use_mag and mag is not None:
            self._note_field(np.asarray(mag, dtype=float))
        if self.epoch_dt >= p.cov_epoch_s:
            self._end_epoch()
            if self.use_mag and mag is not None:
                self._magnetometer(np.asarray(mag, dtype=float), quat.rotate(self.q, gyro - self.bg))

    @property
    def learned_noise(self) -> LearnedNoise:
        return LearnedNoise.of(self.log_scales, self.vel_noise_var[0], float(self.receiver_lag[0]), self.compass_lag,
                               self.params)

    @property
    def status(self) -> int:
        """The status code now (:func:`status`): aiding, the magnetometer's verdict, and whether
        anything measures the heading (a heading update within ``heading_blind_s``, or the
        receiver aiding through a horizontal acceleration of ``heading_accel_m_s2`` or more)."""
        p = self.params
        last = self.last_heading_usec
        observed = ((last is not None and self.t_usec - last <= p.heading_blind_s * 1e6)
                    or (self.aided and self.horizontal_accel >= p.heading_accel_m_s2))
        return status(self.aided, self.diag.mag_verdict, not observed)

    def _go_unaided(self) -> None:
        self._predict()
        self.aided = False
        self.diag.aided = False
        self.v = np.zeros(3)
        for _, pos, vel in self.history:  # frozen all along, as far as a restarting fix can look back
            pos[:] = self.pos
            vel[:] = 0.0
        self.xi[:, VEL] = 0.0
        for blk in (VEL, POS):
            for C in (self.P, *self.M):
                d = np.diag(C)[blk].copy()
                C[blk, :] = 0.0
                C[:, blk] = 0.0
                C[blk, blk] = np.diag(d)

    def _end_epoch(self) -> None:
        dv = self.epoch_dv.copy()
        T = self.epoch_dt
        self.horizontal_accel = math.hypot(dv[0], dv[1]) / T
        self._predict()
        if not self.aided and T > 0.0:
            self._tilt(dv / T, T)

    # ------------------------------------------------------------------ covariance prediction
    def _predict(self) -> None:
        """Φ P Φᵀ + Q over the epoch since the last prediction (first order in T)."""
        T = self.epoch_dt
        if T <= 0.0:
            return
        p = self.params
        F = transition(quat.to_dcm(self.q), self.epoch_dv, T, self.aided)
        Q = np.zeros(N_STATES)
        imu, walk = np.exp(self.log_scales)
        Q[TH] = imu * p.gyro_noise_rad_s_sqrt_hz**2 * T
        Q[BG] = walk * p.gyro_bias_walk_rad_s_sqrt_s**2 * T
        Q[BA] = p.accel_bias_walk_m_s2_sqrt_s**2 * T
        Q[BM] = p.mag_offset_walk_sqrt_s**2 * T
        Q[RG] = p.gyro_bias_rate_walk_rad_s2_sqrt_s**2 * T
        if self.aided:
            Q[VEL] = imu * p.accel_noise_m_s2_sqrt_hz**2 * T
        self.P = F @ self.P @ F.T + np.diag(Q)
        self.P = 0.5 * (self.P + self.P.T)
        dQ = np.zeros((N_SCALES, N_STATES))  # ∂Q/∂θ_j
        dQ[0, TH], dQ[0, VEL], dQ[1, BG] = Q[TH], Q[VEL], Q[BG]
        for j in range(N_SCALES):
            Mj = F @ self.M[j] @ F.T + np.diag(dQ[j])
            self.M[j] = 0.5 * (Mj + Mj.T)
        self.xi = self.xi @ F.T
        self.epoch_dt = 0.0
        self.epoch_dv = np.zeros(3)

    # ------------------------------------------------------------------ measurement updates
    def _update(self, rows: list[tuple[int | NDArray[np.float64], float, float]], scored: int = 0,
                lag: tuple[int, list[float]] | None = None) -> tuple[NDArray[np.float64], float, float]:
        """Scalar measurements y_i = h_i·δx + v_i, var(v_i) = r_i, one after another (Joseph
        form); each innovation is taken against the error state the earlier ones estimated, and
        the error state is folded into the nominal state once at the end. ``h_i`` is a row
        (N_STATES,) or the index of the one state it measures. ``lag``: the receiver whose fix
        the rows are, and how each row's innovation moves with its lag directly (ξ_δ's update).
        Returns the error state folded in, and the first ``scored`` rows' summed score
        (N_SCALES,) and information (N_SCALES, N_SCALES) on the process noise scales
        (:func:`scale_scores`)."""
        dx = np.zeros(N_STATES)
        eye = np.eye(N_STATES)
        score, info = np.zeros(N_SCALES), np.zeros((N_SCALES, N_SCALES))
        for m, (h, y, r) in enumerate(rows):
            if isinstance(h, int):
                h = eye[h]
            ph = self.P @ h
            s = float(h @ ph) + r
            k = ph / s
            nu = y - float(h @ dx)
            mh = self.M @ h  # (N_SCALES, N_STATES)
            hmh = mh @ h
            d_nu = -(self.xi @ h)
            if lag is not None:
                d_nu[N_SCALES + lag[0]] += lag[1][m]
            if m < scored:
                g, i = scale_scores(nu, s, hmh, d_nu[:N_SCALES], self.params)
                score, info = score + g, info + i
            dx = dx + k * nu
            self.xi[:N_SCALES] += (mh - np.outer(hmh, k)) / s * nu
            self.xi = self.xi + np.outer(d_nu, k)
            a = eye - np.outer(k, h)
            self.P = a @ self.P @ a.T + r * np.outer(k, k)
            self.M = a @ self.M @ a.T
        self.P = 0.5 * (self.P + self.P.T)
        self.M = 0.5 * (self.M + self.M.transpose(0, 2, 1))
        self._inject(dx)
        return dx, score, info

    def _inject(self, dx: NDArray[np.float64]) -> None:
        p = self.params
        self.q = quat.normalize(quat.multiply(quat.exp(dx[TH]), self.q))
        self.v = self.v + dx[VEL]
        self.pos = self.pos + dx[POS]
        clip_g = p.gyro_bias_clip_deg_s * DEG
        self.bg = np.clip(self.bg + dx[BG], -clip_g, clip_g)
        self.ba = np.clip(self.ba + dx[BA], -p.accel_bias_clip_m_s2, p.accel_bias_clip_m_s2)
        self.bm = np.clip(self.bm + dx[BM], -p.mag_offset_clip, p.mag_offset_clip)
        clip_r = p.gyro_bias_rate_clip_deg_s_min * DEG_S_PER_MIN
        self.rg = np.clip(self.rg + dx[RG], -clip_r, clip_r)
        clip_d = p.declination_error_clip_deg * DEG
        self.decl_error = min(max(self.decl_error + dx[DECL], -clip_d), clip_d)
        for blk, value, clip in ((BG, self.bg, clip_g), (BA, self.ba, p.accel_bias_clip_m_s2),
                                 (BM, self.bm, p.mag_offset_clip), (RG, self.rg, clip_r),
                                 (slice(DECL, DECL + 1), np.array([self.decl_error]), clip_d)):
            self.xi[:, blk] = np.where(np.abs(value) >= clip, 0.0, self.xi[:, blk])  # held at the bound
        # The history moves with the state, so the next late fix compares against corrected values.
        for _, pos, vel in self.history:
            pos += dx[POS]
            vel += dx[VEL]

    def _tilt(self, f_n: NDArray[np.float64], T: float) -> None:
        p = self.params
        z = -self.g_n - f_n
        excess = abs(float(np.linalg.norm(f_n)) - self.g_n[2])
        r = (p.tilt_accel_sigma_m_s2**2 + excess**2) * max(p.tilt_corr_s / T, 1.0)
        H_th = -skew(f_n)
        R = quat.to_dcm(self.q)
        rows = []
        for i in range(2):
            h = np.zeros(N_STATES)
            h[TH] = H_th[i]
            h[BA] = -R[i]
            rows.append((h, float(z[i]), r))
        self._update(rows)

    def _acceleration_at(self, t_usec: float) -> NDArray[np.float64]:
        """The nominal acceleration (NED, m/s²) about ``t_usec``: the velocity's slope over
        ± ``gnss_lag_slope_s``, as far as the history reaches (zero where it holds no span)."""
        w = self.params.gnss_lag_slope_s * 1e6
        lo, hi = max(t_usec - w, self.history[0][0]), min(t_usec + w, self.history[-1][0])
        if not hi > lo:
            return np.zeros(3)
        return (self._state_at(hi)[1] - self._state_at(lo)[1]) / ((hi - lo) * 1e-6)

    def _state_at(self, t_usec: float) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """Nominal position and velocity at ``t_usec``, interpolated in the history; None when
        older than it."""
        hist = self.history
        if t_usec >= hist[-1][0]:
            return hist[-1][1].copy(), hist[-1][2].copy()
        if t_usec < hist[0][0]:
            return None
        for k in range(len(hist) - 1, 0, -1):
            t0, p0, v0 = hist[k - 1]
            if t0 <= t_usec:
                t1, p1, v1 = hist[k]
                a = (t_usec - t0) / (t1 - t0) if t1 > t0 else 1.0
                return p0 + a * (p1 - p0), v0 + a * (v1 - v0)
        return None

    def fix(self, fixes: gnss_mod.GnssFixes, k: int) -> NDArray[np.float64]:
        """Receiver fix ``k`` of ``fixes``, which has arrived (its arrival before the last sample's time).
        Returns its record (:data:`FIX_RECORD`)."""
        p = self.params
        c = self.counts
        if not fixes.usable()[k]:
            c.fixes_no_fix += 1
            return fix_record(FixVerdict.NO_FIX)
        receiver = min(int(fixes.receiver[k]), 1)
        if int(fixes.t_usec[k]) == self.last_fix_usec[receiver]:
            c.fixes_repeated += 1
            return fix_record(FixVerdict.REPEATED)
        self.last_fix_usec[receiver] = int(fixes.t_usec[k])
        lat, lon, alt = float(fixes.lat_deg[k]), float(fixes.lon_deg[k]), float(fixes.alt_m[k])
        if self.origin is None:
            self.origin = (lat, lon, alt)
        if not self.field_known and self.datable(int(fixes.utc_usec[k])):
            self.place(lat, lon, alt, int(fixes.utc_usec[k]))
        t_fix = int(fixes.t_usec[k])
        t_then = t_fix - self.receiver_lag[receiver] * 1e6  # the fix's sample time, the learned lag applied
        then = self._state_at(t_then)
        if then is None and not self.aided:  # unaided, velocity and position stand still: any time will do
            then = self.history[0][1].copy(), self.history[0][2].copy()
        if then is None:
            c.fixes_stale += 1
            return fix_record(FixVerdict.STALE)
        pos_then, vel_then = then
        z_pos = gnss_mod.to_local_ned(lat, lon, alt, self.origin)
        vel = np.asarray(fixes.vel_ned_m_s[k], dtype=float)
        sig_h = _sigma(float(fixes.h_acc_m[k]), p.gnss_pos_sigma_floor_m, p.gnss_pos_sigma_default_m)
        sig_v = _sigma(float(fixes.v_acc_m[k]), p.gnss_alt_sigma_floor_m, p.gnss_alt_sigma_default_m)
        sig_vel = _sigma(float(fixes.speed_acc_m_s[k]), p.gnss_vel_sigma_floor_m_s, p.gnss_vel_sigma_default_m_s)
        now = self.t_usec
        self._predict()
        if not self.aided:
            self._restart(z_pos - pos_then, np.where(np.isfinite(vel), vel - vel_then, 0.0),
                          np.isfinite(vel), (sig_h, sig_h, sig_v), sig_vel)
            self.last_accept_usec = now
            c.fixes_used += 1
            return fix_record(FixVerdict.RESTART, z_pos - pos_then, vel - vel_then)
        # Innovations against the state at the fix's own time, gated on P before this fix.
        y_pos = z_pos - pos_then
        r_pos = np.array([sig_h, sig_h, sig_v]) ** 2
        s_pos = np.diag(self.P)[POS] + r_pos
        pos_ok = bool(np.all(y_pos**2 <= p.gnss_gate_sigmas**2 * s_pos))
        vel_rows = [i for i in range(3) if math.isfinite(vel[i])]
        y_vel = vel - vel_then
        r_cfg = np.array([sig_vel**2, sig_vel**2, sig_vel**2 + p.gnss_vel_d_extra_sigma_m_s**2])
        learned = self.vel_noise_var[receiver][[0, 0, 1]]
        reported = math.isfinite(float(fixes.speed_acc_m_s[k])) and float(fixes.speed_acc_m_s[k]) > 0.0
        r_vel = np.where(np.isfinite(learned), np.maximum(learned, r_cfg) if reported else learned, r_cfg)
        s_vel = np.diag(self.P)[VEL] + r_vel
        vel_ok = all(y_vel[i] ** 2 <= p.gnss_gate_sigmas**2 * s_vel[i] for i in vel_rows)
        dt_s = learn_step_s(self.last_learn_usec[receiver], t_fix)
        self.last_learn_usec[receiver] = t_fix
        self._learn_noise(receiver, dt_s, y_vel, r_cfg, vel_rows, vel_ok)
        accel_then = self._acceleration_at(t_then)  # the velocity innovations' direct sensitivity to the lag
        if p.gnss_lag_sigma_s > 0.0:  # a gated fix teaches nothing, but its interval counts
            self.receiver_lag[receiver], self.lag_info[receiver] = learned_lag(
                float(self.receiver_lag[receiver]), float(self.lag_info[receiver]),
                y_vel if vel_ok else np.full(3, np.nan), s_vel,
                accel_then - self.xi[N_SCALES + receiver, VEL] if vel_ok else np.zeros(3),
                dt_s / p.process_noise_window_s, p)
        self.diag.pos_innovation_m = y_pos
        self.diag.vel_innovation_m_s = np.where(np.isfinite(y_vel), y_vel, 0.0)
        if pos_ok:
            self.pos_reject_since = None
        elif self.pos_reject_since is None:
            self.pos_reject_since = now
        record = fix_record(FixVerdict.USED, y_pos, y_vel, s_vel)
        if not pos_ok and now - self.pos_reject_since >= p.gnss_reset_s * 1e6:
            self._reset_position(y_pos, (sig_h, sig_h, sig_v), receiver, vel_then)
            self.pos_reject_since = None
            c.position_resets += 1
            pos_ok = True
            y_pos = np.zeros(3)
        if not (pos_ok and vel_ok):
            c.fixes_rejected += 1
            record[0] = FixVerdict.PARTIAL if (pos_ok or vel_ok) else FixVerdict.GATED
            if not vel_ok and not pos_ok:
                return record
        rows, direct = [], []
        if vel_ok:
            rows += [(3 + i, float(y_vel[i]), float(r_vel[i])) for i in vel_rows]
            direct += [float(a) for a in accel_then[vel_rows]]
        if pos_ok:
            rows += [(6 + i, float(y_pos[i]), float(r_pos[i])) for i in range(3)]
            direct += [float(v) for v in vel_then]
        dx, score, info = self._update(rows, len(vel_rows) if vel_ok else 0, (receiver, direct))
        if vel_ok:
            self.vel_residual[receiver] = y_vel - dx[VEL]
            dt_s = learn_step_s(self.last_scale_usec, t_fix)
            self.last_scale_usec = t_fix
            self.log_scales, self.scale_info = learned_scales(self.log_scales, self.scale_info, score, info,
                                                              dt_s / p.process_noise_window_s, p)
        self.last_accept_usec = now
        if pos_ok and vel_ok:
            c.fixes_used += 1
        return record

    def _learn_noise(self, receiver: int, dt_s: float, y_vel, r_cfg, vel_rows: list[int], vel_ok: bool) -> None:
        """The receiver's velocity noise after one more fix, ``dt_s`` after the last it learned from
        (see ``AidedParams``): its velocity innovations ``y_vel`` (NaN: not measured) and the
        configured receiver variances ``r_cfg``; ``vel_ok``: they passed the gate."""
        p = self.params
        previous = self.vel_residual[receiver]
        if vel_ok:
            for group, axes in ((0, (0, 1)), (1, (2,))):
                steps = [float(y_vel[i] - previous[i]) for i in axes if i in vel_rows and math.isfinite(previous[i])]
                if steps:
                    floor = p.gnss_vel_sigma_floor_m_s**2 + (p.gnss_vel_d_extra_sigma_m_s**2 if group else 0.0)
                    alpha = dt_s / p.gnss_vel_noise_window_s
                    var = float(self.vel_noise_var[receiver, group])
                    self.vel_noise_var[receiver, group] = learned_velocity_noise(var, steps, float(r_cfg[axes[0]]),
                                                                                 floor, alpha, p)
        self.vel_residual[receiver] = np.nan  # until this fix's update sets it

    def set_imu_delay(self, delay_s: float) -> None:
        """The state at a stamp is the vehicle's ``delay_s`` earlier (``SensorDelays.gyro_s`` of
        :mod:`bridge.logs.delays`: an autopilot's low-pass less half the interval of its point
        samples; below zero, ahead) and the field is not: the field is compared with the heading
        the vehicle had then (a compass lag of −``delay_s`` beside the learned τ_m)."""
        self.imu_delay_s = float(delay_s)

    def datable(self, utc_usec: int) -> bool:
        """Whether a fix with this UTC (0: unknown) can date the World Magnetic Model."""
        return utc_usec > 0 or self.fallback_decimal_year is not None

    def place(self, lat_deg: float, lon_deg: float, alt_m: float, utc_usec: int) -> None:
        """The first usable fix that can be dated: the earth field there (World Magnetic Model)
        gives the expected dip and, unless given, the declination (the heading turns by the
        change at once). (The first usable fix of all is the origin of the local position.)"""
        self.field_known = True
        ef = earth_field_at((lat_deg, lon_deg, alt_m, utc_usec), self.fallback_decimal_year)
        if ef is None:
            return
        self.expected_dip = math.radians(ef.inclination_deg)
        if not self.declination_known:
            self.set_declination(math.radians(ef.declination_deg))
            self.declination_sigma = math.radians(ef.declination_sigma_deg)
            self.decl_error = 0.0
            self._forget(slice(DECL, DECL + 1))
            self.P[DECL, DECL] = declination_error_var(self.declination_sigma, self.params)

    @property
    def declination_correction(self) -> float:
        """The declination's error d (rad) as learned so far."""
        return self.decl_error

    def set_declination(self, declination_rad: float) -> None:
        """A new declination: the heading (magnetic + declination) turns by the change."""
        delta = declination_rad - self.declination
        self.q = quat.normalize(quat.multiply(quat.exp(np.array([0.0, 0.0, delta])), self.q))
        self.declination = declination_rad
        self.declination_known = True

    def _restart(self, dpos, dvel, vel_given, sig_pos, sig_vel) -> None:
        """Unaided → aided: velocity and position from the fix (moved to now by the history
        offsets), their covariance fresh and uncorrelated."""
        p = self.params
        self.pos = self.pos + dpos
        self.v = self.v + dvel
        for _, pos, vel in self.history:
            pos += dpos
            vel += dvel
        for blk in (VEL, POS):
            self._forget(blk)
        sv = [sig_vel if vel_given[i] else 3.0 * p.gnss_vel_sigma_default_m_s for i in range(3)]
        self.P[VEL, VEL] = np.diag(np.square(sv))
        self.P[POS, POS] = np.diag(np.square(sig_pos))
        self.vel_residual[:] = np.nan
        self.last_learn_usec = [None, None]  # an outage is no interval to learn over
        self.last_scale_usec = None
        self.aided = True
        self.diag.aided = True
        self.counts.gnss_restarts += 1

    def _reset_position(self, dpos, sig_pos, receiver: int, vel_then: NDArray[np.float64]) -> None:
        """The position taken from receiver ``receiver``'s fix, ``dpos`` from the state at its time,
        whose velocity was ``vel_then``."""
        self.pos = self.pos + dpos
        for _, pos, _v in self.history:
            pos += dpos
        self._forget(POS)
        self.xi[N_SCALES + receiver, POS] = vel_then  # the fix's p − p̂(t − δ) moves with δ by v(t − δ)
        self.P[POS, POS] = np.diag(np.square(sig_pos))

    def _forget(self, blk: slice) -> None:
        """Zero the rows and columns of the states ``blk`` in P and each M_j, and those of each ξ_j:
        nothing known of them yet, nor of how they move with the learned noise and lags."""
        for C in (self.P, *self.M):
            C[blk, :] = 0.0
            C[:, blk] = 0.0
        self.xi[:, blk] = 0.0

    def _note_field(self, m_b: NDArray[np.float64]) -> None:
        """Note when the field changes: a stream that carries a slower compass repeats its last
        field over several IMU samples (a DataFlash MAG at 10 Hz held for 40 samples, HIGHRES_IMU
        for 20), and that field is as old as the repetition, besides the compass's own lag."""
        if not usable_field(m_b):
            return
        if self.mag_last is None or np.any(m_b != self.mag_last):
            self.mag_last = m_b.copy()
            self.mag_changed_usec = self.t_usec

    def _magnetometer(self, m_b: NDArray[np.float64], rate_n: NDArray[np.float64]) -> None:
        """A heading update from the field ``m_b``, the vehicle rotating at ``rate_n`` (rad/s, NED)."""
        p = self.params
        if not usable_field(m_b):
            return
        if self.last_mag_usec is not None and self.t_usec - self.last_mag_usec < 1e6 / p.mag_rate_hz - 1.0:
            return
        learn_s = learn_step_s(self.last_mag_usec, self.t_usec)
        self.last_mag_usec = self.t_usec
        if self.mag_norm_ref is None:
            self.mag_norm_ref = float(np.linalg.norm(m_b))
        m_n = quat.rotate(self.q, m_b - self.mag_norm_ref * self.bm)
        norm, dip = field_norm_dip(m_n)
        dip_ref = self.expected_dip if self.expected_dip is not None else dip
        disturbed = abs(norm - self.mag_norm_ref) > p.mag_norm_th * self.mag_norm_ref or abs(dip - dip_ref) > (
            p.mag_dip_th_deg * DEG)
        self.diag.mag_disturbed = disturbed
        if disturbed or math.hypot(m_n[0], m_n[1]) < 0.05 * norm:
            self.counts.mag_disturbed += 1
            self.diag.mag_verdict = MagVerdict.DISTURBED
            return
        h_theta = heading_row(m_n)
        rate_h = float(h_theta @ rate_n)  # the field's heading rate ω_h
        # the field is compass_lag older than when it was first given, and held since; the state imu_delay
        hold_s = min((self.t_usec - self.mag_changed_usec) * 1e-6, MAG_HOLD_MAX_S)
        y = wrap(self.declination + self.decl_error - math.atan2(m_n[1], m_n[0])
                 + rate_h * (self.compass_lag + hold_s - self.imu_delay_s))
        if not self.heading_known:
            self.q = quat.normalize(quat.multiply(quat.exp(np.array([0.0, 0.0, y])), self.q))
            self.heading_known = True
            self.xi[:, 2] = 0.0  # the heading is the field's now
            self.last_heading_usec = self.t_usec
            self.diag.mag_verdict = MagVerdict.USED
            return
        age_var = rate_h**2 * (p.mag_age_s**2 + compass_lag_var(self.compass_lag_info))
        r = self.mag_noise_var + age_var
        R = quat.to_dcm(self.q)
        h = np.zeros(N_STATES)
        h[TH] = h_theta
        h[BM] = -self.mag_norm_ref * (m_n[0] * R[1] - m_n[1] * R[0]) / (m_n[0] ** 2 + m_n[1] ** 2)
        h[DECL] = -1.0
        hph = float(h @ self.P @ h)
        s = hph + r
        self.mag_noise_var = learned_heading_noise(self.mag_noise_var, y, hph + age_var, p)
        self.diag.heading_innovation_rad = y
        gated = y * y > p.mag_gate_sigmas**2 * s
        if p.mag_lag_sigma_s > 0.0:  # a gated heading teaches nothing, but its interval counts
            d_nu = rate_h - float(self.xi[XI_COMPASS] @ h)  # less what the state already took of the lag
            self.compass_lag, self.compass_lag_info = lag_step(
                self.compass_lag, self.compass_lag_info, np.array([math.nan if gated else y]), np.array([s]),
                np.array([d_nu]), learn_s / p.process_noise_window_s, compass_lag_prior_info(p),
                p.mag_lag_max_s, p.mag_gate_sigmas)
        if gated:
            if self.mag_reject_since is None:
                self.mag_reject_since = self.t_usec
            if self.t_usec - self.mag_reject_since < p.mag_reset_s * 1e6:
                self.counts.mag_rejected += 1
                self.diag.mag_verdict = MagVerdict.REJECTED
                return
            if y * y > self.P[2, 2]:  # heading reset: trust the field again
                self.P[2, 2] = y * y
                self.M[:, 2, 2] = 0.0
        self.mag_reject_since = None
        self._update([(h, y, r)], lag=(XI_COMPASS - N_SCALES, [rate_h]))
        self.last_heading_usec = self.t_usec
        self.counts.mag_used += 1
        self.diag.mag_verdict = MagVerdict.USED


def declination_error_var(sigma_rad: float, p: AidedParams) -> float:
    """The declination error's variance at the start (rad²): the model's 1σ ``sigma_rad`` (0: a
    given declination; infinite where the field has no horizontal part) scaled by
    ``declination_sigma_scale`` (0: none), at most its bound."""
    if sigma_rad == 0.0 or p.declination_sigma_scale == 0.0:
        return 0.0
    return min(p.declination_sigma_scale * sigma_rad, p.declination_error_clip_deg * DEG) ** 2


def usable_field(m_b: NDArray[np.float64]) -> bool:
    """Whether a magnetometer sample is a field: finite, and not the zeros of a vehicle without one."""
    return bool(np.all(np.isfinite(m_b)) and np.any(m_b))


def heading_row(m_n: NDArray[np.float64]) -> NDArray[np.float64]:
    """The heading innovation's derivative by the attitude error δθ, the field ``m_n`` in NED:
    e_z, and the tilt's share −m_z·(m_x, m_y)/(m_x² + m_y²) — a tilt about the horizontal turns
    the dipping field's vertical part into heading. A rotation ω_n (rad/s, NED) moves the field's
    heading at ``heading_row(m_n) @ ω_n``: the field's heading rate ω_h."""
    h2 = m_n[0] ** 2 + m_n[1] ** 2
    return np.array([-m_n[2] * m_n[0] / h2, -m_n[2] * m_n[1] / h2, 1.0])


def learned_heading_noise(var: float, innovation: float, predicted_var: float, p: AidedParams) -> float:
    """The heading noise R̂ (rad²) after one more innovation (see ``AidedParams``): the exponential
    mean of ν² less its predicted part (H·P·Hᵀ and the field's age), bounded."""
    top = (p.mag_heading_sigma_deg * DEG) ** 2
    alpha = 1.0 / max(p.mag_noise_window_s * p.mag_rate_hz, 1.0)
    excess = min(innovation * innovation, p.mag_gate_sigmas**2 * top) - predicted_var
    return min(max(var + alpha * (excess - var), (p.mag_heading_sigma_min_deg * DEG) ** 2), top)


def learn_step_s(last_usec: int | None, t_usec: int) -> float:
    """The time (s) a fix at ``t_usec`` learns over, since the fix at ``last_usec`` (None: none
    since the start or an outage), at most ``LEARN_STEP_MAX_S``."""
    return 0.0 if last_usec is None else min(max(t_usec - last_usec, 0) * 1e-6, LEARN_STEP_MAX_S)


def scale_scores(nu: float, s: float, hmh: NDArray[np.float64], d_nu: NDArray[np.float64],
                 p: AidedParams) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One scalar innovation ν of variance s, whose variance grows by ``hmh`` = hᵀ·M_j·h and
    which changes by ``d_nu`` = −hᵀ·ξ_j per unit of each θ_j: the log-likelihood's slope in θ
    (N_SCALES,) and the (Fisher) information on θ (N_SCALES, N_SCALES) (see
    ``AidedParams.process_noise_window_s``); ν²/s at most the gate's square."""
    g = hmh / s
    nis = min(nu * nu / s, p.gnss_gate_sigmas**2)
    z = math.copysign(math.sqrt(nis), nu) / math.sqrt(s)  # ν/s, ν clipped as ν²/s
    return 0.5 * g * (nis - 1.0) - z * d_nu, 0.5 * np.outer(g, g) + np.outer(d_nu, d_nu) / s


def start_log_scales(p: AidedParams) -> NDArray[np.float64]:
    """θ = (ln λ, ln μ) at the start: ``imu_noise_scale_start`` and ``gyro_bias_walk_scale_start``
    within their bounds (see ``AidedParams``)."""
    low = np.log([p.imu_noise_scale_min, p.gyro_bias_walk_scale_min])
    return np.clip(np.log([p.imu_noise_scale_start, p.gyro_bias_walk_scale_start]), low, 0.0)


def learned_scales(log_scales: NDArray[np.float64], info: NDArray[np.float64], score: NDArray[np.float64],
                   fix_info: NDArray[np.float64], alpha: float,
                   p: AidedParams) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The process noise scales θ = (ln λ, ln μ) and the information on them after one more fix
    (see ``AidedParams``): ``score``, ``fix_info`` its velocity innovations' summed
    :func:`scale_scores`, ``alpha`` its Δt over the window: the information gathered fades
    (``PRIOR_INFO``'s does not), then a Gauss–Newton step on the scales not held at a bound by a
    slope pushing past it, each component at most ``SCALE_STEP_MAX``, then bounded. A fix whose
    score or information is not finite teaches nothing."""
    prior = np.eye(N_SCALES) * PRIOR_INFO
    if not (np.all(np.isfinite(score)) and np.all(np.isfinite(fix_info))):
        score, fix_info = np.zeros(N_SCALES), np.zeros((N_SCALES, N_SCALES))  # nothing learned from it
    info = (1.0 - min(alpha, 1.0)) * (info - prior) + prior + fix_info
    low = np.log([p.imu_noise_scale_min, p.gyro_bias_walk_scale_min])
    # a scale at its bound that the slope pushes past stays there; the others step without it
    free = ~(((log_scales >= 0.0) & (score > 0.0)) | ((log_scales <= low) & (score < 0.0)))
    step = np.zeros(N_SCALES)
    if free.any():
        sub = info[np.ix_(free, free)]
        if np.linalg.det(sub) > 0.0:  # else too ill-conditioned to step on
            step[free] = np.linalg.solve(sub, score[free])
    step = np.clip(np.where(np.isfinite(step), step, 0.0), -SCALE_STEP_MAX, SCALE_STEP_MAX)
    return np.clip(log_scales + step, low, 0.0), info


def lag_prior_info(p: AidedParams) -> float:
    """The information (1/s²) on a receiver's lag correction before its first fix (0: not learned)."""
    return p.gnss_lag_sigma_s**-2 if p.gnss_lag_sigma_s > 0.0 else 0.0


def compass_lag_prior_info(p: AidedParams) -> float:
    """The information (1/s²) on the compass's lag before its first heading update (0: not learned)."""
    return p.mag_lag_sigma_s**-2 if p.mag_lag_sigma_s > 0.0 else 0.0


def compass_lag_var(info: float) -> float:
    """The variance (s²) of the learned compass lag with the information ``info`` on it (0: none)."""
    return 1.0 / info if info > 0.0 else 0.0


def learned_lag(lag_s: float, info: float, nu: ArrayLike, s: ArrayLike, d_nu: ArrayLike, alpha: float,
                p: AidedParams) -> tuple[float, float]:
    """A receiver's lag correction δ (s) and the information on it after one more fix (see
    ``AidedParams.gnss_lag_sigma_s``): ``nu`` its velocity innovations (NaN: not measured), ``s``
    their variances, ``d_nu`` how they move with the lag, ∂ν/∂δ (the nominal acceleration at
    the fix's time less what the state took of it, hᵀξ_δ), ``alpha`` its Δt over the window."""
    return lag_step(lag_s, info, nu, s, d_nu, alpha, lag_prior_info(p), p.gnss_lag_max_s, p.gnss_gate_sigmas)


def lag_step(lag_s: float, info: float, nu: ArrayLike, s: ArrayLike, d_nu: ArrayLike, alpha: float,
             prior: float, lag_max_s: float, gate_sigmas: float) -> tuple[float, float]:
    """A learned lag (s) and the information on it after one more measurement: a Gauss–Newton step
    on the likelihood of its innovations ``nu`` (NaN: not measured) of variances ``s``, which move
    with the lag by ``d_nu``; the information fades by ``alpha`` (its Δt over the window) beside
    the ``prior``, each step at most ``LAG_STEP_MAX_S``, the lag within ± ``lag_max_s``. Each ν²/s
    at most the gate's square; a measurement whose terms are not finite teaches nothing."""
    score = new_info = 0.0
    for n_i, s_i, a_i in zip(np.asarray(nu, float), np.asarray(s, float), np.asarray(d_nu, float), strict=True):
        if math.isfinite(n_i) and math.isfinite(a_i) and s_i > 0.0:
            nis = min(n_i * n_i / s_i, gate_sigmas**2)
            score -= math.copysign(math.sqrt(nis), n_i) * a_i / math.sqrt(s_i)
            new_info += a_i * a_i / s_i
    if not (math.isfinite(score) and math.isfinite(new_info)):
        score = new_info = 0.0
    info = (1.0 - min(alpha, 1.0)) * (info - prior) + prior + new_info
    step = min(max(score / info, -LAG_STEP_MAX_S), LAG_STEP_MAX_S) if info > 0.0 else 0.0
    return min(max(lag_s + step, -lag_max_s), lag_max_s), info


def learned_velocity_noise(var: float, steps: list[float], configured: float, floor: float, alpha: float,
                           p: AidedParams) -> float:
    """The receiver's velocity noise R̂ (m²/s², horizontal or vertical) after one more fix (see
    ``AidedParams``): ``steps`` its components' ν_k − ε_{k−1}, ``configured`` the variance the
    parameters give (where R̂ starts: ``var`` NaN), ``floor`` the least variance, ``alpha`` the
    fix's Δt over the window."""
    base = var if math.isfinite(var) else configured
    cap = p.gnss_gate_sigmas**2 * base
    term = sum(min(0.5 * d * d, cap) for d in steps) / len(steps)
    return max(base + min(alpha, 1.0) * (term - base), floor)


def earth_field_at(place: tuple[float, float, float, int], fallback_decimal_year: float | None):
    """The World Magnetic Model's field at (lat°, lon°, alt m, UTC µs or 0), dated by the fix's UTC
    or else ``fallback_decimal_year``; None when neither dates it or the place is invalid."""
    from estimator import geomag

    lat, lon, alt, utc_usec = place
    year = geomag.decimal_year_from_unix(utc_usec * 1e-6) if utc_usec > 0 else fallback_decimal_year
    if year is None:
        return None
    try:
        return geomag.earth_field(lat, lon, alt, year)
    except ValueError:
        return None


def declination_at(place: tuple[float, float, float, int], fallback_decimal_year: float | None) -> float | None:
    """The model's declination (rad) at ``place`` (see :func:`earth_field_at`), or None."""
    ef = earth_field_at(place, fallback_decimal_year)
    return None if ef is None else math.radians(ef.declination_deg)


def _sigma(reported: float, floor: float, default: float) -> float:
    return max(reported, floor) if math.isfinite(reported) and reported > 0.0 else default
