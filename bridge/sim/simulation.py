"""Simulated vehicles: scenarios → true motion; an MPU-9250-like error model → measurements;
a GNSS receiver model → its fixes (:func:`measure_gnss`).

Pure numpy/scipy (no I/O, no MAVLink); :mod:`bridge.sim.command` turns the result into a .tlog.

Conventions (SPEC §3, :mod:`estimator.quaternion`): world NED, body FRD, ``q_nb``
rotates body vectors into NED (Hamilton, w first). Gravity ``g_n = [0, 0, 9.80665]``
m/s². The accelerometer measures the specific force ``f_b = C_bn (a_n − g_n)``, so
``[0, 0, −9.80665]`` level at rest. A gyro sample stamped ``t_k`` is the body rate
over ``(t_{k−1}, t_k]``: the true rate is ``ω_k = log(q_{k−1}* ⊗ q_k) / Δt_k``, so that
``q_k = q_{k−1} ⊗ exp(ω_k Δt_k)`` holds exactly (``exp`` of a rotation vector as in
:func:`estimator.quaternion.exp`). The first sample's interval starts one nominal
period before it; every scenario is evaluated there too, so every sample has a rate.

Timestamps are ``start_usec + round(k · 10⁶ / rate_hz)`` µs (int64): exact, without
accumulated drift; ``Δt_k`` is taken from these integers. A scenario of duration T has
⌈T·rate⌉ samples whose intervals cover (0, T] of scenario time, which starts one period
before the first sample (``start_usec``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import linalg, signal

from bridge.logs.delays import ARDUPILOT_RECEIVER_DEFAULT_MS
from bridge.logs.units import GRAVITY_M_S2
from estimator import geomag
from estimator import quaternion as quat
from estimator.gnss import GnssFixes, from_local_ned

FloatArray = NDArray[np.float64]

DEG = np.pi / 180.0


def field_ned_from_elements(
    intensity_gauss: float, declination_deg: float, inclination_deg: float
) -> FloatArray:
    """Earth-field vector in NED (gauss) from total intensity, declination (east +) and
    inclination (down +, so negative in the southern hemisphere where the field points up)."""
    d, i = declination_deg * DEG, inclination_deg * DEG
    horizontal = intensity_gauss * np.cos(i)
    return np.array([horizontal * np.cos(d), horizontal * np.sin(d), intensity_gauss * np.sin(i)])


# ArduPilot SITL's default home (CMAC, Canberra: −35.363261°, 149.165230°, 584 m): the field
# ArduPilot SITL simulates there (its declination tables), 0.5800 G, declination +12.797°
# (east), inclination −65.765° (southern hemisphere: the field points up). NED ≈ (0.2322,
# 0.0527, −0.5289) G. The scenarios' default; ``mavatt sim`` takes the WMM field at its home
# and date instead (:func:`earth_field_at`: WMM2025 on 2026-01-01 there gives 12.672°).
_SITL_FIELD = field_ned_from_elements(0.5800, 12.797, -65.765)
SITL_HOME_FIELD_NED_GAUSS: tuple[float, float, float] = (
    float(_SITL_FIELD[0]), float(_SITL_FIELD[1]), float(_SITL_FIELD[2]))
SITL_HOME_LAT_DEG = -35.363261
SITL_HOME_LON_DEG = 149.165230
SITL_HOME_ALT_M = 584.0
# The simulated date: UTC at boot time 0, 2026-01-01T00:00:00Z (fixed, so runs are reproducible).
SIM_DATE_UNIX_S = 1_767_225_600


@dataclass(frozen=True)
class Place:
    """A place on the WGS-84 ellipsoid: latitude, longitude (degrees, north and east positive)
    and altitude (m). The simulated world has no geoid: its mean sea level is the ellipsoid, so
    the altitude is both the MSL altitude a receiver reports and the ellipsoid height."""

    lat_deg: float = SITL_HOME_LAT_DEG
    lon_deg: float = SITL_HOME_LON_DEG
    alt_m: float = SITL_HOME_ALT_M

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lat_deg) and -90.0 <= self.lat_deg <= 90.0):
            raise ValueError(f"latitude must be in -90..90 deg, got {self.lat_deg}")
        if not (np.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"longitude must be in -180..180 deg, got {self.lon_deg}")
        if not (np.isfinite(self.alt_m) and geomag.MIN_ALT_M <= self.alt_m <= 20_000.0):
            raise ValueError(f"altitude must be in {geomag.MIN_ALT_M:g}..20000 m, got {self.alt_m}")

    def as_tuple(self) -> tuple[float, float, float]:
        """(lat°, lon°, alt m), the ``origin`` of :mod:`estimator.gnss`."""
        return (self.lat_deg, self.lon_deg, self.alt_m)


SITL_HOME = Place()


def earth_field_at(place: Place = SITL_HOME, date_unix_s: float = SIM_DATE_UNIX_S
                   ) -> geomag.EarthField:
    """The World Magnetic Model's field at ``place`` on ``date_unix_s`` (UTC, s since 1970):
    declination, inclination, intensity and ``ned_gauss`` (3,) — the field a simulated vehicle
    there senses (``field_ned_gauss`` of the scenarios). A flight's few hundred metres change
    it by far less than the magnetometer's noise, so one value at home serves the whole flight."""
    return geomag.earth_field(place.lat_deg, place.lon_deg, place.alt_m,
                              geomag.decimal_year_from_unix(date_unix_s))

_AXES = {"x": 0, "y": 1, "z": 2}


# --------------------------------------------------------------------------- error model
@dataclass(frozen=True)
class GyroErrorParams:
    """Gyro error model per axis (SI): ``y = (1 + scale_error)·ω + bias + d + w``, then
    saturated at ±``full_scale_rad_s`` and rounded to ``lsb_rad_s``.

    * ``bias_rad_s`` (3,): turn-on bias, rad/s.
    * ``scale_error`` (3,): fractional scale-factor error (0.001 = 0.1 %).
    * ``ar``: AR(p) coefficients φ1..φp of the drift ``d_k = Σ φ_i d_{k−i} + e_k`` (paper
      eq. 12), the same for the three axes; ``()`` for none. Must be stationary.
    * ``ar_noise_std_rad_s``: std of the AR driving noise ``e_k``, rad/s (per sample).
    * ``bias_walk_rad_s_sqrt_s``: the bias's random walk (its instability over minutes),
      rad/s/√s, the same for the three axes; 0 for none (the default: a bias that stays put).
    * ``warmup_rad_s`` (3,), ``warmup_time_s``: a thermal drift as the board warms after
      power-on: the bias moves by ``warmup_rad_s·(1 − exp(−t/warmup_time_s))``, t from the first
      sample (its rate ``warmup_rad_s/warmup_time_s`` at the start, slowing); zeros for none (the
      default).
    * ``white_noise_density_rad_s_sqrt_hz``: white rate noise density ``N``, rad/s/√Hz. The
      discrete white noise ``w_k`` has std ``N·√(fs/2)`` (noise band-limited to Nyquist, fs
      the sample rate): the datasheet's rms = density·√bandwidth (0.01 °/s/√Hz · √92 Hz ≈
      its 0.1 °/s rms at DLPF 92 Hz).
    * ``full_scale_rad_s``: saturation, rad/s (``inf``: none).
    * ``lsb_rad_s``: quantization step, rad/s (0: none).

    Defaults: an MPU-9250 (see :meth:`ImuErrorModel.mpu9250`).
    """

    bias_rad_s: tuple[float, float, float] = (0.29 * DEG, -0.31 * DEG, 0.22 * DEG)
    scale_error: tuple[float, float, float] = (1.0e-3, -0.8e-3, 0.6e-3)
    ar: tuple[float, ...] = (0.1850, 0.0798)
    ar_noise_std_rad_s: float = 0.07 * DEG
    bias_walk_rad_s_sqrt_s: float = 0.0
    warmup_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    warmup_time_s: float = 300.0
    white_noise_density_rad_s_sqrt_hz: float = 0.01 * DEG
    full_scale_rad_s: float = 2000.0 * DEG
    lsb_rad_s: float = 2000.0 * DEG / 32768.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.warmup_time_s) and self.warmup_time_s > 0.0):
            raise ValueError(f"gyro warm-up time must be > 0 s, got {self.warmup_time_s}")


