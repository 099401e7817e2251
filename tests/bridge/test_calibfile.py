"""Calibration files (SPEC §6): dumps → load round trip, the contract's keys, one-line errors."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from bridge import calibfile
from bridge.errors import ConfigError
from calib.model import Calibration, NoiseStart, RawUnits
from estimator import aided
from estimator.aided import AidedParams, LearnedNoise
from estimator.ar_model import GyroAxisModel
from estimator.attitude import EstimatorParams, GyroModel

FULL = Calibration(
    source="stationary.tlog",
    imu="raw_imu",
    sample_rate_hz=200.0,
    gyro=GyroModel(
        x=GyroAxisModel(bias_rad_s=-3.25e-4, ar=(0.1850, 0.0798), noise_var=1.2e-7, meas_var=3.4e-7),
        y=GyroAxisModel(bias_rad_s=2.5e-4, ar=(0.5,), noise_var=2.0e-7, meas_var=1.0e-7),
        z=GyroAxisModel(bias_rad_s=0.0, ar=(0.3, -0.2, 0.1), noise_var=0.0, meas_var=5.0e-8),
    ),
    accel_bias_m_s2=(0.01, -0.02, 0.03),
    mag_offset_gauss=(0.005, 0.013, -0.018),
    declination_deg=12.797,
)
SPEC_KEYS = {
    "meta": {"source", "imu", "sample_rate_hz"},
    "gyro": {"x", "y", "z"},
    "accel": {"bias_m_s2"},
    "mag": {"offset_gauss", "declination_deg"},
}
AXIS_KEYS = {"bias_rad_s", "ar", "noise_var", "meas_var"}


def write(tmp_path: Path, text: str | bytes, name: str = "calib.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def test_round_trip_dumps_then_load(tmp_path: Path) -> None:
    loaded = calibfile.load(write(tmp_path, calibfile.dumps(FULL)))
    assert loaded == FULL


def test_round_trip_with_raw_units(tmp_path: Path) -> None:
    cal = Calibration(units=RawUnits(accel_m_s2_per_count=9.80665 / 16384, gyro_rad_s_per_count=1.3323e-4),
                      declination_deg=-3.5)
    loaded = calibfile.load(write(tmp_path, calibfile.dumps(cal)))
    assert loaded == cal and loaded.units.given
    assert tomllib.loads(calibfile.dumps(cal))["units"] == {"accel_m_s2_per_count": 9.80665 / 16384,
                                                           "gyro_rad_s_per_count": 1.3323e-4}


def test_round_trip_keeps_an_unknown_declination_unknown(tmp_path: Path) -> None:
    cal = Calibration(source="s.tlog", imu="highres_imu", sample_rate_hz=200.0)
    assert cal.declination_deg is None
    assert calibfile.load(write(tmp_path, calibfile.dumps(cal))).declination_deg is None


def test_keys_are_exactly_the_contracts() -> None:
    doc = tomllib.loads(calibfile.dumps(FULL))
    assert {k: set(v) for k, v in doc.items()} == SPEC_KEYS  # no [units] without raw counts
    for axis in "xyz":
        assert set(doc["gyro"][axis]) == AXIS_KEYS
    assert doc["gyro"]["x"] == {"bias_rad_s": -3.25e-4, "ar": [0.1850, 0.0798], "noise_var": 1.2e-7,
                                "meas_var": 3.4e-7}
    assert doc["meta"] == {"source": "stationary.tlog", "imu": "raw_imu", "sample_rate_hz": 200.0}
    assert doc["accel"]["bias_m_s2"] == [0.01, -0.02, 0.03]
    assert doc["mag"] == {"offset_gauss": [0.005, 0.013, -0.018], "declination_deg": 12.797}


def test_the_spec_example_loads(tmp_path: Path) -> None:
    text = """
