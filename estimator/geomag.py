"""Earth's main magnetic field from the World Magnetic Model (WMM), and the GPS/UNIX/decimal-year time it needs.

The WMM (NOAA NCEI and BGS) is a degree-12 spherical-harmonic model of the geomagnetic main field, one model per
five-year epoch with a linear secular variation inside it. `earth_field` evaluates it at a geodetic position and a
decimal year and returns the declination (the angle from true north to magnetic north, east positive, degrees), the
inclination (dip, positive when the field points down, degrees), the total intensity and the field vector in the
local NED frame (SPEC section 3), in gauss (1 gauss = 1e5 nT; the model itself works in nT).

Models, all from the `pygeomag` package (a pure-Python port of NOAA's legacy C code, no dependencies), chosen by
date:

    WMM2010     2010.0 - 2015.0
    WMM2015v2   2015.0 - 2020.0   (NOAA's out-of-cycle 2019 revision, which replaced WMM2015)
    WMM2020     2020.0 - 2025.0
    WMM2025     2025.0 - 2030.0

At a shared boundary the newer model is used (2020.0 is WMM2020). A date outside 2010.0 - 2030.0 uses the nearest
model with its secular variation extrapolated and is flagged `extrapolated`; the further from the span, the less the
value means. The coefficients come from the package's Python modules (`pygeomag.wmm.wmm_2025` ...), not its .COF
files, so nothing is read from disk here; each model is built once, on first use (`functools.cache`), and the
package itself is imported only then (importing this module costs about 2-3 ms beyond numpy).

The model's own error, 1σ, is given with each field (``declination_sigma_deg``): the WMM technical reports' error
model (WMM2025 report §3.4; Chulliat et al. 2020, 2025), δD = √(a² + (b/H)²) degrees, H the horizontal intensity in
nT — the crustal field the model leaves out and its drift over the epoch, growing toward the magnetic poles where H is
weak. a, b: 0.23°, 5430 nT (WMM2015, also used for WMM2010, whose report gives no such formula), 0.26°, 5625 nT
(WMM2020) and 0.26°, 5417 nT (WMM2025): about 0.3-0.4° at mid latitudes, 0.35° at ArduPilot SITL's home.

Height: pass height above the WGS-84 ellipsoid or above mean sea level (the 10-100 m between them changes the field
by well under 0.1 nT); the model is defined from -1 km to 850 km. Declination is unreliable where the horizontal
field is weak (within a few hundred km of the magnetic poles: H < 2000 nT is NOAA's blackout zone).

Pure computation: no I/O, no global state other than the model cache.
"""

from __future__ import annotations

import functools
import importlib
import math
import threading
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pygeomag import GeoMag

NT_PER_GAUSS = 1e5
MIN_ALT_M = -1_000.0  # the model's documented height range
MAX_ALT_M = 850_000.0

# (name, pygeomag.wmm module, attribute in it, epoch, declination error model (a deg, b nT)): each valid from
# epoch to epoch + 5 years.
_MODELS: tuple[tuple[str, str, str, float, tuple[float, float]], ...] = (
    ("WMM2010", "wmm_2010", "WMM_2010", 2010.0, (0.23, 5430.0)),
    ("WMM2015v2", "wmm_2015v2", "WMM_2015v2", 2015.0, (0.23, 5430.0)),
    ("WMM2020", "wmm_2020", "WMM_2020", 2020.0, (0.26, 5625.0)),
    ("WMM2025", "wmm_2025", "WMM_2025", 2025.0, (0.26, 5417.0)),
)
_LIFE_SPAN_YEARS = 5.0

GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z, GPS week 0
SECONDS_PER_WEEK = 604_800

# GPS - UTC in seconds from each UTC date on (IERS leap seconds since the GPS epoch). No leap second has been
# announced since 2017-01-01; a new one needs a row here.
_LEAP_SECONDS_FROM: tuple[tuple[tuple[int, int, int], int], ...] = (
    ((1981, 7, 1), 1),
    ((1982, 7, 1), 2),
    ((1983, 7, 1), 3),
    ((1985, 7, 1), 4),
    ((1988, 1, 1), 5),
    ((1990, 1, 1), 6),
    ((1991, 1, 1), 7),
    ((1992, 7, 1), 8),
    ((1993, 7, 1), 9),
    ((1994, 7, 1), 10),
    ((1996, 1, 1), 11),
    ((1997, 7, 1), 12),
    ((1999, 1, 1), 13),
    ((2006, 1, 1), 14),
    ((2009, 1, 1), 15),
    ((2012, 7, 1), 16),
    ((2015, 7, 1), 17),
    ((2017, 1, 1), 18),
)
# The same steps on the GPS time scale (seconds since the GPS epoch): at UTC midnight of the date, GPS time is the
# UNIX time less the epoch plus the new offset.
_UNIX_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def _unix_midnight(year: int, month: int = 1, day: int = 1) -> int:
    """UNIX seconds of 00:00:00 UTC on the date."""
    return int((datetime(year, month, day, tzinfo=UTC) - _UNIX_EPOCH).total_seconds())


_LEAP_STEPS_GPS_S: tuple[tuple[int, int], ...] = tuple(
    (_unix_midnight(*ymd) - GPS_EPOCH_UNIX_S + offset, offset) for ymd, offset in _LEAP_SECONDS_FROM
)


@dataclass(frozen=True)
class EarthField:
    """The main field at one place and time. Angles in degrees, field in gauss, vector in NED."""

    declination_deg: float  # east positive
    inclination_deg: float  # dip, positive down
    intensity_gauss: float  # total field
    ned_gauss: np.ndarray  # (3,) north, east, down, gauss (read-only)
    model: str  # e.g. "WMM2025"
    decimal_year: float
    extrapolated: bool  # date outside every shipped model's validity span (nearest model used)
    declination_sigma_deg: float  # the model's own error, 1σ (the reports' error model, see the module's docstring)