@dataclass(frozen=True)
class AccelErrorParams:
    """Accelerometer error model per axis (SI): ``y = (1 + scale_error)·f + bias + w``, then
    saturated at ±``full_scale_m_s2`` and rounded to ``lsb_m_s2``.

    ``bias_m_s2`` (3,) m/s²; ``scale_error`` (3,) fraction; ``noise_density_m_s2_sqrt_hz``
    m/s²/√Hz, discrete std ``density·√(fs/2)`` as for the gyro; ``full_scale_m_s2`` (inf:
    none); ``lsb_m_s2`` (0: none).
    """

    bias_m_s2: tuple[float, float, float] = (
        3e-3 * GRAVITY_M_S2,
        -2e-3 * GRAVITY_M_S2,
        4e-3 * GRAVITY_M_S2,
    )
    scale_error: tuple[float, float, float] = (0.5e-3, -0.3e-3, 0.4e-3)
    noise_density_m_s2_sqrt_hz: float = 300e-6 * GRAVITY_M_S2
    full_scale_m_s2: float = 16.0 * GRAVITY_M_S2
    lsb_m_s2: float = 16.0 * GRAVITY_M_S2 / 32768.0


@dataclass(frozen=True)
class MagErrorParams:
    """Magnetometer error model (gauss): ``y = m + offset + w``, rounded to ``lsb_gauss``.

    ``offset_gauss`` (3,) residual hard-iron offset after calibration; ``noise_std_gauss``
    white noise std per sample (independent of the rate); ``lsb_gauss`` (0: none).
    """

    offset_gauss: tuple[float, float, float] = (0.004, -0.003, 0.006)
    noise_std_gauss: float = 0.003
    lsb_gauss: float = 0.0015


@dataclass(frozen=True)
class ImuErrorModel:
    """Errors of the three sensors of one IMU."""

    gyro: GyroErrorParams = field(default_factory=GyroErrorParams)
    accel: AccelErrorParams = field(default_factory=AccelErrorParams)
    mag: MagErrorParams = field(default_factory=MagErrorParams)
    # The autopilot's low-pass on gyro and accel before it reports them (ArduPilot's
    # INS_GYRO_FILTER / INS_ACCEL_FILTER, 20 Hz by default): a 2nd-order Butterworth at the
    # sensor's rate (:func:`autopilot_lowpass`); 0 turns it off. It also makes the quantized sensor
    # values continuous again before RAW_IMU truncates them to whole milli-units, as on
    # a real vehicle.
    lowpass_hz: float = 20.0

    @classmethod
    def mpu9250(cls) -> ImuErrorModel:
        """An MPU-9250 after the autopilot's accelerometer (and compass) calibration, with
        the gyro's turn-on bias uncalibrated (fixed numbers; the seed only draws noise).

        Gyro (±2000 °/s as ArduPilot configures it; LSB 2000/32768 °/s = 0.061 °/s):

        * bias (+0.29, −0.31, +0.22) °/s: well inside the datasheet's ±5 °/s zero-rate
          tolerance, typical of a part at room temperature. Uncalibrated, it alone makes a
          10 s turntable rotation of 100° about x off by 2.9 % (the paper's raw integration:
          3.4–4.2 %).
        * scale error (+0.10, −0.08, +0.06) %: after a factory/turntable trim. The
          datasheet's untrimmed ±3 % sensitivity tolerance would make any rate filter's
          result off by up to that much, more than the paper's 0.27–0.47 %.
        * AR(2) drift φ = (0.1850, 0.0798) (paper, MPU-9250 roll axis), driving noise
          0.07 °/s: drift std 0.072 °/s, comparable to the white noise.
        * white noise 0.01 °/s/√Hz (datasheet): 0.1 °/s rms at 200 Hz.

        Accelerometer (±16 g; LSB 16 g/32768 = 0.49 mg): bias (+3, −2, +4) mg and scale
        error (+0.05, −0.03, +0.04) % left after calibration (the datasheet's untrimmed
        ±60/±80 mg zero-g tolerance is what the calibration removes); noise 300 µg/√Hz
        (datasheet).

        Magnetometer (AK8963, 16-bit: LSB 0.15 µT = 1.5 mG): residual offset (4, −3, 6) mG
        after compass calibration; noise 3 mG per sample (an assumption: the datasheet gives
        no noise figure; this is two LSB).
        """
        return cls(GyroErrorParams(), AccelErrorParams(), MagErrorParams())

    @classmethod
    def ideal(cls) -> ImuErrorModel:
        """No errors at all: no bias, scale error, drift, noise, quantization, saturation or filter."""
        return cls(
            GyroErrorParams(
                bias_rad_s=(0.0, 0.0, 0.0),
                scale_error=(0.0, 0.0, 0.0),
                ar=(),
                ar_noise_std_rad_s=0.0,
                white_noise_density_rad_s_sqrt_hz=0.0,
                full_scale_rad_s=np.inf,
                lsb_rad_s=0.0,
            ),
            AccelErrorParams(
                bias_m_s2=(0.0, 0.0, 0.0),
                scale_error=(0.0, 0.0, 0.0),
                noise_density_m_s2_sqrt_hz=0.0,
                full_scale_m_s2=np.inf,
                lsb_m_s2=0.0,
            ),
            MagErrorParams(offset_gauss=(0.0, 0.0, 0.0), noise_std_gauss=0.0, lsb_gauss=0.0),
            lowpass_hz=0.0,
        )


# --------------------------------------------------------------------------- truth
@dataclass(frozen=True, eq=False)  # arrays: no element-wise ==
class Motion:
    """The true motion at N samples.

    * ``t_usec`` (N,) int64: vehicle time since boot, µs.
    * ``q_nb`` (N, 4): true attitude, unit, sign-continuous (neighbours have a
      non-negative dot product; the first has w ≥ 0).
    * ``omega_b_rad_s`` (N, 3): true body rate over (t_{k−1}, t_k], rad/s.
    * ``accel_b_m_s2`` (N, 3): true specific force in body, m/s².
    * ``mag_b_gauss`` (N, 3): true magnetic field in body, gauss.
    * ``vel_n_m_s``, ``pos_n_m`` (N, 3) or None: velocity and position (NED, relative to
      home), for HIL_STATE_QUATERNION.
    """

    t_usec: np.ndarray
    q_nb: np.ndarray
    omega_b_rad_s: np.ndarray
    accel_b_m_s2: np.ndarray
    mag_b_gauss: np.ndarray
    vel_n_m_s: np.ndarray | None = None
    pos_n_m: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_usec)


