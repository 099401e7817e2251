"""GNSS receiver fixes as the aided estimator takes them (SPEC §2.7), in SI units.

A fix is the receiver's own solution — position, velocity and their accuracies — never
the autopilot's fused navigation output. Every fix carries two times on the vehicle's
boot clock (the IMU samples' clock):

* ``t_usec``: when the receiver measured it (its sample time);
* ``t_arrival_usec``: when it reached the log or the link, i.e. the time of the latest IMU
  sample before it. A causal estimate stamped t uses only fixes with ``t_arrival_usec < t``
  (one that arrived after the sample stamped t is news for the next sample, as on a live link),
  and applies each to its state at ``t_usec`` (a receiver's data is 0.1–0.3 s old on arrival).

Readers (``bridge``) fill :class:`GnssFixes` from GPS_RAW_INT / GPS2_RAW, DataFlash GPS + GPA
and ULog sensor_gps; the estimator only reads them. Fields a receiver does not give are NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# WGS-84 (NIMA TR8350.2)
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

FIX_3D = 3  # 3-D fix and better (DGPS 4, RTK float 5, RTK fixed 6): MAVLink, DataFlash Status, ULog alike


@dataclass(frozen=True)
class GnssFixes:
    """N fixes in arrival order, struct of arrays.

    t_usec (N,) int64: receiver sample time, µs on the boot clock.
    t_arrival_usec (N,) int64: arrival time, µs on the boot clock (≥ t_usec for a sane receiver).
    fix_type (N,) int64: 0–1 no fix, 2 2-D, 3 3-D, 4 DGPS, 5 RTK float, 6 RTK fixed.
    lat_deg, lon_deg (N,) float64: WGS-84 geodetic latitude and longitude (deg).
    alt_m (N,) float64: altitude (m, MSL as the receiver reports it).
    vel_ned_m_s (N, 3) float64: velocity north, east, down (m/s); down NaN when not given
        (GPS_RAW_INT has no vertical velocity), all NaN when the receiver gave none.
    h_acc_m, v_acc_m, speed_acc_m_s (N,) float64: 1σ horizontal and vertical position and speed
        accuracy as reported (NaN when absent or reported as 0).
    receiver (N,) int64: which receiver (0 first, 1 second).
    utc_usec (N,) int64: UTC of the fix, µs since the UNIX epoch, when known (the receiver's
        week and time of week, or a UNIX time_usec, or the boot→UNIX mapping of SYSTEM_TIME);
        0 when unknown. It dates the fix for the World Magnetic Model.
    """

    t_usec: NDArray[np.int64]
    t_arrival_usec: NDArray[np.int64]
    fix_type: NDArray[np.int64]
    lat_deg: NDArray[np.float64]
    lon_deg: NDArray[np.float64]
    alt_m: NDArray[np.float64]
    vel_ned_m_s: NDArray[np.float64]
    h_acc_m: NDArray[np.float64]
    v_acc_m: NDArray[np.float64]
    speed_acc_m_s: NDArray[np.float64]
    receiver: NDArray[np.int64]
    utc_usec: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.t_usec.size)

    @staticmethod
    def empty() -> GnssFixes:
        i, f = np.zeros(0, np.int64), np.zeros(0)
        return GnssFixes(i, i, i, f, f, f, np.zeros((0, 3)), f, f, f, i, i)

    def take(self, index: NDArray[np.int64] | NDArray[np.bool_] | slice) -> GnssFixes:
        """The fixes selected by ``index`` (an index array, a mask or a slice), as a new object."""
        return GnssFixes(*(np.asarray(getattr(self, name))[index] for name in _FIELDS))

    @staticmethod
    def concatenate(parts: list[GnssFixes]) -> GnssFixes:
        if not parts:
            return GnssFixes.empty()
        return GnssFixes(*(np.concatenate([getattr(p, name) for p in parts]) for name in _FIELDS))

    def lagged(self, delay_usec: int) -> GnssFixes:
        """The fixes on the clock of an IMU that lags ``delay_usec`` behind its stamps
        (:mod:`estimator.latency`): each sample time that much later, never past its arrival."""
        if delay_usec == 0:
            return self
        t = np.minimum(self.t_usec + np.int64(delay_usec), self.t_arrival_usec)
        return GnssFixes(t, *(getattr(self, name) for name in _FIELDS[1:]))

    def usable(self) -> NDArray[np.bool_]:
        """(N,) the 3-D fixes with finite, plausible coordinates (not the 0, 0 that some receivers
        report before a fix)."""
        lat, lon = self.lat_deg, self.lon_deg
        with np.errstate(invalid="ignore"):
            return ((self.fix_type >= FIX_3D) & np.isfinite(lat) & np.isfinite(lon) & np.isfinite(self.alt_m)
                    & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0) & ((lat != 0.0) | (lon != 0.0)))


_FIELDS = tuple(GnssFixes.__dataclass_fields__)


def geodetic_to_ecef(lat_deg: NDArray | float, lon_deg: NDArray | float, alt_m: NDArray | float
                     ) -> NDArray[np.float64]:
    """WGS-84 geodetic → Earth-centred Earth-fixed (m), (..., 3)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    s, c = np.sin(lat), np.cos(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
    h = np.asarray(alt_m, dtype=np.float64)
    return np.stack([(n + h) * c * np.cos(lon), (n + h) * c * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * s], axis=-1)


def ecef_to_ned_matrix(lat_deg: float, lon_deg: float) -> NDArray[np.float64]:
    """R (3, 3) taking ECEF vectors into the local NED frame at (lat, lon)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sl * co, -sl * so, cl],
                     [-so, co, 0.0],
                     [-cl * co, -cl * so, -sl]])


def to_local_ned(lat_deg: NDArray | float, lon_deg: NDArray | float, alt_m: NDArray | float,
                 origin: tuple[float, float, float]) -> NDArray[np.float64]:
    """Positions (..., 3) in metres north, east, down of ``origin`` (lat°, lon°, alt m), exact on the
    WGS-84 ellipsoid (through ECEF: no flat-earth error however far from the origin)."""
    d = geodetic_to_ecef(lat_deg, lon_deg, alt_m) - geodetic_to_ecef(*origin)
    return d @ ecef_to_ned_matrix(origin[0], origin[1]).T


def ecef_to_geodetic(xyz_m: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Earth-centred Earth-fixed (m), (..., 3) → WGS-84 (lat°, lon°, height m), each (...).

    Fixed-point iteration on the latitude, φ ← atan2(z + e²·N(φ)·sin φ, p) with p the distance from the
    axis: it contracts by about e² ≈ 0.0067 a step, so six steps reach rounding error for any point
    outside the Earth's core (poles included); the height h = p·cos φ + z·sin φ − a·√(1 − e² sin² φ)
    holds at any latitude."""
    xyz = np.asarray(xyz_m, dtype=np.float64)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(6):
        s = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
        lat = np.arctan2(z + WGS84_E2 * n * s, p)
    s, c = np.sin(lat), np.cos(lat)
    h = p * c + z * s - WGS84_A_M * np.sqrt(1.0 - WGS84_E2 * s * s)
    return np.degrees(lat), np.degrees(np.arctan2(y, x)), h


def from_local_ned(ned_m: NDArray, origin: tuple[float, float, float]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The inverse of :func:`to_local_ned`: positions (..., 3) in metres north, east, down of ``origin``
    (lat°, lon°, alt m) → (lat°, lon°, alt m), each (...), exact on the WGS-84 ellipsoid."""
    ned = np.asarray(ned_m, dtype=np.float64)
    ecef = geodetic_to_ecef(*origin) + ned @ ecef_to_ned_matrix(origin[0], origin[1])
    return ecef_to_geodetic(ecef)
