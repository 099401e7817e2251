"""``mavatt replay`` end to end: logs from ``mavatt sim`` and hand-built tlogs, through ``bridge.cli.main``.

Accuracy bounds (paper mode on the simulated MPU-9250 at 100 Hz), measured before choosing them:
the turntable's 100° rotation is off by 0.02–0.16 % at seed 0 (0.02–0.2 % over seeds 0–5 and the
three rates), against SPEC §7's bar of 0.27 %; the 25 s flight's total attitude error against the
truth is 0.89° RMS, 1.64° max at seed 0 (0.74–0.89° / 0.9–1.6° over seeds 0–5). A lost bias
correction (0.3 °/s of turn-on bias: 7° in 25 s) or a wrong integration sign breaks these many times over.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import calibfile, cli
from bridge.logs import units
from bridge.logs.tlog import TlogReader
from bridge.replay import command as replay
from bridge.sim import simulation
from calib.model import Calibration
from estimator.ar_model import GyroAxisModel
from estimator.attitude import GyroModel

REPO = Path(__file__).resolve().parents[3]
CSV_HEADER = "time_usec,qw,qx,qy,qz,roll_deg,pitch_deg,yaw_deg,p_rad_s,q_rad_s,r_rad_s"
SIM_DECLINATION_DEG = simulation.earth_field_at().declination_deg  # the simulated field's (WMM at CMAC)
# (no receiver: these tests are about the IMU path; aided replays have tests of their own)
FLIGHT_ARGS = ("--scenario", "flight", "--duration", "25", "--circle-s", "0", "--rate-hz", "100", "--no-gnss")
STATIONARY_ARGS = ("--scenario", "stationary", "--duration", "3", "--rate-hz", "100")


# --------------------------------------------------------------------------- helpers
def main_quiet(*argv: str | Path) -> tuple[int, str]:
    """``bridge.cli.main`` with stdout collected (for module-scoped fixtures, which have no capsys)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue()


