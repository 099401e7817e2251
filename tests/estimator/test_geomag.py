"""estimator.geomag: NOAA's published WMM test values, the NED vector's closed form, time conversions, bad input."""

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.geomag import (
    EarthField,
    decimal_year_from_unix,
    declination_sigma_deg,
    earth_field,
    unix_from_gps,
)

# NOAA NCEI's test values, as published with each model (WMM2025_TEST_VALUES.txt / WMM2025testvalues.pdf,
# WMM2020testvalues.pdf, WMM2015v2testvalues.pdf): decimal year, height km, lat, lon, X, Y, Z, H, F (nT), I, D (deg).
# Printed to 0.1 nT and 0.01 deg, so each must agree to half of that.
NOAA_TEST_VALUES = {
    "WMM2025": [
        (2025.0, 0, 80, 0, 6521.6, 145.9, 54791.5, 6523.2, 55178.5, 83.21, 1.28),
        (2025.0, 0, 0, 120, 39677.8, -109.6, -10580.2, 39677.9, 41064.3, -14.93, -0.16),
        (2025.0, 0, -80, 240, 6117.5, 15751.9, -52022.5, 16898.1, 54698.2, -72.00, 68.78),
        (2025.0, 100, 80, 0, 6216.0, 92.4, 52598.8, 6216.7, 52964.9, 83.26, 0.85),
        (2025.0, 100, 0, 120, 37688.6, -96.2, -10152.1, 37688.7, 39032.1, -15.08, -0.15),
        (2025.0, 100, -80, 240, 5907.6, 14780.3, -49540.7, 15917.1, 52035.0, -72.19, 68.21),
        (2027.5, 0, 80, 0, 6500.8, 294.5, 54869.4, 6507.5, 55253.9, 83.24, 2.59),
        (2027.5, 0, 0, 120, 39701.6, -167.4, -10381.8, 39702.0, 41036.9, -14.65, -0.24),
        (2027.5, 0, -80, 240, 6200.7, 15730.3, -51783.7, 16908.3, 54474.2, -71.92, 68.49),
        (2027.5, 100, 80, 0, 6196.7, 233.8, 52670.5, 6201.1, 53034.3, 83.29, 2.16),
        (2027.5, 100, 0, 120, 37711.5, -148.7, -9969.8, 37711.8, 39007.4, -14.81, -0.23),
        (2027.5, 100, -80, 240, 5984.0, 14760.1, -49317.7, 15927.0, 51825.7, -72.10, 67.93),
    ],
    "WMM2020": [
        (2020.0, 0, 80, 0, 6570.4, -146.3, 54606.0, 6572.0, 55000.1, 83.14, -1.28),
        (2020.0, 0, 0, 120, 39624.3, 109.9, -10932.5, 39624.4, 41104.9, -15.42, 0.16),
        (2020.0, 0, -80, 240, 5940.6, 15772.1, -52480.8, 16853.8, 55120.6, -72.20, 69.36),
        (2020.0, 100, 80, 0, 6261.8, -185.5, 52429.1, 6264.5, 52802.0, 83.19, -1.70),
        (2020.0, 100, 0, 120, 37636.7, 104.9, -10474.8, 37636.9, 39067.3, -15.55, 0.16),
        (2020.0, 100, -80, 240, 5744.9, 14799.5, -49969.4, 15875.4, 52430.6, -72.37, 68.78),
        (2022.5, 0, 80, 0, 6529.9, 1.1, 54713.4, 6529.9, 55101.7, 83.19, 0.01),
        (2022.5, 0, 0, 120, 39684.7, -42.2, -10809.5, 39684.7, 41130.5, -15.24, -0.06),
        (2022.5, 0, -80, 240, 6016.5, 15776.7, -52251.6, 16885.0, 54912.1, -72.09, 69.13),
        (2022.5, 100, 80, 0, 6224.0, -44.5, 52527.0, 6224.2, 52894.5, 83.24, -0.41),
        (2022.5, 100, 0, 120, 37694.0, -35.3, -10362.0, 37694.1, 39092.4, -15.37, -0.05),
        (2022.5, 100, -80, 240, 5815.0, 14803.0, -49755.3, 15904.1, 52235.4, -72.27, 68.55),
    ],
    "WMM2015v2": [
        (2015.0, 0, 80, 0, 6636.6, -451.9, 54408.9, 6651.9, 54814.0, 83.03, -3.90),
        (2015.0, 0, 0, 120, 39521.1, 377.7, -11228.8, 39522.9, 41087.1, -15.86, 0.55),
        (2015.0, 0, -80, 240, 5796.3, 15759.1, -52927.1, 16791.2, 55526.8, -72.40, 69.81),
        (2017.5, 0, 80, 0, 6605.2, -298.7, 54506.3, 6612.0, 54905.9, 83.08, -2.59),
        (2017.5, 0, 0, 120, 39569.4, 252.3, -11067.9, 39570.2, 41088.9, -15.63, 0.37),
        (2017.5, 100, -80, 240, 5674.9, 14793.1, -50179.5, 15844.2, 52621.5, -72.48, 69.01),
    ],
}
NT_TOL = 0.05 + 1e-6  # half of 0.1 nT
DEG_TOL = 0.005 + 1e-6  # half of 0.01 deg
GAUSS_PER_NT = 1e-5

