"""Deterministic parts of one gyro axis at rest: the constant (bias), a polynomial trend, periodic lines.

Paper §2: before the AR model is fitted, "the constant term, the trend term and the
periodic terms" are removed. Over all segments of one axis (times ``t_s`` in seconds,
absolute, so that a drift or a fan keeps its phase across segments) the model is

    y(t) = b + Σ_{d=1..D} c_d (t − t̄)^d + Σ_j [a_j cos 2πf_j t + s_j sin 2πf_j t] + e(t)

fitted jointly by linear least squares, t̄ the mean sample time, so ``bias`` b is the
level at t̄ (the mean level of the data when there is no line).

**Periodic lines** (a fan, motor idle, a temperature cycle, mains pick-up) are found in
the Welch PSD of the bias- and trend-free data, averaged over the segments (Hann
window, ``nperseg`` a power of two at most a quarter of the shortest segment, so at
least ~7 averages): a local maximum standing ``line_threshold_db`` above the running
median of the PSD (the smooth background, ``median_bins`` wide) is a candidate. Each
candidate's frequency is refined on the whole span with a zoomed DFT (chirp-z,
resolution 1/(10·span)) and kept only if the fitted sinusoid explains at least
``min_coherent_share`` of the peak's excess power — a narrowband *random* process (a
lightly damped AR resonance) has no coherent phase over the span and stays in e(t) for
the AR model. Cycles slower than the Welch resolution are part of the trend: raise
``trend_degree`` for them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage, signal

from calib.errors import CalibrationError


@dataclass(frozen=True)
class DetrendParams:
    """Trend and line settings: polynomial degree D, line threshold (dB over background), …"""

    trend_degree: int = 1
    line_threshold_db: float = 10.0
    max_lines: int = 6
    median_bins: int = 0  # 0: about 1/32 of the PSD's bins, at least 15
    min_coherent_share: float = 0.5
    max_nperseg: int = 16384


@dataclass(frozen=True)
class Line:
    """A removed sinusoid: frequency (Hz), amplitude (input units), phase (rad, of cos at t = 0), and
    how far its PSD peak stood over the background (dB)."""

    freq_hz: float
    amplitude: float
    phase_rad: float
    peak_db: float


@dataclass(frozen=True, eq=False)
class Cleaned:
    """The deterministic fit of one axis and the residual per segment (each (N_i,))."""

    bias: float
    t_ref_s: float
    trend: tuple[float, ...]  # c_1 … c_D, units/s^d
    lines: tuple[Line, ...]
    rejected_lines: tuple[tuple[float, str], ...]  # (Hz, why)
    residual: tuple[NDArray[np.float64], ...]
    var_raw: float
    var_after_trend: float
    var_after_lines: float
    psd_freq_hz: NDArray[np.float64]
    psd_before: NDArray[np.float64]  # bias/trend removed, lines still in
    psd_after: NDArray[np.float64]  # the residual
    psd_background: NDArray[np.float64]
    line_threshold_db: float


def welch_nperseg(lengths: list[int], max_nperseg: int = 16384) -> int:
    """Welch segment length: the largest power of two ≤ shortest/4 (≥ 16), capped."""
    n = max(16, min(lengths) // 4)
    return int(min(max_nperseg, 2 ** int(np.floor(np.log2(n)))))


def mean_psd(segments: list[NDArray[np.float64]], rate_hz: float, nperseg: int
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One-sided Welch PSD (units²/Hz) averaged over segments, weighted by their lengths."""
    total = None
    weight = 0
    freq = None
    for s in segments:
        if s.size < nperseg:
            continue
        freq, p = signal.welch(s, fs=rate_hz, window="hann", nperseg=nperseg, detrend=False)
        total = p * s.size if total is None else total + p * s.size
        weight += s.size
    if total is None:
        raise CalibrationError("segments too short for a spectrum")
    return freq, total / weight


def _design(t: NDArray[np.float64], t_ref: float, scale: float, degree: int,
            freqs: list[float]) -> NDArray[np.float64]:
    u = (t - t_ref) / scale
    cols = [np.ones_like(t)] + [u**d for d in range(1, degree + 1)]
    for f in freqs:
        w = 2.0 * np.pi * f * t
        cols += [np.cos(w), np.sin(w)]
    return np.column_stack(cols)


