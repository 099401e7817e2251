"""Simulate a vehicle with an MPU-9250-like IMU and a GNSS receiver and write what it sends to a .tlog.

Scenarios (bridge.sim.simulation):
  stationary  at rest in --attitude-deg for --duration (default 60 s)
  turntable   the paper's experiment: rest 10 s, rotate about body x at
              --turntable-rate-dps (default -10) until |angle| = 100 deg, rest 5 s
              (--duration, if given, lengthens the final rest)
  flight      a multicopter flight (default 120 s): hover, manoeuvres with tilts
              up to --max-tilt-deg, yaw turns, a circle with sustained acceleration

The vehicle is at --lat/--lon/--alt (default ArduPilot SITL's home, CMAC: -35.363261,
149.165230, 584 m) on 2026-01-01; its magnetometer senses the World Magnetic Model's field
there (WMM2025: declination +12.67 deg). The GNSS receiver (bridge.sim.simulation.measure_gnss)
makes --gnss-rate-hz fixes a second (default 5) whose messages arrive --gnss-delay-s
(default 0.2) +- 0.02 s after they were measured; it is on by default except for the
turntable (a lab rig indoors, as in the paper: no sky, no fix); --no-gnss / --gnss override.

The log holds, from --sysid/--compid, in time order: HEARTBEAT at 1 Hz (quadrotor,
ArduPilot; armed in flight), one PARAM_VALUE COMPASS_DEC (the simulated field's
declination, rad; with --compass-autodec 0, and COMPASS_AUTODEC 1, as ArduPilot's defaults
log it), INS_GYRO_FILTER, INS_ACCEL_FILTER (the low-pass the IMU went through, Hz;
0 with --ideal) and, with a receiver, GPS1_DELAY_MS (its lag, ms) after the first
HEARTBEAT, with a receiver SYSTEM_TIME after every
HEARTBEAT (time_unix_usec 0 until the first fix has arrived, as ArduPilot before its clock
is set), then per sample the IMU message (--imu: RAW_IMU filled as ArduPilot does, mG /
mrad/s / mG; HIGHRES_IMU in SI with mag in gauss; SCALED_IMU) followed by
HIL_STATE_QUATERNION with the true attitude, rates, position, velocity and specific force;
each GPS_RAW_INT after the last IMU sample before its arrival, stamped (time_usec) as
ArduPilot stamps it, when its driver had the fix: the sample time on the boot clock plus the
receiver's lag (120 ms, GPS1_DELAY_MS), so the message arrives the rest of the delay later. Record
times are a fixed epoch (2026-01-01 UTC) plus vehicle time (a fix: its arrival time), so a
given command always writes the same bytes.

With --out CONN instead of -o the vehicle runs live, in real time, on a link (for example
`mavatt sim --out tcpin:127.0.0.1:5760`, then `mavatt serve --fc tcp:127.0.0.1:5760`):
it sends the same messages plus its own ATTITUDE at 10 Hz (the truth, standing in for the
autopilot's estimate), its IMU at --stream-hz until asked for another rate, every fix until
asked for another GPS_RAW_INT rate, and answers SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM
and requests for COMPASS_DEC (bridge.sim.live).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.errors import ConfigError
from bridge.logs.codec import MavlinkCodec
from bridge.logs.tlog import TlogWriter
from bridge.logs.units import GRAVITY_M_S2, si_to_scaled
from bridge.sim import simulation
from bridge.sim.simulation import GnssMeasurements, GnssReceiverParams, ImuErrorModel, ImuMeasurements, Motion, Place
from estimator import quaternion as quat
from estimator.gnss import from_local_ned

SCENARIOS = ("stationary", "turntable", "flight")
IMU_MESSAGES = ("raw_imu", "highres_imu", "scaled_imu")
DEFAULT_DURATION_S = {"stationary": 60.0, "flight": 120.0}

EPOCH_USEC = simulation.SIM_DATE_UNIX_S * 1_000_000  # 2026-01-01T00:00:00Z: host time of vehicle time 0
HEARTBEAT_PERIOD_USEC = 1_000_000
HIGHRES_FIELDS_ACCEL_GYRO_MAG = 0x1FF
GNSS_DEFAULT = {"stationary": True, "turntable": False, "flight": True}
UINT16_MAX = 0xFFFF
_BASE_MODE = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
              | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``mavatt sim`` options."""
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("-o", "--output", metavar="FILE.tlog",
                       help="write the simulated telemetry to this .tlog")
    where.add_argument("--out", metavar="CONN",
                       help="run the vehicle live, in real time, on this link (pymavlink syntax: "
                       "udpout:HOST:PORT, tcpin:HOST:PORT, ...), answering SET_MESSAGE_INTERVAL")
    parser.add_argument("--stream-hz", type=float, default=4.0, metavar="HZ",
                        help="--out: IMU message rate until asked for another (default: 4, ArduPilot's "
                        "default telemetry rate); at most --rate-hz")
    parser.add_argument("--scenario", choices=SCENARIOS, default="flight",
                        help="what the vehicle does (default: flight)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="length in seconds (default: 60 stationary, 120 flight; "
                        "turntable: as long as the experiment)")
    parser.add_argument("--rate-hz", type=float, default=200.0, metavar="HZ",
                        help="IMU sample rate (default: 200)")
    parser.add_argument("--seed", type=int, default=0, metavar="N",
                        help="seed of the flight's manoeuvres, the sensor noise and the receiver's "
                        "errors (default: 0)")
    parser.add_argument("--imu", choices=IMU_MESSAGES, default="raw_imu",
                        help="IMU message to send (default: raw_imu)")
    parser.add_argument("--attitude-deg", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                        metavar=("ROLL", "PITCH", "YAW"),
                        help="initial attitude (stationary, turntable); flight: only yaw")
    parser.add_argument("--turntable-rate-dps", type=float, default=-10.0, metavar="R",
                        help="turntable rate, deg/s (default: -10, the paper's first case)")
    parser.add_argument("--turntable-angle-deg", type=float, default=None, metavar="A",
                        help="turntable total angle, deg (default: 100 with the rate's sign)")
    parser.add_argument("--max-tilt-deg", type=float, default=25.0, metavar="DEG",
                        help="flight: largest tilt (default: 25)")
    parser.add_argument("--circle-s", type=float, default=20.0, metavar="S",
                        help="flight: length of the circling segment, 0 for none (default: 20)")
    parser.add_argument("--circle-accel", type=float, default=2.5, metavar="M_S2",
                        help="flight: centripetal acceleration while circling, m/s^2 "
                        "(default: 2.5)")
    parser.add_argument("--ideal", action="store_true",
                        help="perfect sensors: no bias, scale error, noise or quantization; a "
                        "receiver without position or velocity errors or delay jitter")
    parser.add_argument("--gyro-bias-walk", type=float, default=0.0, metavar="RAD_S_SQRT_S",
                        help="the gyro bias's random walk, rad/s/sqrt(s), each axis (default: 0, a bias "
                        "that stays put)")
    parser.add_argument("--gyro-warmup", default="0,0,0", metavar="X,Y,Z",
                        help="a board warming after power-on: the gyro bias moves by this much (deg/s per "
                        "axis) as 1 - exp(-t/T), T = --gyro-warmup-time-s (default: 0,0,0, none)")
    parser.add_argument("--gyro-warmup-time-s", type=float, default=300.0, metavar="S",
                        help="the warm-up's time constant, s (default: 300)")
    parser.add_argument("--no-mag", action="store_true",
                        help="send zeros as the magnetometer (a vehicle without compass)")
    parser.add_argument("--gnss", action=argparse.BooleanOptionalAction, default=None,
                        help="a GNSS receiver sending GPS_RAW_INT and SYSTEM_TIME (default: on, except "
                        "for the turntable, a lab rig indoors); --no-gnss: none")
    parser.add_argument("--lat", type=float, default=simulation.SITL_HOME_LAT_DEG, metavar="DEG",
                        help="home latitude, deg north (default: %(default)s, ArduPilot SITL's CMAC)")
    parser.add_argument("--lon", type=float, default=simulation.SITL_HOME_LON_DEG, metavar="DEG",
                        help="home longitude, deg east (default: %(default)s)")
    parser.add_argument("--alt", type=float, default=simulation.SITL_HOME_ALT_M, metavar="M",
                        help="home altitude, m above mean sea level (default: %(default)s); the "
                        "magnetic field is the WMM's at home on 2026-01-01")
    parser.add_argument("--gnss-rate-hz", type=float, default=5.0, metavar="HZ",
                        help="GNSS fixes per second (default: 5)")
    parser.add_argument("--gnss-delay-s", type=float, default=0.2, metavar="S",
                        help="how long after its sample time a fix's message arrives "
                        "(default: 0.2; +- 0.02 s jitter, less if the delay is smaller)")
    parser.add_argument("--compass-autodec", action="store_true",
                        help="play an ArduPilot with its default COMPASS_AUTODEC 1: it logs COMPASS_DEC 0, "
                        "never the declination it learned, so a reader must take it from the WMM at the fix")
    parser.add_argument("--sysid", type=int, default=1, help="system id (default: 1)")
    parser.add_argument("--compid", type=int, default=1, help="component id (default: 1)")


def place_for(args: argparse.Namespace) -> Place:
    """Home (--lat, --lon, --alt; raises :class:`ConfigError` for bad values)."""
    try:
        return Place(getattr(args, "lat", simulation.SITL_HOME_LAT_DEG),
                     getattr(args, "lon", simulation.SITL_HOME_LON_DEG),
                     getattr(args, "alt", simulation.SITL_HOME_ALT_M))
    except ValueError as exc:
        raise ConfigError(f"home: {exc}") from exc


def gnss_params_for(args: argparse.Namespace) -> GnssReceiverParams | None:
    """The receiver the arguments describe, or None for none (--no-gnss; the turntable's default)."""
    on = getattr(args, "gnss", None)
    if on is None:
        on = GNSS_DEFAULT[args.scenario]
    if not on:
        return None
    rate_hz = getattr(args, "gnss_rate_hz", 5.0)
    delay_s = getattr(args, "gnss_delay_s", 0.2)
    if not (np.isfinite(rate_hz) and 0.0 < rate_hz <= 50.0):
        raise ConfigError(f"--gnss-rate-hz must be in (0, 50], got {rate_hz:g}")
    if not (np.isfinite(delay_s) and 0.0 <= delay_s <= 2.0):
        raise ConfigError(f"--gnss-delay-s must be in 0..2 s, got {delay_s:g}")
    if getattr(args, "ideal", False):  # no errors, no jitter: the fixed delay only
        return GnssReceiverParams.ideal(rate_hz, delay_s)
    jitter_s = min(GnssReceiverParams.delay_jitter_s, delay_s, 0.2 / rate_hz)
    return GnssReceiverParams(rate_hz=rate_hz, delay_s=delay_s, delay_jitter_s=jitter_s)


def gnss_for(args: argparse.Namespace, motion: Motion) -> GnssMeasurements | None:
    """The receiver's fixes on ``motion`` (None without a receiver); noise from --seed."""
    params = gnss_params_for(args)
    if params is None:
        return None
    return simulation.measure_gnss(motion, params, args.seed, home=place_for(args),
                                   date_unix_s=EPOCH_USEC / 1e6)


def _warmup_rad_s(text: str) -> tuple[float, float, float]:
    """``--gyro-warmup X,Y,Z`` (deg/s) in rad/s; ConfigError unless three finite numbers."""
    try:
        values = tuple(math.radians(float(v)) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--gyro-warmup must be three numbers X,Y,Z in deg/s, got {text!r}")
    return values


def motion_for(args: argparse.Namespace) -> Motion:
    """The true motion the arguments describe (raises :class:`ConfigError` for bad values);
    the magnetic field is the WMM's at home (--lat, --lon, --alt) on the simulated date."""
    field_ned = simulation.earth_field_at(place_for(args), EPOCH_USEC / 1e6).ned_gauss
    duration = args.duration
    if duration is not None and not (np.isfinite(duration) and duration > 0.0):
        raise ConfigError(f"--duration must be > 0 s, got {duration:g}")
    if not (np.isfinite(args.rate_hz) and 0.0 < args.rate_hz <= 10_000.0):
        raise ConfigError(f"--rate-hz must be in (0, 10000], got {args.rate_hz:g}")
    rpy_rad = tuple(float(v) * simulation.DEG for v in args.attitude_deg)
    try:
        if args.scenario == "stationary":
            return simulation.stationary(
                duration or DEFAULT_DURATION_S["stationary"], args.rate_hz, rpy_rad,
                field_ned_gauss=field_ned)
        if args.scenario == "turntable":
            rest_after_s = 5.0
            if duration is not None:
                rest_after_s = duration - simulation.turntable_duration_s(
                    args.turntable_rate_dps, args.turntable_angle_deg, rest_after_s=0.0)
                if rest_after_s < 0.0:
                    raise ConfigError(
                        f"--duration {duration:g} s is shorter than the turntable experiment")
            return simulation.turntable(args.turntable_rate_dps, args.turntable_angle_deg,
                                        rest_after_s=rest_after_s, rate_hz=args.rate_hz,
                                        attitude_rpy_rad=rpy_rad, field_ned_gauss=field_ned)
        if args.scenario == "flight":
            if rpy_rad[0] != 0.0 or rpy_rad[1] != 0.0:
                raise ConfigError("flight starts level: --attitude-deg takes only a yaw (0 0 YAW)")
            return simulation.flight(
                duration or DEFAULT_DURATION_S["flight"], args.rate_hz, args.seed,
                max_tilt_deg=args.max_tilt_deg, circle_s=args.circle_s,
                circle_accel_m_s2=args.circle_accel, initial_yaw_deg=args.attitude_deg[2],
                field_ned_gauss=field_ned)
    except ValueError as exc:
        raise ConfigError(f"{args.scenario}: {exc}") from exc
    raise ConfigError(f"unknown scenario {args.scenario!r}")


def imu_message_list(meas: ImuMeasurements, imu: str) -> list[mav.MAVLink_message]:
    """The IMU message of every sample."""
    t_usec = meas.t_usec.tolist()
    if imu == "highres_imu":
        acc, gyro, mag = (np.asarray(v, dtype=np.float64).tolist()
                          for v in (meas.accel_m_s2, meas.gyro_rad_s, meas.mag_gauss))
        return [
            mav.MAVLink_highres_imu_message(t, *a, *g, *m, 0.0, 0.0, 0.0, 0.0,
                                            HIGHRES_FIELDS_ACCEL_GYRO_MAG, 0)
            for t, a, g, m in zip(t_usec, acc, gyro, mag, strict=True)
        ]
    acc, gyro, mag = (v.tolist() for v in si_to_scaled(meas.gyro_rad_s, meas.accel_m_s2,
                                                       meas.mag_gauss))
    if imu == "raw_imu":
        return [
            mav.MAVLink_raw_imu_message(t, *a, *g, *m, 0, 0)
            for t, a, g, m in zip(t_usec, acc, gyro, mag, strict=True)
        ]
    if imu == "scaled_imu":
        if np.any(np.diff(meas.t_usec // 1000) <= 0):
            raise ConfigError("scaled_imu carries milliseconds: the sample rate must be <= 1 kHz")
        return [
            mav.MAVLink_scaled_imu_message(t // 1000, *a, *g, *m, 0)
            for t, a, g, m in zip(t_usec, acc, gyro, mag, strict=True)
        ]
    raise ConfigError(f"unknown IMU message {imu!r}")


def _truth_messages(motion: Motion, home: Place = simulation.SITL_HOME) -> list[mav.MAVLink_message]:
    """HIL_STATE_QUATERNION with the true state for every sample: attitude, body rates, position
    (WGS-84, exact, from the NED position around ``home``; None: at home), NED velocity, speed
    (as both airspeeds: no wind) and specific force."""
    n = len(motion.t_usec)
    zeros = np.zeros((n, 3))
    pos = zeros if motion.pos_n_m is None else motion.pos_n_m
    vel = zeros if motion.vel_n_m_s is None else motion.vel_n_m_s
    lat_deg, lon_deg, alt_m = from_local_ned(pos, home.as_tuple())
    lat = np.round(lat_deg * 1e7).astype(np.int64).tolist()
    lon = np.round(lon_deg * 1e7).astype(np.int64).tolist()
    alt_mm = np.round(alt_m * 1000.0).astype(np.int64).tolist()
    vel_cm_s = np.clip(np.round(vel * 100.0), -32768, 32767).astype(np.int64).tolist()
    speed_cm_s = np.clip(np.round(np.linalg.norm(vel, axis=1) * 100.0), 0, 65535)
    speed = speed_cm_s.astype(np.int64).tolist()
    acc_mg = np.clip(np.round(motion.accel_b_m_s2 * 1000.0 / GRAVITY_M_S2), -32768, 32767)
    acc = acc_mg.astype(np.int64).tolist()
    q = np.asarray(motion.q_nb, dtype=np.float64).tolist()
    omega = np.asarray(motion.omega_b_rad_s, dtype=np.float64).tolist()
    return [
        mav.MAVLink_hil_state_quaternion_message(
            t, q[k], *omega[k], lat[k], lon[k], alt_mm[k], *vel_cm_s[k], speed[k], speed[k],
            *acc[k])
        for k, t in enumerate(motion.t_usec.tolist())
    ]


def _params(declination_rad: float, compass_autodec: bool, lowpass_hz: float,
            gnss: GnssMeasurements | None) -> list[mav.MAVLink_message]:
    """PARAM_VALUE COMPASS_DEC (rad) alone, or COMPASS_DEC 0 and COMPASS_AUTODEC 1 (ArduPilot's
    default); then INS_GYRO_FILTER and INS_ACCEL_FILTER, the low-pass the IMU went through (Hz, 0:
    none); with a receiver GPS1_DELAY_MS, its lag (ms) behind the stamps of its GPS_RAW_INT."""
    values = ([("COMPASS_DEC", declination_rad, mav.MAV_PARAM_TYPE_REAL32)] if not compass_autodec else
              [("COMPASS_DEC", 0.0, mav.MAV_PARAM_TYPE_REAL32), ("COMPASS_AUTODEC", 1.0, mav.MAV_PARAM_TYPE_INT8)])
    values += [("INS_GYRO_FILTER", lowpass_hz, mav.MAV_PARAM_TYPE_INT16),
               ("INS_ACCEL_FILTER", lowpass_hz, mav.MAV_PARAM_TYPE_INT16)]
    if gnss is not None:
        values.append(("GPS1_DELAY_MS", round(gnss.params.receiver_lag_s() * 1e3), mav.MAV_PARAM_TYPE_INT16))
    return [mav.MAVLink_param_value_message(name.encode(), value, kind, len(values), k)
            for k, (name, value, kind) in enumerate(values)]


def _declination_rad(mag_b_gauss: np.ndarray, q_nb: np.ndarray) -> float:
    """Declination of the simulated field (east of true north), from the first sample."""
    field_n = quat.rotate(q_nb[0], mag_b_gauss[0])
    return float(np.arctan2(field_n[1], field_n[0]))


def gnss_messages(gnss: GnssMeasurements) -> list[mav.MAVLink_message]:
    """GPS_RAW_INT of every fix, filled as ArduPilot's AP_GPS::send_mavlink_gps_raw does:
    ``time_usec`` when the driver had it on the boot clock (whole ms): the fix's sample time plus
    the receiver's lag (:meth:`GnssReceiverParams.receiver_lag_s`), lat/lon degE7, alt mm MSL
    (and the same as ``alt_ellipsoid``: the simulated world has no geoid), eph/epv HDOP/VDOP
    ×100, ground speed cm/s, course over ground cdeg in 0..35999 (from the velocity, however
    slow), satellites, h_acc/v_acc mm and vel_acc mm/s (1σ), no heading accuracy or GPS yaw."""
    f = gnss.fixes
    lat = np.round(f.lat_deg * 1e7).astype(np.int64).tolist()
    lon = np.round(f.lon_deg * 1e7).astype(np.int64).tolist()
    alt_mm = np.round(f.alt_m * 1000.0).astype(np.int64).tolist()
    vn, ve = f.vel_ned_m_s[:, 0], f.vel_ned_m_s[:, 1]
    speed = np.clip(np.round(np.hypot(vn, ve) * 100.0), 0, UINT16_MAX - 1).astype(np.int64).tolist()
    cog = (np.round(np.degrees(np.arctan2(ve, vn)) % 360.0 * 100.0).astype(np.int64) % 36000).tolist()
    eph = np.clip(np.round(gnss.hdop * 100.0), 0, UINT16_MAX - 1).astype(np.int64).tolist()
    epv = np.clip(np.round(gnss.vdop * 100.0), 0, UINT16_MAX - 1).astype(np.int64).tolist()
    h_acc, v_acc, vel_acc = (np.round(a * 1000.0).astype(np.int64).tolist()
                             for a in (f.h_acc_m, f.v_acc_m, f.speed_acc_m_s))
    stamp = ((f.t_usec + round(gnss.params.receiver_lag_s() * 1e6)) // 1000 * 1000).tolist()
    return [
        mav.MAVLink_gps_raw_int_message(
            t, fix, lat[i], lon[i], alt_mm[i], eph[i], epv[i], speed[i], cog[i], sats,
            alt_mm[i], h_acc[i], v_acc[i], vel_acc[i], 0, 0)
        for i, (t, fix, sats) in enumerate(zip(stamp, f.fix_type.tolist(),
                                               gnss.satellites.tolist(), strict=True))
    ]


def system_time_message(gnss: GnssMeasurements, t_usec: int) -> mav.MAVLink_message:
    """SYSTEM_TIME at boot time ``t_usec``: UTC (the simulated date + boot time) once the first
    fix has arrived — ArduPilot's clock is set from the receiver — and 0 before, as ArduPilot
    sends it while its clock is unset."""
    known = len(gnss) > 0 and t_usec >= int(gnss.arrival_usec[0])
    return mav.MAVLink_system_time_message(gnss.date_usec + t_usec if known else 0, t_usec // 1000)


def write_tlog(
    path: str | os.PathLike[str],
    motion: Motion,
    meas: ImuMeasurements,
    *,
    imu: str,
    sysid: int = 1,
    compid: int = 1,
    armed: bool = False,
    epoch_usec: int = EPOCH_USEC,
    gnss: GnssMeasurements | None = None,
    home: Place | None = None,
    compass_autodec: bool = False,
) -> int:
    """Write ``motion`` and ``meas`` as a tlog (see the module docstring); return the number
    of records. Record time = ``epoch_usec`` + vehicle time.

    ``gnss`` (from :func:`bridge.sim.simulation.measure_gnss` on ``motion``): the receiver's
    GPS_RAW_INT, each after the IMU sample it arrives after (record time = its arrival), and a
    SYSTEM_TIME after every HEARTBEAT; None: neither. ``home``: the origin of the truth's
    position (default: the receiver's home, else ArduPilot SITL's). ``compass_autodec``: the
    parameters of an ArduPilot that learns its declination, COMPASS_DEC 0 and COMPASS_AUTODEC 1,
    instead of COMPASS_DEC = the field's declination alone."""
    if len(meas.t_usec) != len(motion.t_usec) or np.any(meas.t_usec != motion.t_usec):
        raise ValueError("measurements and motion have different sample times")
    if gnss is not None:
        if home is not None and home != gnss.home:
            raise ValueError(f"home {home} is not the receiver's {gnss.home}")
        if len(gnss) and (gnss.after_sample[-1] >= len(motion.t_usec)
                          or np.any(motion.t_usec[gnss.after_sample] != gnss.fixes.t_arrival_usec)):
            raise ValueError("the GNSS fixes were not simulated on this motion")
        home = gnss.home
    imu_msgs = imu_message_list(meas, imu)
    truth_msgs = _truth_messages(motion, home or simulation.SITL_HOME)
    heartbeat = mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        _BASE_MODE | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0), 0,
        mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY, 3)
    params = _params(_declination_rad(motion.mag_b_gauss, motion.q_nb), compass_autodec, meas.lowpass_hz, gnss)
    codec = MavlinkCodec()

    def pack(msg: mav.MAVLink_message) -> bytes:
        return codec.pack(msg, sysid=sysid, compid=compid)

    fix_msgs = [] if gnss is None else gnss_messages(gnss)
    fix_after = [] if gnss is None else gnss.after_sample.tolist()
    fix_arrival = [] if gnss is None else gnss.arrival_usec.tolist()
    next_fix = 0
    records = 0
    t_all = motion.t_usec.tolist()
    next_heartbeat = t_all[0]
    with TlogWriter(path) as out:
        for k, t in enumerate(t_all):
            host = epoch_usec + t
            if t >= next_heartbeat:
                out.write(host, pack(heartbeat))
                records += 1
                if k == 0:
                    for param in params:
                        out.write(host, pack(param))
                    records += len(params)
                if gnss is not None:
                    out.write(host, pack(system_time_message(gnss, t)))
                    records += 1
                next_heartbeat += HEARTBEAT_PERIOD_USEC
            out.write(host, pack(imu_msgs[k]))
            out.write(host, pack(truth_msgs[k]))
            records += 2
            while next_fix < len(fix_msgs) and fix_after[next_fix] == k:
                out.write(epoch_usec + fix_arrival[next_fix], pack(fix_msgs[next_fix]))
                records += 1
                next_fix += 1
    return records


def run(args: argparse.Namespace) -> int:
    """``mavatt sim``: simulate, write the tlog, print one summary line (``--out``: run it live)."""
    live = getattr(args, "out", None) is not None
    if not live and not str(args.output).lower().endswith(".tlog"):
        raise ConfigError(f"-o must name a .tlog file, got {args.output!r}")
    for name, value, low in (("--sysid", args.sysid, 1), ("--compid", args.compid, 0)):
        if not low <= value <= 255:
            raise ConfigError(f"{name} must be in {low}..255, got {value}")
    if live:
        stream_hz = getattr(args, "stream_hz", 4.0)
        if not (np.isfinite(stream_hz) and stream_hz >= 0):
            raise ConfigError(f"--stream-hz must be >= 0, got {stream_hz:g}")
    walk = args.gyro_bias_walk
    if not (np.isfinite(walk) and walk >= 0.0):
        raise ConfigError(f"--gyro-bias-walk must be a rate >= 0, got {walk:g}")
    warmup = _warmup_rad_s(getattr(args, "gyro_warmup", "0,0,0"))
    model = ImuErrorModel.ideal() if args.ideal else ImuErrorModel.mpu9250()
    try:
        model = dataclasses.replace(model, gyro=dataclasses.replace(
            model.gyro, bias_walk_rad_s_sqrt_s=walk, warmup_rad_s=warmup,
            warmup_time_s=getattr(args, "gyro_warmup_time_s", 300.0)))
    except ValueError as exc:
        raise ConfigError(f"--gyro-warmup-time-s: {exc}") from None
    motion = motion_for(args)
    meas = simulation.measure(motion, model, args.seed)
    if args.no_mag:
        meas = dataclasses.replace(meas, mag_gauss=np.zeros_like(meas.mag_gauss))
    gnss = gnss_for(args, motion)
    if live:
        return _run_live(args, motion, meas, gnss)
    records = write_tlog(args.output, motion, meas, imu=args.imu, sysid=args.sysid,
                         compid=args.compid, armed=args.scenario == "flight", gnss=gnss,
                         home=place_for(args), compass_autodec=getattr(args, "compass_autodec", False))
    n = len(motion.t_usec)
    span_s = (motion.t_usec[-1] - motion.t_usec[0]) * 1e-6 + 1.0 / args.rate_hz
    size_kb = os.path.getsize(args.output) / 1024.0
    fixes = "" if gnss is None else f" + {len(gnss)} GPS_RAW_INT"
    print(f"mavatt sim: wrote {args.output}: {args.scenario}, {span_s:.1f} s at "
          f"{args.rate_hz:g} Hz, {n} {args.imu.upper()} + {n} HIL_STATE_QUATERNION{fixes}, "
          f"{records} records, {size_kb:.0f} KiB (seed {args.seed}"
          f"{', ideal sensors' if args.ideal else ''}{', no mag' if args.no_mag else ''})")
    return 0



def live_vehicle(args: argparse.Namespace, motion: Motion, meas: ImuMeasurements,
                 gnss: GnssMeasurements | None = None):
    """The :class:`bridge.sim.live.LiveVehicle` sending these messages (``--out``), with the
    receiver's fixes if ``gnss``."""
    from bridge.sim import live as sim_live

    armed = args.scenario == "flight"
    heartbeat = mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        _BASE_MODE | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0), 0,
        mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY, 3)
    autodec = getattr(args, "compass_autodec", False)
    stream = None
    if gnss is not None:
        fix_msgs = gnss_messages(gnss)
        stream = sim_live.GnssStream(
            first_sample=np.searchsorted(motion.t_usec, gnss.arrival_usec, side="left").tolist(),
            t_usec=gnss.fixes.t_usec.tolist(), message=fix_msgs.__getitem__,
            system_time=lambda t: system_time_message(gnss, t), period_us=1e6 / gnss.params.rate_hz)
    return sim_live.LiveVehicle(
        _live_messages(motion, meas, args.imu, place_for(args)), motion.t_usec.tolist(), imu=args.imu,
        heartbeat=heartbeat, declination_rad=0.0 if autodec else _declination_rad(motion.mag_b_gauss, motion.q_nb),
        sysid=args.sysid, compid=args.compid, stream_hz=min(args.stream_hz, args.rate_hz),
        gnss=stream, compass_autodec=True if autodec else None)


def _live_messages(motion: Motion, meas: ImuMeasurements, imu: str, home: Place = simulation.SITL_HOME,
                   chunk: int = 1000):
    """``messages(k)`` → (IMU message, HIL_STATE_QUATERNION, ATTITUDE) of sample k, built a chunk at a time."""
    n = len(motion.t_usec)
    cache: dict[int, tuple[list, list, list]] = {}

    def sliced(obj, sl: slice):
        return dataclasses.replace(obj, **{f.name: getattr(obj, f.name)[sl] for f in dataclasses.fields(obj)
                                           if isinstance(getattr(obj, f.name), np.ndarray)})

    def messages(k: int) -> tuple:
        c = k // chunk
        lists = cache.get(c)
        if lists is None:
            sl = slice(c * chunk, min((c + 1) * chunk, n))
            m = sliced(motion, sl)
            roll, pitch, yaw = (a.tolist() for a in quat.to_euler(m.q_nb))
            rates = m.omega_b_rad_s.tolist()
            attitude = [mav.MAVLink_attitude_message(t // 1000, r, p, y, *w)
                        for t, r, p, y, w in zip(m.t_usec.tolist(), roll, pitch, yaw, rates, strict=True)]
            cache.clear()
            lists = cache[c] = (imu_message_list(sliced(meas, sl), imu), _truth_messages(m, home), attitude)
        i = k - c * chunk
        return lists[0][i], lists[1][i], lists[2][i]

    return messages


def _run_live(args: argparse.Namespace, motion: Motion, meas: ImuMeasurements,
              gnss: GnssMeasurements | None = None) -> int:
    """``mavatt sim --out CONN``: the vehicle in real time (bridge.sim.live)."""
    import asyncio

    from bridge.sim import live as sim_live

    vehicle = live_vehicle(args, motion, meas, gnss)
    n = len(motion.t_usec)
    span_s = (motion.t_usec[-1] - motion.t_usec[0]) * 1e-6 + 1.0 / args.rate_hz
    print(f"mavatt sim: {args.scenario} live on {args.out} for {span_s:.1f} s: {args.imu.upper()} from a "
          f"{args.rate_hz:g} Hz sensor, {min(args.stream_hz, args.rate_hz):g} Hz until asked (seed {args.seed})",
          flush=True)
    stats = asyncio.run(sim_live.run_live(args.out, vehicle))
    fixes = "" if gnss is None else f", {stats.fixes_sent} of {len(gnss)} GNSS fixes"
    print(f"mavatt sim: sent {stats.imu_sent} of {n} samples, {stats.heartbeats} heartbeats{fixes}; "
          f"{stats.requests} stream requests answered")
    return 0