ROWS = [(model, row) for model, rows in NOAA_TEST_VALUES.items() for row in rows]


@pytest.mark.parametrize(("model", "row"), ROWS, ids=[f"{m}-{r[0]}-{r[1]}km-{r[2]}-{r[3]}" for m, r in ROWS])
def test_noaa_published_test_values(model, row):
    year, h_km, lat, lon, x, y, z, h, f, incl, decl = row
    field = earth_field(lat, lon, h_km * 1000.0, year)
    assert field.model == model
    assert not field.extrapolated
    got_nt = field.ned_gauss / GAUSS_PER_NT
    assert got_nt == pytest.approx([x, y, z], abs=NT_TOL)
    assert math.hypot(got_nt[0], got_nt[1]) == pytest.approx(h, abs=NT_TOL)
    assert field.intensity_gauss / GAUSS_PER_NT == pytest.approx(f, abs=NT_TOL)
    assert field.inclination_deg == pytest.approx(incl, abs=DEG_TOL)
    assert field.declination_deg == pytest.approx(decl, abs=DEG_TOL)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    lat=st.floats(-90, 90),
    lon=st.floats(-180, 360),
    alt_m=st.floats(-1000, 850_000),
    year=st.floats(2005, 2035),
)
def test_ned_vector_matches_angles_and_intensity(lat, lon, alt_m, year):
    field = earth_field(lat, lon, alt_m, year)
    d, i, f = math.radians(field.declination_deg), math.radians(field.inclination_deg), field.intensity_gauss
    expected = [f * math.cos(i) * math.cos(d), f * math.cos(i) * math.sin(d), f * math.sin(i)]
    assert field.ned_gauss.shape == (3,)
    np.testing.assert_allclose(field.ned_gauss, expected, rtol=0, atol=1e-12)
    assert float(np.linalg.norm(field.ned_gauss)) == pytest.approx(f, rel=1e-12)
    assert 0.12 < f < 0.7  # 0.22-0.67 G at the surface, about (6371 / 7221)^3 of that at 850 km
    assert -180 <= field.declination_deg <= 180 and -90 <= field.inclination_deg <= 90


@settings(max_examples=100, deadline=None, derandomize=True)
@given(lat=st.floats(-89, 89), lon=st.floats(-180, 180), alt_m=st.floats(0, 10_000), year=st.floats(2015.0, 2029.99))
def test_declination_error_is_the_reports_error_model(lat, lon, alt_m, year):
    # an independent implementation of the WMM2015/2020/2025 reports' error models: pygeomag's own
    from pygeomag import GeoMag
    from pygeomag.wmm import wmm_2015v2, wmm_2020, wmm_2025

    field = earth_field(lat, lon, alt_m, year)
    coefficients = {"WMM2015v2": wmm_2015v2.WMM_2015v2, "WMM2020": wmm_2020.WMM_2020, "WMM2025": wmm_2025.WMM_2025}
    result = GeoMag(coefficients_data=coefficients[field.model]).calculate(
        glat=lat, glon=lon, alt=alt_m / 1000.0, time=year, allow_date_outside_lifespan=True)
    assert field.declination_sigma_deg == pytest.approx(result.calculate_uncertainty().d, rel=1e-9)