def _time_grid(n_samples: int, rate_hz: float, start_usec: int) -> tuple[np.ndarray, FloatArray]:
    """Sample times with one extra sample before the first: int64 µs (N+1,), and the scenario
    time in s (N+1,), which is 0 at that extra sample: the start of the first interval."""
    if not np.isfinite(rate_hz) or rate_hz <= 0.0 or rate_hz > 1e6:
        raise ValueError(f"rate_hz must be in (0, 1e6], got {rate_hz}")
    if n_samples < 2:
        raise ValueError(f"a scenario needs at least 2 samples, got {n_samples}")
    if start_usec < 0:
        raise ValueError(f"start_usec must be >= 0, got {start_usec}")
    k = np.arange(-1, n_samples, dtype=np.int64)
    offset = np.round(k * (1e6 / rate_hz)).astype(np.int64)
    t_usec = np.int64(start_usec) + offset
    return t_usec, (offset - offset[0]) * 1e-6


def _n_samples(duration_s: float, rate_hz: float) -> int:
    if not np.isfinite(duration_s) or duration_s <= 0.0:
        raise ValueError(f"duration must be > 0 s, got {duration_s}")
    return int(np.ceil(duration_s * rate_hz - 1e-6))


def _motion(
    t_usec: np.ndarray,
    q_nb: FloatArray,
    accel_n_m_s2: FloatArray,
    field_ned_gauss: ArrayLike,
    vel_n_m_s: FloatArray,
    pos_n_m: FloatArray,
) -> Motion:
    """Assemble a :class:`Motion` from (N+1) samples whose first one only sets the first rate."""
    q = q_nb / np.linalg.norm(q_nb, axis=-1, keepdims=True)
    # Sign continuity: flip a sample whose dot product with its predecessor is negative.
    flips = np.concatenate(([q[0, 0] < 0.0], np.sum(q[1:] * q[:-1], axis=-1) < 0.0))
    q = q * np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)[:, None]
    dt_s = np.diff(t_usec).astype(float) * 1e-6
    omega = quat.log(quat.multiply(quat.conjugate(q[:-1]), q[1:])) / dt_s[:, None]
    omega[np.all(q[1:] == q[:-1], axis=1)] = 0.0  # at rest exactly, not to rounding
    q_bn = quat.conjugate(q[1:])
    g_n = np.array([0.0, 0.0, GRAVITY_M_S2])
    field_n = np.broadcast_to(np.asarray(field_ned_gauss, dtype=float), (len(q_bn), 3))
    return Motion(
        t_usec=t_usec[1:].copy(),
        q_nb=q[1:].copy(),
        omega_b_rad_s=omega,
        accel_b_m_s2=quat.rotate(q_bn, accel_n_m_s2[1:] - g_n),
        mag_b_gauss=quat.rotate(q_bn, field_n),
        vel_n_m_s=np.array(vel_n_m_s[1:], dtype=float),
        pos_n_m=np.array(pos_n_m[1:], dtype=float),
    )


def stationary(
    duration_s: float = 60.0,
    rate_hz: float = 200.0,
    attitude_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
    start_usec: int = 1_000_000,
    *,
    field_ned_gauss: ArrayLike = SITL_HOME_FIELD_NED_GAUSS,
) -> Motion:
    """At rest in the attitude (roll, pitch, yaw) rad for ``duration_s`` (⌈duration·rate⌉
    samples): zero rate, ``f_b = C_bn·[0, 0, −g]``, ``m_b = C_bn·field_ned``."""
    t_usec, _ = _time_grid(_n_samples(duration_s, rate_hz), rate_hz, start_usec)
    q = np.broadcast_to(quat.from_euler(*attitude_rpy_rad), (len(t_usec), 4))
    zeros = np.zeros((len(t_usec), 3))
    return _motion(t_usec, q, zeros, field_ned_gauss, zeros, zeros)


def _ramp_angle(u_s: FloatArray, ramp_s: float) -> FloatArray:
    """∫₀ᵘ of a raised-cosine rate ramp 0 → 1 over ``ramp_s``, for u in [0, ramp_s]."""
    return u_s / 2.0 - ramp_s / (2.0 * np.pi) * np.sin(np.pi * u_s / ramp_s)


def _turntable_angle_deg(rate_deg_s: float, angle_deg: float | None) -> float:
    if not np.isfinite(rate_deg_s) or rate_deg_s == 0.0:
        raise ValueError(f"turntable rate must be nonzero, got {rate_deg_s} °/s")
    if angle_deg is None:
        return float(100.0 * np.sign(rate_deg_s))
    if not np.isfinite(angle_deg) or angle_deg == 0.0 or np.sign(angle_deg) != np.sign(rate_deg_s):
        raise ValueError(f"turntable angle {angle_deg}° must be nonzero with the rate's sign")
    return float(angle_deg)


def turntable_duration_s(
    rate_deg_s: float = -10.0,
    angle_deg: float | None = None,
    rest_before_s: float = 10.0,
    rest_after_s: float = 5.0,
    ramp_s: float = 0.2,
) -> float:
    """Length of :func:`turntable`'s experiment, s: rest + |angle/rate| + ramp + rest."""
    angle_deg = _turntable_angle_deg(rate_deg_s, angle_deg)
    return rest_before_s + angle_deg / rate_deg_s + ramp_s + rest_after_s


def turntable(
    rate_deg_s: float = -10.0,
    angle_deg: float | None = None,
    rest_before_s: float = 10.0,
    rest_after_s: float = 5.0,
    rate_hz: float = 200.0,
    axis: str = "x",
    ramp_s: float = 0.2,
    *,
    attitude_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
    start_usec: int = 1_000_000,
    field_ned_gauss: ArrayLike = SITL_HOME_FIELD_NED_GAUSS,
) -> Motion:
    """The paper's turntable test (table 1): at rest for ``rest_before_s``, then a rotation
    about the body ``axis`` at ``rate_deg_s`` until the total angle is ``angle_deg``
    (default 100° with the sign of the rate), then at rest for ``rest_after_s``.

    The rate steps are raised-cosine ramps of ``ramp_s`` (0: ideal steps): the rate is
    constant for ``|angle/rate| − ramp_s`` and the rotation lasts ``|angle/rate| + ramp_s``,
    so the total rotation is exactly ``angle_deg``. Starts from ``attitude_rpy_rad``.
    Duration: ``rest_before_s + |angle/rate| + ramp_s + rest_after_s``.
    """
    if axis not in _AXES:
        raise ValueError(f"axis must be one of x, y, z, got {axis!r}")
    angle_deg = _turntable_angle_deg(rate_deg_s, angle_deg)
    if rest_before_s < 0.0 or rest_after_s < 0.0 or ramp_s < 0.0:
        raise ValueError("rest and ramp durations must be >= 0 s")
    spin_s = angle_deg / rate_deg_s  # > 0
    if spin_s < ramp_s:
        raise ValueError(f"the rotation ({spin_s:g} s) is shorter than the ramp ({ramp_s:g} s)")
    total_s = turntable_duration_s(rate_deg_s, angle_deg, rest_before_s, rest_after_s, ramp_s)
    t_usec, tau_s = _time_grid(_n_samples(total_s, rate_hz), rate_hz, start_usec)

    rate = rate_deg_s * DEG
    angle = angle_deg * DEG
    u = tau_s - rest_before_s  # time since the rotation started
    end = spin_s + ramp_s  # the rotation stops at u = end
    theta = np.zeros_like(u)
    if ramp_s > 0.0:
        up = (u > 0.0) & (u < ramp_s)
        theta[up] = rate * _ramp_angle(u[up], ramp_s)
        down = (u > end - ramp_s) & (u < end)
        theta[down] = angle - rate * _ramp_angle(end - u[down], ramp_s)
    steady = (u >= ramp_s) & (u <= end - ramp_s)
    theta[steady] = rate * (ramp_s / 2.0 + (u[steady] - ramp_s))
    theta[u >= end] = angle

    rotvec = np.zeros((len(u), 3))
    rotvec[:, _AXES[axis]] = theta
    q = quat.multiply(quat.from_euler(*attitude_rpy_rad), quat.exp(rotvec))
    zeros = np.zeros((len(u), 3))
    return _motion(t_usec, q, zeros, field_ned_gauss, zeros, zeros)