def _refine(t: NDArray[np.float64], r: NDArray[np.float64], rate_hz: float, f0: float, df: float) -> float:
    """Frequency of the strongest sinusoid in [f0 − df, f0 + df] over the whole span (zoomed DFT)."""
    k = np.round((t - t[0]) * rate_hz).astype(np.int64)
    grid = np.zeros(int(k[-1]) + 1)
    grid[k] = r
    span_s = grid.size / rate_hz
    lo, hi = max(f0 - df, 1e-9), min(f0 + df, rate_hz / 2.0)
    m = int(min(50000, max(64, np.ceil((hi - lo) * 10.0 * span_s) + 1)))
    spec = np.abs(signal.zoom_fft(grid, [lo, hi], m=m, fs=rate_hz, endpoint=True)) ** 2
    i = int(np.argmax(spec))
    step = (hi - lo) / (m - 1)
    f = lo + i * step
    if 0 < i < m - 1:  # parabolic interpolation of the peak
        a, b, c = spec[i - 1], spec[i], spec[i + 1]
        den = a - 2.0 * b + c
        if den < 0:
            f += 0.5 * (a - c) / den * step
    # Back to absolute time: the grid starts at t[0]; a frequency does not depend on it.
    return float(f)


def clean_axis(t_segments: list[ArrayLike], y_segments: list[ArrayLike], rate_hz: float,
               params: DetrendParams | None = None) -> Cleaned:
    """Remove bias, trend and periodic lines from one axis (module docstring).

    ``t_segments``: sample times (s) per segment; ``y_segments``: values per segment.
    """
    p = params or DetrendParams()
    ts = [np.asarray(t, dtype=float) for t in t_segments]
    ys = [np.asarray(y, dtype=float) for y in y_segments]
    lengths = [y.size for y in ys]
    t = np.concatenate(ts)
    y = np.concatenate(ys)
    if not np.all(np.isfinite(y)):
        raise CalibrationError("non-finite gyro values in the segments")
    t_ref = float(t.mean())
    scale = max(float(np.max(np.abs(t - t_ref))), 1e-9)
    bounds = np.cumsum([0] + lengths)

    def fit(freqs: list[float]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        d = _design(t, t_ref, scale, p.trend_degree, freqs)
        coef, *_ = np.linalg.lstsq(d, y, rcond=None)
        return coef, y - d @ coef

    def split(r: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        return [r[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]

    coef0, r0 = fit([])
    nperseg = welch_nperseg(lengths, p.max_nperseg)
    freq, psd0 = mean_psd(split(r0), rate_hz, nperseg)
    kernel = p.median_bins or max(15, (freq.size // 32) | 1)
    background = ndimage.median_filter(psd0, size=kernel, mode="nearest")
    ratio = psd0 / np.maximum(background, np.finfo(float).tiny)
    threshold = 10.0 ** (p.line_threshold_db / 10.0)
    peaks, _ = signal.find_peaks(ratio, height=threshold, distance=4)
    peaks = peaks[(peaks >= 3) & (peaks < freq.size - 1)]
    peaks = peaks[np.argsort(ratio[peaks])[::-1]][: p.max_lines]
    df = float(freq[1] - freq[0])
    candidates = []
    for i in peaks.tolist():
        excess = float(np.sum(np.clip(psd0[i - 3:i + 4] - background[i - 3:i + 4], 0.0, None)) * df)
        candidates.append((float(freq[i]), float(10.0 * np.log10(ratio[i])), excess))
    freqs: list[float] = []
    kept: list[tuple[float, float, float]] = []
    rejected: list[tuple[float, str]] = []
    residual = r0
    for f0, db, excess in candidates:
        f = _refine(t, residual, rate_hz, f0, 1.5 * df)
        if any(abs(f - g) < df for g in freqs):
            rejected.append((f, "duplicate of a kept line"))
            continue
        trial, r_trial = fit(freqs + [f])
        a, s = trial[-2], trial[-1]
        share = 0.5 * (a * a + s * s) / excess if excess > 0 else 0.0
        if share < p.min_coherent_share:
            rejected.append((f, f"not coherent: the sinusoid explains {100 * share:.0f}% of the peak's power"))
            continue
        freqs.append(f)
        kept.append((f, db, excess))
        residual = r_trial
    coef, residual = fit(freqs)
    lines = []
    for j, (f, db, _) in enumerate(kept):
        a, s = coef[1 + p.trend_degree + 2 * j], coef[2 + p.trend_degree + 2 * j]
        lines.append(Line(f, float(np.hypot(a, s)), float(np.arctan2(-s, a)), db))
    _, psd1 = mean_psd(split(residual), rate_hz, nperseg)
    trend = tuple(float(coef[d] / scale**d) for d in range(1, p.trend_degree + 1))
    return Cleaned(
        bias=float(coef[0]),
        t_ref_s=t_ref,
        trend=trend,
        lines=tuple(lines),
        rejected_lines=tuple(rejected),
        residual=tuple(split(residual)),
        var_raw=float(np.var(y)),
        var_after_trend=float(np.var(r0)),
        var_after_lines=float(np.var(residual)),
        psd_freq_hz=freq,
        psd_before=psd0,
        psd_after=psd1,
        psd_background=background,
        line_threshold_db=p.line_threshold_db,
    )
