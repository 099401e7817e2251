"""replay with a GNSS receiver in the log: --mode auto picks aided, --no-gnss forces unaided, the
declination comes in SPEC §5's order, the summary counts the fixes."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from bridge import declination
from bridge.logs.tlog import TlogReader, TlogWriter
from bridge.sim import simulation
from estimator.aided import AidedParams
from tests.bridge.replay_helpers import read_csv, read_mcap, twice_in_a_row

GPS_RAW_INT = 24

FLIGHT = ("--scenario", "flight", "--duration", "60", "--rate-hz", "100", "--seed", "2", "--compass-autodec")


def summary(run_mavatt, log: Path, tmp_path: Path, name: str, *args: str) -> dict:
    out = tmp_path / f"{name}.json"
    r = run_mavatt("replay", log, "--no-progress", "--summary-json", out, *args)
    assert r.rc == 0, r.err
    return json.loads(out.read_text())


def test_auto_is_aided_with_a_fix_and_beats_fused(sim_log, run_mavatt, tmp_path: Path) -> None:
    log = sim_log("gnss_flight", *FLIGHT)
    aided = summary(run_mavatt, log, tmp_path, "auto")
    fused = summary(run_mavatt, log, tmp_path, "nognss", "--no-gnss")
    assert (aided["mode"], aided["mode_requested"]) == ("aided", "auto")
    assert fused["mode"] == "fused" and fused["gnss"] is None
    g = aided["gnss"]
    assert g["fixes_read"] == g["fixes_3d"] and g["rate_hz"] == pytest.approx(5.0, abs=0.05)
    assert g["source"] == "GPS_RAW_INT"
    assert g["fixes_used"] + g["during_alignment"] + g["fixes_stale"] >= g["fixes_read"] - 2
    assert g["fixes_rejected"] == 0 and g["gnss_restarts"] == 1
    # true heading without flags: COMPASS_AUTODEC 1 (as ArduPilot's default) leaves the model at the fix
    assert aided["declination_source"] == declination.WMM_AT_FIX
    assert aided["declination_deg"] == pytest.approx(simulation.earth_field_at().declination_deg, abs=0.01)
    t_a, t_f = aided["compare"]["truth"], fused["compare"]["truth"]
    tilt = lambda t: math.hypot(t["roll_rms_deg"], t["pitch_rms_deg"])  # noqa: E731
    assert tilt(t_a) < 0.5 and t_a["yaw_rms_deg"] < 1.5
    assert tilt(t_a) < tilt(t_f) / 2


def test_a_log_without_fix_runs_fused(sim_log, run_mavatt, tmp_path: Path) -> None:
    log = sim_log("no_gnss_flight", *FLIGHT, "--no-gnss")
    s = summary(run_mavatt, log, tmp_path, "auto")
    assert s["mode"] == "fused" and s["gnss"] is None
    forced = summary(run_mavatt, log, tmp_path, "aided", "--mode", "aided")
    assert forced["mode"] == "aided" and forced["gnss"]["fixes_read"] == 0
    assert forced["declination_source"] in ("log COMPASS_DEC", declination.NO_DECLINATION)


def test_a_receiver_outage_and_its_length_are_in_the_summary(sim_log, run_mavatt, tmp_path: Path) -> None:
    """The receiver's messages dropped for 15 s of the flight: aiding lapses once, for the outage
    less the timeout before the filter gives the receiver up, and the summary says so."""
    log = sim_log("gnss_flight", *FLIGHT)
    records = list(TlogReader(log))
    t0 = next(r.t_usec for r in records if r.frame.msgid == GPS_RAW_INT)
    cut = tmp_path / "outage.tlog"
    with TlogWriter(cut) as out:
        for r in records:
            if not (r.frame.msgid == GPS_RAW_INT and 25e6 < r.t_usec - t0 < 40e6):
                out.write(r.t_usec, r.frame.buf)
    whole = summary(run_mavatt, log, tmp_path, "whole")["gnss"]
    outage = summary(run_mavatt, cut, tmp_path, "outage")["gnss"]
    assert whole["gnss_lost"] == {"intervals": 0, "seconds": 0.0}
    lost = outage["gnss_lost"]
    timeout = AidedParams().gnss_timeout_s
    assert lost["intervals"] == 1 and 15.0 - timeout - 0.5 < lost["seconds"] < 15.0 - timeout + 0.5
    assert outage["gnss_restarts"] == 2
    r = run_mavatt("replay", cut, "--no-progress")
    line = next(x for x in r.out.splitlines() if x.strip().startswith("lapses"))
    assert f"GNSS aiding lost 1× ({lost['seconds']} s in all)" in line and "magnetometer disturbed" in line


def test_stdout_has_the_gnss_line(sim_log, run_mavatt) -> None:
    r = run_mavatt("replay", sim_log("gnss_flight", *FLIGHT), "--no-progress")
    assert r.rc == 0
    line = next(x for x in r.out.splitlines() if x.strip().startswith("GNSS"))
    assert "GPS_RAW_INT: " in line and "3-D (5.0 Hz)" in line and "used" in line
    assert "mode       aided (auto)" in r.out


@pytest.mark.parametrize(("params", "expected"), [
    ({"COMPASS_DEC": 0.2, "COMPASS_AUTODEC": 0.0}, (math.degrees(0.2), "log COMPASS_DEC")),
    ({"COMPASS_DEC": 0.2}, (math.degrees(0.2), "log COMPASS_DEC")),
    ({"COMPASS_DEC": 0.0, "COMPASS_AUTODEC": 1.0}, None),  # ArduPilot's default: learned, never logged
    ({"EKF2_MAG_DECL": 3.3, "EKF2_DECL_TYPE": 6.0}, (3.3, "log EKF2_MAG_DECL")),
    ({"EKF2_MAG_DECL": 3.3, "EKF2_DECL_TYPE": 7.0}, None),  # bit 0: PX4 looks it up itself
    ({}, None),
])
def test_declination_precedence_among_the_parameters(params: dict, expected) -> None:
    by_system = {(1, k): v for k, v in params.items()}
    assert declination.given_declination(None, None, by_system, 1) == expected
    assert declination.given_declination(5.0, None, by_system, 1) == (5.0, "--declination-deg")
    if expected is not None:  # a live autopilot's parameters name their origin so
        assert declination.given_declination(None, None, by_system, 1, "autopilot") == (
            expected[0], expected[1].replace("log", "autopilot"))


@pytest.mark.parametrize(("requested", "no_gnss", "has_fix", "mode"), [
    ("auto", False, True, "aided"), ("auto", False, False, "fused"), ("auto", True, True, "fused"),
    ("aided", False, False, "aided"), ("aided", True, True, "fused"), ("paper", False, True, "paper"),
])
def test_resolve_mode(requested: str, no_gnss: bool, has_fix: bool, mode: str) -> None:
    assert declination.resolve_mode(requested, no_gnss, has_fix) == mode


@pytest.mark.parametrize(("fmt", "receivers", "name"), [
    ("tlog", {0}, "GPS_RAW_INT"), ("tlog", {0, 1}, "GPS_RAW_INT and GPS2_RAW"), ("tlog", {1}, "GPS2_RAW"),
    ("dataflash", {0}, "GPS+GPA"), ("ulog", {0}, "vehicle_gps_position/sensor_gps"), ("tlog", set(), None),
])
def test_the_summary_names_the_receiver_messages(fmt: str, receivers: set, name: str | None) -> None:
    from bridge.replay.stream import gnss_source

    assert gnss_source(fmt, receivers) == name


def test_sigma_columns_mcap_field_and_summary_agree(sim_log, run_mavatt, tmp_path: Path) -> None:
    """Aided mode's 1σ: three CSV columns after the usual ones ("nan" before aiding starts), the
    same numbers in MCAP /diagnostics, their median in the summary; the truth mostly within 2σ;
    the velocity innovations' ν²/S in the summary."""
    log = sim_log("gnss_flight", *FLIGHT)
    csv, mcap = tmp_path / "out.csv", tmp_path / "out.mcap"
    s = summary(run_mavatt, log, tmp_path, "sigma", "-o", csv, "-o", mcap)
    header = csv.read_text().splitlines()[0]
    assert header.endswith(",r_rad_s,sigma_roll_deg,sigma_pitch_deg,sigma_yaw_deg")
    rows = read_csv(csv)
    sigma = rows[:, 11:]
    known = np.isfinite(sigma).all(axis=1)
    first = int(np.argmax(known))
    assert first > 0 and known[first:].all() and not known[:first].any()  # NaN until aiding starts, then always
    # the aided filter starts at rest (the simulated vehicle sits through its alignment): its tilt
    # is the accelerometer's, off by the bias over g, and its own; then the fixes shrink it
    p = AidedParams()
    start = math.hypot(math.degrees(p.accel_bias_sigma_m_s2 / 9.80665), p.tilt_sigma_rest_deg)
    assert sigma[first, :2] == pytest.approx([start, start], rel=0.01) and (sigma[-1, :2] < start / 3).all()
    assert (sigma[known] > 0.0).all()
    diag = [doc for _, doc, _ in read_mcap(mcap)["/diagnostics"]]
    assert len(diag) == len(rows)
    assert all(d["sigma_deg"] is None for d in diag[:first])
    np.testing.assert_allclose([d["sigma_deg"] for d in diag[first:]], sigma[first:], atol=6e-5)
    med = s["gnss"]["sigma_median_deg"]
    assert med["samples"] == int(known.sum())
    for j, axis in enumerate(("roll", "pitch", "yaw")):
        assert med[axis] == pytest.approx(float(np.median(sigma[known, j])), rel=0.02)
    r = run_mavatt("replay", log, "--no-progress")
    assert f"median 1σ roll {med['roll']}°" in r.out
    # the self-check: two terms (north, east: GPS_RAW_INT has no vertical speed) per fix used
    # after the start; the simulated receiver's 0.07 m/s is under the filter's 0.15 m/s floor
    g, nis = s["gnss"], s["gnss"]["velocity_nis"]
    assert nis["terms"] == 2 * (g["fixes_used"] - g["gnss_restarts"])
    assert 0.05 < nis["mean"] < 0.5
    assert f"ν²/S mean {nis['mean']} over {nis['terms']} terms" in r.out and "σ conservative on this log" in r.out
    # what it learned: the IMU noise and the gyro bias walk scaled down (the simulated bias does not
    # wander; the bias's rate takes some of the innovations' information from the walk, so in this
    # minute it descends more slowly: 0.50 of the ceiling, 0.39 before the rate), the receiver held
    # at that floor
    learned, p = g["learned_noise"], AidedParams()
    assert p.imu_noise_scale_min <= learned["imu_noise_scale"] < 0.5
    assert 0.0 < learned["gyro_bias_walk_rad_s_sqrt_s"] < 0.6 * p.gyro_bias_walk_rad_s_sqrt_s
    assert learned["vel_sigma_m_s"] == p.gnss_vel_sigma_floor_m_s and learned["vel_d_sigma_m_s"] is None
    assert (f"IMU white noise ×{learned['imu_noise_scale']} of the defaults' variance; "
            f"gyro bias walk {learned['gyro_bias_walk_rad_s_sqrt_s']} rad/s/√s") in r.out


