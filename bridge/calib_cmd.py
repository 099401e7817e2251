"""Fit the gyro error model (paper §2) from the stationary parts of a telemetry log.

Finds the segments where the vehicle is at rest (sliding-window gyro and
accelerometer variance and accelerometer norm; the thresholds are printed), or
takes them from --segment START:END (seconds from the log's first IMU sample;
repeatable). Per gyro axis it removes the bias, a polynomial trend and periodic
lines (spectral peaks: a fan, motor idle), checks stationarity (ADF, KPSS),
fits AR(p) + white noise for p = 1..--max-order with the paper's least squares
(eq. 17, with the white-noise bias compensated), chooses p by BIC or AIC (the
table is printed), tests the innovations' whiteness (Ljung-Box) and estimates
the AR driving-noise variance Q (noise_var) and the white measurement-noise
variance R (meas_var). It also reports the Allan deviation (angle random walk,
bias instability), the accelerometer bias when the segments' orientations make it
identifiable, and the magnetic field's norm and inclination.

Writes the calibration file (TOML, -o, default calib.toml) that `replay --calib`
uses, only when everything succeeded; --report writes all results as JSON and
--plot a figure (ACF/PACF, PSD, Allan deviation per axis; needs mavatt[plot]).

Examples:
  mavatt calib bench.tlog -o imu.toml
  mavatt calib flight.tlog --segment 0:55 --segment 300:360 -o imu.toml --report imu.json
  mavatt calib bench.tlog --order 2 --max-order 4 --plot imu.png
  mavatt replay flight.tlog --calib imu.toml
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import logging
import math
import os

import numpy as np

from bridge import calibfile
from bridge.errors import ConfigError, InputError, MavattError
from bridge.logs import imu_messages, logscan, units
from calib.calibrate import CalibParams, CalibrationResult, calibrate
from calib.detrend import DetrendParams
from calib.errors import CalibrationError
from calib.fit import model_spectrum
from calib.model import Calibration
from calib.segments import RestParams

logger = logging.getLogger(__name__)

DEG = 180.0 / math.pi
GYRO_RESOLUTION_RAD_S = units.MRAD_S_TO_RAD_S  # RAW_IMU / SCALED_IMU*: whole mrad/s
ACCEL_RESOLUTION_M_S2 = units.MILLI_G_TO_M_S2  # whole milli-g


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="INPUT",
                   help="log (.tlog, DataFlash .bin or ULog .ulg, told apart by content) with rests in it")
    p.add_argument("-o", "--output", default="calib.toml", metavar="FILE.toml",
                   help="calibration file to write (default: calib.toml)")
    p.add_argument("--imu", choices=imu_messages.IMU_CHOICES, default="auto",
                   help="IMU message to use (default auto: the highest rate with gyro and accel data)")
    p.add_argument("--segment", action="append", default=[], metavar="START:END",
                   help="use this stretch (seconds from the first IMU sample) instead of detecting rest; may repeat")
    p.add_argument("--order", default="auto", metavar="auto|N",
                   help="AR order: auto (by the criterion, default) or N")
    p.add_argument("--max-order", type=int, default=6, metavar="N", help="largest AR order tried (default: 6)")
    p.add_argument("--criterion", choices=("bic", "aic"), default="bic",
                   help="information criterion for the order (default: bic)")
    p.add_argument("--trend-degree", type=int, default=1, metavar="D",
                   help="degree of the polynomial trend removed with the bias (default: 1, a linear drift)")
    p.add_argument("--min-segment", type=float, default=10.0, metavar="S",
                   help="shortest usable rest segment, seconds (default: 10)")
    p.add_argument("--window", type=float, default=1.0, metavar="S",
                   help="window of the rest test, seconds (default: 1)")
    p.add_argument("--line-threshold-db", type=float, default=10.0, metavar="DB",
                   help="a spectral peak this far over the background is a periodic term (default: 10)")
    p.add_argument("--report", metavar="FILE.json", help="also write every result as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="also draw ACF/PACF, PSD and Allan deviation per axis")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


# --------------------------------------------------------------------------- arguments
def parse_segment(text: str) -> tuple[float, float]:
    """``START:END`` in seconds → (start, end); raises :class:`ConfigError`."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start, end = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(f"--segment {text!r}: expected START:END in seconds, e.g. 5:65") from None
    if not (math.isfinite(start) and math.isfinite(end)) or end <= start:
        raise ConfigError(f"--segment {text!r}: END must be a number after START")
    return start, end