[meta]
source = "stationary.tlog"
imu = "raw_imu"
sample_rate_hz = 200.0
[gyro.x]
bias_rad_s = -3.25e-4
ar = [0.1850, 0.0798]
noise_var = 1.2e-7
meas_var = 3.4e-7
[accel]
bias_m_s2 = [0.0, 0.0, 0.0]
[mag]
offset_gauss = [0.0, 0.0, 0.0]
declination_deg = 0.0
[units]
"""
    cal = calibfile.load(write(tmp_path, text))
    assert cal.gyro.x == GyroAxisModel(-3.25e-4, (0.1850, 0.0798), 1.2e-7, 3.4e-7)
    assert cal.gyro.y == GyroAxisModel()  # axes left out take the defaults
    assert cal.declination_deg == 0.0 and not cal.units.given and cal.sample_rate_hz == 200.0


def test_an_empty_file_is_the_default_calibration(tmp_path: Path) -> None:
    cal = calibfile.load(write(tmp_path, ""))
    assert cal == Calibration(declination_deg=None)


BAD_FILES = {
    "invalid TOML": ("[gyro.x\nar = [0.5]\n", "is not valid TOML"),
    "non-stationary AR": ("[gyro.x]\nar = [1.5]\n", "gyro.x: AR coefficients (1.5,) are not stationary"),
    "non-stationary AR(2)": ("[gyro.z]\nar = [0.5, 0.6]\n", "gyro.z: AR coefficients (0.5, 0.6) are not stationary"),
    "empty AR": ("[gyro.y]\nar = []\n", "gyro.y.ar must be a non-empty list"),
    "AR not a list": ("[gyro.x]\nar = 0.5\n", "gyro.x.ar must be a non-empty list"),
    "AR text": ("[gyro.x]\nar = ['a']\n", "gyro.x.ar.v must be a finite number, not 'a'"),
    "negative variance": ("[gyro.x]\nnoise_var = -1e-7\n", "gyro.x: noise variances must be non-negative"),
    "nan bias": ("[gyro.x]\nbias_rad_s = nan\n", "gyro.x.bias_rad_s must be a finite number"),
    "boolean rate": ("[meta]\nsample_rate_hz = true\n", "meta.sample_rate_hz must be a finite number, not True"),
    "short vector": ("[accel]\nbias_m_s2 = [0.0, 0.0]\n", "accel.bias_m_s2 must be a list of three numbers"),
    "text in vector": ("[mag]\noffset_gauss = [0.0, 'x', 0.0]\n", "mag.offset_gauss.v must be a finite number"),
    "declination text": ("[mag]\ndeclination_deg = 'east'\n", "mag.declination_deg must be a finite number"),
    "section not a table": ("meta = 5\n", "[meta] must be a table"),
    "axis not a table": ("gyro = {x = 3}\n", "[gyro.x] must be a table"),
    "bad unit": ("[units]\ngyro_rad_s_per_count = 'fast'\n", "units.gyro_rad_s_per_count must be a finite number"),
    "aided not a table": ("aided = 0.5\n", "[aided] must be a table"),
    "aided without its walk": ("[aided]\nimu_noise_scale = 0.5\n", "[aided] needs imu_noise_scale and"),
    "aided scale zero": ("[aided]\nimu_noise_scale = 0.0\ngyro_bias_walk_rad_s_sqrt_s = 1e-5\n",
                         "aided.imu_noise_scale must be in (0, 1]"),
    "aided scale above the ceiling": ("[aided]\nimu_noise_scale = 1.5\ngyro_bias_walk_rad_s_sqrt_s = 1e-5\n",
                                      "aided.imu_noise_scale must be in (0, 1]"),
    "aided walk negative": ("[aided]\nimu_noise_scale = 0.5\ngyro_bias_walk_rad_s_sqrt_s = -1e-5\n",
                            "aided.gyro_bias_walk_rad_s_sqrt_s must be positive"),
    "aided walk text": ("[aided]\nimu_noise_scale = 0.5\ngyro_bias_walk_rad_s_sqrt_s = 'slow'\n",
                        "aided.gyro_bias_walk_rad_s_sqrt_s must be a finite number"),
}


@pytest.mark.parametrize("text,expected", BAD_FILES.values(), ids=BAD_FILES.keys())
def test_bad_files_raise_a_one_line_config_error(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(ConfigError) as exc:
        calibfile.load(write(tmp_path, text))
    message = str(exc.value)
    assert expected in message
    assert "\n" not in message and message.strip() == message


def test_a_missing_file_or_a_directory_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"cannot read calibration file .*nothing\.toml: No such file"):
        calibfile.load(tmp_path / "nothing.toml")
    with pytest.raises(ConfigError, match="cannot read calibration file"):
        calibfile.load(tmp_path)


def test_a_binary_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        calibfile.load(write(tmp_path, b"\xff\xfe\x00[gyro.x]\n"))


def test_the_learned_noise_round_trips_and_starts_the_aided_filter(tmp_path: Path) -> None:
    """``[aided]``: λ as is, the walk in rad/s/√s, which the filter starts from as a scale of its
    own ceiling; a calibration without it leaves a caller's tuning alone."""
    cal = Calibration(declination_deg=None, noise_start=NoiseStart(0.02, 3e-5, "flight.tlog"))
    assert calibfile.load(write(tmp_path, calibfile.dumps(cal))) == cal
    assert tomllib.loads(calibfile.dumps(cal))["aided"] == {"source": "flight.tlog", "imu_noise_scale": 0.02,
                                                            "gyro_bias_walk_rad_s_sqrt_s": 3e-5}
    base = EstimatorParams(mode="aided", aided=AidedParams(gyro_bias_walk_rad_s_sqrt_s=1e-4, cov_epoch_s=0.01))
    p = cal.tuned(base).aided
    assert p.imu_noise_scale_start == 0.02 and p.gyro_bias_walk_scale_start == pytest.approx(0.09)  # of the variance
    assert p.cov_epoch_s == 0.01 and cal.tuned(base).mode == "aided"  # the rest of the tuning kept
    assert FULL.tuned(base) is base
    # what the filter starts from is what was saved, as the summary's `learned` line would say it
    start = LearnedNoise.of(aided.start_log_scales(p), [0.0, 0.0], 0.0, 0.0, p)
    assert (start.imu_noise_scale, start.gyro_bias_walk_rad_s_sqrt_s) == pytest.approx((0.02, 3e-5), rel=1e-12)


