"""Calibration files (TOML, SPEC §6): read with validation, write with the contract's keys."""

from __future__ import annotations

import contextlib
import math
import os
import tomllib
from typing import Any

import tomli_w

from bridge.errors import ConfigError
from calib.model import Calibration, NoiseStart, RawUnits
from estimator.ar_model import GyroAxisModel
from estimator.attitude import GyroModel

AXES = ("x", "y", "z")
DEFAULT_AXIS = GyroAxisModel()


def _number(table: dict, key: str, where: str, default: float | None = None) -> float | None:
    value = table.get(key, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}.{key} must be a finite number, not {value!r}")
    return float(value)


def _vector(table: dict, key: str, where: str) -> tuple[float, float, float]:
    value = table.get(key, [0.0, 0.0, 0.0])
    if not isinstance(value, list) or len(value) != 3:
        raise ConfigError(f"{where}.{key} must be a list of three numbers")
    return tuple(_number({"v": v}, "v", f"{where}.{key}") for v in value)  # type: ignore[return-value]


def _axis(table: dict[str, Any], where: str) -> GyroAxisModel:
    ar = table.get("ar", list(DEFAULT_AXIS.ar))
    if not isinstance(ar, list) or not ar:
        raise ConfigError(f"{where}.ar must be a non-empty list of AR coefficients")
    coeffs = tuple(_number({"v": v}, "v", f"{where}.ar") for v in ar)
    try:
        return GyroAxisModel(
            bias_rad_s=_number(table, "bias_rad_s", where, 0.0),
            ar=coeffs,
            noise_var=_number(table, "noise_var", where, DEFAULT_AXIS.noise_var),
            meas_var=_number(table, "meas_var", where, DEFAULT_AXIS.meas_var),
        )
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def load(path: str | os.PathLike[str]) -> Calibration:
    """Read a calibration file; raise :class:`ConfigError` with one line on any problem."""
    name = os.fspath(path)
    return _calibration(_read(name), name)


def _read(name: str) -> dict[str, Any]:
    """The TOML document of the file ``name``."""
    try:
        with open(name, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"cannot read calibration file {name}: {exc.strerror or exc}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"calibration file {name} is not valid TOML: {exc}") from exc


def _calibration(doc: dict[str, Any], name: str) -> Calibration:
    """The calibration the document ``doc`` of the file ``name`` says, checked."""
    meta = doc.get("meta", {})
    gyro = doc.get("gyro", {})
    for section, value in (("meta", meta), ("gyro", gyro), ("accel", doc.get("accel", {})), ("mag", doc.get("mag", {})),
                           ("units", doc.get("units", {})), ("aided", doc.get("aided", {}))):
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: [{section}] must be a table")
    axes = {}
    for axis in AXES:
        table = gyro.get(axis, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{name}: [gyro.{axis}] must be a table")
        axes[axis] = _axis(table, f"gyro.{axis}")
    mag = doc.get("mag", {})
    units = doc.get("units", {})
    aided = doc.get("aided")
    return Calibration(
        source=str(meta.get("source", "")),
        imu=str(meta.get("imu", "")),
        sample_rate_hz=_number(meta, "sample_rate_hz", "meta", 0.0),
        gyro=GyroModel(**axes),
        accel_bias_m_s2=_vector(doc.get("accel", {}), "bias_m_s2", "accel"),
        mag_offset_gauss=_vector(mag, "offset_gauss", "mag"),
        declination_deg=_number(mag, "declination_deg", "mag"),
        units=RawUnits(
            accel_m_s2_per_count=_number(units, "accel_m_s2_per_count", "units"),
            gyro_rad_s_per_count=_number(units, "gyro_rad_s_per_count", "units"),
            mag_gauss_per_count=_number(units, "mag_gauss_per_count", "units"),
        ),
        noise_start=None if aided is None else _noise_start(aided),
    )


def _noise_start(table: dict[str, Any]) -> NoiseStart:
    """``[aided]``: both numbers, λ in (0, 1] and a positive walk."""
    scale = _number(table, "imu_noise_scale", "aided")
    walk = _number(table, "gyro_bias_walk_rad_s_sqrt_s", "aided")
    if scale is None or walk is None:
        raise ConfigError("[aided] needs imu_noise_scale and gyro_bias_walk_rad_s_sqrt_s")
    if not 0.0 < scale <= 1.0:
        raise ConfigError(f"aided.imu_noise_scale must be in (0, 1] (a scale of the noise ceilings), not {scale!r}")
    if walk <= 0.0:
        raise ConfigError(f"aided.gyro_bias_walk_rad_s_sqrt_s must be positive, not {walk!r}")
    return NoiseStart(scale, walk, str(table.get("source", "")))


def _noise_table(start: NoiseStart) -> dict[str, Any]:
    return {"source": start.source, "imu_noise_scale": start.imu_noise_scale,
            "gyro_bias_walk_rad_s_sqrt_s": start.gyro_bias_walk_rad_s_sqrt_s}


def save_noise_start(path: str | os.PathLike[str], start: NoiseStart) -> None:
    """Write ``start`` as the ``[aided]`` table of the calibration file ``path``: into it when it
    exists (checked first; every other table keeps its values, though not its comments or
    layout), else as a file of that table alone. Written whole to a temporary file beside it,
    then moved over it: a failed save leaves the file as it was."""
    name = os.fspath(path)
    doc: dict[str, Any] = {}
    if os.path.exists(name):
        doc = _read(name)
        _calibration(doc, name)  # a file that is not a calibration is reported, not overwritten
    doc["aided"] = _noise_table(start)
    text = tomli_w.dumps(doc)
    tmp = f"{name}.tmp{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, name)
    except OSError as exc:
        raise ConfigError(f"cannot write calibration file {name}: {exc.strerror or exc}") from exc
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)  # gone already when the move succeeded


def dumps(cal: Calibration) -> str:
    """The TOML text of a calibration, with SPEC §6's keys."""
    doc: dict[str, Any] = {
        "meta": {"source": cal.source, "imu": cal.imu, "sample_rate_hz": cal.sample_rate_hz},
        "gyro": {
            axis: {
                "bias_rad_s": model.bias_rad_s,
                "ar": list(model.ar),
                "noise_var": model.noise_var,
                "meas_var": model.meas_var,
            }
            for axis, model in zip(AXES, cal.gyro.axes, strict=True)
        },
        "accel": {"bias_m_s2": list(cal.accel_bias_m_s2)},
        "mag": {"offset_gauss": list(cal.mag_offset_gauss)},
    }
    # An unknown declination stays unknown (absent), so the log's own value still applies.
    if cal.declination_deg is not None:
        doc["mag"]["declination_deg"] = cal.declination_deg
    units = {k: v for k, v in vars(cal.units).items() if v is not None}
    if units:
        doc["units"] = units
    if cal.noise_start is not None:
        doc["aided"] = _noise_table(cal.noise_start)
    return tomli_w.dumps(doc)
