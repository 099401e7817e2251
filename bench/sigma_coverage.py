"""Is the σ honest? The share of true errors within 2σ, per axis, against the truth.

For each log with a true attitude — ArduPilot SITL's telemetry and onboard logs from
../shared/data when present, and ``mavatt sim`` flights with a receiver (``--seeds`` of each
length in ``--durations``, with a gyro bias that stays put and with one that wanders at
``--walk`` rad/s/√s) — replay it as a user would (``mavatt replay LOG --mode aided --smooth``)
and, on the airborne samples where the filter carries a covariance, compare each sample's roll,
pitch and yaw error with the σ the replay reports (CSV ``sigma_*_deg``), for the causal
estimate and for the smoothed one (``smoothed_sigma_*_deg``). A σ that is honest for Gaussian
errors has about 95 % of the errors within 2σ; the issue's bar is 90–98 % per axis. The σ
scale says by how much: the factor that would put 95 % of the errors within 2σ (the 95th
percentile of |error|/σ, halved), 1 for an honest σ, 0.25 for one four times too wide.

The simulated flights are a Monte Carlo ensemble, pooled per kind and length: each seed draws
its own accelerometer bias, gyro warm-up and compass offset from the filter's prior
(:func:`drawn_accel_bias`, which says what that tests and what it does not;
:func:`drawn_gyro_warmup`, :func:`drawn_mag_offset`), its field's declination from the World
Magnetic Model's own error (:func:`drawn_declination_error`), and its own flight and noise. Every share
comes with its 95 % interval from the number of independent values the errors hold (a flight's
errors wander: a few dozen values, not thousands of samples), so a 100 % of 30 values can be told
from a 100 % of 300.

Beside it, the filter's own check that needs no truth (the summary's ``consistency`` line): the
mean ν²/S of its GNSS velocity innovations, 1 when its noise model fits the log; and the gyro
bias walk and the receiver lag the filter learned (the summary's ``learned`` line). They are
also given for the PX4 logs with a receiver and no truth (a real CubeOrange, PX4's SITL): what
a tuning does on a real vehicle shows there first — above 1, the filter is surer than its
innovations allow.

With ``--aided NAME=VALUE`` (repeatable) the aided filter runs with that
:class:`estimator.aided.AidedParams` field in place of its default — a what-if for tuning
experiments, e.g. ``--aided accel_noise_m_s2_sqrt_hz=0.005``; everything else as a user's replay.
``--imu-delay-ms`` and ``--gnss-delay-ms`` pass the replay's flags of those names to every log.

A vehicle's later flights start from what its earlier ones learned (``replay --save-learned``,
``--calib``): the rows "each started from the noise the one before it learned" replay the same
flights of each kind and length again, seed s from the noise seed s − 1 learned from its
cautious start (seed 0 from the last seed's), as other flights of one vehicle (``--no-started``:
without them). Paired with the row above them: the same flights, only the start differs.

A second table says what those shares rest on, flight by flight: the share, the RMS of
error/σ (1 for an honest σ); how many independent values the errors hold (an error that
wanders for a minute is a few values, not thousands of samples, and 100 % of five within 2σ
proves little); and how much of each error is timing rather than attitude: the time offset
that best explains the errors as the estimate running ahead of the truth (their least-squares
regression on the truth's Euler-angle rates), and the share within 2σ and RMS with that part
taken off. It is a diagnosis of the comparison, not a correction: the figures above stand.

Usage:  python bench/sigma_coverage.py [--seeds 4] [--durations 120,360] [--walk 5e-5] [--no-started]
        [--aided NAME=VALUE ...] [--imu-delay-ms MS] [--gnss-delay-ms MS]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flights  # noqa: E402

from bridge.replay import compare, pipeline  # noqa: E402
from bridge.sim import simulation as simu  # noqa: E402
from calib.model import Calibration, NoiseStart  # noqa: E402
from estimator import aided, uncertainty  # noqa: E402
from estimator import quaternion as quat  # noqa: E402

AXES = ("roll", "pitch", "yaw")
NO_TRUTH = (("PX4 CubeOrange hover .ulg", flights.DATA / "px4" / "px4_cubeorange_takeoff_hover.ulg"),
            ("PX4 SITL .ulg", flights.DATA / "px4" / "px4_sitl_events.ulg"))


def time_offset(err: np.ndarray, rate: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The time offset τ (s) per axis that best explains the errors (N, 3) as the estimate being
    τ ahead of the truth, err ≈ τ·rate + c (least squares, c a constant offset), ``rate`` the
    truth's Euler-angle rates (N, 3); and the errors with τ·rate taken off."""
    tau = np.empty(3)
    for k in range(3):
        design = np.column_stack([rate[:, k], np.ones(len(rate))])
        tau[k] = np.linalg.lstsq(design, err[:, k], rcond=None)[0][0]
    return tau, err - tau * rate


