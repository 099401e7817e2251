"""PX4 ULog ``.ulg``: streams and references as pyulog reads them, the held magnetometer, damage
(a cut data section, a corrupted block, a cut definitions section), and ``mavatt replay`` on the
two shared PX4 logs."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyulog import ULog

from bridge import cli
from bridge.errors import InputError
from bridge.logs import logscan, ulog
from tests.bridge.damage import OPS, mangle

FLIGHT = "px4/px4_auav_x21_flight.ulg"
SITL = "px4/px4_sitl_events.ulg"


def run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def shared(shared_data: Path, name: str) -> Path:
    p = shared_data / name
    if not p.is_file():
        pytest.skip(f"{p} not found")
    return p


@pytest.fixture(scope="module")
def flight(shared_data) -> Path:
    return shared(shared_data, FLIGHT)


@pytest.fixture(scope="module")
def sitl(shared_data) -> Path:
    return shared(shared_data, SITL)


def topic(path: Path, name: str) -> dict:
    return ULog(str(path), [name]).get_dataset(name).data


def test_flight_stream_equals_pyulog(flight):
    log = logscan.scan_any(flight)
    t, v, rec = log.streams[(1, "sensor_combined")].arrays()
    sc = topic(flight, "sensor_combined")
    np.testing.assert_array_equal(t, sc["timestamp"])
    np.testing.assert_array_equal(rec, sc["timestamp"])
    for j, key in enumerate([f"accelerometer_m_s2[{i}]" for i in range(3)] + [f"gyro_rad[{i}]" for i in range(3)]
                            + [f"magnetometer_ga[{i}]" for i in range(3)]):
        np.testing.assert_array_equal(v[:, j], sc[key].astype(float), err_msg=key)
    assert log.streams[(1, "sensor_combined")].rate_hz() == pytest.approx(250.0, rel=0.02)
    va = topic(flight, "vehicle_attitude")
    ref = log.references[(1, "ATTITUDE")]
    assert ref.kind == "vehicle_attitude" and len(ref.t_usec) == va["timestamp"].size
    np.testing.assert_allclose(np.asarray(ref.q_nb), np.column_stack([va[f"q[{i}]"] for i in range(4)]))
    assert log.truth(1) is None  # a real flight: no ground truth


def test_sitl_magnetometer_held_and_declination(sitl):
    log = logscan.scan_any(sitl)
    t, v, _ = log.streams[(1, "sensor_combined")].arrays()
    vm = topic(sitl, "vehicle_magnetometer")
    mt = vm["timestamp"].astype(np.int64)
    mv = np.column_stack([vm[f"magnetometer_ga[{i}]"] for i in range(3)]).astype(float)
    k = np.searchsorted(mt, t, side="right") - 1  # the latest at or before, never later
    expect = np.where((k >= 0)[:, None], mv[np.maximum(k, 0)], 0.0)
    np.testing.assert_array_equal(v[:, 6:9], expect)
    assert log.params[(1, "EKF2_MAG_DECL")] == pytest.approx(3.323, abs=1e-3)


def test_replay_px4_flight_against_vehicle_attitude(flight, tmp_path):
    rc, out, err = run_cli("replay", flight, "--summary-json", tmp_path / "s.json", "--no-progress")
    assert rc == 0, err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["imu"] == "sensor_combined" and s["samples_used"] == 17070
    d = s["compare"]["vehicle"]
    assert d["reference"] == "vehicle_attitude" and d["samples"] > 5000
    # Measured: roll 0.12°, pitch 0.08°, yaw 0.24° RMS (the 2016 log has no declination parameter).
    assert d["roll_rms_deg"] < 0.5 and d["pitch_rms_deg"] < 0.5 and d["total_rms_deg"] < 1.0
    assert "truth" not in s["compare"]


def test_replay_px4_sitl_declination_from_ekf2_mag_decl(sitl, tmp_path):
    rc, out, err = run_cli("replay", sitl, "--summary-json", tmp_path / "s.json", "-o", tmp_path / "o.tlog",
                           "--no-progress")
    assert rc == 0, err
    s = json.loads((tmp_path / "s.json").read_text())
    # EKF2_DECL_TYPE 7 asks for the lookup, and the log has GNSS fixes (vehicle_gps_position): the WMM
    # at the first fix (3.43°) comes before the logged EKF2_MAG_DECL (3.3231°, what PX4 looked up).
    assert s["declination_source"] == "World Magnetic Model at the first fix"
    assert s["declination_deg"] == pytest.approx(3.3231, abs=0.2)
    assert s["compare"]["vehicle"]["total_rms_deg"] < 1.0  # measured 0.43°
    rc, out2, _ = run_cli("replay", tmp_path / "o.tlog", "--no-progress")
    assert rc == 0 and "HIGHRES_IMU" in out2 and "7783 of 7783" in out2


def test_cut_data_section_keeps_every_intact_sample(sitl, tmp_path):
    full = np.asarray(logscan.scan_any(sitl).streams[(1, "sensor_combined")].t_usec)
    data = sitl.read_bytes()
    p = tmp_path / "cut.ulg"
    p.write_bytes(data[: int(len(data) * 0.6) + 1])
    log = logscan.scan_any(p)
    t = np.asarray(log.streams[(1, "sensor_combined")].t_usec)
    assert 0.4 * full.size < t.size < full.size
    np.testing.assert_array_equal(t, full[: t.size])  # a prefix: nothing intact lost
    assert log.stats.truncated_tail and 0 < log.stats.bytes_skipped < 1000
    # pyulog stops at the same place: the last complete sensor_combined message.
    assert t.size == ULog(str(p), ["sensor_combined"]).get_dataset("sensor_combined").data["timestamp"].size
    rc, out, err = run_cli("replay", p, "--no-progress")
    assert rc == 0 and "(truncated tail)" in out


def test_corrupted_block_counted(flight, tmp_path):
    full = np.asarray(logscan.scan_any(flight).streams[(1, "sensor_combined")].t_usec)
    data = bytearray(flight.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 200] = bytes(200)
    p = tmp_path / "bad.ulg"
    p.write_bytes(bytes(data))
    log = logscan.scan_any(p)
    t = np.asarray(log.streams[(1, "sensor_combined")].t_usec)
    assert np.isin(t, full).all() and t.size > full.size - 100  # 200 bytes ≈ 30 messages' worth
    assert log.stats.bad_frames >= 1 and log.stats.bytes_skipped >= 100 and not log.stats.truncated_tail


@pytest.mark.parametrize("cut", [16, 20, 500, 3000])
def test_cut_definitions_exit_2_one_line(sitl, tmp_path, cut, capsys):
    p = tmp_path / "head.ulg"
    p.write_bytes(sitl.read_bytes()[:cut])
    rc = cli.main(["replay", str(p), "--no-progress"])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "Traceback" not in captured.err
    assert captured.out == ""  # pyulog's own notes stay off stdout


def test_walk_counts_an_intact_log(sitl):
    stats = ulog.walk(sitl)
    assert stats.bytes_skipped == 0 and stats.bad_frames == 0 and not stats.truncated_tail and stats.records > 1000


@pytest.fixture(scope="module")
def sitl_head(sitl) -> bytes:
    return sitl.read_bytes()[:400_000]  # the definitions and a few seconds of data


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1),
       ops=OPS,
       cut=st.one_of(st.none(), st.integers(0, 400_000)))
def test_mangled_ulogs_read_or_fail_in_one_line(tmp_path, sitl_head, seed, ops, cut):
    """Random damage anywhere (the header and definitions included): a read, or InputError."""
    path = tmp_path / f"m{seed}.ulg"
    path.write_bytes(mangle(sitl_head, ops, seed, cut))
    try:
        log = logscan.scan_any(path)
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    for s in log.streams.values():
        t, values, _ = s.arrays()
        assert t.shape[0] == values.shape[0] and values.shape[1] == 9
    for fixes in log.gnss.values():  # the head holds ~110 GNSS fixes (vehicle_gps_position)
        n = len(fixes)
        assert n and fixes.vel_ned_m_s.shape == (n, 3)
        assert all(getattr(fixes, name).shape[0] == n for name in type(fixes).__dataclass_fields__)
        assert fixes.t_usec.dtype == fixes.utc_usec.dtype == np.int64


def test_a_corrupted_header_running_past_the_end_in_the_definitions_is_an_error_not_a_hang(sitl, tmp_path):
    """pyulog's definitions loop steps back over a corrupted header; when the header's message
    runs past the end of the file the step lands before it, and pyulog may loop forever (the
    damage below, found by the fuzz test above, makes it)."""
    import subprocess
    import sys

    data = bytearray(sitl.read_bytes())
    pos = ulog.HEADER_LEN  # a message boundary in the definitions (formats, parameters)
    while pos < 6000:
        pos += 3 + int.from_bytes(data[pos:pos + 2], "little")
    data[pos:pos + 3] = b"\x88\x13\x00"  # now a header of message type 0, 5000 bytes long
    assert ulog.cut_in_definitions(bytes(data[:pos + 100]))  # and the file cut inside that message
    assert not ulog.cut_in_definitions(bytes(data))  # not cut: pyulog skips it a byte at a time
    assert not ulog.cut_in_definitions(sitl.read_bytes()[:900_000])  # cut in the data section
    looping = mangle(sitl.read_bytes()[:400_000], [("overwrite", 348, 6), ("overwrite", 50920, 348),
                                                   ("overwrite", 50920, 348)], 524369, 93934)
    path = tmp_path / "looping.ulg"
    path.write_bytes(looping)
    done = subprocess.run([sys.executable, "-m", "bridge", "replay", str(path), "--no-progress"],
                          capture_output=True, text=True, timeout=120)
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(err) == 1 and "runs past the end of the file" in err[0]