def params_from(args: argparse.Namespace, floats: bool) -> CalibParams:
    order = None
    if args.order != "auto":
        try:
            order = int(args.order)
        except ValueError:
            raise ConfigError(f"--order must be auto or a whole number, not {args.order!r}") from None
    if not 1 <= args.max_order <= 30:
        raise ConfigError(f"--max-order must be in 1..30, got {args.max_order}")
    if order is not None and not 1 <= order <= args.max_order:
        raise ConfigError(f"--order {order} must be in 1..--max-order ({args.max_order})")
    if not 0 <= args.trend_degree <= 5:
        raise ConfigError(f"--trend-degree must be in 0..5, got {args.trend_degree}")
    for name, value in (("--min-segment", args.min_segment), ("--window", args.window)):
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{name} must be a positive number of seconds, got {value:g}")
    if not math.isfinite(args.line_threshold_db) or args.line_threshold_db <= 0:
        raise ConfigError(f"--line-threshold-db must be positive, got {args.line_threshold_db:g}")
    rest = RestParams(window_s=args.window, min_segment_s=args.min_segment,
                      gyro_resolution_rad_s=0.0 if floats else GYRO_RESOLUTION_RAD_S,
                      accel_resolution_m_s2=0.0 if floats else ACCEL_RESOLUTION_M_S2)
    return CalibParams(rest=rest, detrend=DetrendParams(trend_degree=args.trend_degree,
                                                        line_threshold_db=args.line_threshold_db),
                       max_order=args.max_order, order=order, criterion=args.criterion)


# --------------------------------------------------------------------------- reading
def read_samples(path: str, imu: str) -> tuple[imu_messages.ImuSource, int, imu_messages.Samples, np.ndarray, dict]:
    """The chosen IMU stream in SI, its longest run of accepted samples (indices) and facts about the log."""
    log = logscan.scan_any(path)
    vehicle = logscan.vehicle_imu(log, imu)
    sysid, systems, stream, samples = vehicle.sysid, vehicle.systems, vehicle.stream, vehicle.samples
    valid, runs, tstats = vehicle.valid, vehicle.runs, vehicle.time_stats
    longest = max(runs, key=len)
    facts = {
        "records": log.stats.records,
        "sysid": sysid,
        "systems": systems,
        "runs": len(runs),
        "duplicates": tstats.duplicates,
        "reordered": tstats.reordered,
        "rejected_saturated": samples.saturated,
        "rejected_non_finite": samples.non_finite,
        "compass_dec_rad": log.params.get((sysid, "COMPASS_DEC")),
    }
    if len(runs) > 1:
        logger.info("the log holds %d runs (flight-controller reboots); using the longest, %d samples",
                    len(runs), len(longest))
    return stream.source, sysid, samples, valid[longest], facts


# --------------------------------------------------------------------------- outputs
def calibration_of(result: CalibrationResult, source: str, imu: str, declination_deg: float | None) -> Calibration:
    bias = result.accel.bias_m_s2 if result.accel.identifiable else (0.0, 0.0, 0.0)
    return Calibration(source=source, imu=imu, sample_rate_hz=round(result.rate_hz, 6), gyro=result.gyro_model(),
                       accel_bias_m_s2=bias, mag_offset_gauss=(0.0, 0.0, 0.0), declination_deg=declination_deg)


def _f(v: float | None, digits: int = 6) -> float | None:
    if v is None or not math.isfinite(v):
        return None
    return float(f"{v:.{digits}g}")