def test_a_declination_from_the_model_is_as_uncertain_as_the_model_says(sim_log, run_mavatt, tmp_path: Path) -> None:
    """The World Magnetic Model's declination is off by the crustal field it leaves out (0.35° at
    the simulated home, 1σ): the summary prints it with that, the filter learns a correction from
    there, and the yaw σ is wider for it than with the same declination given as exact (which
    learns none), roll and pitch much the same."""
    log = sim_log("gnss_flight", *FLIGHT)
    model_csv, given_csv = tmp_path / "model.csv", tmp_path / "given.csv"
    s = summary(run_mavatt, log, tmp_path, "model", "-o", model_csv)
    assert s["declination_source"] == declination.WMM_AT_FIX
    assert s["declination_sigma_deg"] == pytest.approx(simulation.earth_field_at().declination_sigma_deg, abs=1e-3)
    correction = s["gnss"]["declination_correction_deg"]
    assert correction is not None and abs(correction) < 3 * s["declination_sigma_deg"]
    g = summary(run_mavatt, log, tmp_path, "given", "-o", given_csv, "--declination-deg", str(s["declination_deg"]))
    assert g["declination_sigma_deg"] == 0.0 and g["gnss"]["declination_correction_deg"] is None
    model, given = read_csv(model_csv)[:, 11:], read_csv(given_csv)[:, 11:]
    known = np.isfinite(model).all(axis=1)
    np.testing.assert_array_equal(known, np.isfinite(given).all(axis=1))
    np.testing.assert_allclose(np.median(model[known, :2], axis=0), np.median(given[known, :2], axis=0), rtol=0.05)
    assert np.all(model[known, 2] >= given[known, 2] - 1e-3) and np.median(model[known, 2] - given[known, 2]) > 0.01
    out = run_mavatt("replay", log, "--no-progress").out
    assert f"± {s['declination_sigma_deg']}° ({declination.WMM_AT_FIX})" in out
    assert f"declination {correction:+g}° from the model's" in out


