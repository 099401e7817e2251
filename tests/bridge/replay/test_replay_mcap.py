"""``mavatt replay -o X.mcap`` read back with the ``mcap`` package's reader: the channels of SPEC §6,
one message per CSV row with the CSV's times and values, and the vehicle's own ATTITUDE."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.logs.mcap_writer import ned_to_enu
from estimator import quaternion as quat
from tests.bridge.replay_helpers import SHORT_FLIGHT, main_quiet, read_csv, read_mcap, with_vehicle_attitude


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("mcap")
    sim = d / "sim.tlog"
    assert main_quiet("sim", "-o", sim, *SHORT_FLIGHT)[0] == 0
    log = d / "flight.tlog"
    added = with_vehicle_attitude(sim, log)
    rc, out = main_quiet("replay", log, "-o", d / "out.csv", "-o", d / "out.mcap", "--summary-json", d / "s.json")
    assert rc == 0, out
    return log, added, read_csv(d / "out.csv"), read_mcap(d / "out.mcap"), out


def test_channels_and_schemas(replayed) -> None:
    _, _, _, topics, _ = replayed
    assert {t: m[0][2] for t, m in topics.items()} == {
        "/imu": "mavatt.Imu", "/attitude": "foxglove.FrameTransform", "/attitude/euler": "mavatt.Euler",
        "/attitude/enu": "foxglove.FrameTransform", "/diagnostics": "mavatt.Diagnostics",
        "/vehicle/attitude": "foxglove.FrameTransform", "/gnss": "mavatt.GnssFix"}


def test_aided_diagnostics_and_receiver_fixes(replayed) -> None:
    """The simulated flight has a receiver, so replay ran aided: /diagnostics carries the velocity and the
    accelerometer bias (null until aiding starts), /gnss one message per fix the filter took, all strict
    JSON (read_mcap refuses NaN)."""
    _, _, data, topics, out = replayed
    diag = [m[1] for m in topics["/diagnostics"]]
    assert len(diag) == len(data)
    vel = [d["vel_n_m_s"] for d in diag]
    assert vel[0] is None and vel[-1] is not None and len(vel[-1]) == 3
    assert all((v is None) == (b is None) for v, b in zip(vel, (d["accel_bias_m_s2"] for d in diag), strict=True))
    fixes = topics["/gnss"]
    assert {m[1]["verdict"] for m in fixes} <= {"used", "restart", "partial", "gated", "no_fix", "stale"}
    assert sum(m[1]["verdict"] == "restart" for m in fixes) == 1
    used = [m[1] for m in fixes if m[1]["verdict"] == "used"]
    assert len(used) > 5
    assert all(len(u["pos_innovation_m"]) == 3 and u["vel_innovation_m_s"][2] is None for u in used)  # no VD
    assert max(abs(u["pos_innovation_m"][0]) for u in used) < 5.0
    t_fix = [m[0] for m in fixes]
    assert t_fix == sorted(t_fix)


def test_attitude_is_the_csv_row_by_row(replayed) -> None:
    _, _, csv, topics, _ = replayed
    att = topics["/attitude"]
    assert len(att) == len(csv) > 500
    assert [t for t, _, _ in att] == [int(v) * 1000 for v in csv[:, 0]]  # log time = sample time (ns)
    docs = [d for _, d, _ in att]
    assert all(d["parent_frame_id"] == "ned" and d["child_frame_id"] == "body_frd" for d in docs)
    q = np.array([[d["rotation"][k] for k in "wxyz"] for d in docs])
    np.testing.assert_allclose(q, csv[:, 1:5], rtol=0, atol=5.1e-10)  # the CSV prints 9 decimals
    stamp = np.array([d["timestamp"]["sec"] * 1_000_000 + d["timestamp"]["nsec"] // 1000 for d in docs])
    np.testing.assert_array_equal(stamp, csv[:, 0].astype(np.int64))
    euler = topics["/attitude/euler"]
    assert [t for t, _, _ in euler] == [t for t, _, _ in att]
    e = np.array([[d[f"{k}_deg"] for k in ("roll", "pitch", "yaw")] for _, d, _ in euler])
    np.testing.assert_allclose(e, csv[:, 5:8], rtol=0, atol=5.1e-7)


def test_enu_view_is_the_same_rotation_in_z_up_frames(replayed) -> None:
    _, _, csv, topics, _ = replayed
    enu = topics["/attitude/enu"]
    assert len(enu) == len(csv)
    m_en = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # NED → ENU
    m_bf = np.diag([1.0, -1, -1])  # FLU → FRD
    for k in (0, len(csv) // 2, len(csv) - 1):
        d = enu[k][1]
        assert d["parent_frame_id"] == "enu" and d["child_frame_id"] == "body_flu"
        q = [d["rotation"][c] for c in "wxyz"]
        np.testing.assert_allclose(quat.to_dcm(q), m_en @ quat.to_dcm(csv[k, 1:5]) @ m_bf, atol=1e-8)
    # identity attitude: the nose (FLU x) points north, which is ENU +y
    np.testing.assert_allclose(quat.rotate(ned_to_enu([1.0, 0, 0, 0]), [1.0, 0, 0]), [0, 1, 0], atol=1e-12)


def test_imu_holds_each_accepted_sample_in_si(replayed) -> None:
    log, _, csv, topics, _ = replayed
    imu = topics["/imu"]
    assert [t for t, _, _ in imu] == [int(v) * 1000 for v in csv[:, 0]]
    conn = mavutil.mavlink_connection(str(log))
    raw = {}
    while (m := conn.recv_match(type="RAW_IMU")) is not None:
        raw[m.time_usec] = m
    for _, d, _ in imu[::97]:
        t = d["timestamp"]["sec"] * 1_000_000 + d["timestamp"]["nsec"] // 1000
        m = raw[t]
        assert d["source"] == "raw_imu" and d["sysid"] == 1
        # ArduPilot truncates toward zero when it packs RAW_IMU: mavatt takes the middle of the count
        gyro, acc = np.array([m.xgyro, m.ygyro, m.zgyro]), np.array([m.xacc, m.yacc, m.zacc])
        np.testing.assert_allclose(d["gyro_rad_s"], (gyro + 0.5 * np.sign(gyro)) * 1e-3, rtol=1e-12)
        np.testing.assert_allclose(d["accel_m_s2"], (acc + 0.5 * np.sign(acc)) * 9.80665e-3, rtol=1e-9)
        np.testing.assert_allclose(d["mag_gauss"], np.array([m.xmag, m.ymag, m.zmag]) * 1e-3, rtol=1e-12)


def test_diagnostics_hold_rates_bias_and_innovations(replayed) -> None:
    _, _, csv, topics, out = replayed
    diag = [d for _, d, _ in topics["/diagnostics"]]
    assert len(diag) == len(csv)
    np.testing.assert_allclose(np.array([d["rate_rad_s"] for d in diag]), csv[:, 8:11], rtol=1e-8, atol=1e-12)
    aligned = np.array([d["aligned"] for d in diag])
    assert not aligned[0] and aligned[-1] and np.all(np.diff(aligned.astype(int)) >= 0)
    bias = np.array([d["bias_rad_s"] for d in diag])
    innov = np.array([d["innovation_rad_s"] for d in diag])
    assert np.all(np.isfinite(bias)) and np.all(np.isfinite(innov))
    assert np.any(innov[aligned] != 0) and np.all(innov[~aligned] == 0)
    # at the end of the window the bias is the window's mean rate, as the summary prints it (°/s)
    first = int(np.argmax(aligned))
    printed = [float(v) for v in out.split("bias from rest [")[1].split("]")[0].split(",")]
    np.testing.assert_allclose(np.rad2deg(bias[first - 1]), printed, atol=6e-6)
    # the simulated MPU-9250's turn-on bias is a few tenths of a degree per second; fused mode tracks it
    assert 0.05 < np.degrees(np.abs(bias[first:]).max()) < 3


def test_vehicle_attitude_is_the_logged_attitude(replayed) -> None:
    _, added, _, topics, _ = replayed
    veh = topics["/vehicle/attitude"]
    assert len(veh) == len(added) > 100
    assert [t for t, _, _ in veh] == [a[0] * 1_000_000 for a in added]  # time_boot_ms, in ns
    assert all(d["parent_frame_id"] == "ned" and d["child_frame_id"] == "vehicle_body_frd" for _, d, _ in veh)
    q = np.array([[d["rotation"][c] for c in "wxyz"] for _, d, _ in veh])
    expected = quat.from_euler(*np.array([a[1:] for a in added]).T)
    np.testing.assert_allclose(np.abs(np.sum(q * expected, axis=1)), 1.0, atol=1e-9)  # same rotation (±q)
