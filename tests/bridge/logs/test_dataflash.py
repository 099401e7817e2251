"""ArduPilot DataFlash ``.bin``: the vectorized reader against pymavlink's DFReader, the streams and
references it yields, damage (a cut-off tail, corrupted blocks), and ``mavatt replay`` on it.

The shared SITL log (20 MB) is used through cut copies written into tmp_path: its first 3 MB for
the DFReader comparison (DFReader's loop reads the whole file in ~11 s) and its first 11 MB — the
60 s at rest, takeoff and the three yaw turns, ending inside a message — for a replay against
SIM truth and ATT.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from pymavlink import DFReader, mavutil

from bridge import cli
from bridge.logs import dataflash, imu_messages, logscan
from tests.bridge.onboard_logs import hand_made_bin, message_length, old_imu_types_bin

BIN_NAME = "sitl/sitl_copter_flight.bin"


def run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def dfreader_columns(path: Path, name: str, columns: tuple[str, ...]) -> np.ndarray:
    f = DFReader.DFReader_binary(str(path))
    rows = []
    while (m := f.recv_match(type=[name])) is not None:
        rows.append([getattr(m, c) for c in columns])
    return np.asarray(rows, dtype=float).reshape(-1, len(columns))


def reader_columns(path: Path, name: str, columns: tuple[str, ...]) -> np.ndarray:
    r = dataflash.DataFlashReader(path)
    try:
        _, recs = r.messages(name)
        return np.column_stack([r.column(name, recs, c).astype(float) for c in columns]).reshape(-1, len(columns))
    finally:
        r.close()


# --------------------------------------------------------------------------- hand-made logs
@pytest.fixture(scope="module")
def handmade():
    return hand_made_bin(n_imu=6000)


def write(tmp_path: Path, data: bytes, name: str = "log.bin") -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


def test_hand_made_streams_references_params(tmp_path, handmade):
    log = logscan.scan_any(write(tmp_path, handmade.data))
    stream = log.streams[(1, "imu0")]
    t, v, rec = stream.arrays()
    np.testing.assert_array_equal(t, handmade.imu_t_usec)
    np.testing.assert_allclose(v[:, 0:3], handmade.accel, rtol=0, atol=0)
    np.testing.assert_allclose(v[:, 3:6], handmade.gyro, rtol=0, atol=0)
    assert np.all(np.diff(rec) > 0)
    # MAG held: the latest sample at or before each IMU time (milligauss → gauss), zeros before the first.
    k = np.searchsorted(handmade.mag_t_usec, t, side="right") - 1
    expect = np.where((k >= 0)[:, None], handmade.mag_mgauss[np.maximum(k, 0)] * 1e-3, 0.0)
    np.testing.assert_allclose(v[:, 6:9], expect, rtol=0, atol=1e-12)
    assert np.all(handmade.mag_t_usec[k[k >= 0]] <= t[k >= 0])  # never a later sample
    assert log.references[(1, "ATTITUDE")].kind == "ATT"
    assert log.truth(1).kind == "SIM"
    np.testing.assert_allclose(log.truth(1).q_nb[0], [1, 0, 0, 0])
    assert log.params[(1, "COMPASS_DEC")] == pytest.approx(0.1)
    assert log.stats.bytes_skipped == 0 and not log.stats.truncated_tail
    assert stream.source in imu_messages.ONBOARD_SOURCES and stream.source.floats


def test_hand_made_equals_dfreader(tmp_path, handmade):
    p = write(tmp_path, handmade.data)
    for name, cols in (("IMU", ("TimeUS", "I", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ")),
                       ("MAG", ("TimeUS", "MagX", "MagY", "MagZ")),
                       ("SIM", ("TimeUS", "Roll", "Pitch", "Yaw", "Lat", "Q1", "Q4"))):
        np.testing.assert_array_equal(reader_columns(p, name, cols), dfreader_columns(p, name, cols))


def test_truncated_mid_message_keeps_every_intact_sample(tmp_path, handmade):
    cut = handmade.imu_offsets[-1] + 20  # power lost inside the last IMU message
    log = logscan.scan_any(write(tmp_path, handmade.data[:cut]))
    assert len(log.streams[(1, "imu0")].t_usec) == handmade.imu_t_usec.size - 1
    assert log.stats.truncated_tail and log.stats.bytes_skipped == 20 and log.stats.bad_frames == 0


def test_corrupted_block_is_skipped_and_counted(tmp_path, handmade):
    data = bytearray(handmade.data)
    first, span = 3001, 3  # three consecutive IMU messages overwritten with noise (no 0xA3 in it)
    start = handmade.imu_offsets[first]
    length = 3 * message_length("IMU")
    assert handmade.imu_offsets[first + span] - start == length  # nothing else in between
    data[start:start + length] = np.random.default_rng(1).integers(0, 0xA3, length, dtype=np.uint8).tobytes()
    log = logscan.scan_any(write(tmp_path, bytes(data)))
    t = np.asarray(log.streams[(1, "imu0")].t_usec)
    np.testing.assert_array_equal(t, np.delete(handmade.imu_t_usec, range(first, first + span)))
    assert log.stats.bad_frames == 1 and log.stats.bytes_skipped == length and not log.stats.truncated_tail


def test_corrupted_type_byte_loses_only_that_message(tmp_path, handmade):
    data = bytearray(handmade.data)
    k = 4000
    data[handmade.imu_offsets[k] + 2] = 72  # IMU → ATT: a known, shorter type
    log = logscan.scan_any(write(tmp_path, bytes(data)))
    t = np.asarray(log.streams[(1, "imu0")].t_usec)
    np.testing.assert_array_equal(t, np.delete(handmade.imu_t_usec, k))
    assert log.stats.bad_frames == 1


def test_replay_hand_made_bin_and_tlog_output(tmp_path, handmade):
    p = write(tmp_path, handmade.data, "flight.dat")  # content decides, not the extension
    out = tmp_path / "out.tlog"
    summary = tmp_path / "s.json"
    rc, stdout, _ = run_cli("replay", p, "-o", out, "-o", tmp_path / "o.csv", "--summary-json", summary,
                            "--no-progress")
    assert rc == 0, stdout
    s = json.loads(summary.read_text())
    assert s["imu"] == "imu0" and s["samples_used"] == 6000 and s["rate_hz"] == pytest.approx(400.0)
    assert s["declination_source"] == "log COMPASS_DEC" and s["declination_deg"] == pytest.approx(5.7296, abs=1e-3)
    assert s["compare"]["vehicle"]["reference"] == "ATT" and s["compare"]["truth"]["reference"] == "SIM"
    assert s["compare"]["truth"]["roll_rms_deg"] < 0.5
    conn = mavutil.mavlink_connection(str(out))
    counts: dict[str, int] = {}
    imu_times, att_times = [], []
    while (m := conn.recv_match()) is not None:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        if m.get_type() == "HIGHRES_IMU":
            imu_times.append(m.time_usec)
        elif m.get_type() == "ATTITUDE_QUATERNION":
            att_times.append(m.time_boot_ms)
    assert counts["HIGHRES_IMU"] == counts["ATTITUDE_QUATERNION"] == 6000 and counts["HEARTBEAT"] >= 10
    np.testing.assert_array_equal(imu_times, handmade.imu_t_usec)
    np.testing.assert_array_equal(att_times, handmade.imu_t_usec // 1000)
    # The written tlog replays like any tlog: its HIGHRES_IMU gives the same estimate.
    rc, stdout2, _ = run_cli("replay", out, "-o", tmp_path / "o2.csv", "--declination-deg", "5.7296",
                             "--no-progress")
    assert rc == 0 and "HIGHRES_IMU" in stdout2


@pytest.mark.parametrize("dec, autodec, kept", [(0.0, 1.0, False), (0.0, 0.0, True), (0.2, 1.0, True)])
def test_compass_dec_zero_with_autodec_is_not_used(tmp_path, dec, autodec, kept):
    log = logscan.scan_any(write(tmp_path, hand_made_bin(n_imu=10, compass_dec_rad=dec, autodec=autodec).data))
    assert ((1, "COMPASS_DEC") in log.params) == kept


@pytest.mark.parametrize("data, words", [
    (b"", "empty file"),
    (hand_made_bin(n_imu=0).data, "no IMU message"),
])
def test_unusable_bin_exits_2_with_one_line(tmp_path, data, words, capsys):
    rc = cli.main(["replay", str(write(tmp_path, data)), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0] and "Traceback" not in err[0]


@pytest.mark.parametrize("column, char", [("GyrX", b"X"), ("AccZ", b"\xff")])
def test_a_corrupted_imu_format_is_not_used_and_said_in_one_line(tmp_path, column, char, capsys):
    data = bytearray(hand_made_bin(n_imu=500).data)
    fmt_at = data.index(b"TimeUS,I,GyrX")  # the IMU FMT message's column names
    data[fmt_at + data[fmt_at:].index(column.encode())] = char[0]
    log = logscan.scan_any(write(tmp_path, bytes(data)))
    assert not log.streams and log.stats.unknown_msgid == 1  # the FMT is counted as unusable
    rc = cli.main(["replay", str(write(tmp_path, bytes(data))), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "no IMU message" in err[-1] and not any("Traceback" in line for line in err)


# --------------------------------------------------------------------------- the shared SITL log
@pytest.fixture(scope="module")
def shared_bin(shared_data) -> Path:
    path = shared_data / BIN_NAME
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


@pytest.fixture(scope="module")
def head_3mb(shared_bin, tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("bin") / "head.bin"
    with open(shared_bin, "rb") as f:
        p.write_bytes(f.read(3_000_000))
    return p


def test_real_log_equals_dfreader(head_3mb):
    for name, cols in (("IMU", ("TimeUS", "I", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ")),
                       ("MAG", ("TimeUS", "I", "MagX", "MagY", "MagZ")),
                       ("ATT", ("TimeUS", "Roll", "Pitch", "Yaw")),
                       ("XKQ", ("TimeUS", "C", "Q1", "Q2", "Q3", "Q4")),
                       ("SIM", ("TimeUS", "Roll", "Pitch", "Yaw", "Q1", "Q2", "Q3", "Q4"))):
        ours, theirs = reader_columns(head_3mb, name, cols), dfreader_columns(head_3mb, name, cols)
        assert ours.shape[0] > 10
        np.testing.assert_array_equal(ours, theirs, err_msg=name)


def test_real_log_contents(head_3mb):
    log = logscan.scan_any(head_3mb)
    assert set(log.streams) == {(1, "imu0"), (1, "imu1")}
    s0 = log.streams[(1, "imu0")]
    assert s0.rate_hz() == pytest.approx(400.0, rel=0.01)
    assert imu_messages.choose_stream(log.streams, "auto", 1) is s0  # a tie at 400 Hz: the primary
    assert imu_messages.choose_stream(log.streams, "imu1", 1) is log.streams[(1, "imu1")]
    v = np.asarray(s0.values)
    assert np.median(np.linalg.norm(v[:, 0:3], axis=1)) == pytest.approx(9.80665, rel=0.01)
    assert 0.2 < np.median(np.linalg.norm(v[:, 6:9], axis=1)) < 0.7  # Earth's field in gauss
    assert log.references[(1, "ATTITUDE")].kind == "ATT" and log.truth(1).kind == "SIM"
    # COMPASS_AUTODEC on and COMPASS_DEC 0 at log start: not the learned value, so not used.
    assert log.params[(1, "COMPASS_AUTODEC")] == 1.0 and (1, "COMPASS_DEC") not in log.params
    assert log.stats.truncated_tail  # the 3 MB cut ends inside a message


@pytest.fixture(scope="module")
def replay_11mb(shared_bin, tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("bin11")
    p = d / "cut.bin"
    with open(shared_bin, "rb") as f:
        p.write_bytes(f.read(11_000_001))
    rc, stdout, stderr = run_cli("replay", p, "--summary-json", d / "s.json", "--no-progress")
    assert rc == 0, stderr
    return json.loads((d / "s.json").read_text())


def test_real_log_replay_against_sim_truth_and_att(replay_11mb):
    s = replay_11mb
    assert s["imu"] == "imu0" and s["rate_hz"] == pytest.approx(400.0, rel=0.01)
    assert s["truncated_tail"] and s["samples_used"] == s["samples_read"] > 35_000
    truth, vehicle = s["compare"]["truth"], s["compare"]["vehicle"]
    assert truth["reference"] == "SIM" and vehicle["reference"] == "ATT"
    # COMPASS_AUTODEC: the learned value is not in the log; the GPS fixes give the WMM's (the sim's
    # field is ArduPilot's own IGRF table, 12.797°).
    assert s["declination_source"] == "World Magnetic Model at the first fix"
    assert s["declination_deg"] == pytest.approx(12.797, abs=0.2)
    assert truth["samples"] > 300 and vehicle["samples"] > 300
    # Roll and pitch: measured 0.6-1.1° RMS on this part of the flight (takeoff and yaw turns).
    assert truth["roll_rms_deg"] < 2.0 and truth["pitch_rms_deg"] < 2.0
    assert vehicle["roll_rms_deg"] < 2.0 and vehicle["pitch_rms_deg"] < 2.0


def test_old_logs_with_imu2_message_types(tmp_path):
    """Before ArduPilot 4.0: no instance field, the second IMU as its own type IMU2."""
    data = old_imu_types_bin(100)
    log = logscan.scan_any(write(tmp_path, bytes(data)))
    assert set(log.streams) == {(1, "imu0"), (1, "imu1")}
    assert np.asarray(log.streams[(1, "imu1")].values)[:, 3] == pytest.approx(0.02)
    assert len(log.streams[(1, "imu0")].t_usec) == 100
