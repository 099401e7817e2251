"""Tests of ``mavatt sim``: the .tlog it writes, read back with our reader and pymavlink."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.errors import ConfigError
from bridge.logs.codec import MavlinkCodec
from bridge.logs.tlog import TlogReader
from bridge.logs.units import GRAVITY_M_S2, si_to_scaled
from bridge.sim import command as sim
from bridge.sim import simulation
from estimator import geomag
from estimator import gnss as gnss_math
from estimator import quaternion as quat

REPO = Path(__file__).resolve().parents[3]


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="mavatt sim")
    sim.add_arguments(parser)
    return parser.parse_args(list(argv))


def write(tmp_path: Path, *argv: str, name: str = "out.tlog") -> tuple[Path, argparse.Namespace]:
    path = tmp_path / name
    args = parse("-o", str(path), *argv)
    assert sim.run(args) == 0
    return path, args


def read(path: Path) -> list[tuple[int, object]]:
    """(record time, decoded message) for every record."""
    codec = MavlinkCodec()
    out = []
    for record in TlogReader(path):
        msg = codec.decode(record.frame)
        assert msg is not None
        assert (record.frame.sysid, record.frame.compid, record.frame.version) == (1, 1, 2)
        out.append((record.t_usec, msg))
    return out


def truth_and_measurements(args: argparse.Namespace) -> tuple[simulation.Motion,
                                                              simulation.ImuMeasurements]:
    motion = sim.motion_for(args)
    return motion, simulation.measure(motion, simulation.ImuErrorModel.mpu9250(), args.seed)


def test_raw_imu_tlog_holds_the_expected_messages_in_order(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    path, args = write(tmp_path, "--scenario", "flight", "--duration", "3.5", "--rate-hz", "50",
                       "--circle-s", "0")
    assert "RAW_IMU" in capsys.readouterr().out
    records = read(path)
    counts = Counter(msg.get_type() for _, msg in records)
    n_fixes = len(sim.gnss_for(args, sim.motion_for(args)))
    assert 14 <= n_fixes <= 17  # 5 Hz over 3.5 s, less the first phase and the last delay
    assert counts == {"HEARTBEAT": 4, "PARAM_VALUE": 4, "SYSTEM_TIME": 4, "RAW_IMU": 175,
                      "HIL_STATE_QUATERNION": 175, "GPS_RAW_INT": n_fixes}
    times = [t for t, _ in records]
    assert times == sorted(times)
    kinds = [msg.get_type() for _, msg in records]
    assert kinds[:8] == ["HEARTBEAT", *["PARAM_VALUE"] * 4, "SYSTEM_TIME", "RAW_IMU", "HIL_STATE_QUATERNION"]
    samples = [(t, m) for t, m in records if m.get_type() in ("RAW_IMU", "HIL_STATE_QUATERNION")]
    for (t_imu, imu), (t_truth, truth) in zip(samples[::2], samples[1::2], strict=True):
        assert imu.get_type() == "RAW_IMU" and truth.get_type() == "HIL_STATE_QUATERNION"
        assert imu.time_usec == truth.time_usec
        assert t_imu == t_truth == sim.EPOCH_USEC + imu.time_usec
    heartbeats = [m for _, m in records if m.get_type() == "HEARTBEAT"]
    assert all(h.type == 2 and h.autopilot == 3 and h.base_mode & 128 for h in heartbeats)
    # The declination parameter is the simulated field's: the WMM's at SITL's home on 2026-01-01.
    params = {m.param_id: m for _, m in records if m.get_type() == "PARAM_VALUE"}
    assert list(params) == ["COMPASS_DEC", "INS_GYRO_FILTER", "INS_ACCEL_FILTER", "GPS1_DELAY_MS"]
    assert [(m.param_count, m.param_index) for m in params.values()] == [(4, k) for k in range(4)]
    # the low-pass the simulated IMU went through (MPU-9250 model: ArduPilot's 20 Hz); the receiver's lag
    assert params["INS_GYRO_FILTER"].param_value == params["INS_ACCEL_FILTER"].param_value == 20.0
    assert params["GPS1_DELAY_MS"].param_value == 120.0
    param = params["COMPASS_DEC"]
    assert np.degrees(param.param_value) == pytest.approx(simulation.earth_field_at().declination_deg, abs=1e-4)
    assert np.degrees(param.param_value) == pytest.approx(12.672, abs=1e-3)
    assert args.seed == 0


def test_raw_imu_values_are_the_measurements_packed_as_ardupilot(tmp_path: Path) -> None:
    path, args = write(tmp_path, "--scenario", "turntable", "--turntable-rate-dps", "-50",
                       "--rate-hz", "100")
    motion, meas = truth_and_measurements(args)
    msgs = [m for _, m in read(path)]
    raw = [m for m in msgs if m.get_type() == "RAW_IMU"]
    acc, gyro, mag = si_to_scaled(meas.gyro_rad_s, meas.accel_m_s2, meas.mag_gauss)
    got = np.array([[m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro, m.xmag, m.ymag, m.zmag]
                    for m in raw])
    np.testing.assert_array_equal(got, np.hstack([acc, gyro, mag]))
    np.testing.assert_array_equal([m.time_usec for m in raw], motion.t_usec)
    assert got[:, 3].min() < -800  # the -50 deg/s rotation is in there (mrad/s)

    truth = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    q = np.array([m.attitude_quaternion for m in truth])
    np.testing.assert_allclose(q, motion.q_nb, atol=1e-7)
    rates = np.array([[m.rollspeed, m.pitchspeed, m.yawspeed] for m in truth])
    np.testing.assert_allclose(rates, motion.omega_b_rad_s, rtol=1e-7, atol=1e-12)
    acc_mg = np.array([[m.xacc, m.yacc, m.zacc] for m in truth])  # true specific force, mG
    np.testing.assert_array_equal(acc_mg, np.round(motion.accel_b_m_s2 * 1000.0 / GRAVITY_M_S2))
    assert acc_mg[0].tolist() == [0, 0, -1000]  # level on the table


def test_highres_and_scaled_imu(tmp_path: Path) -> None:
    path, args = write(tmp_path, "--scenario", "stationary", "--duration", "2", "--imu",
                       "highres_imu", "--attitude-deg", "10", "-20", "30")
    _, meas = truth_and_measurements(args)
    highres = [m for _, m in read(path) if m.get_type() == "HIGHRES_IMU"]
    assert len(highres) == 400 and all(m.fields_updated == 0x1FF for m in highres)
    got = np.array([[m.xgyro, m.ygyro, m.zgyro, m.xacc, m.yacc, m.zacc, m.xmag, m.ymag, m.zmag]
                    for m in highres])
    want = np.hstack([meas.gyro_rad_s, meas.accel_m_s2, meas.mag_gauss])
    np.testing.assert_array_equal(got, want.astype(np.float32))
    assert np.linalg.norm(got[:, 6:], axis=1).mean() == pytest.approx(0.58, rel=0.02)  # gauss

    path, args = write(tmp_path, "--scenario", "stationary", "--duration", "1", "--imu",
                       "scaled_imu", name="scaled.tlog")
    motion, meas = truth_and_measurements(args)
    scaled = [m for _, m in read(path) if m.get_type() == "SCALED_IMU"]
    np.testing.assert_array_equal([m.time_boot_ms for m in scaled], motion.t_usec // 1000)
    acc, _, _ = si_to_scaled(meas.gyro_rad_s, meas.accel_m_s2, meas.mag_gauss)
    np.testing.assert_array_equal([[m.xacc, m.yacc, m.zacc] for m in scaled], acc)


def test_scaled_imu_refuses_rates_its_millisecond_time_cannot_carry(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="1 kHz"):
        write(tmp_path, "--scenario", "stationary", "--duration", "0.1", "--rate-hz", "2000",
              "--imu", "scaled_imu")


def test_no_mag_and_ideal_sensors(tmp_path: Path) -> None:
    path, args = write(tmp_path, "--scenario", "stationary", "--duration", "1", "--no-mag",
                       "--ideal")
    raw = [m for _, m in read(path) if m.get_type() == "RAW_IMU"]
    assert all((m.xmag, m.ymag, m.zmag) == (0, 0, 0) for m in raw)
    level = si_to_scaled(np.zeros(3), [0.0, 0.0, -GRAVITY_M_S2], np.zeros(3))
    assert all([m.xacc, m.yacc, m.zacc] == level[0].tolist() for m in raw)
    assert all((m.xgyro, m.ygyro, m.zgyro) == (0, 0, 0) for m in raw)


def test_a_wandering_gyro_bias(tmp_path: Path) -> None:
    """--gyro-bias-walk: at rest, the ideal gyro's reading wanders away from zero; a negative or
    infinite walk is refused in one line."""
    path, _ = write(tmp_path, "--scenario", "stationary", "--duration", "60", "--rate-hz", "20", "--ideal",
                    "--gyro-bias-walk", "1e-3")
    raw = [m for _, m in read(path) if m.get_type() == "RAW_IMU"]
    assert any((m.xgyro, m.ygyro, m.zgyro) != (0, 0, 0) for m in raw[len(raw) // 2:])
    for bad in ("-1e-4", "inf"):
        with pytest.raises(ConfigError, match="--gyro-bias-walk"):
            write(tmp_path, "--scenario", "stationary", "--duration", "1", f"--gyro-bias-walk={bad}")


def test_a_warming_gyro(tmp_path: Path) -> None:
    """--gyro-warmup: at rest, the ideal gyro's RAW_IMU reading (mrad/s) follows the warm-up curve,
    Δ·(1 − exp(−t/T)) from the first sample; a malformed drift or a time constant of 0 is refused
    in one line."""
    path, _ = write(tmp_path, "--scenario", "stationary", "--duration", "60", "--rate-hz", "20", "--ideal",
                    "--gyro-warmup", "2,-1,0", "--gyro-warmup-time-s", "30")
    raw = [m for _, m in read(path) if m.get_type() == "RAW_IMU"]
    t = np.array([m.time_usec for m in raw]) * 1e-6
    gyro = np.array([(m.xgyro, m.ygyro, m.zgyro) for m in raw], dtype=float)
    expected = np.outer(1.0 - np.exp(-(t - t[0]) / 30.0), np.radians([2.0, -1.0, 0.0]) * 1e3)
    np.testing.assert_allclose(gyro, expected, atol=1.0)  # RAW_IMU's mrad/s, truncated to integers
    for flag in ("--gyro-warmup=1,2", "--gyro-warmup=a,b,c", "--gyro-warmup-time-s=0"):
        with pytest.raises(ConfigError, match=flag.split("=")[0]):
            write(tmp_path, "--scenario", "stationary", "--duration", "1", flag)


def test_pymavlink_reads_the_log(tmp_path: Path) -> None:
    path, _ = write(tmp_path, "--scenario", "stationary", "--duration", "2.5", "--rate-hz", "40")
    conn = mavutil.mavlink_connection(str(path))
    counts: Counter[str] = Counter()
    while (msg := conn.recv_match()) is not None:
        counts[msg.get_type()] += 1
    assert counts == {"HEARTBEAT": 3, "PARAM_VALUE": 4, "SYSTEM_TIME": 3, "RAW_IMU": 100,
                      "HIL_STATE_QUATERNION": 100, "GPS_RAW_INT": counts["GPS_RAW_INT"]}
    assert 10 <= counts["GPS_RAW_INT"] <= 12  # at rest with a fix: 5 Hz over 2.5 s


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    argv = ("--scenario", "flight", "--duration", "3", "--rate-hz", "50", "--circle-s", "0")
    a, _ = write(tmp_path, *argv, "--seed", "4", name="a.tlog")
    b, _ = write(tmp_path, *argv, "--seed", "4", name="b.tlog")
    c, _ = write(tmp_path, *argv, "--seed", "5", name="c.tlog")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    # Without the receiver (whose fix count depends on its seeded phase) the same size.
    d, _ = write(tmp_path, *argv, "--seed", "4", "--no-gnss", name="d.tlog")
    e, _ = write(tmp_path, *argv, "--seed", "5", "--no-gnss", name="e.tlog")
    assert d.read_bytes() != e.read_bytes() and d.stat().st_size == e.stat().st_size


def test_turntable_duration_lengthens_the_final_rest() -> None:
    motion = sim.motion_for(parse("-o", "x.tlog", "--scenario", "turntable", "--duration", "40"))
    assert len(motion) == 40 * 200
    with pytest.raises(ConfigError, match="shorter"):
        sim.motion_for(parse("-o", "x.tlog", "--scenario", "turntable", "--duration", "15"))


@pytest.mark.parametrize("argv", [
    ("--duration", "-5"),
    ("--duration", "nan"),
    ("--rate-hz", "0"),
    ("--scenario", "turntable", "--turntable-rate-dps", "0"),
    ("--scenario", "flight", "--attitude-deg", "5", "0", "0"),
    ("--scenario", "flight", "--duration", "20"),  # the default circle does not fit
    ("--sysid", "0"),
    ("--gnss-rate-hz", "0"),
    ("--gnss-rate-hz", "nan"),
    ("--gnss-delay-s", "-0.1"),
    ("--gnss-delay-s", "3"),
    ("--lat", "95"),
    ("--lon", "-200"),
    ("--alt", "nan"),
])
def test_bad_values_raise_config_error(tmp_path: Path, argv: tuple[str, ...]) -> None:
    with pytest.raises(ConfigError):
        sim.run(parse("-o", str(tmp_path / "x.tlog"), *argv))
    assert not (tmp_path / "x.tlog").exists()


def test_output_must_be_a_tlog(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=".tlog"):
        sim.run(parse("-o", str(tmp_path / "x.csv")))


def test_unknown_scenario_is_a_usage_error() -> None:
    with pytest.raises(SystemExit) as exc:
        parse("-o", "x.tlog", "--scenario", "hover")
    assert exc.value.code == 2


@pytest.fixture
def cli_main() -> Callable[[list[str]], int]:
    """``bridge.cli.main``: the real command line, returning the exit code."""
    return importlib.import_module("bridge.cli").main


def test_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                        cli_main: Callable[[list[str]], int]) -> None:
    main = cli_main
    out = str(tmp_path / "x.tlog")
    assert main(["sim", "-o", out, "--duration", "-5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--duration" in err[0]
    with pytest.raises(SystemExit) as exc:
        main(["sim", "-o", out, "--scenario", "hover"])
    assert exc.value.code == 2
    assert main(["sim", "-o", out, "--scenario", "stationary", "--duration", "1"]) == 0


def test_python_dash_m_bridge_sim(tmp_path: Path) -> None:
    out = tmp_path / "x.tlog"
    done = subprocess.run([sys.executable, "-m", "bridge", "sim", "--scenario", "hover", "-o",
                           str(out)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "invalid choice" in done.stderr
    done = subprocess.run([sys.executable, "-m", "bridge", "sim", "--scenario", "stationary",
                           "--duration", "1", "-o", str(out)], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("\n") == 1 and "wrote" in done.stdout


# --------------------------------------------------------------------------- GNSS receiver
def pymavlink_messages(path: Path) -> list:
    conn = mavutil.mavlink_connection(str(path))
    out = []
    while (msg := conn.recv_match()) is not None:
        out.append(msg)
    return out


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory: pytest.TempPathFactory,
               cli_main_module: Callable[[list[str]], int]) -> tuple[Path, argparse.Namespace]:
    """``mavatt sim --scenario flight --duration 40 -o X.tlog`` through the real command line."""
    path = tmp_path_factory.mktemp("gnss") / "flight.tlog"
    argv = ["--scenario", "flight", "--duration", "40"]
    assert cli_main_module(["sim", "-o", str(path), *argv]) == 0
    return path, parse("-o", str(path), *argv)


@pytest.fixture(scope="module")
def cli_main_module() -> Callable[[list[str]], int]:
    return importlib.import_module("bridge.cli").main


def test_flight_tlog_has_gps_raw_int_at_5_hz_late_by_the_delay(flight_log: tuple[Path, argparse.Namespace]
                                                               ) -> None:
    path, args = flight_log
    msgs = pymavlink_messages(path)
    gps = [m for m in msgs if m.get_type() == "GPS_RAW_INT"]
    assert abs(len(gps) - 5 * 40) <= 3
    assert all(m.fix_type >= 3 and m.satellites_visible >= 6 for m in gps)
    t_gps = np.array([m.time_usec for m in gps])
    assert set(np.diff(t_gps).tolist()) == {200_000}  # ArduPilot's boot-clock fix times, whole ms
    # Stamped as ArduPilot stamps it, when its driver had the fix (120 ms after its sample); it follows the
    # IMU sample of its arrival, 0.2 s ± 20 ms after its sample (less < one 5 ms IMU period): 80 ms after its stamp.
    lag_us = []
    last_imu = None
    for m in msgs:
        if m.get_type() == "RAW_IMU":
            last_imu = m.time_usec
        elif m.get_type() == "GPS_RAW_INT":
            lag_us.append(last_imu - m.time_usec)
    lag_s = np.array(lag_us) * 1e-6
    assert lag_s.min() >= 0.06 - 0.005 and lag_s.max() <= 0.10
    assert abs(lag_s.mean() - 0.08 + 0.0025) < 0.004  # the IMU sample before the arrival: 2.5 ms earlier on average
    # The record's own time is the arrival, between its neighbours'.
    records = read(path)
    fix_records = [(t, m) for t, m in records if m.get_type() == "GPS_RAW_INT"]
    g = sim.gnss_for(args, sim.motion_for(args))
    np.testing.assert_array_equal([t for t, _ in fix_records], sim.EPOCH_USEC + g.arrival_usec)
    # The fields are the receiver's fixes in MAVLink units.
    f = g.fixes
    np.testing.assert_array_equal(t_gps, f.t_usec + 120_000)
    np.testing.assert_array_equal([m.lat for m in gps], np.round(f.lat_deg * 1e7))
    np.testing.assert_array_equal([m.lon for m in gps], np.round(f.lon_deg * 1e7))
    np.testing.assert_array_equal([m.alt for m in gps], np.round(f.alt_m * 1e3))
    speed = np.hypot(f.vel_ned_m_s[:, 0], f.vel_ned_m_s[:, 1])
    np.testing.assert_array_equal([m.vel for m in gps], np.round(speed * 100))
    cog = np.radians([m.cog / 100.0 for m in gps])
    moving = speed > 1.0
    assert moving.sum() > 50
    np.testing.assert_allclose(np.cos(cog[moving]), f.vel_ned_m_s[moving, 0] / speed[moving], atol=1e-3)
    np.testing.assert_allclose(np.sin(cog[moving]), f.vel_ned_m_s[moving, 1] / speed[moving], atol=1e-3)
    assert all(0 <= m.cog < 36000 for m in gps)
    assert {(m.h_acc, m.v_acc, m.vel_acc, m.eph, m.epv) for m in gps} == {(608, 1217, 70, 80, 130)}


def test_flight_tlog_fixes_follow_the_true_track(flight_log: tuple[Path, argparse.Namespace]) -> None:
    """GPS_RAW_INT against HIL_STATE_QUATERNION at the fix's sample time (its stamp less the
    receiver's lag, GPS1_DELAY_MS): within the error model (σ 0.61 m horizontal, 1.22 m vertical,
    0.07 m/s per axis; 6σ)."""
    path, _ = flight_log
    msgs = pymavlink_messages(path)
    truth = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    gps = [m for m in msgs if m.get_type() == "GPS_RAW_INT"]
    home = (simulation.SITL_HOME_LAT_DEG, simulation.SITL_HOME_LON_DEG, simulation.SITL_HOME_ALT_M)

    def ned(ms: list) -> np.ndarray:
        return gnss_math.to_local_ned(np.array([m.lat for m in ms]) * 1e-7, np.array([m.lon for m in ms]) * 1e-7,
                                      np.array([m.alt for m in ms]) * 1e-3, home)

    # The truth at the fix's sample time, between two 5 ms samples (< 8 m/s: 2 cm at most).
    t_truth = np.array([m.time_usec for m in truth], dtype=float)
    t_fix = np.array([m.time_usec for m in gps], dtype=float) - 120_000
    truth_ned, truth_vel = ned(truth), np.array([[m.vx, m.vy] for m in truth]) / 100.0
    true_ned = np.stack([np.interp(t_fix, t_truth, truth_ned[:, j]) for j in range(3)], axis=1)
    true_vel = np.stack([np.interp(t_fix, t_truth, truth_vel[:, j]) for j in range(2)], axis=1)
    fix_ned = ned(gps)
    err = fix_ned - true_ned
    assert np.max(np.abs(err[:, :2])) < 6 * 0.61 and np.max(np.abs(err[:, 2])) < 6 * 1.22
    assert np.abs(err[:, :2]).mean() > 0.1  # not the truth itself
    assert np.ptp(true_ned[:, 0]) > 20.0 or np.ptp(true_ned[:, 1]) > 20.0  # it went somewhere
    speed_fix = np.array([m.vel for m in gps]) / 100.0
    assert np.max(np.abs(speed_fix - np.hypot(*true_vel.T))) < 6 * 0.07 + 0.02


def test_system_time_dates_the_fixes_and_the_field_is_the_wmm_there(flight_log: tuple[Path, argparse.Namespace]
                                                                    ) -> None:
    path, _ = flight_log
    msgs = pymavlink_messages(path)
    sys_time = [m for m in msgs if m.get_type() == "SYSTEM_TIME"]
    first_fix = next(i for i, m in enumerate(msgs) if m.get_type() == "GPS_RAW_INT")
    assert len(sys_time) == 40  # 1 Hz, after each HEARTBEAT
    for m in sys_time:
        if msgs.index(m) < first_fix:  # ArduPilot's clock is unset until the receiver sets it
            assert m.time_unix_usec == 0
        else:
            assert m.time_unix_usec == sim.EPOCH_USEC + m.time_boot_ms * 1000
    dated = [m for m in sys_time if m.time_unix_usec]
    assert len(dated) >= 39
    fix = msgs[first_fix]
    unix_s = (dated[0].time_unix_usec - dated[0].time_boot_ms * 1000 + fix.time_usec) * 1e-6
    wmm = geomag.earth_field(fix.lat * 1e-7, fix.lon * 1e-7, fix.alt * 1e-3, geomag.decimal_year_from_unix(unix_s))
    assert wmm.declination_deg == pytest.approx(12.67, abs=0.05)  # far from zero: a heading test that means something
    dec = next(m for m in msgs if m.get_type() == "PARAM_VALUE")
    assert np.degrees(dec.param_value) == pytest.approx(wmm.declination_deg, abs=0.01)


def test_the_sensed_field_is_the_wmm_at_home(tmp_path: Path) -> None:
    path, _ = write(tmp_path, "--scenario", "stationary", "--duration", "2", "--ideal", "--imu", "highres_imu",
                    "--attitude-deg", "5", "-10", "40", "--lat", "47.4", "--lon", "8.5", "--alt", "400")
    msgs = pymavlink_messages(path)
    imu = [m for m in msgs if m.get_type() == "HIGHRES_IMU"]
    truth = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    mag_b = np.array([[m.xmag, m.ymag, m.zmag] for m in imu], dtype=float)
    q = np.array([m.attitude_quaternion for m in truth], dtype=float)
    mag_n = quat.rotate(q, mag_b).mean(axis=0)
    wmm = geomag.earth_field(47.4, 8.5, 400.0, 2026.0)
    np.testing.assert_allclose(mag_n, wmm.ned_gauss, atol=2e-6)  # float32 on the wire
    assert np.degrees(np.arctan2(mag_n[1], mag_n[0])) == pytest.approx(wmm.declination_deg, abs=0.01)
    # The truth and the fixes are at that home.
    assert (truth[0].lat, truth[0].lon, truth[0].alt) == (474_000_000, 85_000_000, 400_000)
    gps = [m for m in msgs if m.get_type() == "GPS_RAW_INT"]
    assert gps and all((m.lat, m.lon, m.alt) == (474_000_000, 85_000_000, 400_000) for m in gps)  # ideal receiver
    assert all(m.vel == 0 for m in gps)


def test_no_gnss_and_the_turntable_have_no_receiver(tmp_path: Path) -> None:
    for argv in (("--scenario", "flight", "--duration", "3", "--circle-s", "0", "--no-gnss"),
                 ("--scenario", "turntable", "--turntable-rate-dps", "-50")):
        path, _ = write(tmp_path, *argv, name="none.tlog")
        kinds = Counter(m.get_type() for m in pymavlink_messages(path))
        assert kinds["GPS_RAW_INT"] == kinds["SYSTEM_TIME"] == 0 and kinds["RAW_IMU"] > 0
        path.unlink()
    path, _ = write(tmp_path, "--scenario", "turntable", "--turntable-rate-dps", "-50", "--gnss", name="gnss.tlog")
    assert Counter(m.get_type() for m in pymavlink_messages(path))["GPS_RAW_INT"] > 40


def test_gnss_rate_and_delay_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = write(tmp_path, "--scenario", "stationary", "--duration", "10", "--rate-hz", "100",
                    "--gnss-rate-hz", "2", "--gnss-delay-s", "0.1")
    assert "GPS_RAW_INT" in capsys.readouterr().out
    lag, last_imu, times = [], None, []
    for m in pymavlink_messages(path):
        if m.get_type() == "RAW_IMU":
            last_imu = m.time_usec
        elif m.get_type() == "GPS_RAW_INT":
            lag.append(last_imu - m.time_usec)
            times.append(m.time_usec)
    assert 18 <= len(times) <= 20 and set(np.diff(times).tolist()) == {500_000}
    # 0.1 s ± 20 ms after the sample, less an IMU period; stamped 80 ms after it (the delay less its jitter)
    assert min(lag) >= 20_000 - 30_000 and max(lag) <= 40_000
    delay = next(m for m in pymavlink_messages(path) if m.get_type() == "PARAM_VALUE" and m.param_id == "GPS1_DELAY_MS")
    assert delay.param_value == 80.0


def test_write_tlog_without_a_receiver_is_unchanged_and_checks_its_receiver(tmp_path: Path) -> None:
    motion = simulation.stationary(2.0, 50.0)
    meas = simulation.measure(motion, simulation.ImuErrorModel.ideal(), 0)
    n = sim.write_tlog(tmp_path / "plain.tlog", motion, meas, imu="raw_imu")
    kinds = Counter(m.get_type() for m in pymavlink_messages(tmp_path / "plain.tlog"))
    assert n == sum(kinds.values()) and set(kinds) == {"HEARTBEAT", "PARAM_VALUE", "RAW_IMU", "HIL_STATE_QUATERNION"}
    g = simulation.measure_gnss(motion, simulation.GnssReceiverParams(), 0)
    n = sim.write_tlog(tmp_path / "gnss.tlog", motion, meas, imu="raw_imu", gnss=g)
    kinds = Counter(m.get_type() for m in pymavlink_messages(tmp_path / "gnss.tlog"))
    assert n == sum(kinds.values()) and kinds["GPS_RAW_INT"] == len(g) > 0 and kinds["SYSTEM_TIME"] == 2
    other = simulation.measure_gnss(simulation.stationary(3.0, 40.0), simulation.GnssReceiverParams(), 0)
    with pytest.raises(ValueError, match="not simulated on this motion"):
        sim.write_tlog(tmp_path / "x.tlog", motion, meas, imu="raw_imu", gnss=other)
    with pytest.raises(ValueError, match="home"):
        sim.write_tlog(tmp_path / "x.tlog", motion, meas, imu="raw_imu", gnss=g, home=simulation.Place(0.0, 0.0, 0.0))


def test_help_documents_the_gnss_flags() -> None:
    parser = argparse.ArgumentParser(prog="mavatt sim")
    sim.add_arguments(parser)
    text = parser.format_help()
    for flag in ("--no-gnss", "--lat", "--lon", "--alt", "--gnss-rate-hz", "--gnss-delay-s"):
        assert flag in text


def test_the_log_readers_see_the_simulated_fixes(flight_log: tuple[Path, argparse.Namespace]) -> None:
    """bridge.logs.logscan reads back the receiver's fixes (GnssFixes) up to MAVLink's rounding: the
    same arrival times, degE7, mm, cm/s; stamped, and dated through SYSTEM_TIME once it is, 120 ms
    after the sample time (the receiver's lag: the replay takes it off, bridge.logs.delays)."""
    from bridge.logs import logscan

    path, args = flight_log
    want = sim.gnss_for(args, sim.motion_for(args)).fixes
    got = logscan.scan(path).gnss[1]
    assert len(got) == len(want)
    np.testing.assert_array_equal(got.t_usec, want.t_usec + 120_000)
    np.testing.assert_array_equal(got.t_arrival_usec, want.t_arrival_usec)
    np.testing.assert_array_equal(got.fix_type, want.fix_type)
    np.testing.assert_allclose(got.lat_deg, want.lat_deg, atol=0.6e-7)
    np.testing.assert_allclose(got.lon_deg, want.lon_deg, atol=0.6e-7)
    np.testing.assert_allclose(got.alt_m, want.alt_m, atol=0.6e-3)
    np.testing.assert_allclose(got.vel_ned_m_s[:, :2], want.vel_ned_m_s[:, :2], atol=0.02)
    np.testing.assert_allclose(got.h_acc_m, want.h_acc_m, atol=0.6e-3)
    dated = got.utc_usec != 0
    assert dated.sum() >= len(got) - 5  # the first fixes come before the first dated SYSTEM_TIME
    np.testing.assert_array_equal(got.utc_usec[dated], want.utc_usec[dated] + 120_000)


def test_compass_autodec_leaves_the_declination_to_the_wmm_at_the_fix(tmp_path: Path,
                                                                       cli_main: Callable[[list[str]], int],
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """ArduPilot's defaults log COMPASS_DEC 0 with COMPASS_AUTODEC 1; replay then takes the WMM's
    declination at the first dated fix — the simulated field's, without any external data."""
    path, _ = write(tmp_path, "--scenario", "stationary", "--duration", "12", "--rate-hz", "50",
                    "--compass-autodec")
    params = {m.param_id: m for _, m in read(path) if m.get_type() == "PARAM_VALUE"}
    assert set(params) == {"COMPASS_DEC", "COMPASS_AUTODEC", "INS_GYRO_FILTER", "INS_ACCEL_FILTER", "GPS1_DELAY_MS"}
    assert params["COMPASS_DEC"].param_value == 0.0 and params["COMPASS_AUTODEC"].param_value == 1.0
    assert {(m.param_count, m.param_index) for m in params.values()} == {(5, k) for k in range(5)}
    summary = tmp_path / "s.json"
    capsys.readouterr()
    assert cli_main(["replay", str(path), "--summary-json", str(summary), "--no-progress"]) == 0
    s = json.loads(summary.read_text())
    assert "World Magnetic Model" in s["declination_source"]
    assert s["declination_deg"] == pytest.approx(simulation.earth_field_at().declination_deg, abs=0.01)