def earth_field(lat_deg: float, lon_deg: float, alt_m: float, decimal_year: float) -> EarthField:
    """The WMM main field at geodetic latitude/longitude (degrees, east positive; longitude -180..360), height
    `alt_m` (metres, ellipsoid or MSL, -1 km..850 km) and `decimal_year` (e.g. 2025.53, see
    `decimal_year_from_unix`). Raises ValueError for a non-finite or out-of-range input."""
    lat, lon, alt, year = float(lat_deg), float(lon_deg), float(alt_m), float(decimal_year)
    if not math.isfinite(lat) or not -90.0 <= lat <= 90.0:
        raise ValueError(f"latitude {lat_deg!r} deg is not in -90..90")
    if not math.isfinite(lon) or not -180.0 <= lon <= 360.0:
        raise ValueError(f"longitude {lon_deg!r} deg is not in -180..360")
    if not math.isfinite(alt) or not MIN_ALT_M <= alt <= MAX_ALT_M:
        raise ValueError(f"height {alt_m!r} m is not in the model's -1 km..850 km")
    if not math.isfinite(year):
        raise ValueError(f"decimal year {decimal_year!r} is not finite")

    index, extrapolated = _model_index(year)
    geo_mag, lock = _loaded_model(index)
    with lock:  # GeoMag.calculate reuses arrays of the instance: one call at a time per model
        result = geo_mag.calculate(glat=lat, glon=lon, alt=alt / 1000.0, time=year, allow_date_outside_lifespan=True)
    ned = np.array([result.x, result.y, result.z], dtype=float) / NT_PER_GAUSS
    ned.setflags(write=False)
    return EarthField(
        declination_deg=float(result.d),
        inclination_deg=float(result.i),
        intensity_gauss=float(result.f) / NT_PER_GAUSS,
        ned_gauss=ned,
        model=_MODELS[index][0],
        decimal_year=year,
        extrapolated=extrapolated,
        declination_sigma_deg=declination_sigma_deg(_MODELS[index][0], math.hypot(result.x, result.y)),
    )


def declination_sigma_deg(model: str, horizontal_nt: float) -> float:
    """The model's declination error, 1σ (degrees), where the horizontal field is ``horizontal_nt``:
    √(a² + (b/H)²) (see the module's docstring); infinite where there is no horizontal field."""
    a, b = next(m[4] for m in _MODELS if m[0] == model)
    return math.hypot(a, b / horizontal_nt) if horizontal_nt > 0.0 else math.inf


def decimal_year_from_unix(unix_s: float) -> float:
    """UTC seconds since 1970-01-01 → decimal year: the year plus the elapsed fraction of that year's own length
    (365 or 366 days), so 2025-07-02T12:00Z is 2025.5 and 2024-07-02T00:00Z is 2024.5."""
    t = float(unix_s)
    if not math.isfinite(t):
        raise ValueError(f"UNIX time {unix_s!r} s is not finite")
    try:
        year = (_UNIX_EPOCH + timedelta(seconds=t)).year
        start, end = _unix_midnight(year), _unix_midnight(year + 1)
    except (OverflowError, ValueError):
        raise ValueError(f"UNIX time {unix_s!r} s is outside the calendar (years 1..9998)") from None
    return year + (t - start) / (end - start)


def unix_from_gps(week: int, time_of_week_ms: int) -> float:
    """GPS week (full, not modulo 1024) and milliseconds of the week → UNIX seconds (UTC): GPS time less the
    leap seconds in force (GPS - UTC is 18 s since 2017-01-01, 17 s from 2015-07-01, ...). During an inserted
    leap second (23:59:60 UTC, which UNIX time cannot name) the result is the following midnight."""
    w, tow_ms = float(week), float(time_of_week_ms)
    if not math.isfinite(w) or w < 0:
        raise ValueError(f"GPS week {week!r} is not a week number >= 0")
    if not math.isfinite(tow_ms) or not 0 <= tow_ms < SECONDS_PER_WEEK * 1000:
        raise ValueError(f"GPS time of week {time_of_week_ms!r} ms is not in 0..604800000")
    gps_s = int(week) * SECONDS_PER_WEEK + tow_ms / 1000.0
    offset = 0
    for step_gps_s, step_offset in _LEAP_STEPS_GPS_S:
        if gps_s < step_gps_s:
            break
        offset = step_offset
    return GPS_EPOCH_UNIX_S + gps_s - offset


def _model_index(year: float) -> tuple[int, bool]:
    """The model for `year` (the newest whose epoch is not after it) and whether the year is outside its span."""
    first_epoch, last_epoch = _MODELS[0][3], _MODELS[-1][3]
    if year < first_epoch:
        return 0, True
    index = max(i for i, (_, _, _, epoch, _) in enumerate(_MODELS) if epoch <= year)
    return index, index == len(_MODELS) - 1 and year > last_epoch + _LIFE_SPAN_YEARS


@functools.cache
def _loaded_model(index: int) -> tuple[GeoMag, threading.Lock]:
    """Model `index` of _MODELS, its Schmidt-normalized coefficients prepared once (pygeomag imported here, lazily)."""
    from pygeomag import GeoMag

    name, module, attribute, epoch, _ = _MODELS[index]
    data = getattr(importlib.import_module(f"pygeomag.wmm.{module}"), attribute)
    if data[0][0] != epoch:
        raise RuntimeError(f"pygeomag's {module} has epoch {data[0][0]}, expected {epoch} for {name}")
    return GeoMag(coefficients_data=data), threading.Lock()
