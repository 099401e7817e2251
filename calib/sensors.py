"""Accelerometer bias and magnetic field figures from the rest segments' mean readings.

**Accelerometer bias.** At rest the accelerometer reads f = −g·d_b + b (d_b the down
direction in the body frame, b the bias), so each orientation i gives one equation
|f̄_i − b| = g. Segments whose mean specific forces point within ``same_orientation_deg``
of each other are one orientation (their means are averaged, weighted by samples).
b is identifiable when the orientations' gravity directions span all three axes: the
Gauss–Newton Jacobian of the equations has rows u_iᵀ (unit gravity directions), so the
test is σ_min(U)/√(k/3) ≥ ``min_spread`` (1 for the 6-position or 3 orthogonal
positions; 0 for one orientation or all in one plane). Otherwise only the component
along gravity, |f̄| − g, is seen — bias and scale error mixed — and the bias is left
at zero. (A scale-factor error also moves |f̄| and is absorbed into b by this 3-parameter
fit; with exactly three orientations the fit is exact and has no residual to check.)

**Magnetometer.** Per segment the mean field's norm (gauss) and inclination
asin(m̄·d_b/|m̄|) (positive down, as NED: negative in the southern hemisphere), with
d_b = −f̄/|f̄|. Hard-iron offsets need rotation, so rest segments cannot give them.

Arrays: ``accel_means`` (K, 3) m/s², ``mag_means`` (K, 3) gauss, ``weights`` (K,) samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class AccelBias:
    """Result of the multi-orientation bias fit. ``bias_m_s2`` is None when not identifiable."""

    identifiable: bool
    bias_m_s2: tuple[float, float, float] | None
    orientations: int
    spread: float  # σ_min(U)/√(k/3)
    along_gravity_m_s2: float  # weighted mean of |f̄_i| − g
    residual_rms_m_s2: float | None  # of |f̄_i − b| − g after the fit
    note: str


def group_orientations(accel_means: ArrayLike, weights: ArrayLike, same_orientation_deg: float = 5.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Merge segment means that point within ``same_orientation_deg`` (greedy, in order)."""
    f = np.asarray(accel_means, dtype=float).reshape(-1, 3)
    w = np.asarray(weights, dtype=float)
    groups: list[list[int]] = []
    cos_tol = np.cos(np.deg2rad(same_orientation_deg))
    units = f / np.linalg.norm(f, axis=1, keepdims=True)
    for i in range(f.shape[0]):
        for g in groups:
            if units[g[0]] @ units[i] >= cos_tol:
                g.append(i)
                break
        else:
            groups.append([i])
    means = np.array([np.average(f[g], axis=0, weights=w[g]) for g in groups])
    totals = np.array([w[g].sum() for g in groups])
    return means, totals


def accel_bias(accel_means: ArrayLike, weights: ArrayLike, gravity_m_s2: float = GRAVITY_M_S2,
               same_orientation_deg: float = 5.0, min_spread: float = 0.25) -> AccelBias:
    """Accelerometer bias from rest orientations, when they make it identifiable (module docstring)."""
    f, w = group_orientations(accel_means, weights, same_orientation_deg)
    k = f.shape[0]
    norms = np.linalg.norm(f, axis=1)
    along = float(np.average(norms - gravity_m_s2, weights=w))
    units = f / norms[:, None]
    sv = np.linalg.svd(units, compute_uv=False)
    spread = float(sv[-1] / np.sqrt(k / 3.0)) if k >= 3 else 0.0
    if k < 3 or spread < min_spread:
        what = "one orientation" if k == 1 else f"{k} orientations whose gravity directions do not span 3-D"
        return AccelBias(False, None, k, spread, along, None,
                         f"not identifiable: {what} (only |f| − g = {along:+.4f} m/s² along gravity is seen); "
                         "record at least 3 clearly different orientations (e.g. 6 faces) for a bias")
    b = np.zeros(3)
    sw = np.sqrt(w / w.sum())
    for _ in range(50):
        d = f - b
        dn = np.linalg.norm(d, axis=1)
        r = dn - gravity_m_s2
        jac = -d / dn[:, None]
        step, *_ = np.linalg.lstsq(jac * sw[:, None], -r * sw, rcond=None)
        b = b + step
        if np.max(np.abs(step)) < 1e-12:
            break
    resid = np.linalg.norm(f - b, axis=1) - gravity_m_s2
    rms = float(np.sqrt(np.average(resid**2, weights=w)))
    return AccelBias(True, (float(b[0]), float(b[1]), float(b[2])), k, spread, along, rms,
                     f"fitted from {k} orientations")


@dataclass(frozen=True)
class MagField:
    """Mean field norm (gauss) and inclination (deg, down positive) over the segments, and their spread."""

    norm_gauss: float
    inclination_deg: float
    norm_spread_gauss: float
    inclination_spread_deg: float
    per_segment: tuple[tuple[float, float], ...]  # (norm, inclination) per segment


def mag_field(accel_means: ArrayLike, mag_means: ArrayLike, weights: ArrayLike) -> MagField:
    """Field norm and inclination from each segment's mean field and down direction."""
    f = np.asarray(accel_means, dtype=float).reshape(-1, 3)
    m = np.asarray(mag_means, dtype=float).reshape(-1, 3)
    w = np.asarray(weights, dtype=float)
    down = -f / np.linalg.norm(f, axis=1, keepdims=True)
    norm = np.linalg.norm(m, axis=1)
    incl = np.rad2deg(np.arcsin(np.clip(np.sum(m * down, axis=1) / norm, -1.0, 1.0)))
    return MagField(
        norm_gauss=float(np.average(norm, weights=w)),
        inclination_deg=float(np.average(incl, weights=w)),
        norm_spread_gauss=float(np.ptp(norm)),
        inclination_spread_deg=float(np.ptp(incl)),
        per_segment=tuple((float(a), float(b)) for a, b in zip(norm, incl, strict=True)),
    )