@dataclass(frozen=True)
class _Sines:
    """A sum of sinusoids per column: x(t) = Σ_j amp_j·sin(2π f_j t + φ_j); shapes (n, m)."""

    amp: FloatArray
    freq_hz: FloatArray
    phase: FloatArray

    @classmethod
    def random(cls, rng: np.random.Generator, n: int, m: int, band_hz: tuple[float, float],
               ) -> _Sines:
        return cls(
            rng.standard_normal((n, m)),
            rng.uniform(band_hz[0], band_hz[1], (n, m)),
            rng.uniform(0.0, 2.0 * np.pi, (n, m)),
        )

    def scaled(self, amp: FloatArray) -> _Sines:
        return _Sines(amp, self.freq_hz, self.phase)

    def value(self, t_s: FloatArray) -> FloatArray:
        arg = 2.0 * np.pi * self.freq_hz[None] * t_s[:, None, None] + self.phase[None]
        return np.sum(self.amp[None] * np.sin(arg), axis=1)

    def derivative(self, t_s: FloatArray) -> FloatArray:
        w = 2.0 * np.pi * self.freq_hz
        arg = w[None] * t_s[:, None, None] + self.phase[None]
        return np.sum((self.amp * w)[None] * np.cos(arg), axis=1)


def _window(t_s: FloatArray, t0: float, t1: float, blend_s: float) -> tuple[FloatArray, FloatArray]:
    """Smooth (C²) window rising over [t0, t0+blend], falling over [t1−blend, t1]: value, d/dt."""

    def step(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.clip(x, 0.0, 1.0)
        return x**3 * (10.0 - 15.0 * x + 6.0 * x * x), 30.0 * x * x * (1.0 - x) ** 2

    rise, drise = step((t_s - t0) / blend_s)
    fall, dfall = step((t1 - t_s) / blend_s)
    return rise * fall, (drise * fall - rise * dfall) / blend_s


def _cumtrapz(y: FloatArray, t_s: FloatArray) -> FloatArray:
    """Cumulative trapezoidal integral along axis 0, starting at 0."""
    inc = 0.5 * (y[1:] + y[:-1]) * np.diff(t_s).reshape((-1,) + (1,) * (y.ndim - 1))
    return np.concatenate((np.zeros_like(y[:1]), np.cumsum(inc, axis=0)))


def flight(
    duration_s: float = 120.0,
    rate_hz: float = 200.0,
    seed: int = 0,
    *,
    hover_s: float = 10.0,
    hover_end_s: float = 5.0,
    max_tilt_deg: float = 25.0,
    maneuver_band_hz: tuple[float, float] = (0.05, 0.3),
    yaw_rate_max_deg_s: float = 30.0,
    vertical_speed_max_m_s: float = 0.5,
    circle_s: float = 20.0,
    circle_start_s: float | None = None,
    circle_speed_m_s: float = 5.0,
    circle_accel_m_s2: float = 2.5,
    circle_direction: int = 1,
    blend_s: float = 4.0,
    initial_yaw_deg: float = 0.0,
    altitude_m: float = 10.0,
    start_usec: int = 1_000_000,
    field_ned_gauss: ArrayLike = SITL_HOME_FIELD_NED_GAUSS,
) -> Motion:
    """A multicopter-like flight (point-mass model, thrust along −z_body, no drag).

    Segments: level hover for ``hover_s`` (at ``altitude_m``, heading
    ``initial_yaw_deg``), random manoeuvres, a circling segment, random manoeuvres, level
    hover for the last ``hover_end_s``; the segments blend over ``blend_s`` with C²
    windows, so rates are continuous.

    * Manoeuvres: horizontal velocity = a sum of 8 random sinusoids per axis in
      ``maneuver_band_hz``, scaled so that the largest tilt (angle between body z and down)
      of the whole flight is ``max_tilt_deg`` (never more); vertical speed a sum of
      sinusoids with |v_d| ≤ ``vertical_speed_max_m_s``; yaw rate a sum of sinusoids with
      |ψ̇| ≤ ``yaw_rate_max_deg_s`` (yaw turns).
    * Circle (sustained linear acceleration; ``circle_s = 0`` for none): for ``circle_s``
      starting at ``circle_start_s`` (default: centred in the manoeuvring span), speed
      ``circle_speed_m_s`` with centripetal acceleration ``circle_accel_m_s2`` (tilt
      atan(a/g)), yaw turning with the velocity (rate a/v; ``circle_direction`` +1 turns
      right, i.e. clockwise seen from above).

    The attitude follows from the acceleration as for a multicopter: the thrust, along body
    −z, supplies ``a_n − g_n``; so body z points along ``−(a_n − g_n)`` (horizontal
    acceleration g·tan(tilt) in the tilt direction) and the accelerometer reads
    ``[0, 0, −|a_n − g_n|]``. Velocity is analytic; yaw and position are integrated from
    their rates on the sample grid. Everything random comes from ``seed``.
    """
    for name, value in (("hover_s", hover_s), ("hover_end_s", hover_end_s),
                        ("circle_s", circle_s), ("altitude_m", altitude_m)):
        if not np.isfinite(value) or value < 0.0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    if not 0.0 < max_tilt_deg < 80.0:
        raise ValueError(f"max_tilt_deg must be in (0, 80), got {max_tilt_deg}")
    if blend_s <= 0.0:
        raise ValueError(f"blend_s must be > 0, got {blend_s}")
    if not 0.0 < maneuver_band_hz[0] <= maneuver_band_hz[1]:
        raise ValueError(f"bad maneuver_band_hz {maneuver_band_hz}")
    t_usec, t_s = _time_grid(_n_samples(duration_s, rate_hz), rate_hz, start_usec)
    rng = np.random.default_rng(seed)
    n_sines = 8
    horiz = _Sines.random(rng, n_sines, 2, maneuver_band_hz)
    vert = _Sines.random(rng, n_sines, 1, maneuver_band_hz)
    yaw = _Sines.random(rng, n_sines, 1, (maneuver_band_hz[0] / 5.0, maneuver_band_hz[1] / 5.0))
    # Amplitudes: equal acceleration per sinusoid (velocity amp ∝ 1/f); bounded sums.
    horiz = horiz.scaled(horiz.amp / (2.0 * np.pi * horiz.freq_hz))
    vert = vert.scaled(vertical_speed_max_m_s * vert.amp / np.sum(np.abs(vert.amp)))
    yaw = yaw.scaled(yaw_rate_max_deg_s * DEG * yaw.amp / np.sum(np.abs(yaw.amp)))

    m0, m1 = hover_s, duration_s - hover_end_s  # the manoeuvring span
    span_on, dspan_on = (_window(t_s, m0, m1, blend_s) if m1 > m0
                         else (np.zeros_like(t_s), np.zeros_like(t_s)))
    n = len(t_s)
    v_circ = np.zeros((n, 3))
    a_circ = np.zeros((n, 3))
    yaw_rate_circ = 0.0
    w_c, dw_c = np.zeros(n), np.zeros(n)
    if circle_s > 0.0:
        if circle_speed_m_s <= 0.0 or circle_accel_m_s2 <= 0.0 or circle_direction not in (1, -1):
            raise ValueError("circle speed and acceleration must be > 0, direction ±1")
        c0 = (m0 + m1 - circle_s) / 2.0 if circle_start_s is None else circle_start_s
        c1 = c0 + circle_s
        if c0 < m0 or c1 > m1:
            raise ValueError(
                f"the circle [{c0:g}, {c1:g}] s does not fit the manoeuvring span "
                f"[{m0:g}, {m1:g}] s; lengthen the flight or set circle_s = 0"
            )
        w_c, dw_c = _window(t_s, c0, c1, blend_s)
        yaw_rate_circ = circle_direction * circle_accel_m_s2 / circle_speed_m_s
    # Random manoeuvres fill the span except where the circle is.
    w_r, dw_r = span_on * (1.0 - w_c), dspan_on * (1.0 - w_c) - span_on * dw_c

    # Yaw: integrate its blended rate; the circle's course turns with the heading.
    yaw_rate = w_r * yaw.value(t_s)[:, 0] + w_c * yaw_rate_circ
    psi = initial_yaw_deg * DEG + _cumtrapz(yaw_rate, t_s)
    if circle_s > 0.0:
        course = psi  # the velocity's course: at the circle's start, the current heading
        v_circ[:, 0] = circle_speed_m_s * np.cos(course)
        v_circ[:, 1] = circle_speed_m_s * np.sin(course)
        # d/dt of the course is the yaw rate; inside the circle that is exactly a/v.
        a_circ[:, 0] = -circle_speed_m_s * np.sin(course) * yaw_rate
        a_circ[:, 1] = circle_speed_m_s * np.cos(course) * yaw_rate

    # Velocity and acceleration: v = s·w_r·v_rand_h + w_r·v_rand_d + w_c·v_circ.
    v_h, a_h = horiz.value(t_s), horiz.derivative(t_s)
    vel_rand_h = np.zeros((n, 3))
    vel_rand_h[:, :2] = w_r[:, None] * v_h
    acc_rand_h = np.zeros((n, 3))
    acc_rand_h[:, :2] = dw_r[:, None] * v_h + w_r[:, None] * a_h
    vel_fixed = w_c[:, None] * v_circ
    acc_fixed = dw_c[:, None] * v_circ + w_c[:, None] * a_circ
    vel_fixed[:, 2] = w_r * vert.value(t_s)[:, 0]
    acc_fixed[:, 2] = dw_r * vert.value(t_s)[:, 0] + w_r * vert.derivative(t_s)[:, 0]

    up_m_s2 = GRAVITY_M_S2 - acc_fixed[:, 2]  # thrust's vertical part per unit mass
    if np.any(up_m_s2 <= 0.1 * GRAVITY_M_S2):
        raise ValueError("vertical manoeuvres too violent (near free fall)")
    tan_max = np.tan(max_tilt_deg * DEG)

    def max_tan_tilt(scale: float) -> float:
        a = scale * acc_rand_h[:, :2] + acc_fixed[:, :2]
        return float(np.max(np.hypot(a[:, 0], a[:, 1]) / up_m_s2))

    if max_tan_tilt(0.0) > tan_max:
        raise ValueError(
            f"the circle alone tilts the vehicle beyond {max_tilt_deg}°: lower "
            "circle_accel_m_s2 or circle_speed_m_s, or lengthen blend_s"
        )
    scale = 0.0
    if np.any(acc_rand_h != 0.0):
        lo, hi = 0.0, 1.0
        for _ in range(200):
            if max_tan_tilt(hi) > tan_max:
                break
            lo, hi = hi, 2.0 * hi
        for _ in range(60):  # invariant: max_tan_tilt(lo) <= tan_max
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if max_tan_tilt(mid) <= tan_max else (lo, mid)
        scale = lo
    vel_n = scale * vel_rand_h + vel_fixed
    acc_n = scale * acc_rand_h + acc_fixed
    pos_n = np.array([0.0, 0.0, -altitude_m]) + _cumtrapz(vel_n, t_s)

    # Attitude: body z along −(a − g); roll/pitch in the heading frame (ZYX Euler).
    f_n = acc_n - np.array([0.0, 0.0, GRAVITY_M_S2])
    z_b = -f_n / np.linalg.norm(f_n, axis=1, keepdims=True)
    c, s = np.cos(psi), np.sin(psi)
    zx = c * z_b[:, 0] + s * z_b[:, 1]  # = cos φ sin θ
    zy = -s * z_b[:, 0] + c * z_b[:, 1]  # = −sin φ
    roll = -np.arcsin(np.clip(zy, -1.0, 1.0))
    pitch = np.arctan2(zx, z_b[:, 2])
    q = quat.from_euler(roll, pitch, psi)
    return _motion(t_usec, q, acc_n, field_ned_gauss, vel_n, pos_n)


# --------------------------------------------------------------------------- measurement
@dataclass(frozen=True, eq=False)  # arrays: no element-wise ==
class ImuMeasurements:
    """Sensor readings at the motion's samples, SI, (N, 3); already saturated and quantized.

    Besides the readings, the realized random error terms (before saturation and
    quantization) for tests: ``gyro_ar_drift_rad_s`` (the AR drift d),
    ``gyro_white_rad_s``, ``accel_white_m_s2``, ``mag_noise_gauss``; and ``lowpass_hz``, the cutoff
    of the autopilot's low-pass the gyro and accelerometer went through (0: none).
    """

    t_usec: np.ndarray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    mag_gauss: FloatArray
    gyro_ar_drift_rad_s: FloatArray
    gyro_white_rad_s: FloatArray
    accel_white_m_s2: FloatArray
    mag_noise_gauss: FloatArray
    lowpass_hz: float = 0.0

    def __len__(self) -> int:
        return len(self.t_usec)


def white_noise_std(density_per_sqrt_hz: float, rate_hz: float) -> float:
    """Per-sample std of white noise of one-sided density ``N`` sampled at ``rate_hz`` with
    bandwidth Nyquist: ``N·√(fs/2)``."""
    return density_per_sqrt_hz * np.sqrt(rate_hz / 2.0)


def ar_stationary_cov(ar: tuple[float, ...], noise_std: float) -> FloatArray:
    """Stationary covariance (p, p) of the AR(p) state [d_k, d_{k−1}, …, d_{k−p+1}].

    Raises ValueError unless the process is stationary (all roots inside the unit circle).
    """
    p = len(ar)
    companion = np.zeros((p, p))
    companion[0] = ar
    companion[1:, :-1] = np.eye(p - 1)
    if np.max(np.abs(np.linalg.eigvals(companion))) >= 1.0:
        raise ValueError(f"AR coefficients {ar} are not stationary")
    q = np.zeros((p, p))
    q[0, 0] = noise_std**2
    return linalg.solve_discrete_lyapunov(companion, q)


def ar_drift(
    ar: tuple[float, ...], noise_std: float, n: int, rng: np.random.Generator, n_axes: int = 3
) -> FloatArray:
    """A stationary AR(p) series (n, n_axes): ``d_k = Σ φ_i d_{k−i} + e_k``, e ~ N(0, σ²).

    Starts in the stationary distribution (its initial state is drawn from
    :func:`ar_stationary_cov`), so there is no transient.
    """
    if not ar or noise_std == 0.0:
        return np.zeros((n, n_axes))
    p = len(ar)
    chol = np.linalg.cholesky(ar_stationary_cov(ar, noise_std))
    past = chol @ rng.standard_normal((p, n_axes))  # rows: d_{−1}, d_{−2}, …
    e = noise_std * rng.standard_normal((n, n_axes))
    a = np.concatenate(([1.0], -np.asarray(ar, dtype=float)))
    zi = np.stack([signal.lfiltic([1.0], a, past[:, j]) for j in range(n_axes)], axis=1)
    out, _ = signal.lfilter([1.0], a, e, axis=0, zi=zi)
    return out


def _adc(x: FloatArray, full_scale: float, lsb: float) -> FloatArray:
    """Saturate at ±full_scale, then round to the LSB (0: no rounding)."""
    y = np.clip(x, -full_scale, full_scale)
    return np.round(y / lsb) * lsb if lsb > 0.0 else y


SENSOR_RATE_HZ = 1000.0  # the rate an autopilot samples and low-passes its IMU at, before it reports


def autopilot_lowpass(x: np.ndarray, cutoff_hz: float, rate_hz: float, interval_means: bool = False) -> np.ndarray:
    """2nd-order Butterworth low-pass along axis 0, as an autopilot runs it: at the sensor's rate
    (``SENSOR_RATE_HZ``, at least), then read at each output sample's instant; started in steady
    state (no transient). ``x[k]`` is the value at t_k (the motion's specific force), or with
    ``interval_means`` the mean over the interval before it (the motion's rates), which is then
    placed at that interval's middle; the samples are linearly interpolated between. The output
    at sample k is the filtered signal at t_k — a point sample, as ArduPilot logs and sends its
    filtered IMU (:mod:`bridge.logs.delays`). Its delay is then the filter's own
    (:func:`estimator.latency.butterworth_delay_s`: 11.3 ms at 20 Hz) on the value at that
    instant, whatever the output rate; a filter run at a 50 Hz output rate would delay by less
    than half that."""
    if cutoff_hz <= 0:
        return x
    up = 2 * max(1, math.ceil(SENSOR_RATE_HZ / (2.0 * rate_hz)))  # even: t_k − Δ/2 is a point of the fine grid
    fine_rate = up * rate_hz
    if cutoff_hz >= fine_rate / 2:
        return x
    # fine[j·up] = x[j], at t_j (t_j − Δ/2 for interval means); between them the straight line;
    # after the last, held as long as it takes to reach the last t_k
    shift = up // 2 if interval_means else 0
    frac = np.arange(up) / up
    fine = x[:-1, None, :] * (1.0 - frac)[None, :, None] + x[1:, None, :] * frac[None, :, None]
    fine = np.concatenate([fine.reshape(-1, x.shape[1]), np.repeat(x[-1:], shift + 1, axis=0)])
    b, a = signal.butter(2, cutoff_hz / (fine_rate / 2))
    zi = signal.lfilter_zi(b, a)[:, None] * fine[:1]
    return signal.lfilter(b, a, fine, axis=0, zi=zi)[0][shift::up][: x.shape[0]]


def measure(motion: Motion, model: ImuErrorModel, seed: int) -> ImuMeasurements:
    """Sensor readings of ``motion`` through ``model``; noise from ``seed``.

    * gyro ``(1 + s)·ω + b + b_t + b_w + d + w``, b_t the warm-up drift, b_w the bias's random walk,
      d the AR drift, w white with std ``density·√(fs/2)`` (:func:`white_noise_std`), fs the mean
      sample rate;
    * accel ``(1 + s)·f + b + w``; mag ``m + offset + w``;
    * then each is saturated and quantized (:class:`GyroErrorParams` and siblings).

    The five random streams (AR drift, gyro white, accel white, mag noise, gyro bias walk) are
    independent children of ``np.random.SeedSequence(seed)``: changing one sensor's parameters
    does not change the others' noise.
    """
    n = len(motion.t_usec)
    if n < 2:
        raise ValueError("measure needs at least 2 samples (the rate comes from the times)")
    t = np.asarray(motion.t_usec, dtype=np.int64)
    rate_hz = (n - 1) * 1e6 / float(t[-1] - t[0])
    rng_ar, rng_gyro, rng_accel, rng_mag, rng_walk = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5)
    )
    g, a, m = model.gyro, model.accel, model.mag

    drift = ar_drift(tuple(g.ar), g.ar_noise_std_rad_s, n, rng_ar)
    gyro_white = white_noise_std(g.white_noise_density_rad_s_sqrt_hz, rate_hz) * (
        rng_gyro.standard_normal((n, 3)))
    steps = g.bias_walk_rad_s_sqrt_s * np.sqrt(np.diff(t, prepend=t[0]) * 1e-6)[:, None]
    bias_walk = np.cumsum(steps * rng_walk.standard_normal((n, 3)), axis=0)
    warmup = np.asarray(g.warmup_rad_s) * -np.expm1(-(t - t[0])[:, None] * 1e-6 / g.warmup_time_s)
    gyro = ((1.0 + np.asarray(g.scale_error)) * motion.omega_b_rad_s + np.asarray(g.bias_rad_s)
            + warmup + bias_walk + drift + gyro_white)

    accel_white = white_noise_std(a.noise_density_m_s2_sqrt_hz, rate_hz) * (
        rng_accel.standard_normal((n, 3)))
    accel = ((1.0 + np.asarray(a.scale_error)) * motion.accel_b_m_s2 + np.asarray(a.bias_m_s2)
             + accel_white)

    mag_noise = m.noise_std_gauss * rng_mag.standard_normal((n, 3))
    mag = motion.mag_b_gauss + np.asarray(m.offset_gauss) + mag_noise

    return ImuMeasurements(
        t_usec=t.copy(),
        gyro_rad_s=autopilot_lowpass(_adc(gyro, g.full_scale_rad_s, g.lsb_rad_s), model.lowpass_hz, rate_hz,
                                     interval_means=True),
        accel_m_s2=autopilot_lowpass(_adc(accel, a.full_scale_m_s2, a.lsb_m_s2), model.lowpass_hz, rate_hz),
        mag_gauss=_adc(mag, np.inf, m.lsb_gauss),
        gyro_ar_drift_rad_s=drift,
        gyro_white_rad_s=gyro_white,
        accel_white_m_s2=accel_white,
        mag_noise_gauss=mag_noise,
        lowpass_hz=float(model.lowpass_hz) if model.lowpass_hz > 0 else 0.0,
    )