def read_csv(path: Path) -> tuple[str, list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    data = np.array([[float(v) for v in line.split(",")] for line in lines[1:]]).reshape(-1, 11)
    return lines[0], lines[1:], data


def read_messages(path: Path) -> list:
    conn = mavutil.mavlink_connection(str(path))
    out = []
    while (msg := conn.recv_match()) is not None:
        out.append(msg)
    conn.close()
    return out


def euler_deg(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ZYX Euler angles (deg) of q_nb (N, 4), written out independently of estimator.quaternion."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.degrees(roll), np.degrees(pitch), np.degrees(yaw)


def wrap_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def summary_of(path: Path) -> dict:
    return json.loads(path.read_text())


@dataclass
class Replayed:
    """A sim log replayed once with every output."""

    log: Path
    csv: Path
    tlog: Path
    summary: dict
    stdout: str


@pytest.fixture(scope="module")
def flight(sim_log, tmp_path_factory: pytest.TempPathFactory) -> Replayed:
    log = sim_log("flight25", *FLIGHT_ARGS)
    out = tmp_path_factory.mktemp("flight_replay")
    csv, tlog, js = out / "ours.csv", out / "annotated.tlog", out / "summary.json"
    rc, stdout = main_quiet("replay", log, "--mode", "paper", "-o", csv, "-o", tlog, "--summary-json", js)
    assert rc == 0
    return Replayed(log, csv, tlog, summary_of(js), stdout)


@pytest.fixture(scope="module")
def flight_input(flight: Replayed) -> list:
    return read_messages(flight.log)


# --------------------------------------------------------------------------- CSV
def test_csv_is_exactly_as_specified(flight: Replayed, flight_input: list) -> None:
    header, rows, data = read_csv(flight.csv)
    assert header == CSV_HEADER
    imu = [m for m in flight_input if m.get_type() == "RAW_IMU"]
    assert len(imu) == 2500 and len(rows) == len(imu)  # one row per sample, from the first one on
    # time_usec: an integer, the sample's own time
    assert all(re.fullmatch(r"\d+", row.split(",", 1)[0]) for row in rows)
    assert [int(row.split(",", 1)[0]) for row in rows] == [m.time_usec for m in imu]
    # quaternion components with at least 7 decimals
    quat_field = re.compile(r"-?\d+\.\d{7,}")
    assert all(all(quat_field.fullmatch(v) for v in row.split(",")[1:5]) for row in rows)
    q = data[:, 1:5]
    assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) < 5e-9
    roll, pitch, yaw = euler_deg(q)
    assert np.max(np.abs(wrap_deg(data[:, 5] - roll))) < 2e-5
    assert np.max(np.abs(data[:, 6] - pitch)) < 2e-5
    assert np.max(np.abs(wrap_deg(data[:, 7] - yaw))) < 2e-5
    assert np.all(np.isfinite(data))
    assert np.ptp(data[:, 5]) > 10.0 and np.ptp(data[:, 6]) > 10.0  # the flight does tilt


def test_csv_first_row_is_the_alignment_of_the_first_sample(flight: Replayed, flight_input: list) -> None:
    """Causal output while the alignment window fills: row 0 knows only sample 0."""
    first = next(m for m in flight_input if m.get_type() == "RAW_IMU")
    _, acc, _ = units.scaled_to_si([first.xacc, first.yacc, first.zacc], [0, 0, 0], [0, 0, 0])
    _, _, data = read_csv(flight.csv)
    assert data[0, 5] == pytest.approx(math.degrees(math.atan2(-acc[1], -acc[2])), abs=1e-5)
    assert data[0, 6] == pytest.approx(math.degrees(math.atan2(acc[0], math.hypot(acc[1], acc[2]))), abs=1e-5)


# --------------------------------------------------------------------------- annotated tlog
def test_annotated_tlog_holds_the_input_and_our_attitude_after_each_sample(flight: Replayed,
                                                                          flight_input: list) -> None:
    out = read_messages(flight.tlog)
    assert not [m for m in out if m.get_type() == "BAD_DATA"]
    ours = [m for m in out if m.get_srcComponent() == 200]
    others = [m for m in out if m.get_srcComponent() != 200]
    # every input record, in order, with its bytes unchanged
    assert [m.get_msgbuf() for m in others] == [m.get_msgbuf() for m in flight_input]
    assert {m.get_type() for m in ours} == {"ATTITUDE_QUATERNION"}
    assert all(m.get_srcSystem() == 1 for m in ours)
    for k, m in enumerate(out):
        if m.get_type() == "RAW_IMU":
            nxt = out[k + 1]
            assert nxt.get_type() == "ATTITUDE_QUATERNION" and nxt.get_srcComponent() == 200
            assert nxt.time_boot_ms == m.time_usec // 1000
    _, _, data = read_csv(flight.csv)
    assert len(ours) == len(data)
    q = np.array([[m.q1, m.q2, m.q3, m.q4] for m in ours])
    np.testing.assert_allclose(q, data[:, 1:5], rtol=0, atol=1e-7)  # float32 of the CSV's q_nb
    rates = np.array([[m.rollspeed, m.pitchspeed, m.yawspeed] for m in ours])
    np.testing.assert_allclose(rates, data[:, 8:11], rtol=1e-6, atol=1e-9)


# --------------------------------------------------------------------------- summary
SUMMARY_KEYS = {"input", "mode", "imu", "sysid", "records", "bytes_skipped", "bad_frames", "truncated_tail",
                "samples_read", "samples_used", "rate_hz", "duration_s", "rejected_saturated",
                "rejected_non_finite", "duplicates", "reordered", "resets", "gaps", "longest_gap_s",
                "magnetometer", "declination_deg", "declination_source", "delays", "calibration", "runs",
                "compare"}


def test_summary_json_and_stdout(flight: Replayed) -> None:
    s = flight.summary
    assert SUMMARY_KEYS <= set(s)
    assert (s["mode"], s["imu"], s["sysid"]) == ("paper", "raw_imu", 1)
    assert s["records"] == 2500 * 2 + 25 + 3  # IMU + truth per sample, 1 Hz heartbeats, COMPASS_DEC, INS_*_FILTER
    assert (s["samples_read"], s["samples_used"], s["rate_hz"]) == (2500, 2500, 100.0)
    assert s["duration_s"] == pytest.approx(24.99)
    assert (s["bytes_skipped"], s["bad_frames"], s["truncated_tail"]) == (0, 0, False)
    assert (s["rejected_saturated"], s["rejected_non_finite"]) == (0, 0)
    assert (s["duplicates"], s["reordered"], s["resets"], s["gaps"]) == (0, 0, 0, 0)
    assert s["magnetometer"] == "used"
    assert s["declination_source"] == "log COMPASS_DEC"
    assert s["declination_deg"] == pytest.approx(SIM_DECLINATION_DEG, abs=1e-3)
    assert len(s["runs"]) == 1 and s["runs"][0]["first_time_usec"] == 1_000_000 and s["runs"][0]["aligned"]
    truth = s["compare"]["truth"]
    assert truth["reference"] == "HIL_STATE_QUATERNION"
    assert truth["samples"] == 2500 - s["runs"][0]["alignment_samples"]  # every output after the alignment
    assert "vehicle" not in s["compare"]  # the simulator sends no ATTITUDE of its own
    assert flight.stdout.strip() == replay.format_summary(s)
    assert "RAW_IMU from system 1: 2500 of 2500 samples used, 100.0 Hz" in flight.stdout
    assert "vs HIL_STATE_QUATERNION (truth)" in flight.stdout


# --------------------------------------------------------------------------- accuracy
def rotation_error_percent(csv: Path, true_angle_deg: float) -> float:
    """The turntable's rotation: roll at the end minus roll before the turn (t = 9 s), vs the truth."""
    _, _, data = read_csv(csv)
    t_s = (data[:, 0] - data[0, 0]) * 1e-6
    before = data[np.searchsorted(t_s, 9.0), 5]
    return 100.0 * ((data[-1, 5] - before) / true_angle_deg - 1.0)


def turntable(sim_log, rate_dps: float) -> Path:
    """The paper's turntable experiment at ``rate_dps`` (100 Hz, seed 0), simulated once per session."""
    return sim_log(f"turntable{rate_dps:+.0f}", "--scenario", "turntable", "--turntable-rate-dps", str(rate_dps),
                   "--rate-hz", "100")


@pytest.mark.parametrize("rate_dps", [-10.0, -7.0, 7.0])
def test_accuracy_turntable_paper_mode_beats_the_paper(sim_log, tmp_path: Path, rate_dps: float) -> None:
    log = turntable(sim_log, rate_dps)
    csv, js = tmp_path / "t.csv", tmp_path / "s.json"
    assert main_quiet("replay", log, "--mode", "paper", "-o", csv, "--summary-json", js)[0] == 0
    error = rotation_error_percent(csv, math.copysign(100.0, rate_dps))
    assert abs(error) < 0.27, f"rotation off by {error:.3f} %"  # SPEC §7; measured 0.02–0.16 %
    truth = summary_of(js)["compare"]["truth"]
    assert truth["total_rms_deg"] < 1.0  # measured 0.65–0.78° (seed 0)
    assert truth["roll_max_deg"] < 0.6  # measured 0.27–0.45°


def test_accuracy_flight_paper_mode(flight: Replayed) -> None:
    truth = flight.summary["compare"]["truth"]
    assert truth["roll_rms_deg"] < 1.0 and truth["pitch_rms_deg"] < 1.0  # measured 0.20 / 0.55°
    assert truth["total_rms_deg"] < 1.5  # measured 0.89°
    assert truth["total_max_deg"] < 3.0  # measured 1.64°


# --------------------------------------------------------------------------- time rules
def test_duplicates_reordering_and_a_reset_through_the_pipeline(tmp_path: Path, log_builder,
                                                                run_mavatt) -> None:
    first = [5_000_000 + 10_000 * k for k in range(300)]  # level
    second = [1_000_000 + 10_000 * k for k in range(200)]  # after a reboot, tilted 30° in roll
    b = log_builder().heartbeat()
    sent = []
    for k, t in enumerate(first):
        b.raw_imu(t, gyro=(k % 2, 0, 0))
        sent.append(t)
        if k == 100:
            b.raw_imu(t)  # duplicate (a routing loop)
            sent.append(t)
        if k == 150:
            b.raw_imu(first[140])  # late, out of order
            sent.append(first[140])
    for t in second:
        b.raw_imu(t, acc=(0, -500, -866))
        sent.append(t)
    log = tmp_path / "times.tlog"
    b.write(log)
    csv, out_tlog, js = tmp_path / "o.csv", tmp_path / "o.tlog", tmp_path / "s.json"
    res = run_mavatt("replay", log, "-o", csv, "-o", out_tlog, "--summary-json", js)
    assert res.rc == 0, res.err
    s = summary_of(js)
    assert (s["samples_read"], s["samples_used"]) == (len(sent), 500)
    assert (s["duplicates"], s["reordered"], s["resets"]) == (1, 1, 1)
    assert [(r["first_time_usec"], r["samples"]) for r in s["runs"]] == [(5_000_000, 300), (1_000_000, 200)]
    _, _, data = read_csv(csv)
    assert data[:, 0].astype(np.int64).tolist() == first + second
    # the estimator starts again with a new alignment: the second run's first row is its own sample's
    assert np.max(np.abs(data[:300, 5])) < 0.1
    assert data[300, 5] == pytest.approx(30.0, abs=0.1)
    # our ATTITUDE_QUATERNION follows accepted samples only
    msgs = read_messages(out_tlog)
    ours = [k for k, m in enumerate(msgs) if m.get_srcComponent() == 200]
    assert len(ours) == 500
    assert [msgs[k - 1].time_usec for k in ours] == first + second
    assert [msgs[k].time_boot_ms for k in ours] == [t // 1000 for t in first + second]


def test_a_day_of_flights_each_run_estimated_on_its_own(tmp_path: Path, log_builder, run_mavatt) -> None:
    b = log_builder().heartbeat()
    boots = [1_200_000 + 37_000 * n for n in range(8)]
    for boot in boots:
        for k in range(120):
            b.raw_imu(boot + 10_000 * k, gyro=(k % 2, 0, 0))
    b.write(tmp_path / "day.tlog")
    csv, js = tmp_path / "o.csv", tmp_path / "s.json"
    assert run_mavatt("replay", tmp_path / "day.tlog", "-o", csv, "--summary-json", js).rc == 0
    s = summary_of(js)
    assert s["resets"] == 7 and s["samples_used"] == 960 and s["duplicates"] == s["reordered"] == 0
    assert [r["first_time_usec"] for r in s["runs"]] == boots
    assert read_csv(csv)[2].shape == (960, 11)


# --------------------------------------------------------------------------- bad input
def make_bad_input(kind: str, tmp_path: Path, sim_log, log_builder) -> tuple[list[str], str]:
    good = str(sim_log("stationary3", *STATIONARY_ARGS))
    rng = np.random.default_rng(21)
    if kind == "missing":
        return [str(tmp_path / "nope.tlog")], "nope.tlog: no such file"
    if kind == "directory":
        return [str(tmp_path)], ": no log (.tlog, .bin, .ulg by content)"  # a directory is a batch
    path = tmp_path / "input.tlog"
    if kind == "empty":
        path.write_bytes(b"")
        return [str(path)], "not a telemetry log"
    if kind == "garbage":
        path.write_bytes(rng.integers(0, 256, 20_000, dtype=np.uint8).tobytes())
        return [str(path)], "not a telemetry log"
    if kind == "text":
        path.write_text("time,roll,pitch\n0,1,2\n" * 100)
        return [str(path)], "not a telemetry log"
    if kind == "no IMU":
        b = log_builder()
        for k in range(20):
            b.heartbeat().add(mav.MAVLink_attitude_message(k * 100, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        b.write(path)
        return [str(path)], "no IMU message"
    if kind == "unknown -o":
        return [good, "-o", str(tmp_path / "out.json")], "-o " + str(tmp_path / "out.json") + ": unknown output format"
    calib = tmp_path / "calib.toml"
    if kind == "invalid TOML":
        calib.write_text("[gyro.x\nar = [0.5]\n")
        return [good, "--calib", str(calib)], "is not valid TOML"
    if kind == "non-stationary AR":
        calib.write_text("[gyro.x]\nar = [0.7, 0.6]\n")
        return [good, "--calib", str(calib)], "not stationary"
    if kind == "binary calib":
        calib.write_bytes(b"\xff\xfe\x00\x01")
        return [good, "--calib", str(calib)], "not valid TOML"
    raise AssertionError(kind)


BAD_INPUTS = [
    "missing", "directory", "empty",
    "garbage", "text",
    "no IMU", "unknown -o", "invalid TOML", "non-stationary AR",
    "binary calib",
]


@pytest.mark.parametrize("kind", BAD_INPUTS)
def test_bad_input_exits_2_with_one_line_on_stderr(kind: str, tmp_path: Path, sim_log, log_builder,
                                                   run_mavatt) -> None:
    argv, expected = make_bad_input(kind, tmp_path, sim_log, log_builder)
    res = run_mavatt("replay", *argv)
    assert "Traceback" not in res.err
    assert res.rc == 2
    assert len(res.err_lines) == 1, res.err
    assert res.err_lines[0].startswith("mavatt replay: error: ")
    assert expected in res.err_lines[0]
    assert res.out == ""


def test_a_log_without_imu_names_the_types_found(tmp_path: Path, log_builder, run_mavatt) -> None:
    b = log_builder()
    for k in range(5):
        b.heartbeat().add(mav.MAVLink_attitude_message(k * 100, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)).heartbeat()
    b.write(tmp_path / "noimu.tlog")
    res = run_mavatt("replay", tmp_path / "noimu.tlog")
    assert res.rc == 2
    assert res.err_lines == [f"mavatt replay: error: {tmp_path / 'noimu.tlog'}: no IMU message (HIGHRES_IMU, "
                             "RAW_IMU, SCALED_IMU/2/3) in the log; found HEARTBEAT, ATTITUDE"]


# --------------------------------------------------------------------------- corrupted logs
@dataclass
class Corrupted:
    data: bytes
    intact_records: int
    intact_imu: int
    truncated: bool
    bad_frames: bool  # some damage looks like a frame start with a plausible header


def corrupt(kind: str, base: Path, log_builder) -> Corrupted:
    """The base log's records with damage of one kind; what is still intact, counted from the spans."""
    b = log_builder()
    for record in TlogReader(base):
        b.add_frame(record.frame.buf, record.t_usec)
    data, spans = b.to_bytes()
    rng = np.random.default_rng(sum(map(ord, kind)))
    imu = [k for k, s in enumerate(spans) if s.msgid == 27]
    damaged: set[int] = set()
    truncated = False
    out = bytearray(data)

    def overwrite(start: int, length: int) -> None:
        for i in range(start, start + length):
            out[i] ^= int(rng.integers(1, 256))  # every byte changes
        damaged.update(k for k, s in enumerate(spans) if s.frame_start < start + length and start < s.end)

    inserts: list[tuple[int, bytes]] = []  # (position in the original data, bytes), applied last

    def garbage_between(k: int, n: int) -> None:
        junk = rng.integers(0, 256, n, dtype=np.uint8)
        junk[:: 17] = 0xFD  # plenty of false start bytes
        junk[5:: 23] = 0xFE
        inserts.append((spans[k].end, junk.tobytes()))

    def false_start_between(k: int) -> None:
        # A record timestamp, then the MAVLink 2 header of ENCAPSULATED_DATA (id 131, 255-byte payload): the
        # claimed frame runs 267 bytes over the following records, and its CRC fails only once all are read
        stamp = struct.pack(">Q", 1_767_225_600_000_000)
        inserts.append((spans[k].end, stamp + bytes([0xFD, 255, 0, 0, 7, 1, 1, 131, 0, 0])))

    if kind in ("overwrite", "all"):
        overwrite(len(data) * 2 // 5, 60)
        overwrite(spans[imu[220]].frame_start + 12, 1)  # one flipped payload byte
    if kind in ("garbage", "all"):
        garbage_between(imu[100], 300)
        garbage_between(imu[101] + 1, 7)
    if kind in ("false start", "all"):
        false_start_between(imu[200])
        false_start_between(imu[250] - 1)
    if kind in ("truncated", "all"):
        last = spans[imu[-1]]
        del out[(last.frame_start + last.end) // 2:]  # the file ends inside the last IMU frame
        damaged.update(range(imu[-1], len(spans)))
        truncated = True
    for pos, junk in sorted(inserts, reverse=True):  # all before the cut
        out[pos:pos] = junk
    intact = [k for k in range(len(spans)) if k not in damaged]
    assert damaged or inserts
    return Corrupted(bytes(out), len(intact), len([k for k in imu if k not in damaged]), truncated,
                     bad_frames=kind != "truncated")


@pytest.mark.parametrize("kind", ["overwrite", "garbage", "false start", "truncated", "all"])
def test_corrupted_logs_still_use_every_intact_imu_frame(kind: str, tmp_path: Path, sim_log, log_builder,
                                                         run_mavatt) -> None:
    base = sim_log("stationary3", *STATIONARY_ARGS)
    bad = corrupt(kind, base, log_builder)
    path = tmp_path / "corrupted.tlog"
    path.write_bytes(bad.data)
    js, out_tlog = tmp_path / "s.json", tmp_path / "o.tlog"
    res = run_mavatt("replay", path, "--summary-json", js, "-o", out_tlog)
    assert res.rc == 0, res.err
    s = summary_of(js)
    assert s["bytes_skipped"] > 0
    assert s["records"] == bad.intact_records
    assert s["samples_read"] == s["samples_used"] == bad.intact_imu
    assert s["truncated_tail"] == bad.truncated
    assert (s["bad_frames"] > 0) == bad.bad_frames
    # the annotated copy holds the intact records only, readable by pymavlink without bad data
    msgs = read_messages(out_tlog)
    assert not [m for m in msgs if m.get_type() == "BAD_DATA"]
    assert len(msgs) == bad.intact_records + bad.intact_imu


# --------------------------------------------------------------------------- rejected samples
def test_saturated_and_non_finite_samples_are_rejected_and_counted(tmp_path: Path, log_builder,
                                                                   run_mavatt) -> None:
    times = [2_000_000 + 10_000 * k for k in range(400)]
    saturated = {17, 18, 100, 201, 333}
    b = log_builder().heartbeat()
    for k, t in enumerate(times):
        if k in saturated:  # the accelerometer's or the gyro's int16 limit
            b.raw_imu(t, acc=(0, 0, -32768), gyro=(1, 0, 0)) if k % 2 else b.raw_imu(t, gyro=(32767, 0, 0))
        else:
            b.raw_imu(t, gyro=(k % 2, 0, 0))
    b.write(tmp_path / "sat.tlog")
    csv, js = tmp_path / "sat.csv", tmp_path / "sat.json"
    assert run_mavatt("replay", tmp_path / "sat.tlog", "-o", csv, "--summary-json", js).rc == 0
    s = summary_of(js)
    assert (s["rejected_saturated"], s["rejected_non_finite"]) == (5, 0)
    assert (s["samples_read"], s["samples_used"]) == (400, 395)
    _, _, data = read_csv(csv)
    assert data[:, 0].astype(np.int64).tolist() == [t for k, t in enumerate(times) if k not in saturated]

    bad = {3: (math.nan, 0.0, 0.0), 50: (0.0, math.inf, 0.0), 51: (0.0, 0.0, -math.inf)}
    b = log_builder().heartbeat()
    for k, t in enumerate(times):
        gyro = bad.get(k, (1e-3 * (k % 2), 0.0, 0.0))
        acc = (0.0, 0.0, math.nan) if k == 299 else (0.0, 0.0, -9.80665)
        b.highres_imu(t, acc, gyro, (0.224, 0.080, -0.528))
    b.write(tmp_path / "nan.tlog")
    csv, js = tmp_path / "nan.csv", tmp_path / "nan.json"
    res = run_mavatt("replay", tmp_path / "nan.tlog", "-o", csv, "--summary-json", js)
    assert res.rc == 0
    s = summary_of(js)
    assert (s["imu"], s["rejected_non_finite"], s["rejected_saturated"]) == ("highres_imu", 4, 0)
    assert s["samples_used"] == 396
    _, _, data = read_csv(csv)
    assert np.all(np.isfinite(data)) and len(data) == 396
    assert "4 non-finite" in res.out


# --------------------------------------------------------------------------- options
@pytest.fixture(scope="module")
def turntable_log(sim_log) -> Path:
    return turntable(sim_log, -10.0)


def replay_csv(log: Path, folder: Path, name: str, *options: str) -> tuple[np.ndarray, dict]:
    """Replay in paper mode (unless ``options`` say otherwise): the CSV's rows and the summary."""
    csv, js = folder / f"{name}.csv", folder / f"{name}.json"
    rc, _ = main_quiet("replay", log, "-o", csv, "--summary-json", js, "--mode", "paper", *options)
    assert rc == 0
    return read_csv(csv)[2], summary_of(js)


def test_paper_literal_mode_runs_and_differs_from_paper(turntable_log: Path, tmp_path: Path) -> None:
    paper, s_paper = replay_csv(turntable_log, tmp_path, "paper")
    literal, s_literal = replay_csv(turntable_log, tmp_path, "literal", "--mode", "paper-literal")
    assert (s_paper["mode"], s_literal["mode"]) == ("paper", "paper-literal")
    assert paper.shape == literal.shape
    # the paper's filter as printed passes a constant rate with a gain far below 1: the 100° turn shrinks
    assert paper[-1, 5] - paper[0, 5] == pytest.approx(-100.0, abs=1.0)
    assert abs(literal[-1, 5] - literal[0, 5]) < 50.0
    assert s_literal["compare"]["truth"]["roll_max_deg"] > 10 * s_paper["compare"]["truth"]["roll_max_deg"]


def test_no_mag_gives_no_heading_compare(turntable_log: Path, tmp_path: Path) -> None:
    _, s = replay_csv(turntable_log, tmp_path, "nomag", "--no-mag")
    truth = s["compare"]["truth"]
    assert truth["yaw_rms_deg"] is None and truth["yaw_max_deg"] is None and truth["total_rms_deg"] is None
    assert truth["roll_rms_deg"] < 1.0
    assert s["magnetometer"] == "not used" and not s["runs"][0]["has_heading"]


def test_declination_shifts_yaw_only(turntable_log: Path, tmp_path: Path) -> None:
    zero, s0 = replay_csv(turntable_log, tmp_path, "d0", "--declination-deg", "0")
    ten, s10 = replay_csv(turntable_log, tmp_path, "d10", "--declination-deg", "10")
    assert (s0["declination_source"], s10["declination_deg"]) == ("--declination-deg", 10.0)
    np.testing.assert_allclose(wrap_deg(ten[:, 7] - zero[:, 7]), 10.0, atol=2e-6)
    np.testing.assert_allclose(ten[:, 5:7], zero[:, 5:7], atol=2e-6)
    # the log's COMPASS_DEC (the simulated field's) makes the heading true: 12.7° better than 0
    assert s0["compare"]["truth"]["yaw_rms_deg"] > 11.5
    _, s_log = replay_csv(turntable_log, tmp_path, "dlog")
    assert s_log["declination_source"] == "log COMPASS_DEC" and s_log["compare"]["truth"]["yaw_rms_deg"] < 1.5


def test_calibration_file_changes_the_ar_model_used(turntable_log: Path, tmp_path: Path) -> None:
    decl = ("--declination-deg", str(SIM_DECLINATION_DEG))
    default = Calibration(declination_deg=SIM_DECLINATION_DEG)
    slow = GyroAxisModel(ar=(0.95,), noise_var=1e-5, meas_var=1e-7)
    other = Calibration(gyro=GyroModel(x=slow, y=slow, z=slow), declination_deg=SIM_DECLINATION_DEG)
    (tmp_path / "default.toml").write_text(calibfile.dumps(default))
    (tmp_path / "other.toml").write_text(calibfile.dumps(other))
    none, _ = replay_csv(turntable_log, tmp_path, "nocal", *decl)
    same, s_same = replay_csv(turntable_log, tmp_path, "defcal", *decl, "--calib", str(tmp_path / "default.toml"))
    changed, s_changed = replay_csv(turntable_log, tmp_path, "othercal", *decl, "--calib", str(tmp_path / "other.toml"))
    assert s_same["calibration"] == str(tmp_path / "default.toml")
    np.testing.assert_array_equal(same, none)  # a file holding the defaults changes nothing
    assert np.max(np.abs(changed[:, 1:5] - none[:, 1:5])) > 1e-4
    assert np.max(np.abs(changed[:, 8:11] - none[:, 8:11])) > 1e-4
    assert s_changed["compare"]["truth"] != s_same["compare"]["truth"]


def test_a_calibration_without_declination_keeps_the_logs_compass_dec(turntable_log: Path, tmp_path: Path) -> None:
    calib = tmp_path / "nodecl.toml"
    calib.write_text(calibfile.dumps(Calibration()))  # declination_deg None: the file does not know it
    _, s = replay_csv(turntable_log, tmp_path, "nodecl", "--calib", str(calib))
    assert s["declination_source"] == "log COMPASS_DEC"


# --------------------------------------------------------------------------- a real process
def test_python_dash_m_bridge_replay(flight: Replayed, tmp_path: Path) -> None:
    csv = tmp_path / "sub.csv"
    done = subprocess.run([sys.executable, "-m", "bridge", "replay", str(flight.log), "--mode", "paper", "-o",
                           str(csv), "--no-progress"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stdout.strip() == flight.stdout.strip()
    assert csv.read_bytes() == flight.csv.read_bytes()  # deterministic, same as in process
    done = subprocess.run([sys.executable, "-m", "bridge", "replay", str(tmp_path / "missing.tlog")], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [f"mavatt replay: error: {tmp_path / 'missing.tlog'}: no such file"]