def test_the_summary_table_carries_the_self_check(sim_log, run_mavatt, tmp_path: Path) -> None:
    """A fleet's table (--summary-table) has each log's ν²/S, as its own summary says it."""
    log = sim_log("gnss_flight", *FLIGHT)
    table = tmp_path / "fleet.csv"
    js = tmp_path / "fleet.json"
    r = run_mavatt("replay", log, log, "--summary-table", table, "--summary-json", js, "--no-progress")
    assert r.rc == 0, r.err
    with open(table, newline="") as f:
        cells = [row["gnss_velocity_nis"] for row in csv.DictReader(f)]
    means = [row["summary"]["gnss"]["velocity_nis"]["mean"] for row in json.loads(js.read_text())["logs"]]
    assert [float(c) for c in cells] == means and 0.05 < means[0] < 0.5
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    learned = json.loads(js.read_text())["logs"][0]["summary"]["gnss"]["learned_noise"]
    assert [float(r["gnss_imu_noise_scale"]) for r in rows] == [learned["imu_noise_scale"]] * 2
    assert float(rows[0]["gnss_gyro_bias_walk"]) == learned["gyro_bias_walk_rad_s_sqrt_s"]
    assert float(rows[0]["gnss_vel_sigma_m_s"]) == learned["vel_sigma_m_s"]