def independent_errors(z: np.ndarray) -> float:
    """How many independent values a series (N,) of errors holds: N over its integrated
    autocorrelation time in samples, 1 + 2·Σρ_k summed until ρ first drops below 0 (a simple
    window; the airborne stretches joined end to end). An error that wanders for a minute is a
    few values, not thousands. The correlation is taken about zero, the error's own origin, not
    about the series' mean: a flight's constant error (the tilt its accelerometer bias makes) is
    one draw, however many samples carry it."""
    x = np.asarray(z, dtype=float)
    n = x.size
    spectrum = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
    if acf[0] <= 0.0:
        return float(n)
    acf = acf / acf[0]
    below = np.flatnonzero(acf < 0.0)
    cut = int(below[0]) if below.size else n
    return float(n / max(1.0, 1.0 + 2.0 * acf[1:cut].sum()))


def wilson_interval(share: float, n: float, z: float = 1.96) -> tuple[float, float]:
    """The 95 % (Wilson score) interval of a share observed on ``n`` independent values: how far
    the true share may lie from it by chance alone (Wilson 1927)."""
    if n <= 0:
        return 0.0, 1.0
    centre = (share + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(share * (1 - share) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def shares(signed: np.ndarray, sig: np.ndarray, untimed: np.ndarray, independent: list[float]) -> dict:
    """Per axis, of signed errors and their σ (N, 3), rad: the share within 2σ and its interval
    (:func:`wilson_interval` on the ``independent`` values), the σ scale, the error RMS and the
    median σ (deg), the RMS of error/σ; the share within 2σ and RMS of the errors ``untimed``."""
    err = np.abs(signed)
    inside = np.mean(err <= 2.0 * sig, axis=0)
    return {"inside": inside, "interval": [wilson_interval(v, n) for v, n in zip(inside, independent, strict=True)],
            "scale": np.quantile(err / sig, 0.95, axis=0) / 2, "rms_deg": np.degrees(np.sqrt(np.mean(err**2, axis=0))),
            "sigma_deg": np.degrees(np.median(sig, axis=0)), "samples": len(signed),
            "z_rms": np.sqrt(np.mean((signed / sig) ** 2, axis=0)), "independent": independent,
            "inside_untimed": np.mean(np.abs(untimed) <= 2.0 * sig, axis=0),
            "rms_untimed_deg": np.degrees(np.sqrt(np.mean(untimed**2, axis=0))),
            "errors": (signed, sig, untimed)}


def coverage(path: Path, everything_airborne: bool = False, cal: Calibration | None = None) -> dict[str, dict]:
    """Causal and smoothed: :func:`shares` of the airborne samples' errors against the truth, and
    the time offset that best explains them (:func:`time_offset`, ms); and the noise the filter
    learned (``learned``, a :class:`NoiseStart` for the next flight). ``cal``: as ``--calib``."""
    res = flights.replay_run(path, "aided", cal)  # with --smooth
    ref = res.truth
    t_ref = np.asarray(ref.t_usec)
    euler_ref = np.unwrap(np.stack(quat.to_euler(np.asarray(ref.q_nb))), axis=1)
    rate_ref = np.gradient(euler_ref, t_ref * 1e-6, axis=1).T
    i_est, i_ref = compare.pair_by_time(res.t_usec, t_ref, 3000)
    keep = (res.aligned[i_est] & np.all(np.isfinite(res.sigma_rad[i_est]), axis=1)
            & flights.airborne_mask(path, res.t_usec[i_est], res.sysid, everything_airborne))
    i_est, i_ref = i_est[keep], i_ref[keep]
    gnss = res.summary["gnss"]
    learned = gnss["learned_noise"]
    out = {"velocity_nis": gnss["velocity_nis"]["mean"],
           "walk": learned["gyro_bias_walk_rad_s_sqrt_s"],
           "lag": pipeline.learned_receiver_lag_ms(res.summary),
           "learned": NoiseStart.from_learned(learned, path.name)}
    for name, q, sigma in (("causal", res.q_nb, res.sigma_rad), ("smoothed", res.smoothed_q_nb,
                                                                  res.smoothed_sigma_rad)):
        signed = uncertainty.euler_errors(q[i_est], np.asarray(ref.q_nb)[i_ref])
        sig = sigma[i_est]
        tau, untimed = time_offset(signed, rate_ref[i_ref])
        out[name] = shares(signed, sig, untimed, [independent_errors(signed[:, k] / sig[:, k]) for k in range(3)])
        out[name]["offset_ms"] = tau * 1e3
    return out


def pooled(flights_: list[dict]) -> dict[str, dict]:
    """Several flights' :func:`coverage` as one ensemble: every sample of every flight, the
    independent values summed (the flights' errors are independent of each other)."""
    out = {}
    for name in ("causal", "smoothed"):
        parts = [f[name]["errors"] for f in flights_]
        signed, sig, untimed = (np.concatenate([p[i] for p in parts]) for i in range(3))
        independent = list(np.sum([f[name]["independent"] for f in flights_], axis=0))
        out[name] = shares(signed, sig, untimed, independent)
    return out


def drawn_accel_bias(seed: int) -> tuple[float, float, float]:
    """A simulated flight's turn-on accelerometer bias (m/s²), drawn per axis from the aided
    filter's default prior on it, as a Monte Carlo consistency test draws the initial state
    (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and Navigation*,
    2001, §5.4). One bias for every seed would test the σ on one draw of it: in a hover the tilt
    and that bias are one unknown, so a bias a third of the prior's σ (the simulated MPU-9250's)
    keeps every error well inside 2σ. This state, the gyro bias's rate (:func:`drawn_gyro_warmup`)
    the compass offset (:func:`drawn_mag_offset`) and the declination's error
    (:func:`drawn_declination_error`) are drawn; the gyro's turn-on bias is fixed
    (the alignment measures it at rest), and the filter's process noise is its own cautious model,
    not the simulator's — so the rows test that the σ is not too small, and by how much it is too
    large, more than they test an exact match. Seed s draws the same bias in every kind and length:
    those rows are paired, not independent."""
    sigma = aided.AidedParams().accel_bias_sigma_m_s2  # the default's: the same flights whatever --aided sets
    return tuple(float(v) for v in np.random.default_rng([seed, 0xACCE1]).normal(0.0, sigma, 3))


def drawn_mag_offset(seed: int) -> tuple[float, float, float]:
    """A simulated flight's residual compass offset (gauss, body), drawn per axis from the aided
    filter's default prior on it (1σ ``mag_offset_sigma`` of the field's norm at the simulated
    home), as :func:`drawn_accel_bias` draws that bias: the simulated AK8963's fixed (4, −3, 6) mG
    is a fixed 0.5–1σ draw."""
    sigma = aided.AidedParams().mag_offset_sigma * float(np.linalg.norm(simu.earth_field_at().ned_gauss))
    return tuple(float(v) for v in np.random.default_rng([seed, 0x3A6]).normal(0.0, sigma, 3))


def drawn_declination_error(seed: int) -> float:
    """How far (degrees, east) a simulated flight's field's declination is from the World Magnetic
    Model's, drawn from the model's own error at the simulated home (``declination_sigma_deg``,
    0.35° there), as :func:`drawn_accel_bias` draws that bias: a real field differs from the model
    by its crustal part, which the filter learns from the receiver's accelerations (aided.DECL)."""
    sigma = simu.earth_field_at().declination_sigma_deg
    return float(np.random.default_rng([seed, 0xDEC1]).normal(0.0, sigma))


WARMUP_TIME_S = 300.0  # a board's thermal time constant: its warm-up slows over minutes


def drawn_gyro_warmup(seed: int) -> tuple[tuple[float, float, float], float]:
    """A simulated flight's gyro warm-up (``mavatt sim --gyro-warmup``: the total drift per axis,
    rad/s, and its time constant, s) whose rate at power-on is drawn per axis from the aided
    filter's default prior on the bias's rate (1σ ``gyro_bias_rate_sigma_deg_s_min``), as
    :func:`drawn_accel_bias` draws that bias: a gyro that does not warm at all sits at the prior's
    centre. The drift slows as a board's temperature settles (``WARMUP_TIME_S``), which the
    filter meets as the rate's walk."""
    sigma = aided.AidedParams().gyro_bias_rate_sigma_deg_s_min * aided.DEG_S_PER_MIN  # rad/s²
    rate = np.random.default_rng([seed, 0x4A7E]).normal(0.0, sigma, 3)
    return tuple(float(v) for v in rate * WARMUP_TIME_S), WARMUP_TIME_S


def _span(values: list[float | None]) -> str:
    known = [v for v in values if v is not None]
    if not known:
        return "—"
    lo, hi = min(known), max(known)
    return f"{lo:.3g}" if lo == hi else f"{lo:.3g}–{hi:.3g}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=4, help="simulated flights per kind and length")
    ap.add_argument("--durations", default="120,360", help="the simulated flights' lengths, s, comma-separated")
    ap.add_argument("--bias-deg-s", type=float, default=1.5, help="simulated turn-on gyro bias per axis")
    ap.add_argument("--walk", type=float, default=5e-5, help="the wandering simulated gyro's bias walk, rad/s/√s")
    ap.add_argument("--no-started", dest="started", action="store_false",
                    help="without the rows of the same flights replayed again, each started from the noise the "
                         "seed before it learned (seed 0 from the last seed's; replay --save-learned, --calib)")
    flights.add_tuning_argument(ap)
    args = ap.parse_args()
    flights.apply_tuning(args)
    rows = []  # (label, coverage, the flights behind a pooled row)
    for label, path in flights.REAL_LOGS:
        if path.exists() and "SITL" in label:
            rows.append((label, coverage(path), []))
    detail = [(label, c) for label, c, _ in rows]
    with tempfile.TemporaryDirectory() as tmp:
        for duration in (float(d) for d in args.durations.split(",")):
            for walk in (0.0, args.walk):
                kind = f"gyro bias walk {walk:g} rad/s/√s" if walk else "gyro bias still"
                paths = [flights.sim_flight_log(Path(tmp), seed, args.bias_deg_s, walk, drawn_accel_bias(seed),
                                                duration, drawn_gyro_warmup(seed), drawn_mag_offset(seed),
                                                drawn_declination_error(seed))
                         for seed in range(args.seeds)]
                group = [coverage(path, everything_airborne=True) for path in paths]
                detail += [(f"sim {duration:g} s, {kind}, seed {seed}", c) for seed, c in enumerate(group)]
                if group:
                    rows.append((f"sim, {args.seeds} flights of {duration:g} s, {kind}", pooled(group), group))
                if args.started and len(group) > 1:  # each from another flight's learned noise: the seed before
                    started = [coverage(path, True, Calibration(noise_start=group[seed - 1]["learned"]))
                               for seed, path in enumerate(paths)]
                    detail += [(f"sim {duration:g} s, {kind}, seed {seed}, from seed {(seed - 1) % len(paths)}'s "
                                "noise", c) for seed, c in enumerate(started)]
                    rows.append((f"sim, the same {args.seeds} flights, each started from the noise the one "
                                 "before it learned (--calib)", pooled(started), started))
                for path in paths:
                    path.unlink()
    print("Aided estimate, airborne: share of errors within 2σ (goal 90–98 %) and its 95 % interval from the\n"
          "independent values the errors hold, error RMS / median σ (deg); causal, and smoothed (non-causal,\n"
          "replay --smooth). Simulated flights pooled per kind and length, each with its own accelerometer\n"
          "bias, gyro warm-up and compass offset drawn from the filter's prior, and its field's declination\n"
          "off the World Magnetic Model's by the model's own error.\n")
    print("| flight | estimate | samples | " + " | ".join(f"{a} within 2σ" for a in AXES) + " | σ scale r / p / y | "
          + " | ".join(f"{a} RMS / σ" for a in AXES) + " | velocity ν²/S | learned walk rad/s/√s | "
          "learned receiver lag ms |")
    print("|---|---|---|" + "---|" * 10)
    for label, both, group in rows:
        sources = group or [both]
        checks = [_span([f[key] for f in sources]) for key in ("velocity_nis", "walk", "lag")]
        for name in ("causal", "smoothed"):
            r = both[name]
            cells = [f"{100 * v:.1f} % ({100 * lo:.1f}–{100 * hi:.1f})"
                     for v, (lo, hi) in zip(r["inside"], r["interval"], strict=True)]
            cells += [" / ".join(f"{v:.2f}" for v in r["scale"])]
            cells += [f"{e:.2f} / {s:.2f}" for e, s in zip(r["rms_deg"], r["sigma_deg"], strict=True)]
            cells += checks if name == "causal" else ["", "", ""]
            print(f"| {label} | {name} | {r['samples']} | " + " | ".join(cells) + " |")
    print("\nWhat the shares rest on, flight by flight. RMS of error/σ: 1 for an honest σ. Independent errors:\n"
          "how many independent values the errors hold (their integrated autocorrelation time): 100 % within\n"
          "2σ says little of 5, much of 50. And how much is timing: the time offset τ that best explains the\n"
          "errors as the estimate running τ ahead of the truth (least squares on the truth's Euler-angle\n"
          "rates, with a constant offset), and the errors with τ·rate taken off. A simulated flight's IMU\n"
          "and truth share one clock (τ ≈ 0 on roll and pitch).\n")
    print("| flight | estimate | within 2σ r / p / y | RMS error/σ r / p / y | independent errors r / p / y | "
          "τ r / p / y ms | " + " | ".join(f"{a} within 2σ, RMS without τ" for a in AXES) + " |")
    print("|---|---|---|---|---|---|" + "---|" * 3)
    for label, both in detail:
        for name in ("causal", "smoothed"):
            r = both[name]
            cells = [" / ".join(f"{100 * v:.1f}" for v in r["inside"]), " / ".join(f"{v:.2f}" for v in r["z_rms"]),
                     " / ".join(f"{v:.0f}" for v in r["independent"]), " / ".join(f"{v:.1f}" for v in r["offset_ms"])]
            pairs = zip(r["inside_untimed"], r["rms_untimed_deg"], strict=True)
            cells += [f"{100 * v:.1f} %, {e:.3f}" for v, e in pairs]
            print(f"| {label} | {name} | " + " | ".join(cells) + " |")
    untrue = [(name, path) for name, path in NO_TRUTH if path.exists()]
    if untrue:
        print("\nNo truth, the filter's own check only (causal):\n\n| flight | velocity ν²/S | learned walk rad/s/√s | "
              "learned receiver lag ms |\n|---|---|---|---|")
        for name, path in untrue:
            summary = flights.replay_run(path, "aided").summary
            gnss = summary["gnss"]
            if gnss:
                print(f"| {name} | {gnss['velocity_nis']['mean']} | "
                      f"{gnss['learned_noise']['gyro_bias_walk_rad_s_sqrt_s']} | "
                      f"{pipeline.learned_receiver_lag_ms(summary)} |")
            else:
                print(f"| {name} | no receiver | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
