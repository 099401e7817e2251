"""``replay --plot FILE.png``: our attitude against the vehicle's, raw against filtered gyro
rates, and the gyro bias estimate, over log time. matplotlib (the ``plot`` extra) is imported
only here, lazily, with the non-interactive Agg backend: nothing is shown."""

from __future__ import annotations

import os

import numpy as np

from bridge.errors import ConfigError, MavattError
from estimator import quaternion as quat

AXES = ("roll", "pitch", "yaw")
MAX_POINTS = 8000  # per curve: a ~1000-pixel-wide panel shows no more, and long logs plot fast
RATE_AXES = ("p (x)", "q (y)", "r (z)")


def _matplotlib():
    try:
        import matplotlib
    except ImportError as exc:
        raise ConfigError("--plot needs matplotlib: install mavatt[plot]") from exc
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_replay(path: str | os.PathLike[str], result, *, dpi: int = 80) -> None:
    """Write a 3-row × 3-column figure of ``result`` (a :class:`bridge.replay.ReplayResult`)
    to ``path`` (format by extension, PNG recommended). Time axis: seconds from the first
    accepted sample (boot time)."""
    plt = _matplotlib()
    t0 = int(result.t_usec[0]) if result.t_usec.size else 0
    step = max(1, -(-result.t_usec.size // MAX_POINTS))
    t_s = (result.t_usec[::step] - t0) * 1e-6
    ours = np.rad2deg(np.column_stack(quat.to_euler(result.q_nb[::step])))
    fig, ax = plt.subplots(3, 3, figsize=(12, 7.5), sharex=True, layout="constrained")
    refs = [("vehicle ATTITUDE", result.vehicle, "C1"), ("truth", result.truth, "C2")]
    for j, name in enumerate(AXES):
        a = ax[0, j]
        a.plot(t_s, ours[:, j], lw=1.0, color="C0", label="mavatt")
        for label, track, color in refs:
            if track is not None and track.t_usec:
                ref_step = max(1, -(-len(track.t_usec) // MAX_POINTS))
                ref = np.rad2deg(np.column_stack(quat.to_euler(np.asarray(track.q_nb[::ref_step]))))
                a.plot((np.asarray(track.t_usec[::ref_step]) - t0) * 1e-6, ref[:, j], lw=0.8, ls="--", color=color,
                       label=label)
        a.set_title(f"{name} (deg)")
        a.grid(alpha=0.3)
    ax[0, 0].legend(loc="best", fontsize="small")
    for j, name in enumerate(RATE_AXES):
        a = ax[1, j]
        if result.gyro_rad_s is not None:
            a.plot(t_s, np.rad2deg(result.gyro_rad_s[::step, j]), lw=0.5, color="0.6", label="raw gyro")
        a.plot(t_s, np.rad2deg(result.rate_rad_s[::step, j]), lw=0.8, color="C0", label="filtered")
        a.set_title(f"rate {name} (deg/s)")
        a.grid(alpha=0.3)
        b = ax[2, j]
        if result.bias_rad_s is not None:
            b.plot(t_s, np.rad2deg(result.bias_rad_s[::step, j]), lw=1.0, color="C3")
        b.set_title(f"gyro bias {name[0]} (deg/s)")
        b.set_xlabel("time (s)")
        b.grid(alpha=0.3)
    ax[1, 0].legend(loc="best", fontsize="small")
    s = result.summary
    fig.suptitle(f"{os.path.basename(str(s.get('input', '')))}: {s.get('mode')} mode, "
                 f"{str(s.get('imu', '')).upper()} {s.get('rate_hz')} Hz", fontsize="medium")
    try:
        fig.savefig(path, dpi=dpi)
    except OSError as exc:
        raise MavattError(f"cannot write {os.fspath(path)}: {exc.strerror or exc}") from exc
    finally:
        plt.close(fig)
