"""``mavatt calib`` end to end on simulated logs: recovery of known models, the file, bad input.

Simulated gyro (bridge.sim.simulation, autopilot low-pass off so that the AR structure stays what
it was made): turn-on bias b, AR(p) drift with driving std σ (Q = σ²), white noise of std
w = density·√(fs/2), and the sensor's quantization (LSB 1.065e-3 rad/s, plus RAW_IMU's whole
mrad/s). Tolerances: φ, Q and the bias within 4.5 of the fit's own standard errors (the bias's
is √(S(0)/n), the fitted model's long-run variance over the samples used); R, the white part,
within 4.5 standard errors plus a quarter of the quantization variance it includes
(quantization noise of a signal that moves over many steps is white with variance LSB²/12,
but not exactly independent of the signal).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import calibfile, cli
from bridge.logs.codec import MavlinkCodec
from bridge.logs.tlog import TlogWriter
from bridge.logs.units import GRAVITY_M_S2
from bridge.replay import stream as replay_stream
from bridge.sim import command as sim
from bridge.sim import simulation

SITL = Path(__file__).resolve().parents[3] / "shared" / "data" / "sitl" / "sitl_copter_stationary.tlog"


def make_log(path: Path, imu: str, ar: tuple[float, ...], ar_std: float, white_density: float, rate_hz: float,
             duration_s: float, seed: int = 1) -> simulation.ImuErrorModel:
    motion = simulation.stationary(duration_s, rate_hz)
    base = simulation.ImuErrorModel.mpu9250()
    gyro = dataclasses.replace(base.gyro, ar=ar, ar_noise_std_rad_s=ar_std,
                               white_noise_density_rad_s_sqrt_hz=white_density)
    model = dataclasses.replace(base, gyro=gyro, lowpass_hz=0.0)
    sim.write_tlog(path, motion, simulation.measure(motion, model, seed), imu=imu)
    return model


CASES = [
    # imu, AR φ, σ (rad/s), white density (rad/s/√Hz), rate (Hz), duration (s). The drift's wander
    # over a 1 s window stays well inside the rest test's 0.5 °/s tolerance on the mean rate.
    ("raw_imu", (0.9,), 0.002, 1e-4, 200.0, 60.0),
    ("highres_imu", (1.2, -0.5), 0.003, 1e-4, 200.0, 60.0),
    ("raw_imu", (0.6, 0.25), 0.004, 5e-5, 400.0, 40.0),
    ("highres_imu", (0.4, 0.1, 0.35), 0.002, 1e-4, 100.0, 120.0),
]


@pytest.mark.parametrize(("imu", "ar", "ar_std", "white", "rate", "duration"), CASES)
def test_recovers_known_models(tmp_path, capsys, imu, ar, ar_std, white, rate, duration):
    log = tmp_path / "rest.tlog"
    model = make_log(log, imu, ar, ar_std, white, rate, duration, seed=len(ar) + int(rate))
    out, report = tmp_path / "imu.toml", tmp_path / "imu.json"
    assert cli.main(["calib", str(log), "-o", str(out), "--report", str(report), "--max-order", "5"]) == 0
    printed = capsys.readouterr().out
    assert "segments   1 detected at rest" in printed and "*AR(" in printed and str(out) in printed
    rep = json.loads(report.read_text())
    cal = calibfile.load(out)
    g = model.gyro
    white_var = simulation.white_noise_std(white, rate) ** 2
    quant = g.lsb_rad_s**2 / 12 + (1e-6 / 12 if imu == "raw_imu" else 0.0)
    for k, axis in enumerate("xyz"):
        a = rep["gyro"][axis]
        assert a["order"] == len(ar), (axis, a["criteria_table"])
        assert np.all(np.abs(np.array(a["ar"]) - ar) <= 4.5 * np.array(a["ar_stderr"])), (axis, a["ar"])
        assert abs(a["noise_var"] - ar_std**2) <= 4.5 * a["noise_var_stderr"]
        assert abs(a["meas_var"] - white_var - quant) <= 4.5 * a["meas_var_stderr"] + 0.25 * quant
        assert abs(a["bias_rad_s"] - g.bias_rad_s[k]) <= 4.5 * a["bias_stderr_rad_s"]
        # The file holds the same model.
        m = cal.gyro.axes[k]
        assert m.ar == pytest.approx(tuple(a["ar"]), rel=1e-12)
        assert (m.bias_rad_s, m.noise_var, m.meas_var) == pytest.approx(
            (a["bias_rad_s"], a["noise_var"], a["meas_var"]), rel=1e-12)
        assert a["stationarity"]["stationary"] and a["ljung_box"]["p_value"] > 1e-3
    assert (cal.source, cal.imu, cal.sample_rate_hz) == ("rest.tlog", imu, pytest.approx(rate, rel=1e-6))
    assert rep["accel"]["identifiable"] is False and cal.accel_bias_m_s2 == (0.0, 0.0, 0.0)
    assert rep["mag"]["inclination_deg"] == pytest.approx(-65.765, abs=0.5)


def test_file_has_spec_keys_and_replay_uses_it(tmp_path, capsys, monkeypatch):
    log = tmp_path / "rest.tlog"
    make_log(log, "raw_imu", (1.2, -0.5), 0.003, 1e-4, 200.0, 40.0)
    out = tmp_path / "imu.toml"
    assert cli.main(["calib", str(log), "-o", str(out)]) == 0
    doc = tomllib.loads(out.read_text())
    assert set(doc) == {"meta", "gyro", "accel", "mag"}  # no [units]: ArduPilot's milli-units
    assert set(doc["meta"]) == {"source", "imu", "sample_rate_hz"}
    assert set(doc["gyro"]) == {"x", "y", "z"}
    for axis in "xyz":
        assert set(doc["gyro"][axis]) == {"bias_rad_s", "ar", "noise_var", "meas_var"}
    assert set(doc["accel"]) == {"bias_m_s2"} and set(doc["mag"]) == {"offset_gauss", "declination_deg"}
    # The simulator's COMPASS_DEC (the field's declination) goes to [mag].
    assert doc["mag"]["declination_deg"] == pytest.approx(12.797, abs=1e-3)
    capsys.readouterr()

    seen = []
    real = replay_stream.AttitudeEstimator

    def spy(params, model=None, **kwargs):
        seen.append(model)
        return real(params, model, **kwargs)

    monkeypatch.setattr(replay_stream, "AttitudeEstimator", spy)
    rates = {}
    for name, extra in (("default", []), ("calib", ["--calib", str(out)])):
        csv = tmp_path / f"{name}.csv"
        assert cli.main(["replay", str(log), "-o", str(csv), "--no-progress", *extra]) == 0
        rates[name] = np.loadtxt(csv, delimiter=",", skiprows=1)[:, 8:11]
    assert seen[0] is None and seen[1] == calibfile.load(out).gyro
    assert not np.allclose(rates["default"], rates["calib"])


def one_line_error(capsys, argv: list[str], match: str) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert match in err, err


def test_bad_input_exits_2_without_writing(tmp_path, capsys, monkeypatch):
    out = tmp_path / "imu.toml"
    # No stationary segment: a flight that manoeuvres from start to end.
    motion = simulation.flight(40.0, 100.0, seed=3, hover_s=0.0, hover_end_s=0.0, circle_s=0.0, blend_s=1.0)
    model = simulation.ImuErrorModel.mpu9250()
    flight = tmp_path / "flight.tlog"
    sim.write_tlog(flight, motion, simulation.measure(motion, model, 3), imu="raw_imu")
    one_line_error(capsys, ["calib", str(flight), "-o", str(out)], "no stationary segment of at least 10 s")
    # Too short a segment.
    rest = tmp_path / "rest.tlog"
    make_log(rest, "raw_imu", (0.9,), 0.004, 1e-4, 100.0, 20.0)
    one_line_error(capsys, ["calib", str(rest), "-o", str(out), "--segment", "2:5"], "only 3.00 s")
    one_line_error(capsys, ["calib", str(rest), "-o", str(out), "--segment", "5-9"], "expected START:END")
    one_line_error(capsys, ["calib", str(rest), "-o", str(out), "--order", "9"], "--order 9 must be in 1..")
    # No gyro data: a log without IMU messages, and one whose gyro reads zeros.
    stationary = simulation.stationary(20.0, 100.0)
    meas = simulation.measure(stationary, model, 4)
    zeros = tmp_path / "zeros.tlog"
    sim.write_tlog(zeros, stationary, dataclasses.replace(meas, gyro_rad_s=np.zeros_like(meas.gyro_rad_s)),
                   imu="highres_imu")
    one_line_error(capsys, ["calib", str(zeros), "-o", str(out)], "the gyro reads all zeros")
    heartbeats = tmp_path / "hb.tlog"
    codec = MavlinkCodec()
    with TlogWriter(heartbeats) as w:
        for k in range(5):
            w.write(sim.EPOCH_USEC + k * 1_000_000, codec.pack(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3),
                                                                sysid=1, compid=1))
    one_line_error(capsys, ["calib", str(heartbeats), "-o", str(out)], "no IMU message")
    one_line_error(capsys, ["calib", str(tmp_path / "missing.tlog"), "-o", str(out)], "no such file")
    # --plot without matplotlib.
    import importlib.util

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "matplotlib" else real_find_spec(name, *a))
    one_line_error(capsys, ["calib", str(rest), "-o", str(out), "--plot", str(tmp_path / "x.png")],
                   "install mavatt[plot]")
    assert not out.exists() and not (tmp_path / "x.png").exists()


def test_given_segments_and_plot(tmp_path, capsys):
    log = tmp_path / "rest.tlog"
    make_log(log, "highres_imu", (0.9,), 0.004, 1e-4, 100.0, 50.0)
    out, png = tmp_path / "imu.toml", tmp_path / "imu.png"
    assert cli.main(["calib", str(log), "-o", str(out), "--segment", "2:20", "--segment", "25:45",
                     "--order", "1", "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "2 given (--segment)" in printed and "AR(1) forced" in printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert calibfile.load(out).gyro.x.ar[0] == pytest.approx(0.9, abs=0.03)


@pytest.mark.skipif(not SITL.exists(), reason="ArduPilot SITL logs not present")
def test_sitl_stationary_log(tmp_path, capsys):
    out, report = tmp_path / "sitl.toml", tmp_path / "sitl.json"
    assert cli.main(["calib", str(SITL), "-o", str(out), "--report", str(report)]) == 0
    rep = json.loads(report.read_text())
    assert rep["imu"] == "highres_imu"  # floats: RAW_IMU's whole mrad/s cannot show this gyro's noise
    for axis in "xyz":
        a = rep["gyro"][axis]
        # SITL's drift ramp, 0.05 °/s per minute on every axis, is removed as the trend.
        assert a["trend_per_s"][0] == pytest.approx(np.deg2rad(0.05) / 60, rel=0.02)
        assert a["stationarity"]["stationary"]
        assert 2 <= a["order"] <= 6  # the 20 Hz low-pass makes the noise an AR of several lags
    # HIGHRES_IMU's mag is in µG on this ArduPilot: rescaled, the field is SITL's WMM field.
    assert rep["mag"]["norm_gauss"] == pytest.approx(0.580, abs=0.003)
    assert rep["mag"]["inclination_deg"] == pytest.approx(-65.765, abs=0.3)
    assert calibfile.load(out).declination_deg == pytest.approx(12.797, abs=0.01)
    assert abs(rep["accel"]["along_gravity_m_s2"] - (9.8175 - GRAVITY_M_S2)) < 0.002