# --------------------------------------------------------------------------- GNSS receiver
RECEIVER_LAG_S = ARDUPILOT_RECEIVER_DEFAULT_MS * 1e-3  # a u-blox M8 and later, as ArduPilot's driver takes it
_GNSS_SPAWN_KEY = 0x474E5353  # "GNSS": the receiver's noise, independent of measure()'s streams


@dataclass(frozen=True)
class GnssReceiverParams:
    """A GNSS receiver as ArduPilot's GPS driver reports it (SI; per-axis 1σ).

    Timing:

    * ``rate_hz``: fixes per second (5, a u-blox M8/M9 as ArduPilot configures it).
    * ``delay_s``, ``delay_jitter_s``: a fix's message arrives ``delay_s`` ± ``jitter`` (uniform)
      after its sample time (the receiver computes, then sends at 115200 baud, then the
      autopilot's driver parses it: 0.1–0.3 s; the telemetry link adds more). Jitter at most the
      delay and below half a period, so fixes never arrive before they are measured nor out of
      order.
    * :meth:`receiver_lag_s`: of that delay, the part before the autopilot's driver has the fix:
      ArduPilot stamps its GPS_RAW_INT with that moment, not the sample time, and its EKF takes
      the fix as 120 ms older for a u-blox M8 and later (AP_GPS_UBLOX ``get_lag``): 120 ms, or
      less when the whole delay (less its jitter) is shorter.

    Errors (position in the local NED frame, m; velocity m/s):

    * ``*_markov_std_m``, ``markov_time_constant_s``: a first-order Gauss–Markov error per axis
      (stationary std σ, correlation exp(−Δt/τ)): the slowly wandering part from the
      atmosphere, orbits and multipath. Horizontal 0.6 m (a single-frequency receiver with
      SBAS in open sky: CEP ≈ 1.18·σ ≈ 0.7 m), vertical 1.2 m (VDOP > HDOP), τ = 100 s.
    * ``*_white_std_m``: white position noise per fix (receiver thermal noise): 0.1 m
      horizontal, 0.2 m vertical.
    * ``horiz_vel_std_m_s``, ``vert_vel_std_m_s``: white velocity noise per fix (Doppler):
      0.07 and 0.1 m/s.

    What the receiver reports besides: ``fix_type`` (3: 3-D fix), ``satellites`` and
    ``hdop``/``vdop`` (constant); its accuracies (:meth:`h_acc_m`, :meth:`v_acc_m`,
    :meth:`vel_acc_m_s`) are the model's own 1σ, at least 1 mm (mm/s): a receiver reports 0 only
    for "unknown".
    """

    rate_hz: float = 5.0
    delay_s: float = 0.2
    delay_jitter_s: float = 0.02
    horiz_markov_std_m: float = 0.6
    vert_markov_std_m: float = 1.2
    markov_time_constant_s: float = 100.0
    horiz_white_std_m: float = 0.1
    vert_white_std_m: float = 0.2
    horiz_vel_std_m_s: float = 0.07
    vert_vel_std_m_s: float = 0.1
    fix_type: int = 3
    satellites: int = 16
    hdop: float = 0.8
    vdop: float = 1.3

    def receiver_lag_s(self) -> float:
        """From a fix's sample time to the autopilot's driver having it (see the class docstring)."""
        return min(RECEIVER_LAG_S, self.delay_s - self.delay_jitter_s)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rate_hz) and 0.0 < self.rate_hz <= 100.0):
            raise ValueError(f"GNSS rate must be in (0, 100] Hz, got {self.rate_hz}")
        if not (np.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 5.0):
            raise ValueError(f"GNSS delay must be in 0..5 s, got {self.delay_s}")
        if not (np.isfinite(self.delay_jitter_s) and 0.0 <= self.delay_jitter_s <= self.delay_s
                and 2.0 * self.delay_jitter_s < 1.0 / self.rate_hz):
            raise ValueError(f"GNSS delay jitter {self.delay_jitter_s} s must be in 0..delay "
                             f"({self.delay_s} s) and below half a period ({0.5 / self.rate_hz} s)")
        stds = (self.horiz_markov_std_m, self.vert_markov_std_m, self.horiz_white_std_m,
                self.vert_white_std_m, self.horiz_vel_std_m_s, self.vert_vel_std_m_s)
        if not all(np.isfinite(v) and v >= 0.0 for v in stds):
            raise ValueError(f"GNSS error stds must be >= 0, got {stds}")
        if not (np.isfinite(self.markov_time_constant_s) and self.markov_time_constant_s > 0.0):
            raise ValueError(f"Gauss-Markov time constant must be > 0 s, got {self.markov_time_constant_s}")
        if self.fix_type < 3:
            raise ValueError(f"the simulated receiver has a 3-D fix or better, got fix_type {self.fix_type}")

    @classmethod
    def ideal(cls, rate_hz: float = 5.0, delay_s: float = 0.2, delay_jitter_s: float = 0.0
              ) -> GnssReceiverParams:
        """No position or velocity errors; the timing (rate, delay; no jitter) kept."""
        return cls(rate_hz=rate_hz, delay_s=delay_s, delay_jitter_s=delay_jitter_s,
                   horiz_markov_std_m=0.0, vert_markov_std_m=0.0, horiz_white_std_m=0.0,
                   vert_white_std_m=0.0, horiz_vel_std_m_s=0.0, vert_vel_std_m_s=0.0)

    def h_acc_m(self) -> float:
        """Reported horizontal position accuracy: the per-axis 1σ of the error model, ≥ 1 mm."""
        return max(float(np.hypot(self.horiz_markov_std_m, self.horiz_white_std_m)), 1e-3)

    def v_acc_m(self) -> float:
        """Reported vertical position accuracy, 1σ, ≥ 1 mm."""
        return max(float(np.hypot(self.vert_markov_std_m, self.vert_white_std_m)), 1e-3)

    def vel_acc_m_s(self) -> float:
        """Reported speed accuracy: the horizontal velocity noise's 1σ, ≥ 1 mm/s."""
        return max(self.horiz_vel_std_m_s, 1e-3)


