"""Stationary (rest) segments of an IMU recording, found by sliding-window statistics.

The samples are cut into windows of ``window_s`` (windows never span a time gap).
A window is **at rest** when all of these hold (thresholds are reported):

1. its gyro variance on every axis is at most ``var_factor`` × the *quiet floor* of
   that axis — the ``floor_quantile`` quantile of all windows' variances, but not less
   than the quantization variance (resolution²/12) — and its gyro std at most
   ``gyro_std_max_rad_s`` (an absolute cap, so that a log without any rest does not
   call its quietest flight windows rest);
2. likewise for the accelerometer (``accel_std_max_m_s2``): a vehicle picked up by
   hand or with motors idling vibrates, which raises both variances by orders of
   magnitude;
3. its mean specific-force norm is within ``accel_norm_tol_m_s2`` of gravity (no
   sustained linear acceleration, e.g. carried in a car or a lift);
4. its mean gyro rate is within ``gyro_mean_tol_rad_s`` of the median of the windows
   passing 1–3 (a slow, smooth rotation, e.g. a turntable turning about the vertical,
   has a low variance but a shifted mean).

Consecutive rest windows form a run; ``trim_s`` is cut from both ends (the settling
after the vehicle is put down) and runs shorter than ``min_segment_s`` afterwards are
skipped (and listed). Segments given by hand (:func:`given_segments`) are only split at
gaps and checked for length; the same window test reports how much of them looks at rest.

Arrays: ``t_s`` (N,) seconds, increasing; ``gyro_rad_s``, ``accel_m_s2`` (N, 3), body frame.
Segments are half-open sample index ranges ``[start, stop)`` into these arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationError

DEG = float(np.pi / 180.0)
GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class RestParams:
    """Rest detection settings (SI units). See the module docstring for each test."""

    window_s: float = 1.0
    min_segment_s: float = 10.0
    trim_s: float = 1.0
    floor_quantile: float = 0.05
    var_factor: float = 5.0
    gyro_std_max_rad_s: float = 1.0 * DEG
    accel_std_max_m_s2: float = 0.3
    accel_norm_tol_m_s2: float = 0.5
    gyro_mean_tol_rad_s: float = 0.5 * DEG
    gravity_m_s2: float = GRAVITY_M_S2
    gap_factor: float = 3.0
    gyro_resolution_rad_s: float = 0.0  # quantization step of the gyro values (0: floats)
    accel_resolution_m_s2: float = 0.0

    def __post_init__(self) -> None:
        if not self.window_s > 0 or self.min_segment_s < 0 or self.trim_s < 0:
            raise ValueError("window_s must be > 0, min_segment_s and trim_s >= 0")
        if not 0.0 <= self.floor_quantile <= 1.0 or not self.var_factor > 1.0:
            raise ValueError("floor_quantile must be in [0, 1] and var_factor > 1")


@dataclass(frozen=True)
class Segment:
    """Samples ``[start, stop)``, from ``t_start_s`` to ``t_end_s`` (times of the first and last sample)."""

    start: int
    stop: int
    t_start_s: float
    t_end_s: float
    source: str  # "detected" or "given"
    rest_fraction: float  # share of its windows that pass the rest test

    @property
    def samples(self) -> int:
        return self.stop - self.start

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


@dataclass(frozen=True)
class RestThresholds:
    """The thresholds the window test used (per gyro/accel axis), for the report."""

    window_s: float
    gyro_var_max: tuple[float, float, float]  # (rad/s)²
    accel_var_max: tuple[float, float, float]  # (m/s²)²
    accel_norm_range_m_s2: tuple[float, float]
    gyro_mean_ref_rad_s: tuple[float, float, float] | None
    gyro_mean_tol_rad_s: float


@dataclass(frozen=True, eq=False)
class WindowStats:
    """Per-window statistics: index ranges (W,), mid times (W,), variances and means (W, 3)."""

    start: NDArray[np.int64]
    stop: NDArray[np.int64]
    t_mid_s: NDArray[np.float64]
    gyro_var: NDArray[np.float64]
    gyro_mean: NDArray[np.float64]
    accel_var: NDArray[np.float64]
    accel_norm: NDArray[np.float64]
    block: NDArray[np.int64]  # index of the gap-free block the window lies in

    def __len__(self) -> int:
        return int(self.start.size)


@dataclass(frozen=True, eq=False)
class RestSearch:
    """Result of the rest search: the segments, the thresholds, and each window's verdict."""

    segments: tuple[Segment, ...]
    thresholds: RestThresholds
    windows: WindowStats
    at_rest: NDArray[np.bool_]  # (W,)
    failed: dict[str, int]  # windows failing each test
    skipped_short: tuple[tuple[float, float], ...]  # rest runs too short after trimming (t0, t1)