def report_dict(result: CalibrationResult, meta: dict) -> dict:
    """Everything, as JSON-ready values (SI units unless a key says otherwise)."""
    s = result.search
    th = s.thresholds
    axes = {}
    for a in result.axes:
        c, f, st, w, ar = a.cleaned, a.fit, a.stationarity, a.whiteness, a.allan_read
        axes[a.axis] = {
            "bias_rad_s": c.bias,
            "bias_deg_s": c.bias * DEG,
            "bias_stderr_rad_s": a.bias_stderr_rad_s,
            "bias_time_s": c.t_ref_s,
            "trend_per_s": list(c.trend),
            "lines": [{"freq_hz": ln.freq_hz, "amplitude_rad_s": ln.amplitude, "phase_rad": ln.phase_rad,
                       "peak_db": ln.peak_db} for ln in c.lines],
            "rejected_lines": [{"freq_hz": fr, "why": why} for fr, why in c.rejected_lines],
            "variance": {"raw": c.var_raw, "after_trend": c.var_after_trend, "after_lines": c.var_after_lines},
            "stationarity": {"adf_statistic": st.adf_statistic, "adf_p_value": st.adf_p_value, "adf_lags": st.adf_lags,
                             "adf_stride": st.adf_stride, "kpss_statistic": st.kpss_statistic,
                             "kpss_p_value": st.kpss_p_value, "kpss_p_value_range": [0.01, 0.1],
                             "kpss_lags": st.kpss_lags, "stationary": st.stationary, "verdict": st.verdict},
            "order": f.order,
            "order_forced": f.order_forced,
            "criterion": f.criterion,
            "ar": list(f.coeffs),
            "ar_stderr": list(f.coeffs_stderr),
            "noise_var": f.noise_var,
            "noise_var_stderr": f.noise_var_stderr,
            "meas_var": f.meas_var,
            "meas_var_stderr": f.meas_var_stderr,
            "white_noise_split": f.status,
            "n_obs": f.n_obs,
            "criteria_table": [{"order": r.order, "ar": list(r.coeffs), "noise_var": r.noise_var,
                                "meas_var": r.meas_var, "white_noise_split": r.status, "aic": r.aic, "bic": r.bic,
                                "paper_ls_ar": list(r.ls_coeffs), "paper_ls_noise_var": r.ls_noise_var,
                                "paper_ls_aic": r.ls_aic, "paper_ls_bic": r.ls_bic} for r in f.table],
            "ljung_box": {"lags": w.lags, "statistic": w.statistic, "dof": w.dof, "p_value": w.p_value,
                          "max_abs_acf": w.max_abs_acf, "white": w.white},
            "allan": {"tau_s": a.allan.tau_s.tolist(), "adev_rad_s": a.allan.adev.tolist(),
                      "arw_rad_sqrt_s": ar.arw_rad_sqrt_s, "arw_deg_sqrt_h": ar.arw_deg_sqrt_h,
                      "arw_tau_range_s": list(ar.arw_tau_range_s) if ar.arw_tau_range_s else None,
                      "bias_instability_rad_s": ar.bias_instability_rad_s,
                      "bias_instability_deg_h": ar.bias_instability_deg_h,
                      "bias_instability_tau_s": ar.bias_instability_tau_s,
                      "bias_instability_is_upper_bound": ar.bias_instability_is_bound},
            "acf": a.acf.tolist(),
            "pacf": a.pacf.tolist(),
            "psd": {"freq_hz": c.psd_freq_hz.tolist(), "before_lines": c.psd_before.tolist(),
                    "residual": c.psd_after.tolist(), "background": c.psd_background.tolist(),
                    "line_threshold_db": c.line_threshold_db, "unit": "(rad/s)^2/Hz, one-sided"},
        }
    acc = result.accel
    mag = result.mag
    return {
        **meta,
        "sample_rate_hz": result.rate_hz,
        "samples": result.n_samples,
        "span_s": result.span_s,
        "segments": {
            "source": "given" if s.segments and s.segments[0].source == "given" else "detected",
            "used": [{"start_s": g.t_start_s, "end_s": g.t_end_s, "samples": g.samples,
                      "rest_fraction": _f(g.rest_fraction)} for g in s.segments],
            "skipped_short": [list(x) for x in s.skipped_short],
            "thresholds": {"window_s": th.window_s, "gyro_var_max_rad2_s2": list(th.gyro_var_max),
                           "accel_var_max_m2_s4": list(th.accel_var_max),
                           "accel_norm_range_m_s2": list(th.accel_norm_range_m_s2),
                           "gyro_mean_ref_rad_s": list(th.gyro_mean_ref_rad_s) if th.gyro_mean_ref_rad_s else None,
                           "gyro_mean_tol_rad_s": th.gyro_mean_tol_rad_s},
            "windows": len(s.windows),
            "windows_at_rest": int(np.count_nonzero(s.at_rest)),
            "windows_failing": s.failed,
        },
        "gyro": axes,
        "accel": {"identifiable": acc.identifiable, "bias_m_s2": list(acc.bias_m_s2) if acc.bias_m_s2 else None,
                  "orientations": acc.orientations, "spread": acc.spread,
                  "along_gravity_m_s2": acc.along_gravity_m_s2, "residual_rms_m_s2": acc.residual_rms_m_s2,
                  "note": acc.note},
        "mag": None if mag is None else {"norm_gauss": mag.norm_gauss, "inclination_deg": mag.inclination_deg,
                                         "norm_spread_gauss": mag.norm_spread_gauss,
                                         "inclination_spread_deg": mag.inclination_spread_deg,
                                         "offset": "not fitted: hard-iron offsets need rotation"},
        "notes": list(result.notes),
    }