def test_declination_error_grows_toward_the_poles():
    # the WMM2025 report's figures: 0.29° where H is strongest (41,875 nT), about 5417 nT / H where it is weak
    assert declination_sigma_deg("WMM2025", 41_875.0) == pytest.approx(0.29, abs=0.005)
    assert declination_sigma_deg("WMM2025", 500.0) == pytest.approx(5417.0 / 500.0, rel=1e-3)
    assert declination_sigma_deg("WMM2025", 0.0) == math.inf
    sitl_home = earth_field(-35.363261, 149.165230, 584.0, 2026.0)
    assert 0.3 < sitl_home.declination_sigma_deg < 0.4


def test_field_is_frozen_and_vector_read_only():
    field = earth_field(0.0, 0.0, 0.0, 2025.0)
    assert isinstance(field, EarthField)
    with pytest.raises(AttributeError):
        field.declination_deg = 0.0
    with pytest.raises(ValueError):
        field.ned_gauss[0] = 0.0


def test_ardupilot_sitl_home_declination_mid_2025():
    # ArduPilot's own declination tables give 12.797 deg at SITL's default home (CMAC, Canberra).
    field = earth_field(-35.363262, 149.165237, 584.0, decimal_year_from_unix(1_751_457_600))  # 2025-07-02T12:00Z
    assert field.model == "WMM2025"
    assert field.declination_deg == pytest.approx(12.797, abs=0.5)
    assert field.inclination_deg < -60  # southern hemisphere: the field points up


@pytest.mark.parametrize(
    ("year", "model", "extrapolated"),
    [
        (2009.99, "WMM2010", True),
        (2010.0, "WMM2010", False),
        (2014.999, "WMM2010", False),
        (2015.0, "WMM2015v2", False),
        (2016.4, "WMM2015v2", False),  # the older PX4 logs
        (2020.0, "WMM2020", False),  # a boundary goes to the newer model
        (2025.0, "WMM2025", False),
        (2030.0, "WMM2025", False),
        (2030.01, "WMM2025", True),
        (2040.0, "WMM2025", True),
        (1970.0, "WMM2010", True),  # an unset clock
    ],
)
def test_model_selection_by_date(year, model, extrapolated):
    field = earth_field(45.0, 10.0, 100.0, year)
    assert (field.model, field.extrapolated, field.decimal_year) == (model, extrapolated, year)


def test_extrapolated_field_is_still_finite_and_continuous_with_the_last_model():
    inside, outside = earth_field(45.0, 10.0, 0.0, 2030.0), earth_field(45.0, 10.0, 0.0, 2030.001)
    assert outside.extrapolated and np.all(np.isfinite(outside.ned_gauss))
    np.testing.assert_allclose(outside.ned_gauss, inside.ned_gauss, atol=1e-6)


def test_model_change_at_an_epoch_is_small():
    # Two models meet at 2025.0: the last WMM2020 value and the first WMM2025 value differ by the model's error.
    before, after = earth_field(-35.36, 149.17, 584.0, 2024.9999), earth_field(-35.36, 149.17, 584.0, 2025.0)
    assert (before.model, after.model) == ("WMM2020", "WMM2025")
    assert abs(before.declination_deg - after.declination_deg) < 0.5
    assert np.max(np.abs(before.ned_gauss - after.ned_gauss)) < 0.002  # 200 nT


@pytest.mark.parametrize(
    ("lat", "lon", "alt_m", "year", "words"),
    [
        (90.5, 0.0, 0.0, 2025.0, "latitude"),
        (-91.0, 0.0, 0.0, 2025.0, "latitude"),
        (float("nan"), 0.0, 0.0, 2025.0, "latitude"),
        (0.0, 360.5, 0.0, 2025.0, "longitude"),
        (0.0, -181.0, 0.0, 2025.0, "longitude"),
        (0.0, float("inf"), 0.0, 2025.0, "longitude"),
        (0.0, 0.0, float("nan"), 2025.0, "height"),
        (0.0, 0.0, -2000.0, 2025.0, "height"),
        (0.0, 0.0, 900_000.0, 2025.0, "height"),
        (0.0, 0.0, 0.0, float("nan"), "year"),
    ],
)
def test_bad_input_raises_one_line(lat, lon, alt_m, year, words):
    with pytest.raises(ValueError, match=words) as info:
        earth_field(lat, lon, alt_m, year)
    assert "\n" not in str(info.value)