def blocks(t_s: ArrayLike, gap_factor: float = 3.0) -> list[tuple[int, int]]:
    """Index ranges [start, stop) of gap-free stretches (a step over gap_factor × the median step ends one)."""
    t = np.asarray(t_s, dtype=float)
    if t.size < 2:
        return [(0, int(t.size))] if t.size else []
    dt = np.diff(t)
    typical = float(np.median(dt))
    cuts = np.flatnonzero(dt > gap_factor * typical) + 1
    edges = np.concatenate(([0], cuts, [t.size]))
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def window_stats(t_s: ArrayLike, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, p: RestParams) -> WindowStats:
    """Non-overlapping windows of ``p.window_s`` inside each gap-free block."""
    t = np.asarray(t_s, dtype=float)
    gyro = np.asarray(gyro_rad_s, dtype=float)
    accel = np.asarray(accel_m_s2, dtype=float)
    if t.size < 2:
        raise CalibrationError("too few samples to look for rest")
    rate = 1.0 / float(np.median(np.diff(t)))
    w = max(2, int(round(p.window_s * rate)))
    starts, gv, gm, av, an, bl = [], [], [], [], [], []
    for block, (a, b) in enumerate(blocks(t, p.gap_factor)):
        k = (b - a) // w
        if k == 0:
            continue
        g = gyro[a:a + k * w].reshape(k, w, 3)
        f = accel[a:a + k * w].reshape(k, w, 3)
        starts.append(a + w * np.arange(k))
        gv.append(g.var(axis=1))
        gm.append(g.mean(axis=1))
        av.append(f.var(axis=1))
        an.append(np.linalg.norm(f.mean(axis=1), axis=1))
        bl.append(np.full(k, block))
    if not starts:
        raise CalibrationError(f"no gap-free stretch of {p.window_s:g} s in the data")
    start = np.concatenate(starts).astype(np.int64)
    stop = start + w
    return WindowStats(start, stop, 0.5 * (t[start] + t[stop - 1]), np.concatenate(gv), np.concatenate(gm),
                       np.concatenate(av), np.concatenate(an), np.concatenate(bl).astype(np.int64))


def classify_windows(ws: WindowStats, p: RestParams) -> tuple[NDArray[np.bool_], RestThresholds, dict[str, int]]:
    """The window test of the module docstring: (at rest (W,), thresholds, failures per test)."""
    q_g = p.gyro_resolution_rad_s**2 / 12.0
    q_a = p.accel_resolution_m_s2**2 / 12.0
    floor_g = np.maximum(np.quantile(ws.gyro_var, p.floor_quantile, axis=0), q_g)
    floor_a = np.maximum(np.quantile(ws.accel_var, p.floor_quantile, axis=0), q_a)
    gyro_max = np.minimum(p.var_factor * floor_g, p.gyro_std_max_rad_s**2)
    accel_max = np.minimum(p.var_factor * floor_a, p.accel_std_max_m_s2**2)
    ok_gyro = np.all(ws.gyro_var <= gyro_max, axis=1)
    ok_accel = np.all(ws.accel_var <= accel_max, axis=1)
    lo, hi = p.gravity_m_s2 - p.accel_norm_tol_m_s2, p.gravity_m_s2 + p.accel_norm_tol_m_s2
    ok_norm = (ws.accel_norm >= lo) & (ws.accel_norm <= hi)
    quiet = ok_gyro & ok_accel & ok_norm
    ref = None
    ok_mean = np.ones(len(ws), dtype=bool)
    if quiet.any():
        ref_arr = np.median(ws.gyro_mean[quiet], axis=0)
        ref = tuple(float(v) for v in ref_arr)
        ok_mean = np.all(np.abs(ws.gyro_mean - ref_arr) <= p.gyro_mean_tol_rad_s, axis=1)
    at_rest = quiet & ok_mean
    thresholds = RestThresholds(
        window_s=p.window_s,
        gyro_var_max=tuple(float(v) for v in gyro_max),  # type: ignore[arg-type]
        accel_var_max=tuple(float(v) for v in accel_max),  # type: ignore[arg-type]
        accel_norm_range_m_s2=(lo, hi),
        gyro_mean_ref_rad_s=ref,  # type: ignore[arg-type]
        gyro_mean_tol_rad_s=p.gyro_mean_tol_rad_s,
    )
    failed = {
        "gyro_variance": int(np.count_nonzero(~ok_gyro)),
        "accel_variance": int(np.count_nonzero(~ok_accel)),
        "accel_norm": int(np.count_nonzero(~ok_norm)),
        "gyro_mean": int(np.count_nonzero(quiet & ~ok_mean)),
    }
    return at_rest, thresholds, failed


