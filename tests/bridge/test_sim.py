"""Tests of ``mavatt sim``: the .tlog it writes, read back with our reader and pymavlink."""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from bridge import sim, simulation
from bridge.codec import MavlinkCodec
from bridge.errors import ConfigError
from bridge.tlog import TlogReader
from bridge.units import GRAVITY_M_S2, si_to_scaled

REPO = Path(__file__).resolve().parents[2]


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
    assert counts == {"HEARTBEAT": 4, "PARAM_VALUE": 1, "RAW_IMU": 175,
                      "HIL_STATE_QUATERNION": 175}
    times = [t for t, _ in records]
    assert times == sorted(times)
    kinds = [msg.get_type() for _, msg in records]
    assert kinds[:4] == ["HEARTBEAT", "PARAM_VALUE", "RAW_IMU", "HIL_STATE_QUATERNION"]
    samples = [(t, m) for t, m in records if m.get_type() in ("RAW_IMU", "HIL_STATE_QUATERNION")]
    for (t_imu, imu), (t_truth, truth) in zip(samples[::2], samples[1::2], strict=True):
        assert imu.get_type() == "RAW_IMU" and truth.get_type() == "HIL_STATE_QUATERNION"
        assert imu.time_usec == truth.time_usec
        assert t_imu == t_truth == sim.EPOCH_USEC + imu.time_usec
    heartbeats = [m for _, m in records if m.get_type() == "HEARTBEAT"]
    assert all(h.type == 2 and h.autopilot == 3 and h.base_mode & 128 for h in heartbeats)
    # The declination parameter is the simulated field's.
    param = next(m for _, m in records if m.get_type() == "PARAM_VALUE")
    assert param.param_id == "COMPASS_DEC"
    assert np.degrees(param.param_value) == pytest.approx(12.797, abs=1e-4)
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


def test_pymavlink_reads_the_log(tmp_path: Path) -> None:
    path, _ = write(tmp_path, "--scenario", "stationary", "--duration", "2.5", "--rate-hz", "40")
    conn = mavutil.mavlink_connection(str(path))
    counts: Counter[str] = Counter()
    while (msg := conn.recv_match()) is not None:
        counts[msg.get_type()] += 1
    assert counts == {"HEARTBEAT": 3, "PARAM_VALUE": 1, "RAW_IMU": 100,
                      "HIL_STATE_QUATERNION": 100}


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    argv = ("--scenario", "flight", "--duration", "3", "--rate-hz", "50", "--circle-s", "0")
    a, _ = write(tmp_path, *argv, "--seed", "4", name="a.tlog")
    b, _ = write(tmp_path, *argv, "--seed", "4", name="b.tlog")
    c, _ = write(tmp_path, *argv, "--seed", "5", name="c.tlog")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes() and a.stat().st_size == c.stat().st_size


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
