"""``replay --plot FILE.png``: our attitude against the vehicle's, raw against filtered gyro
rates, and the gyro bias estimate, over log time — in aided mode also the velocity, the
accelerometer bias and the receiver's innovations (:class:`PlotSink`, from a decimated copy of the
streamed series). matplotlib (the ``plot`` extra) is imported only here, lazily, with the
non-interactive Agg backend: nothing is shown."""

from __future__ import annotations

import os

import numpy as np

from bridge.errors import ConfigError, MavattError
from bridge.logs.outfile import remove_partial
from bridge.replay.chunks import EstimateChunk, ReferenceChunk, StreamInfo
from estimator import aided
from estimator import quaternion as quat

AXES = ("roll", "pitch", "yaw")
MAX_POINTS = 8000  # per curve: a ~1000-pixel-wide panel shows no more, and long logs plot fast
RATE_AXES = ("p (x)", "q (y)", "r (z)")


def load_pyplot():
    try:
        import matplotlib
    except ImportError as exc:
        raise ConfigError("--plot needs matplotlib: install mavatt[plot]") from exc
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


class Decimated:
    """Every ``step``-th row of a stream (by position in the whole stream), in bounded memory:
    when more than 2 × MAX_POINTS rows are kept, every other one is dropped and ``step`` doubles."""

    def __init__(self) -> None:
        self.step = 1
        self.seen = 0
        self._index: list[np.ndarray] = []  # positions in the stream of the kept rows
        self._parts: list[tuple[np.ndarray, ...]] = []

    def add(self, *columns: np.ndarray) -> None:
        """Rows (first axis) of ``columns``, the next ones of the stream."""
        n = len(columns[0])
        first = -self.seen % self.step  # of the chunk's rows at positions multiple of step
        pick = np.arange(first, n, self.step)
        self._index.append(self.seen + pick)
        self._parts.append(tuple(np.asarray(c)[pick] for c in columns))
        self.seen += n
        while sum(i.size for i in self._index) > 2 * MAX_POINTS:
            self.step *= 2
            keep = [i % self.step == 0 for i in self._index]
            self._index = [i[k] for i, k in zip(self._index, keep, strict=True)]
            self._parts = [tuple(c[k] for c in part) for part, k in zip(self._parts, keep, strict=True)]
        if len(self._parts) > 64:  # few, larger pieces
            self._index, self._parts = [np.concatenate(self._index)], [self._columns()]

    def _columns(self) -> tuple[np.ndarray, ...]:
        return tuple(np.concatenate(c) for c in zip(*self._parts, strict=True))

    def columns(self) -> tuple[np.ndarray, ...] | None:
        """The kept rows, at most MAX_POINTS of them (evenly thinned), or None when none."""
        if not self._parts or not sum(i.size for i in self._index):
            return None
        cols = self._columns()
        step = max(1, -(-cols[0].shape[0] // MAX_POINTS))
        return tuple(c[::step] for c in cols)


class PlotSink:
    """``--plot FILE.png``: a 3-row × 3-column figure (format by extension, PNG recommended) of
    our attitude against the vehicle's (and the truth), raw and filtered gyro rates, and the
    gyro bias estimate. Time axis: seconds from the first accepted sample (boot time).

    The series are kept decimated as they stream (at most 2 × MAX_POINTS rows each); the
    figure is drawn at ``close`` with the summary in its title. matplotlib is imported when
    the sink is made, so a missing matplotlib fails before the replay.
    """

    def __init__(self, path: str | os.PathLike[str], *, dpi: int = 80) -> None:
        self.path = os.fspath(path)
        self.dpi = dpi
        load_pyplot()
        self._samples = Decimated()
        self._nav = Decimated()  # aided mode: t, velocity, accelerometer bias, status
        self._fixes = Decimated()  # aided mode: t, verdict, innovations of each fix taken
        self._smoothed = Decimated()  # --smooth: t, the smoothed q_nb
        self._refs: dict[str, Decimated] = {}

    def start(self, info: StreamInfo) -> None:
        pass

    def estimates(self, chunk: EstimateChunk) -> None:
        if len(chunk):
            sigma = chunk.sigma_rad if chunk.sigma_rad is not None else np.full((len(chunk), 3), np.nan)
            self._samples.add(chunk.t_usec, chunk.q_nb, chunk.gyro_rad_s, chunk.rate_rad_s, chunk.bias_rad_s, sigma)
            if chunk.smoothed_q_nb is not None:
                self._smoothed.add(chunk.t_usec, chunk.smoothed_q_nb)
            if chunk.aided:
                self._nav.add(chunk.t_usec, chunk.vel_n_m_s, chunk.accel_bias_m_s2, chunk.aided_status)
                taken = chunk.gnss_verdict >= 0
                if taken.any():
                    self._fixes.add(chunk.t_usec[taken], chunk.gnss_verdict[taken], chunk.gnss_innovation[taken])

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        if len(chunk.t_usec):
            self._refs.setdefault(name, Decimated()).add(np.asarray(chunk.t_usec), np.asarray(chunk.q_nb))

    def close(self, summary: dict | None) -> None:
        if summary is None:
            return
        samples = self._samples.columns()
        refs = {name: self._refs[name].columns() if name in self._refs else None for name in ("vehicle", "truth")}
        draw(self.path, samples, refs, summary, dpi=self.dpi, nav=self._nav.columns(), fixes=self._fixes.columns(),
             smoothed=self._smoothed.columns())


def draw(path: str, samples: tuple[np.ndarray, ...] | None, refs: dict[str, tuple[np.ndarray, ...] | None],
         summary: dict, *, dpi: int = 80, nav: tuple[np.ndarray, ...] | None = None,
         fixes: tuple[np.ndarray, ...] | None = None, smoothed: tuple[np.ndarray, ...] | None = None) -> None:
    """Draw and save the figure. ``samples``: (t µs, q_nb, gyro, rate, bias rad/s, the attitude's
    1σ rad (NaN: none) — a ±2σ band around the estimate) rows or None;
    ``refs``: "vehicle" and "truth" (t µs, q_nb) rows or None; aided mode: ``nav`` (t µs, velocity
    NED m/s, accelerometer bias m/s², status (estimator.aided.status)) and ``fixes`` (t µs,
    verdict, innovations (6,)) rows: a fourth row of panels, and the lapses (GNSS aiding lost,
    the magnetometer disturbed or rejected) shaded behind the attitude; --smooth: ``smoothed`` (t µs,
    q_nb) rows, drawn over the attitude and labelled non-causal."""
    plt = load_pyplot()
    if samples is None:
        samples = (np.zeros(0, np.int64), np.zeros((0, 4)), *(np.zeros((0, 3)),) * 4)
    t, q, gyro, rate, bias, sigma = samples
    t0 = int(t[0]) if t.size else 0
    t_s = (t - t0) * 1e-6
    ours = np.rad2deg(np.column_stack(quat.to_euler(q))) if t.size else np.zeros((0, 3))
    rows = 4 if nav is not None else 3
    fig, ax = plt.subplots(rows, 3, figsize=(12, 2.5 * rows), sharex=True, layout="constrained")
    tracks = [("vehicle ATTITUDE", refs.get("vehicle"), "C1"), ("truth", refs.get("truth"), "C2")]
    for j, name in enumerate(AXES):
        a = ax[0, j]
        a.plot(t_s, ours[:, j], lw=1.0, color="C0", label="mavatt")
        if np.isfinite(sigma[:, j]).any():
            two = 2.0 * np.rad2deg(sigma[:, j])
            a.fill_between(t_s, ours[:, j] - two, ours[:, j] + two, color="C0", alpha=0.25, lw=0,
                           label="±2σ (the filter's)")
        if smoothed is not None:
            s_t, s_q = smoothed
            a.plot((s_t - t0) * 1e-6, np.rad2deg(quat.to_euler(s_q)[j]), lw=0.9, color="C3",
                   label="mavatt smoothed (non-causal)")
        for label, track, color in tracks:
            if track is not None:
                ref_t, ref_q = track
                ref = np.rad2deg(np.column_stack(quat.to_euler(ref_q)))
                a.plot((ref_t - t0) * 1e-6, ref[:, j], lw=0.8, ls="--", color=color, label=label)
        a.set_title(f"{name} (deg)")
        a.grid(alpha=0.3)
    if nav is not None:
        _shade_lapses(ax[0], (nav[0] - t0) * 1e-6, nav[3])
    ax[0, 0].legend(loc="best", fontsize="small")
    for j, name in enumerate(RATE_AXES):
        a = ax[1, j]
        a.plot(t_s, np.rad2deg(gyro[:, j]), lw=0.5, color="0.6", label="raw gyro")
        a.plot(t_s, np.rad2deg(rate[:, j]), lw=0.8, color="C0", label="filtered")
        a.set_title(f"rate {name} (deg/s)")
        a.grid(alpha=0.3)
        b = ax[2, j]
        b.plot(t_s, np.rad2deg(bias[:, j]), lw=1.0, color="C3")
        b.set_title(f"gyro bias {name[0]} (deg/s)")
        b.set_xlabel("time (s)")
        b.grid(alpha=0.3)
    ax[1, 0].legend(loc="best", fontsize="small")
    if nav is not None:
        _draw_navigation(ax[3], nav, fixes, t0)
    s = summary
    fig.suptitle(f"{os.path.basename(str(s.get('input', '')))}: {s.get('mode')} mode, "
                 f"{str(s.get('imu', '')).upper()} {s.get('rate_hz')} Hz", fontsize="medium")
    try:
        fig.savefig(path, dpi=dpi)
    except OSError as exc:
        remove_partial(os.fspath(path))
        raise MavattError(f"cannot write {os.fspath(path)}: {exc.strerror or exc}") from exc
    finally:
        plt.close(fig)


def spans(t_s: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """The (start, end) times of each stretch of consecutive samples with ``on``."""
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(t_s[a]), float(t_s[b])) for a, b in zip(starts, ends, strict=True)]


def _shade_lapses(ax, t_s: np.ndarray, status: np.ndarray) -> None:
    """Behind the attitude panels: where the receiver stopped aiding after it had begun, where the
    magnetometer was found disturbed or rejected, and where nothing measured the heading."""
    found = aided.lapses(status)
    shaded = ((found.gnss_lost, "C1", "GNSS aiding lost"),
              (found.magnetometer_disturbed | found.magnetometer_rejected, "0.5", "magnetometer disturbed or rejected"),
              (found.heading_unobservable, "C4", "heading unobservable"))
    for on, color, label in shaded:
        for k, (a, b) in enumerate(spans(t_s, on)):
            for j, panel in enumerate(ax):
                panel.axvspan(a, b, color=color, alpha=0.15, lw=0, label=label if j == 0 and k == 0 else None)


def _draw_navigation(ax, nav: tuple[np.ndarray, ...], fixes: tuple[np.ndarray, ...] | None, t0: int) -> None:
    """Aided mode's panels: velocity NED, accelerometer bias, and each fix's position innovation
    (used fixes as dots, gated ones as crosses)."""
    t, vel, ba, _ = nav
    t_s = (t - t0) * 1e-6
    for k, (axis, color) in enumerate(zip("NED", ("C0", "C1", "C2"), strict=True)):
        ax[0].plot(t_s, vel[:, k], lw=0.8, color=color, label=f"v {axis}")
        ax[1].plot(t_s, ba[:, k], lw=0.8, color=color, label="xyz"[k])
    ax[0].set_title("velocity (m/s, NED)")
    ax[1].set_title("accelerometer bias (m/s²)")
    ax[2].set_title("GNSS position innovation (m, NED)")
    if fixes is not None:
        ft, verdict, innov = fixes
        f_s = (ft - t0) * 1e-6
        gated = (verdict == 1) | (verdict == 2)
        for k, (axis, color) in enumerate(zip("NED", ("C0", "C1", "C2"), strict=True)):
            ax[2].plot(f_s[~gated], innov[~gated, k], ".", ms=2, color=color, label=axis)
            ax[2].plot(f_s[gated], innov[gated, k], "x", ms=4, color=color)
    for a in ax:
        a.grid(alpha=0.3)
        a.set_xlabel("time (s)")
        if a.get_legend_handles_labels()[0]:  # no fix taken: no innovation curves
            a.legend(loc="best", fontsize="small")