def _rest_fraction(ws: WindowStats, at_rest: NDArray[np.bool_], start: int, stop: int) -> float:
    inside = (ws.start >= start) & (ws.stop <= stop)
    return float(at_rest[inside].mean()) if inside.any() else float("nan")


def find_rest(t_s: ArrayLike, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike,
              params: RestParams | None = None) -> RestSearch:
    """Find the rest segments (module docstring). Raises nothing when none is found: check ``segments``."""
    p = params or RestParams()
    t = np.asarray(t_s, dtype=float)
    ws = window_stats(t, gyro_rad_s, accel_m_s2, p)
    at_rest, thresholds, failed = classify_windows(ws, p)
    rate = 1.0 / float(np.median(np.diff(t)))
    trim = int(round(p.trim_s * rate))
    segments, skipped = [], []
    # Runs of consecutive rest windows within one gap-free block.
    k = 0
    n = len(ws)
    while k < n:
        if not at_rest[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and at_rest[j + 1] and ws.block[j + 1] == ws.block[j]:
            j += 1
        a, b = int(ws.start[k]) + trim, int(ws.stop[j]) - trim
        if b - a >= 2 and t[b - 1] - t[a] >= p.min_segment_s:
            segments.append(Segment(a, b, float(t[a]), float(t[b - 1]), "detected", 1.0))
        else:
            skipped.append((float(t[ws.start[k]]), float(t[ws.stop[j] - 1])))
        k = j + 1
    return RestSearch(tuple(segments), thresholds, ws, at_rest, failed, tuple(skipped))


def given_segments(t_s: ArrayLike, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike,
                   ranges: list[tuple[float, float]], params: RestParams | None = None) -> RestSearch:
    """Segments from ``(start_s, end_s)`` ranges on the ``t_s`` axis, split at gaps.

    Raises :class:`CalibrationError` for an empty or reversed range, a range outside the
    data, or a piece shorter than ``min_segment_s``.
    """
    p = params or RestParams()
    t = np.asarray(t_s, dtype=float)
    ws = window_stats(t, gyro_rad_s, accel_m_s2, p)
    at_rest, thresholds, failed = classify_windows(ws, p)
    gap_blocks = blocks(t, p.gap_factor)
    segments = []
    for t0, t1 in ranges:
        if not (np.isfinite(t0) and np.isfinite(t1)) or t1 <= t0:
            raise CalibrationError(f"segment {t0:g}:{t1:g}: END must be after START")
        if t1 < t[0] or t0 > t[-1]:
            raise CalibrationError(f"segment {t0:g}:{t1:g} s lies outside the data ({t[0]:.2f} to {t[-1]:.2f} s)")
        a = int(np.searchsorted(t, t0, side="left"))
        b = int(np.searchsorted(t, t1, side="right"))
        for ba, bb in gap_blocks:
            lo, hi = max(a, ba), min(b, bb)
            if hi - lo < 1:
                continue
            length = t[hi - 1] - t[lo]
            if hi - lo < 2 or length < p.min_segment_s:
                raise CalibrationError(
                    f"segment {t0:g}:{t1:g} s holds a gap-free piece of only {length:.2f} s "
                    f"(at least {p.min_segment_s:g} s needed)")
            segments.append(Segment(lo, hi, float(t[lo]), float(t[hi - 1]), "given",
                                    _rest_fraction(ws, at_rest, lo, hi)))
    segments.sort(key=lambda s: s.start)
    for s0, s1 in zip(segments[:-1], segments[1:], strict=False):
        if s1.start < s0.stop:
            raise CalibrationError(f"segments {s0.t_start_s:g}–{s0.t_end_s:g} s and {s1.t_start_s:g}–"
                                   f"{s1.t_end_s:g} s overlap")
    return RestSearch(tuple(segments), thresholds, ws, at_rest, failed, ())