def test_the_learned_noise_is_saved_into_a_calibration_and_keeps_the_rest(tmp_path: Path) -> None:
    """Into an existing file: only ``[aided]`` changes (a second save replaces the first); a missing
    file gets that table alone; a file that is not a calibration is reported and left as it was."""
    path = write(tmp_path, calibfile.dumps(FULL))
    calibfile.save_noise_start(path, NoiseStart(0.5, 1e-4, "a.tlog"))
    calibfile.save_noise_start(path, NoiseStart(0.03, 2e-5, "b.tlog"))
    assert calibfile.load(path) == Calibration(**{**vars(FULL), "noise_start": NoiseStart(0.03, 2e-5, "b.tlog")})
    fresh = tmp_path / "new.toml"
    calibfile.save_noise_start(fresh, NoiseStart(0.1, 5e-5))
    assert set(tomllib.loads(fresh.read_text())) == {"aided"}
    assert calibfile.load(fresh) == Calibration(declination_deg=None, noise_start=NoiseStart(0.1, 5e-5))
    broken = write(tmp_path, "[gyro.x\n", "broken.toml")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        calibfile.save_noise_start(broken, NoiseStart(0.1, 5e-5))
    assert broken.read_text() == "[gyro.x\n"
    with pytest.raises(ConfigError, match="cannot write calibration file"):
        calibfile.save_noise_start(tmp_path / "no" / "such" / "dir.toml", NoiseStart(0.1, 5e-5))


def test_a_save_that_fails_leaves_the_file_as_it_was_and_no_temporary(tmp_path: Path, monkeypatch) -> None:
    path = write(tmp_path, calibfile.dumps(FULL))
    before = path.read_text()

    def refuse(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(calibfile.os, "replace", refuse)
    with pytest.raises(ConfigError, match="cannot write calibration file .*: No space left on device"):
        calibfile.save_noise_start(path, NoiseStart(0.1, 5e-5))
    assert path.read_text() == before and [p.name for p in tmp_path.iterdir()] == ["calib.toml"]
