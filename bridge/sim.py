"""Simulate a vehicle with an MPU-9250-like IMU and write what it sends to a .tlog.

Scenarios (bridge.simulation):
  stationary  at rest in --attitude-deg for --duration (default 60 s)
  turntable   the paper's experiment: rest 10 s, rotate about body x at
              --turntable-rate-dps (default -10) until |angle| = 100 deg, rest 5 s
              (--duration, if given, lengthens the final rest)
  flight      a multicopter flight (default 120 s): hover, manoeuvres with tilts
              up to --max-tilt-deg, yaw turns, a circle with sustained acceleration

The log holds, from --sysid/--compid, in time order: HEARTBEAT at 1 Hz (quadrotor,
ArduPilot; armed in flight), one PARAM_VALUE COMPASS_DEC (the simulated field's
declination, rad) after the first HEARTBEAT, then per sample the IMU message
(--imu: RAW_IMU filled as ArduPilot does, mG / mrad/s / mG; HIGHRES_IMU in SI with
mag in gauss; SCALED_IMU) followed by HIL_STATE_QUATERNION with the true attitude,
rates, velocity and specific force. Record times are a fixed epoch (2026-01-01
UTC) plus vehicle time, so a given command always writes the same bytes.

With --out CONN instead of -o the vehicle runs live, in real time, on a link (for example
`mavatt sim --out tcpin:127.0.0.1:5760`, then `mavatt serve --fc tcp:127.0.0.1:5760`):
it sends the same messages plus its own ATTITUDE at 10 Hz (the truth, standing in for the
autopilot's estimate), its IMU at --stream-hz until asked for another rate, and answers
SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM and requests for COMPASS_DEC (bridge.sim_live).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import simulation
from bridge.codec import MavlinkCodec
from bridge.errors import ConfigError
from bridge.simulation import ImuErrorModel, ImuMeasurements, Motion
from bridge.tlog import TlogWriter
from bridge.units import GRAVITY_M_S2, si_to_scaled
from estimator import quaternion as quat

SCENARIOS = ("stationary", "turntable", "flight")
IMU_MESSAGES = ("raw_imu", "highres_imu", "scaled_imu")
DEFAULT_DURATION_S = {"stationary": 60.0, "flight": 120.0}

EPOCH_USEC = 1_767_225_600 * 1_000_000  # 2026-01-01T00:00:00Z: host time of vehicle time 0
HEARTBEAT_PERIOD_USEC = 1_000_000
HIGHRES_FIELDS_ACCEL_GYRO_MAG = 0x1FF
EARTH_RADIUS_M = 6_378_137.0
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
                        help="seed of the flight's manoeuvres and the sensor noise (default: 0)")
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
                        help="perfect sensors: no bias, scale error, noise or quantization")
    parser.add_argument("--no-mag", action="store_true",
                        help="send zeros as the magnetometer (a vehicle without compass)")
    parser.add_argument("--sysid", type=int, default=1, help="system id (default: 1)")
    parser.add_argument("--compid", type=int, default=1, help="component id (default: 1)")


def motion_for(args: argparse.Namespace) -> Motion:
    """The true motion the arguments describe (raises :class:`ConfigError` for bad values)."""
    duration = args.duration
    if duration is not None and not (np.isfinite(duration) and duration > 0.0):
        raise ConfigError(f"--duration must be > 0 s, got {duration:g}")
    if not (np.isfinite(args.rate_hz) and 0.0 < args.rate_hz <= 10_000.0):
        raise ConfigError(f"--rate-hz must be in (0, 10000], got {args.rate_hz:g}")
    rpy_rad = tuple(float(v) * simulation.DEG for v in args.attitude_deg)
    try:
        if args.scenario == "stationary":
            return simulation.stationary(
                duration or DEFAULT_DURATION_S["stationary"], args.rate_hz, rpy_rad)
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
                                        attitude_rpy_rad=rpy_rad)
        if args.scenario == "flight":
            if rpy_rad[0] != 0.0 or rpy_rad[1] != 0.0:
                raise ConfigError("flight starts level: --attitude-deg takes only a yaw (0 0 YAW)")
            return simulation.flight(
                duration or DEFAULT_DURATION_S["flight"], args.rate_hz, args.seed,
                max_tilt_deg=args.max_tilt_deg, circle_s=args.circle_s,
                circle_accel_m_s2=args.circle_accel, initial_yaw_deg=args.attitude_deg[2])
    except ValueError as exc:
        raise ConfigError(f"{args.scenario}: {exc}") from exc
    raise ConfigError(f"unknown scenario {args.scenario!r}")


def _imu_messages(meas: ImuMeasurements, imu: str) -> list[mav.MAVLink_message]:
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


def _truth_messages(motion: Motion) -> list[mav.MAVLink_message]:
    """HIL_STATE_QUATERNION with the true state for every sample (position from SITL's home)."""
    n = len(motion.t_usec)
    zeros = np.zeros((n, 3))
    pos = zeros if motion.pos_n_m is None else motion.pos_n_m
    vel = zeros if motion.vel_n_m_s is None else motion.vel_n_m_s
    lat_deg = simulation.SITL_HOME_LAT_DEG + np.degrees(pos[:, 0] / EARTH_RADIUS_M)
    lon_deg = simulation.SITL_HOME_LON_DEG + np.degrees(
        pos[:, 1] / (EARTH_RADIUS_M * np.cos(np.radians(simulation.SITL_HOME_LAT_DEG))))
    lat = np.round(lat_deg * 1e7).astype(np.int64).tolist()
    lon = np.round(lon_deg * 1e7).astype(np.int64).tolist()
    alt_mm = np.round((simulation.SITL_HOME_ALT_M - pos[:, 2]) * 1000.0).astype(np.int64).tolist()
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


def _declination_rad(mag_b_gauss: np.ndarray, q_nb: np.ndarray) -> float:
    """Declination of the simulated field (east of true north), from the first sample."""
    field_n = quat.rotate(q_nb[0], mag_b_gauss[0])
    return float(np.arctan2(field_n[1], field_n[0]))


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
) -> int:
    """Write ``motion`` and ``meas`` as a tlog (see the module docstring); return the number
    of records. Record time = ``epoch_usec`` + vehicle time."""
    if len(meas.t_usec) != len(motion.t_usec) or np.any(meas.t_usec != motion.t_usec):
        raise ValueError("measurements and motion have different sample times")
    imu_msgs = _imu_messages(meas, imu)
    truth_msgs = _truth_messages(motion)
    heartbeat = mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        _BASE_MODE | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0), 0,
        mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY, 3)
    declination = mav.MAVLink_param_value_message(
        b"COMPASS_DEC", _declination_rad(motion.mag_b_gauss, motion.q_nb),
        mav.MAV_PARAM_TYPE_REAL32, 1, 0)
    codec = MavlinkCodec()

    def pack(msg: mav.MAVLink_message) -> bytes:
        return codec.pack(msg, sysid=sysid, compid=compid)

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
                    out.write(host, pack(declination))
                    records += 1
                next_heartbeat += HEARTBEAT_PERIOD_USEC
            out.write(host, pack(imu_msgs[k]))
            out.write(host, pack(truth_msgs[k]))
            records += 2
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
    motion = motion_for(args)
    model = ImuErrorModel.ideal() if args.ideal else ImuErrorModel.mpu9250()
    meas = simulation.measure(motion, model, args.seed)
    if args.no_mag:
        meas = dataclasses.replace(meas, mag_gauss=np.zeros_like(meas.mag_gauss))
    if live:
        return _run_live(args, motion, meas)
    records = write_tlog(args.output, motion, meas, imu=args.imu, sysid=args.sysid,
                         compid=args.compid, armed=args.scenario == "flight")
    n = len(motion.t_usec)
    span_s = (motion.t_usec[-1] - motion.t_usec[0]) * 1e-6 + 1.0 / args.rate_hz
    size_kb = os.path.getsize(args.output) / 1024.0
    print(f"mavatt sim: wrote {args.output}: {args.scenario}, {span_s:.1f} s at "
          f"{args.rate_hz:g} Hz, {n} {args.imu.upper()} + {n} HIL_STATE_QUATERNION, "
          f"{records} records, {size_kb:.0f} KiB (seed {args.seed}"
          f"{', ideal sensors' if args.ideal else ''}{', no mag' if args.no_mag else ''})")
    return 0