def _g(v: float) -> str:
    return f"{v:.4g}"


def format_report(result: CalibrationResult, meta: dict) -> str:
    """The readable report printed on stdout."""
    s = result.search
    th = s.thresholds
    lines = [f"{meta['input']}: {meta['imu'].upper()} from system {meta['sysid']}, {result.n_samples} samples, "
             f"{result.rate_hz:.1f} Hz, {result.span_s:.1f} s (times below from its first sample, vehicle time "
             f"{meta['first_sample_time_usec'] * 1e-6:.3f} s)"]
    given = bool(s.segments) and s.segments[0].source == "given"
    total = sum(g.duration_s for g in s.segments)
    if given:
        lines.append(f"  segments   {len(s.segments)} given (--segment), {total:.1f} s in all:")
    else:
        lines.append(f"  segments   {len(s.segments)} detected at rest, {total:.1f} s in all "
                     f"({int(np.count_nonzero(s.at_rest))} of {len(s.windows)} windows of {th.window_s:g} s at rest)")
        gstd = ", ".join(f"{math.sqrt(v) * DEG:.3g}" for v in th.gyro_var_max)
        astd = ", ".join(f"{math.sqrt(v):.3g}" for v in th.accel_var_max)
        lo, hi = th.accel_norm_range_m_s2
        lines.append(f"             rest test: gyro std ≤ ({gstd}) °/s, accel std ≤ ({astd}) m/s², "
                     f"|accel| in [{lo:.2f}, {hi:.2f}] m/s², gyro mean within {th.gyro_mean_tol_rad_s * DEG:.2g} °/s")
    for k, g in enumerate(s.segments):
        extra = "" if not given else f", {100 * g.rest_fraction:.0f}% of it passes the rest test"
        lines.append(f"             #{k + 1}  {g.t_start_s:9.2f} – {g.t_end_s:9.2f} s  ({g.duration_s:.1f} s, "
                     f"{g.samples} samples{extra})")
    if s.skipped_short:
        lines.append(f"             {len(s.skipped_short)} shorter rest(s) skipped")
    for a in result.axes:
        c, f, st, w, al = a.cleaned, a.fit, a.stationarity, a.whiteness, a.allan_read
        trend = ", ".join(f"{v * DEG * 60.0 ** (d + 1):+.3g} °/s/min" + (f"^{d + 1}" if d else "")
                          for d, v in enumerate(c.trend))
        per = ("none" if not c.lines else
               ", ".join(f"{ln.freq_hz:.3f} Hz ({ln.amplitude * DEG:.3g} °/s)" for ln in c.lines))
        lines.append(f"  gyro {a.axis}     bias {c.bias * DEG:+.5f} ± {a.bias_stderr_rad_s * DEG:.5f} °/s "
                     f"({c.bias:+.4e} rad/s); trend {trend or 'none'}; periodic: {per}")
        adf = f"ADF p = {st.adf_p_value:.3g}"
        kp = ("KPSS p > 0.1" if st.kpss_p_value >= 0.1 else "KPSS p < 0.01" if st.kpss_p_value <= 0.01
              else f"KPSS p = {st.kpss_p_value:.3g}")
        lines.append(f"             stationarity: {adf}, {kp} → {st.verdict}")
        lines.append("             order  BIC−min   AIC−min   Q (rad/s)²  R (rad/s)²   | paper eq. 17 alone: "
                     "BIC−min   φ")
        bmin = min(r.bic for r in f.table)
        amin = min(r.aic for r in f.table)
        lbmin = min(r.ls_bic for r in f.table)
        for r in f.table:
            mark = "*" if r.order == f.order else " "
            phi = ", ".join(f"{v:.4f}" for v in r.ls_coeffs)
            lines.append(f"             {mark}AR({r.order}) {r.bic - bmin:8.1f}  {r.aic - amin:8.1f}   "
                         f"{r.noise_var:.3e}   {r.meas_var:.3e}   | {r.ls_bic - lbmin:26.1f}   [{phi}]")
        phi = ", ".join(f"{v:.4f} ± {e:.4f}" for v, e in zip(f.coeffs, f.coeffs_stderr, strict=True))
        how = "forced" if f.order_forced else f"by {f.criterion.upper()}"
        lines.append(f"             AR({f.order}) {how}: φ = [{phi}]")
        if f.meas_var == 0.0:
            r_text = "R = 0" + (f" (+{f.meas_var_stderr:.2g})" if math.isfinite(f.meas_var_stderr) else "")
        else:
            r_text = f"R = {f.meas_var:.4g} ± {f.meas_var_stderr:.2g}"
        lines.append(f"             Q = {f.noise_var:.4g} ± {f.noise_var_stderr:.2g}, {r_text} (rad/s)²  [{f.status}]")
        lines.append(f"             Ljung–Box({w.lags}) of the innovations: p = {w.p_value:.3g} "
                     f"({'white' if w.white else 'NOT white'}; largest |ACF| {w.max_abs_acf:.3f})")
        arw = "not found" if al.arw_deg_sqrt_h is None else f"{al.arw_deg_sqrt_h:.3g} °/√h"
        bound = "≤ " if al.bias_instability_is_bound else ""
        lines.append(f"             Allan: ARW {arw}, bias instability {bound}{al.bias_instability_deg_h:.3g} °/h "
                     f"(at τ = {al.bias_instability_tau_s:.3g} s)")
    acc = result.accel
    if acc.identifiable and acc.bias_m_s2 is not None:
        b = ", ".join(f"{v:+.4f}" for v in acc.bias_m_s2)
        lines.append(f"  accel      bias [{b}] m/s² from {acc.orientations} orientations "
                     f"(residual {acc.residual_rms_m_s2:.2g} m/s²)")
    else:
        lines.append(f"  accel      bias {acc.note}")
    if result.mag is None:
        lines.append("  mag        no magnetometer data")
    else:
        m = result.mag
        lines.append(f"  mag        |B| {m.norm_gauss:.4f} G, inclination {m.inclination_deg:+.2f}° "
                     "(offsets need rotation: not fitted)")
    lines.append(f"  declination {meta['declination']}")
    for note in result.notes:
        lines.append(f"  note       {note}")
    return "\n".join(lines)