def test_sitl_onboard_log_receiver_lag_is_learned_where_its_simulator_puts_it(shared_data: Path, run_mavatt,
                                                                             tmp_path: Path) -> None:
    """ArduPilot's SITL onboard log says GPS1_DELAY_MS 0, so the replay assumes the u-blox
    driver's 120 ms; its fixes match the simulator's true velocity (SIM2) 83 ms before their
    stamps (bench/receiver_lag.py), and the innovations' likelihood peaks there too. The learned
    lag lands within 8 ms of it — not at the 102 ms where the innovations merely stop correlating
    with the acceleration, which is where a learner blind to what the state already took of the
    lag error (its sensitivity ξ_δ) settles."""
    s = summary(run_mavatt, shared_data / "sitl" / "sitl_copter_flight.bin", tmp_path, "bin", "--mode", "aided")
    assert s["delays"]["receiver_ms"] == 120.0
    assert 75.0 < 120.0 + s["gnss"]["learned_noise"]["receiver_lag_correction_ms"] < 91.0


def test_a_misstated_receiver_lag_is_learned_and_reported(sim_log, run_mavatt, tmp_path: Path) -> None:
    """The simulated receiver's fixes are 120 ms older than their stamps (GPS1_DELAY_MS says so);
    told 70 ms, the replay learns most of the difference, and the summary, its JSON and the fleet
    table say what it learned."""
    log = sim_log("gnss_flight", *FLIGHT)
    js = tmp_path / "one.json"
    r = run_mavatt("replay", log, "--gnss-delay-ms", "70", "--summary-json", js, "--no-progress")
    assert r.rc == 0, r.err
    s = json.loads(js.read_text())
    correction = s["gnss"]["learned_noise"]["receiver_lag_correction_ms"]
    assert s["delays"]["receiver_ms"] == 70.0 and 25.0 < correction < 60.0
    assert f"receiver lag {70.0 + correction:.1f} ms (70 assumed)" in r.out
    table, fleet = tmp_path / "fleet.csv", tmp_path / "fleet.json"  # a fleet's replay takes the flags too
    r = run_mavatt("replay", log, log, "--gnss-delay-ms", "70", "--imu-delay-ms", "6.25", "--summary-table", table,
                   "--summary-json", fleet, "--no-progress")
    assert r.rc == 0, r.err
    logs = json.loads(fleet.read_text())["logs"]
    # 6.25 ms is a hair off the default, the 20 Hz filter's own delay less half the 100 Hz point
    # samples' interval (6.254 ms): the same lag to the printed digit or nearly, and the table
    # rounds what each log learned
    fleet_corrections = [row["summary"]["gnss"]["learned_noise"]["receiver_lag_correction_ms"] for row in logs]
    assert fleet_corrections == pytest.approx([correction] * 2, abs=0.2)
    with open(table, newline="") as f:
        assert [float(row["gnss_receiver_lag_ms"]) for row in csv.DictReader(f)] == [round(70.0 + c, 1)
                                                                                     for c in fleet_corrections]
    for row in logs:
        d = row["summary"]["delays"]
        assert (d["receiver_source"], d["source"], d["gyro_ms"]) == ("--gnss-delay-ms", "--imu-delay-ms", 6.25)