def live_vehicle(args: argparse.Namespace, motion: Motion, meas: ImuMeasurements):
    """The :class:`bridge.sim_live.LiveVehicle` sending these messages (``--out``)."""
    from bridge import sim_live

    armed = args.scenario == "flight"
    heartbeat = mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        _BASE_MODE | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0), 0,
        mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY, 3)
    return sim_live.LiveVehicle(
        _live_messages(motion, meas, args.imu), motion.t_usec.tolist(), imu=args.imu,
        heartbeat=heartbeat, declination_rad=_declination_rad(motion.mag_b_gauss, motion.q_nb),
        sysid=args.sysid, compid=args.compid, stream_hz=min(args.stream_hz, args.rate_hz))


def _live_messages(motion: Motion, meas: ImuMeasurements, imu: str, chunk: int = 1000):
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
            lists = cache[c] = (_imu_messages(sliced(meas, sl), imu), _truth_messages(m), attitude)
        i = k - c * chunk
        return lists[0][i], lists[1][i], lists[2][i]

    return messages


def _run_live(args: argparse.Namespace, motion: Motion, meas: ImuMeasurements) -> int:
    """``mavatt sim --out CONN``: the vehicle in real time (bridge.sim_live)."""
    import asyncio

    from bridge import sim_live

    vehicle = live_vehicle(args, motion, meas)
    n = len(motion.t_usec)
    span_s = (motion.t_usec[-1] - motion.t_usec[0]) * 1e-6 + 1.0 / args.rate_hz
    print(f"mavatt sim: {args.scenario} live on {args.out} for {span_s:.1f} s: {args.imu.upper()} from a "
          f"{args.rate_hz:g} Hz sensor, {min(args.stream_hz, args.rate_hz):g} Hz until asked (seed {args.seed})",
          flush=True)
    stats = asyncio.run(sim_live.run_live(args.out, vehicle))
    print(f"mavatt sim: sent {stats.imu_sent} of {n} samples, {stats.heartbeats} heartbeats; "
          f"{stats.requests} stream requests answered")
    return 0
