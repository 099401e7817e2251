"""Tests of estimator.gnss: the WGS-84 conversions (local NED ↔ geodetic round trips) and the fixes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator import gnss

CMAC = (-35.363261, 149.165230, 584.0)


def test_ecef_to_geodetic_inverts_geodetic_to_ecef_everywhere() -> None:
    lat, lon = np.meshgrid(np.linspace(-90.0, 90.0, 37), np.linspace(-179.0, 180.0, 37))
    alt = np.linspace(-1000.0, 20_000.0, lat.size).reshape(lat.shape)
    got_lat, got_lon, got_alt = gnss.ecef_to_geodetic(gnss.geodetic_to_ecef(lat, lon, alt))
    np.testing.assert_allclose(got_lat, lat, atol=1e-10)
    away_from_poles = np.abs(lat) < 90.0  # the longitude of a pole is arbitrary
    np.testing.assert_allclose(got_lon[away_from_poles], lon[away_from_poles], atol=1e-10)
    np.testing.assert_allclose(got_alt, alt, atol=1e-6)


def test_ecef_to_geodetic_known_points() -> None:
    a, b = gnss.WGS84_A_M, gnss.WGS84_A_M * (1.0 - gnss.WGS84_F)
    lat, lon, alt = gnss.ecef_to_geodetic(np.array([[a + 10.0, 0.0, 0.0], [0.0, 0.0, -(b + 5.0)]]))
    np.testing.assert_allclose(lat, [0.0, -90.0], atol=1e-12)
    assert lon[0] == 0.0
    np.testing.assert_allclose(alt, [10.0, 5.0], atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.floats(-89.0, 89.0), st.floats(-180.0, 180.0), st.floats(-500.0, 5000.0),
       st.floats(-50_000.0, 50_000.0), st.floats(-50_000.0, 50_000.0), st.floats(-3000.0, 3000.0))
def test_local_ned_round_trip(lat0: float, lon0: float, alt0: float, n: float, e: float, d: float) -> None:
    origin = (lat0, lon0, alt0)
    lat, lon, alt = gnss.from_local_ned(np.array([n, e, d]), origin)
    np.testing.assert_allclose(gnss.to_local_ned(lat, lon, alt, origin), [n, e, d], atol=1e-6)


def test_from_local_ned_near_the_origin_is_the_flat_earth_answer() -> None:
    ned = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, -10.0]])
    lat, lon, alt = gnss.from_local_ned(ned, CMAC)
    assert (lat[0], lon[0], alt[0]) == pytest.approx(CMAC, abs=1e-9)
    # 100 m of latitude at 35° S, 584 m up: the meridian radius M = a(1 − e²)/(1 − e² sin²φ)^1.5, plus h.
    s = np.sin(np.radians(CMAC[0]))
    m = gnss.WGS84_A_M * (1.0 - gnss.WGS84_E2) / (1.0 - gnss.WGS84_E2 * s * s) ** 1.5
    n = gnss.WGS84_A_M / np.sqrt(1.0 - gnss.WGS84_E2 * s * s)  # prime vertical radius
    r_east = (n + CMAC[2]) * np.cos(np.radians(CMAC[0]))  # the parallel's radius
    assert lat[1] - CMAC[0] == pytest.approx(np.degrees(100.0 / (m + CMAC[2])), rel=1e-6)
    assert lon[2] - CMAC[1] == pytest.approx(np.degrees(100.0 / r_east), rel=1e-6)
    assert alt[3] == pytest.approx(CMAC[2] + 10.0, abs=1e-9)
    # 100 m along the tangent plane is d²/2R ≈ 0.8 mm above the ellipsoid's surface.
    np.testing.assert_allclose(alt[1:3] - CMAC[2], 100.0**2 / (2.0 * np.array([m, n])), rtol=0.01)


def test_lagged_fixes_move_their_sample_time_never_past_their_arrival() -> None:
    t = np.array([1_000_000, 2_000_000, 3_000_000], np.int64)
    fixes = gnss.GnssFixes(t, t + np.array([200_000, 5_000, 0]), np.full(3, 3), np.zeros(3), np.zeros(3), np.zeros(3),
                      np.zeros((3, 3)), np.ones(3), np.ones(3), np.ones(3), np.zeros(3, np.int64), t + 7)
    moved = fixes.lagged(11_254)
    assert moved.t_usec.tolist() == [1_011_254, 2_005_000, 3_000_000]
    for name in ("t_arrival_usec", "lat_deg", "vel_ned_m_s", "utc_usec"):
        np.testing.assert_array_equal(getattr(moved, name), getattr(fixes, name))
    assert fixes.lagged(0) is fixes