def test_poles_and_longitude_conventions():
    east = earth_field(-80.0, 240.0, 0.0, 2025.0)
    west = earth_field(-80.0, -120.0, 0.0, 2025.0)
    np.testing.assert_allclose(east.ned_gauss, west.ned_gauss, atol=1e-12)
    for lat in (-90.0, 90.0):
        assert np.all(np.isfinite(earth_field(lat, 0.0, 0.0, 2025.0).ned_gauss))


@pytest.mark.parametrize(
    ("unix_s", "year"),
    [
        (0.0, 1970.0),
        (1_735_689_600.0, 2025.0),  # 2025-01-01T00:00:00Z
        (1_751_457_600.0, 2025.5),  # 2025-07-02T12:00:00Z: 182.5 of 365 days
        (1_719_878_400.0, 2024.5),  # 2024-07-02T00:00:00Z: 183 of 366 days (leap year)
        (1_451_606_400.0, 2016.0),  # 2016-01-01T00:00:00Z
        (1_767_225_599.0, 2025.0 + (365 * 86400 - 1) / (365 * 86400)),  # 2025-12-31T23:59:59Z
        (1_893_456_000.0, 2030.0),  # 2030-01-01T00:00:00Z
    ],
)
def test_decimal_year_from_unix_known_dates(unix_s, year):
    assert decimal_year_from_unix(unix_s) == pytest.approx(year, abs=1e-12)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.floats(0, 4e9), st.floats(0.001, 1e6))
def test_decimal_year_is_increasing(unix_s, step_s):
    assert decimal_year_from_unix(unix_s + step_s) > decimal_year_from_unix(unix_s)


def test_decimal_year_from_unix_rejects_non_finite():
    for bad in (float("nan"), float("inf"), 1e15):
        with pytest.raises(ValueError, match="UNIX time"):
            decimal_year_from_unix(bad)


@pytest.mark.parametrize(
    ("week", "tow_ms", "unix_s"),
    [
        (0, 0, 315_964_800.0),  # the GPS epoch, 1980-01-06T00:00:00Z, no leap seconds yet
        (2347, 259_218_000, 1_735_689_600.0),  # 2025-01-01T00:00:00Z: Wednesday of week 2347, GPS - UTC = 18 s
        (2347, 259_218_500, 1_735_689_600.5),
        (1903, 432_017_000, 1_467_331_200.0),  # 2016-07-01T00:00:00Z: GPS - UTC = 17 s
        (1930, 18_000, 1_483_228_800.0),  # 2017-01-01T00:00:00Z, the first second with 18 s
        (1930, 16_000, 1_483_228_799.0),  # 2016-12-31T23:59:59Z, still 17 s
        (1929, 604_799_000, 1_483_228_782.0),
        (1024, 0, 935_279_987.0),  # the first 1024-week rollover, 1999-08-22T00:00:00 GPS, 13 s ahead of UTC
    ],
)
def test_unix_from_gps_known_times(week, tow_ms, unix_s):
    assert unix_from_gps(week, tow_ms) == pytest.approx(unix_s, abs=1e-6)


def test_unix_from_gps_through_a_leap_second():
    # GPS counts the inserted second 2016-12-31T23:59:60Z; UNIX time cannot name it and repeats the next midnight.
    times = [unix_from_gps(1930, ms) for ms in (16_000, 17_000, 18_000, 19_000)]  # 23:59:59, :60, 00:00:00, :01
    assert times == [1_483_228_799.0, 1_483_228_800.0, 1_483_228_800.0, 1_483_228_801.0]


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.integers(0, 3000), st.integers(0, 604_799_999))
def test_unix_from_gps_is_gps_time_less_at_most_18_s(week, tow_ms):
    gps_as_unix = 315_964_800 + week * 604_800 + tow_ms / 1000
    assert 0 <= gps_as_unix - unix_from_gps(week, tow_ms) <= 18


@pytest.mark.parametrize(("week", "tow_ms"), [(-1, 0), (0, -1), (0, 604_800_000), (float("nan"), 0)])
def test_unix_from_gps_rejects_out_of_range(week, tow_ms):
    with pytest.raises(ValueError, match="GPS"):
        unix_from_gps(week, tow_ms)


def test_import_is_cheap_and_does_not_load_the_model_package():
    code = "import sys, estimator.geomag; assert 'pygeomag' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