def render_plot(result: CalibrationResult) -> bytes:
    """PNG bytes: per axis (rows) ACF, PACF, PSD with the fitted model, Allan deviation."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(18, 11), constrained_layout=True)
    axs = fig.subplots(3, 4)
    fs = result.rate_hz
    n_used = result.samples_used
    band = 1.96 / math.sqrt(max(n_used, 1))
    for row, a in zip(axs, result.axes, strict=True):
        lags = np.arange(a.acf.size)
        for ax, values, title in ((row[0], a.acf, "ACF"), (row[1], a.pacf, "PACF")):
            ax.bar(lags[1:], values[1:], width=0.6, color="tab:blue")
            ax.axhline(band, color="grey", lw=0.8, ls="--")
            ax.axhline(-band, color="grey", lw=0.8, ls="--")
            ax.set_title(f"gyro {a.axis}: {title} of the residual")
            ax.set_xlabel("lag (samples)")
        c, f = a.cleaned, a.fit
        ax = row[2]
        ax.semilogy(c.psd_freq_hz, c.psd_before, color="lightgrey", label="bias/trend removed")
        ax.semilogy(c.psd_freq_hz, c.psd_after, color="tab:blue", lw=0.8, label="residual")
        w = 2 * np.pi * c.psd_freq_hz / fs
        ax.semilogy(c.psd_freq_hz, 2 * model_spectrum(f.coeffs, f.noise_var, f.meas_var, w) / fs, color="tab:red",
                    label=f"AR({f.order}) + white")
        for ln in c.lines:
            ax.axvline(ln.freq_hz, color="tab:orange", lw=0.8, ls=":")
        ax.set_title(f"gyro {a.axis}: PSD")
        ax.set_xlabel("Hz")
        ax.set_ylabel("(rad/s)²/Hz")
        ax.legend(fontsize=7)
        ax = row[3]
        ax.loglog(a.allan.tau_s, a.allan.adev * DEG * 3600, color="tab:blue", label="Allan deviation")
        al = a.allan_read
        if al.arw_rad_sqrt_s is not None:
            ax.loglog(a.allan.tau_s, al.arw_rad_sqrt_s / np.sqrt(a.allan.tau_s) * DEG * 3600, color="tab:green",
                      ls="--", lw=0.8, label=f"ARW {al.arw_deg_sqrt_h:.3g} °/√h")
        ax.plot([al.bias_instability_tau_s], [al.bias_instability_rad_s * 0.664 * DEG * 3600], "o", color="tab:red",
                label=f"bias instability {al.bias_instability_deg_h:.3g} °/h")
        ax.set_title(f"gyro {a.axis}: Allan deviation")
        ax.set_xlabel("τ (s)")
        ax.set_ylabel("°/h")
        ax.legend(fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def _write(path: str, data: bytes) -> None:
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError as exc:
        raise MavattError(f"cannot write {path}: {exc.strerror or exc}") from exc


# --------------------------------------------------------------------------- command
def run(args: argparse.Namespace) -> int:
    ranges = [parse_segment(s) for s in args.segment]
    if args.plot and importlib.util.find_spec("matplotlib") is None:
        raise ConfigError("--plot needs matplotlib: install mavatt[plot]")
    if not os.path.isfile(args.input):
        raise InputError(f"{args.input}: no such file" if not os.path.exists(args.input)
                         else f"{args.input}: not a file")
    params_from(args, floats=True)  # validate the options before the (long) read
    source, sysid, samples, idx, facts = read_samples(args.input, args.imu)
    params = params_from(args, floats=source.floats)
    t_usec = samples.t_usec[idx]
    t_s = (t_usec - t_usec[0]) * 1e-6
    mag = samples.mag_gauss[idx] if samples.has_mag else None
    try:
        result = calibrate(t_s, samples.gyro_rad_s[idx], samples.accel_m_s2[idx], mag, params, ranges or None)
    except CalibrationError as exc:
        raise InputError(f"{args.input}: {exc}") from exc
    dec_rad = facts["compass_dec_rad"]
    declination = math.degrees(dec_rad) if dec_rad is not None and math.isfinite(dec_rad) else None
    meta = {
        "input": os.fspath(args.input),
        "imu": source.name,
        "sysid": sysid,
        "first_sample_time_usec": int(t_usec[0]),
        "declination": (f"{declination:.3f}° from the log's COMPASS_DEC, written to [mag]" if declination is not None
                        else "unknown (no COMPASS_DEC in the log): the file says 0"),
        "log": facts | {"compass_dec_rad": dec_rad},
    }
    cal = calibration_of(result, os.path.basename(args.input), source.name, declination)
    toml_text = calibfile.dumps(cal)
    report_text = format_report(result, meta)
    json_text = json.dumps(_json_ready(report_dict(result, meta)), indent=1, allow_nan=False) + "\n" \
        if args.report else None
    png = render_plot(result) if args.plot else None
    # Everything succeeded: now write.
    _write(args.output, toml_text.encode())
    if json_text is not None:
        _write(args.report, json_text.encode())
    if png is not None:
        _write(args.plot, png)
    print(report_text)
    written = [args.output] + [p for p in (args.report, args.plot) if p]
    print(f"  wrote      {', '.join(written)}")
    return 0


def _json_ready(value):
    """Plain JSON values: numpy scalars to Python, non-finite floats to null."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value