@dataclass(frozen=True, eq=False)  # arrays: no element-wise ==
class GnssMeasurements:
    """What the simulated receiver reports, and the truth behind it, for N fixes in time order.

    * ``fixes``: the receiver's solution as :class:`estimator.gnss.GnssFixes` (floats, before
      MAVLink's rounding; the full NED velocity, down included). ``t_usec`` is the sample
      time; ``t_arrival_usec`` the time of the IMU sample the fix's message follows in the
      stream (the latest at or before its arrival), as a reader of the log sees it;
      ``utc_usec`` = date + sample time.
    * ``arrival_usec`` (N,) int64: when the message arrives, µs on the boot clock
      (sample time + delay ± jitter); ``after_sample`` (N,) int64: the index of that IMU sample.
    * ``true_pos_n_m``, ``true_vel_n_m_s`` (N, 3): the truth at the sample time (NED from home).
    * ``pos_markov_n_m``, ``pos_white_n_m``, ``vel_error_n_m_s`` (N, 3): the realized errors;
      the reported position is home + truth + markov + white, exactly.
    * ``satellites`` (N,) int64, ``hdop``, ``vdop`` (N,): reported as such.
    * ``home``, ``date_unix_s``, ``params``: what it was simulated with.
    """

    fixes: GnssFixes
    arrival_usec: np.ndarray
    after_sample: np.ndarray
    true_pos_n_m: FloatArray
    true_vel_n_m_s: FloatArray
    pos_markov_n_m: FloatArray
    pos_white_n_m: FloatArray
    vel_error_n_m_s: FloatArray
    satellites: np.ndarray
    hdop: FloatArray
    vdop: FloatArray
    home: Place
    date_unix_s: float
    params: GnssReceiverParams

    def __len__(self) -> int:
        return len(self.arrival_usec)

    @property
    def date_usec(self) -> int:
        """UTC of boot time 0, µs since 1970."""
        return int(round(self.date_unix_s * 1e6))