def test_the_compass_lag_is_learned_against_the_stamps_whatever_the_imu_delay(sim_log, run_mavatt,
                                                                              tmp_path: Path) -> None:
    """The simulated field is read at its stamp, the IMU behind its 20 Hz low-pass (6.25 ms at
    these 100 Hz point samples): the replay tells the filter, which compares the field with the
    heading the state had then, and learns the compass on time (within 3 ms). Told the IMU is on
    time, the filter sees the field 6.25 ms ahead of its state, and the lag it learns moves by
    that much; told 20 ms, by 20 (within 1.5 ms: the same flight, the same noise)."""
    log = sim_log("gnss_flight", *FLIGHT)
    lags = {}
    for delay in (None, 0.0, 20.0):
        flags = () if delay is None else ("--imu-delay-ms", str(delay))
        s = summary(run_mavatt, log, tmp_path, f"delay{delay}", *flags)
        lags[delay] = (s["delays"]["gyro_ms"], s["gnss"]["learned_noise"]["compass_lag_ms"])
    (told, on_time), (_, at_zero), (_, at_20) = lags[None], lags[0.0], lags[20.0]
    assert told == pytest.approx(6.25, abs=0.01) and abs(on_time) < 3.0
    assert on_time - at_zero == pytest.approx(told, abs=1.5)
    assert at_20 - at_zero == pytest.approx(20.0, abs=1.5)


def test_after_a_reboot_the_next_run_takes_its_own_fixes(sim_log, run_mavatt, tmp_path: Path) -> None:
    """The receiver's times start over with the IMU's: the fixes after the jump back are the new run's
    (not taken for the old run's alignment), and both runs are aided."""
    log = sim_log("gnss_flight", *FLIGHT)
    twice = tmp_path / "twice.tlog"
    twice_in_a_row(log, twice)
    one = summary(run_mavatt, log, tmp_path, "one")
    two = summary(run_mavatt, twice, tmp_path, "two")
    assert len(two["runs"]) == 2
    g1, g2 = one["gnss"], two["gnss"]
    assert g2["gnss_restarts"] == 2 and g2["fixes_used"] == 2 * g1["fixes_used"]
    assert g2["during_alignment"] == 2 * g1["during_alignment"]
    assert g2["sigma_median_deg"]["samples"] == 2 * g1["sigma_median_deg"]["samples"]


