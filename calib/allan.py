"""Allan deviation of a rate signal, and the noise terms read off it (IEEE Std 952/1431 style).

For rate samples y_k at ``rate_hz`` (τ₀ = 1/rate_hz), the angle is x_k = τ₀·Σ_{i<k} y_i
(x_0 = 0) and the *overlapping* Allan variance at τ = m·τ₀ is

    σ²(τ) = Σ_k (x_{k+2m} − 2x_{k+m} + x_k)² / (2 τ² (N − 2m + 1))          (N samples)

i.e. half the mean squared difference of adjacent τ-averages, over every start k.
Several segments pool their sums and counts (no difference spans two segments).

Closed forms used for the read-off and tested: white rate noise of per-sample std σ
gives σ(τ) = N/√τ with N = σ/√rate_hz (the angle random walk coefficient, rad/√s,
i.e. rad/s/√Hz); a bias wandering as flicker noise gives a flat floor σ = B·√(2 ln 2/π)
≈ 0.664·B (B the bias instability, rad/s); a rate ramp R gives σ = R·τ/√2.

Read-off (:func:`read_off`):

* **ARW**: where the curve follows the −½ slope (local log–log slope within
  ``slope_tol`` of −½), N is the median of σ(τ)·√τ over those τ — the value of the
  −½ line at τ = 1 s. None when no such stretch exists.
* **Bias instability**: B = min σ(τ) / 0.664, at the τ of the minimum. When the
  minimum is the curve's last point (the curve still falls at the longest τ the
  data allow), B is only an upper bound (``bias_instability_is_bound``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FLICKER_FLOOR = float(np.sqrt(2.0 * np.log(2.0) / np.pi))  # σ_min = 0.664·B for flicker noise
RAD_TO_DEG = float(np.rad2deg(1.0))


@dataclass(frozen=True, eq=False)
class AllanCurve:
    """Overlapping Allan deviation: τ (s), σ(τ) (input units, e.g. rad/s), and the number of terms."""

    tau_s: NDArray[np.float64]
    adev: NDArray[np.float64]
    n_terms: NDArray[np.int64]


@dataclass(frozen=True)
class AllanReadOff:
    """Noise terms read off an Allan curve (see module docstring). Rad-based SI; helpers give °."""

    arw_rad_sqrt_s: float | None  # N, rad/√s (= rad/s/√Hz)
    arw_tau_range_s: tuple[float, float] | None
    bias_instability_rad_s: float
    bias_instability_tau_s: float
    bias_instability_is_bound: bool

    @property
    def arw_deg_sqrt_h(self) -> float | None:
        return None if self.arw_rad_sqrt_s is None else self.arw_rad_sqrt_s * RAD_TO_DEG * 60.0

    @property
    def bias_instability_deg_h(self) -> float:
        return self.bias_instability_rad_s * RAD_TO_DEG * 3600.0


def default_factors(n_max: int, per_decade: int = 10) -> NDArray[np.int64]:
    """Averaging factors m = 1 … n_max // 4, log-spaced (``per_decade`` per decade), unique."""
    top = max(1, n_max // 4)
    m = np.unique(np.round(np.logspace(0.0, np.log10(top), max(2, int(np.log10(top) * per_decade) + 1))))
    return m.astype(np.int64)


def allan_deviation(
    segments: list[ArrayLike], rate_hz: float, factors: ArrayLike | None = None
) -> AllanCurve:
    """Overlapping Allan deviation of rate segments (each (N_i,)) sampled at ``rate_hz``.

    ``factors``: averaging factors m (τ = m / rate_hz); default :func:`default_factors` of the
    longest segment. Factors no segment is long enough for (2m ≥ N) are left out.
    """
    if not rate_hz > 0:
        raise ValueError("rate_hz must be positive")
    tau0 = 1.0 / rate_hz
    segs = [np.asarray(s, dtype=float) for s in segments if np.asarray(s).size >= 3]
    if not segs:
        raise ValueError("Allan deviation needs a segment of at least 3 samples")
    n_max = max(s.size for s in segs)
    m_all = default_factors(n_max) if factors is None else np.unique(np.asarray(factors, dtype=np.int64))
    # Remove each segment's mean: it does not change σ(τ) and keeps the cumulative sums small.
    phases = [np.concatenate(([0.0], np.cumsum(s - s.mean()))) * tau0 for s in segs]
    taus, adevs, counts = [], [], []
    for m in m_all.tolist():
        if m < 1:
            continue
        total, count = 0.0, 0
        for x in phases:
            n = x.size - 1
            if 2 * m >= n + 1:
                continue
            d = x[2 * m:] - 2.0 * x[m:-m] + x[:-2 * m]
            total += float(d @ d)
            count += d.size
        if count == 0:
            continue
        tau = m * tau0
        taus.append(tau)
        adevs.append(np.sqrt(total / (2.0 * tau * tau * count)))
        counts.append(count)
    return AllanCurve(np.array(taus), np.array(adevs), np.array(counts, dtype=np.int64))


def read_off(curve: AllanCurve, slope_tol: float = 0.1) -> AllanReadOff:
    """Angle random walk and bias instability from an Allan curve (module docstring)."""
    tau, adev = curve.tau_s, curve.adev
    if tau.size == 0:
        raise ValueError("empty Allan curve")
    arw = None
    arw_range = None
    if tau.size >= 2:
        lt, la = np.log(tau), np.log(adev)
        slope = np.gradient(la, lt)
        on_line = np.abs(slope + 0.5) <= slope_tol
        if on_line.any():
            arw = float(np.median(adev[on_line] * np.sqrt(tau[on_line])))
            arw_range = (float(tau[on_line].min()), float(tau[on_line].max()))
    k = int(np.argmin(adev))
    return AllanReadOff(
        arw_rad_sqrt_s=arw,
        arw_tau_range_s=arw_range,
        bias_instability_rad_s=float(adev[k] / FLICKER_FLOOR),
        bias_instability_tau_s=float(tau[k]),
        bias_instability_is_bound=k == tau.size - 1,
    )