def gauss_markov(std: float, time_constant_s: float, dt_s: float, n: int, rng: np.random.Generator,
                 n_axes: int = 1) -> FloatArray:
    """A stationary first-order Gauss–Markov series (n, n_axes) sampled every ``dt_s``:
    ``x_k = φ x_{k−1} + w_k``, φ = exp(−dt/τ), w ~ N(0, σ²(1 − φ²)) (the exact discretization of
    dx/dt = −x/τ + noise), starting in its stationary distribution N(0, σ²)."""
    phi = float(np.exp(-dt_s / time_constant_s))
    return ar_drift((phi,), std * np.sqrt(1.0 - phi * phi), n, rng, n_axes)


def _interp_rows(t: np.ndarray, tp: np.ndarray, fp: FloatArray) -> FloatArray:
    """Linear interpolation of each column of ``fp`` (n, 3) at ``t``."""
    t, tp = t.astype(np.float64), tp.astype(np.float64)
    return np.stack([np.interp(t, tp, fp[:, j]) for j in range(fp.shape[1])], axis=1)


def measure_gnss(
    motion: Motion,
    params: GnssReceiverParams,
    seed: int,
    *,
    home: Place = SITL_HOME,
    date_unix_s: float = SIM_DATE_UNIX_S,
) -> GnssMeasurements:
    """The fixes a receiver on ``motion`` (position ``pos_n_m`` NED from ``home``; None: at
    home, at rest) reports through ``params``; noise from ``seed``.

    Sample times: every 1/rate s from a phase in [0, 1/rate) after the first IMU sample (the
    receiver's epochs are on GPS time, not the boot clock), in whole milliseconds as ArduPilot's
    driver stamps them, without drift. The truth
    there is interpolated linearly between IMU samples (the motion is smooth at their rate).
    Only fixes that arrive by the last IMU sample are reported (the run ends first).

    Position error = Gauss–Markov + white per NED axis, velocity error white
    (:class:`GnssReceiverParams`); the reported position is the exact geodetic point
    (:func:`estimator.gnss.from_local_ned`). The random streams (phase, Gauss–Markov, white
    position, velocity, delay jitter) are independent children of a seed sequence of ``seed``
    of their own, so the receiver's noise is independent of :func:`measure`'s with the same
    seed, and changing one error term does not change the others.
    """
    t_imu = np.asarray(motion.t_usec, dtype=np.int64)
    if len(t_imu) < 2:
        raise ValueError("measure_gnss needs at least 2 motion samples")
    n_imu = len(t_imu)
    pos = np.zeros((n_imu, 3)) if motion.pos_n_m is None else np.asarray(motion.pos_n_m, float)
    vel = np.zeros((n_imu, 3)) if motion.vel_n_m_s is None else np.asarray(motion.vel_n_m_s, float)
    p = params
    rng_phase, rng_markov, rng_white, rng_vel, rng_jitter = (
        np.random.default_rng(s)
        for s in np.random.SeedSequence(seed, spawn_key=(_GNSS_SPAWN_KEY,)).spawn(5))

    # Sample times in whole milliseconds (ArduPilot's GPS driver keeps its fix times in ms).
    period_ms = 1e3 / p.rate_hz
    first = (int(t_imu[0]) // 1000 + 1 + int(rng_phase.integers(0, max(int(period_ms), 1)))) * 1000
    n_max = int((t_imu[-1] - first) // (period_ms * 1000.0)) + 1 if t_imu[-1] >= first else 0
    t_fix = first + 1000 * np.round(np.arange(n_max) * period_ms).astype(np.int64)
    jitter_s = rng_jitter.uniform(-p.delay_jitter_s, p.delay_jitter_s, n_max)
    arrival = t_fix + np.round((p.delay_s + jitter_s) * 1e6).astype(np.int64)
    arrival = np.maximum(arrival, t_fix)  # never before its sample (rounding)
    keep = (t_fix <= t_imu[-1]) & (arrival <= t_imu[-1])

    # Every stream is drawn in fix order (and the phase first): a longer run of the same seed
    # starts with the same fixes.
    dt_s = 1.0 / p.rate_hz
    std_h = np.array([p.horiz_markov_std_m, p.horiz_markov_std_m, p.vert_markov_std_m])
    markov = gauss_markov(1.0, p.markov_time_constant_s, dt_s, n_max, rng_markov, 3) * std_h
    white = rng_white.standard_normal((n_max, 3)) * np.array(
        [p.horiz_white_std_m, p.horiz_white_std_m, p.vert_white_std_m])
    vel_err = rng_vel.standard_normal((n_max, 3)) * np.array(
        [p.horiz_vel_std_m_s, p.horiz_vel_std_m_s, p.vert_vel_std_m_s])
    t_fix, arrival, markov, white, vel_err = (a[keep] for a in (t_fix, arrival, markov, white, vel_err))
    n = len(t_fix)

    true_pos = _interp_rows(t_fix, t_imu, pos) if n else np.zeros((0, 3))
    true_vel = _interp_rows(t_fix, t_imu, vel) if n else np.zeros((0, 3))
    lat, lon, alt = from_local_ned(true_pos + markov + white, home.as_tuple())
    after = np.searchsorted(t_imu, arrival, side="right") - 1
    date_usec = int(round(date_unix_s * 1e6))
    fixes = GnssFixes(
        t_usec=t_fix,
        t_arrival_usec=t_imu[after],
        fix_type=np.full(n, p.fix_type, dtype=np.int64),
        lat_deg=np.asarray(lat, dtype=np.float64).reshape(n),
        lon_deg=np.asarray(lon, dtype=np.float64).reshape(n),
        alt_m=np.asarray(alt, dtype=np.float64).reshape(n),
        vel_ned_m_s=true_vel + vel_err,
        h_acc_m=np.full(n, p.h_acc_m()),
        v_acc_m=np.full(n, p.v_acc_m()),
        speed_acc_m_s=np.full(n, p.vel_acc_m_s()),
        receiver=np.zeros(n, dtype=np.int64),
        utc_usec=date_usec + t_fix,
    )
    return GnssMeasurements(
        fixes=fixes,
        arrival_usec=arrival,
        after_sample=after.astype(np.int64),
        true_pos_n_m=true_pos,
        true_vel_n_m_s=true_vel,
        pos_markov_n_m=markov,
        pos_white_n_m=white,
        vel_error_n_m_s=vel_err,
        satellites=np.full(n, p.satellites, dtype=np.int64),
        hdop=np.full(n, p.hdop),
        vdop=np.full(n, p.vdop),
        home=home,
        date_unix_s=float(date_unix_s),
        params=p,
    )