def test_where_nothing_measures_the_heading_the_summary_and_the_mcap_say_so(sim_log, run_mavatt,
                                                                           tmp_path: Path) -> None:
    """With the compass ignored, the heading is measured only by the receiver through
    accelerations: the hovers are flagged (summary lapses, JSON, MCAP /diagnostics); with it, nothing."""
    log = sim_log("gnss_flight", *FLIGHT)
    out = tmp_path / "nomag.mcap"
    s = summary(run_mavatt, log, tmp_path, "nomag", "--no-mag", "-o", out)
    blind = s["gnss"]["heading_unobservable"]
    assert blind["intervals"] >= 1 and blind["seconds"] > 1.0
    diag = [doc for _, doc, _ in read_mcap(out)["/diagnostics"]]
    flags = np.array([d["heading_observable"] for d in diag if d["gnss_aiding"]])
    assert 0.0 < (~flags).mean() < 1.0
    with_mag = summary(run_mavatt, log, tmp_path, "mag")
    assert with_mag["gnss"]["heading_unobservable"] == {"intervals": 0, "seconds": 0.0}
    r = run_mavatt("replay", log, "--no-progress", "--no-mag")
    assert f"heading unobservable {blind['intervals']}× ({blind['seconds']} s)" in r.out


def test_the_learned_noise_is_saved_and_starts_the_next_replay(sim_log, run_mavatt, tmp_path: Path) -> None:
    """--save-learned writes the summary's learned λ and walk as [aided] of a calibration file,
    keeping what is in it; --calib with it starts the next replay there (the summary says so) and
    the filter learns on from it. A batch, or a log that teaches the filter nothing, is refused in
    one line without writing the file."""
    from bridge import calibfile

    log = sim_log("gnss_flight", *FLIGHT)
    cal = tmp_path / "vehicle.toml"
    cal.write_text('[mag]\ndeclination_deg = 12.5\n')
    out = tmp_path / "first.json"
    r = run_mavatt("replay", log, "--no-progress", "--summary-json", out, "--save-learned", cal)
    assert r.rc == 0, r.err
    assert f"saved      the learned noise as [aided] of {cal}" in r.out
    learned = json.loads(out.read_text())["gnss"]["learned_noise"]
    saved = calibfile.load(cal)
    assert saved.declination_deg == 12.5 and saved.noise_start.source == log.name
    assert (saved.noise_start.imu_noise_scale, saved.noise_start.gyro_bias_walk_rad_s_sqrt_s) == (
        learned["imu_noise_scale"], learned["gyro_bias_walk_rad_s_sqrt_s"])
    again = summary(run_mavatt, log, tmp_path, "again", "--calib", cal)
    assert again["noise_start"] == {"imu_noise_scale": learned["imu_noise_scale"],
                                    "gyro_bias_walk_rad_s_sqrt_s": learned["gyro_bias_walk_rad_s_sqrt_s"],
                                    "source": log.name}
    assert again["gnss"]["learned_noise"] != learned  # it learned on from there
    text = run_mavatt("replay", log, "--no-progress", "--calib", cal).out
    assert f"started from ×{learned['imu_noise_scale']} and" in text
    before = cal.read_text()
    no_fix = Path(__file__).resolve().parents[3] / "logs" / "sim_turntable.tlog"
    for logs, args, message in (((no_fix,), (), "taught the aided filter nothing (mode fused)"),
                                ((log,), ("--no-gnss",), "not with --no-gnss"),
                                ((log,), ("--mode", "paper"), "not with --mode paper"),
                                ((log, log), (), "--save-learned takes one log")):
        r = run_mavatt("replay", *logs, "--no-progress", "--save-learned", cal, *args)
        assert r.rc == 2 and message in r.err and len(r.err.strip().splitlines()) == 1, r.err
    assert cal.read_text() == before
