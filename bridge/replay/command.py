"""Estimate the attitude from a telemetry log, post-flight, as fast as possible.

Reads every IMU sample of the chosen message (--imu), drops duplicates and
reordered samples, restarts the estimator at each flight-controller reboot, and
writes our attitude for every accepted sample (-o FILE.csv, -o FILE.tlog,
-o FILE.mcap; the format follows the extension, -o may repeat; --plot FILE.png).
Prints a summary: samples, rate, gaps, rejected samples, and the RMS/max
difference to the vehicle's own ATTITUDE and to the simulator's true attitude
when the log has them.

Several logs (several INPUTs, or directories searched recursively for .tlog,
.bin and .ulg logs by content) are replayed as a batch: one summary line per
log, a failing log reported and skipped; --jobs N runs them in N processes,
--dask ADDRESS on a Dask cluster. In a batch, -o and --plot name formats
(csv, tlog, mcap; png) written per log into --out-dir DIR as LOGNAME.EXT.

Examples:
  mavatt replay flight.tlog
  mavatt replay flight.tlog -o flight.csv -o annotated.tlog -o flight.mcap --plot flight.png
  mavatt replay flight.tlog --mode paper-literal --no-mag
  mavatt replay logs/ --jobs 4 --out-dir out/ -o csv -o mcap --summary-table fleet.csv
  mavatt replay /shared/logs --dask tcp://scheduler:8786 --summary-table fleet.parquet
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from bridge import calibfile
from bridge.errors import ConfigError, InputError, MavattError
from bridge.logs import imu_messages, logformat
from bridge.replay import outputs, pipeline
from calib.model import NoiseStart
from estimator.attitude import MODES

logger = logging.getLogger(__name__)

CLI_MODES = ("auto", *MODES)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="INPUT", nargs="+",
                   help="log to process: a telemetry log (.tlog), an ArduPilot DataFlash log (.bin) or a PX4 "
                        "ULog (.ulg), recognized by content; several logs or a directory (searched "
                        "recursively) make a batch")
    p.add_argument("-o", "--output", action="append", default=[], metavar="OUT",
                   help="write our attitude: OUT.csv (one row per sample), OUT.tlog (the input "
                        "plus our ATTITUDE_QUATERNION after each IMU sample) or OUT.mcap (IMU, attitude, "
                        "vehicle attitude and diagnostics channels, for Foxglove); may repeat. In a batch: "
                        "a format (csv, tlog, mcap) written per log into --out-dir")
    p.add_argument("--plot", metavar="FILE.png",
                   help="plot our attitude against the vehicle's, raw and filtered rates and the bias "
                        "estimate (needs mavatt[plot]); in a batch: png, written per log into --out-dir")
    p.add_argument("--calib", metavar="FILE",
                   help="calibration file (TOML) from `mavatt calib`; its [aided] table (--save-learned) "
                        "starts the aided filter's noise learning where an earlier flight of the vehicle ended")
    p.add_argument("--mode", choices=CLI_MODES, default="auto",
                   help="auto (default): aided when the log has a 3-D GNSS fix, else fused; "
                        "aided: GNSS-aided error-state filter (the receiver's own fixes: GPS_RAW_INT, "
                        "DataFlash GPS/GPA, ULog sensor_gps); "
                        "fused: drift-free, corrected by accelerometer and magnetometer; "
                        "paper: the paper's method (steps 1–5) with a rate-augmented filter; "
                        "paper-literal: the paper's Kalman filter exactly as printed")
    p.add_argument("--no-gnss", action="store_true",
                   help="ignore the GNSS receiver: --mode auto and aided run fused")
    p.add_argument("--smooth", action="store_true",
                   help="also the smoothed attitude (aided and fused modes): NON-CAUSAL, each sample estimated "
                        "from the whole run, before and after it — aided: a Rauch–Tung–Striebel backward pass "
                        "over the filter, with its 1σ; fused: the filter run back from the end, blended with "
                        "the forward run — as smoothed_* CSV columns, the MCAP channel /attitude/smoothed, a "
                        "plot line and summary lines. Reads the log twice; the causal outputs stay as they are")
    p.add_argument("--literal-tuning", choices=("static", "dynamic"), default="dynamic",
                   help="the paper's tuning for --mode paper-literal (default: dynamic)")
    p.add_argument("--imu", choices=imu_messages.IMU_CHOICES, default="auto",
                   help="IMU message to use (default auto: the highest rate with gyro and accel data)")
    p.add_argument("--no-mag", action="store_true", help="ignore the magnetometer (no absolute heading)")
    p.add_argument("--declination-deg", type=float, metavar="D",
                   help="magnetic declination, east positive (default: the calibration file's, else "
                        "the autopilot's own where its automatic declination is off (ArduPilot COMPASS_DEC "
                        "with COMPASS_AUTODEC 0, PX4 EKF2_MAG_DECL without the lookup), else the World "
                        "Magnetic Model at the first GNSS fix, else 0)")
    p.add_argument("--imu-delay-ms", type=float, metavar="MS",
                   help="how late the logged gyro and accelerometer are, from the autopilot's low-pass before "
                        "it logs them; the estimate is carried forward over it and fixes are compared with the "
                        "state that saw their instant (default: from ArduPilot's INS_GYRO_FILTER and "
                        "INS_ACCEL_FILTER in the log, else ArduPilot's defaults for an ArduPilot log, each less "
                        "half the IMU's sample interval, as ArduPilot's samples are the filtered values at their "
                        "stamp rather than means over the interval before it; else 0; 0 turns it off; a value "
                        "given is carried as it is)")
    p.add_argument("--gnss-delay-ms", type=float, metavar="MS",
                   help="how much older a receiver fix is than its stamp (aided mode; default: ArduPilot's "
                        "GPS1_DELAY_MS when set, else its u-blox driver's 120 ms for an ArduPilot log, whose "
                        "fixes are stamped when the autopilot receives them; else 0)")
    p.add_argument("--summary-json", metavar="FILE", help="also write the summary as JSON")
    p.add_argument("--save-learned", metavar="FILE.toml",
                   help="write the process noise the aided filter learned over this log (its IMU white noise "
                        "scale and gyro bias walk, the summary's `learned` line) as the [aided] table of "
                        "calibration file FILE (created if absent, its other tables kept): the vehicle's next "
                        "replay or serve with --calib FILE starts from it, its σ honest from the first fixes "
                        "instead of cautious for minutes; one log, aided mode")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("batches of logs")
    g.add_argument("--out-dir", metavar="DIR", help="per-log outputs (-o FORMAT, --plot png) go here as "
                   "LOGNAME.EXT, keeping each log's sub-directory below the directory given as INPUT")
    runner = g.add_mutually_exclusive_group()
    runner.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                        help="replay N logs at a time in separate processes (default 1: in this process)")
    runner.add_argument("--dask", metavar="ADDRESS", help="run the logs as tasks on a Dask distributed "
                        "cluster (tcp://HOST:8786; needs mavatt[dask]); paths must be readable by the workers")
    g.add_argument("--summary-table", metavar="FILE", help="write one row per log as FILE.csv or FILE.parquet "
                   "(Parquet needs pyarrow: mavatt[dask])")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def format_summary(s: dict) -> str:
    """The summary as the lines printed on stdout."""
    lines = [
        f"{s['input']}: {s['records']} records, {s['bytes_skipped']} bytes skipped"
        + (" (truncated tail)" if s["truncated_tail"] else ""),
        f"  IMU        {s['imu'].upper()} from system {s['sysid']}: {s['samples_used']} of {s['samples_read']} "
        f"samples used, {s['rate_hz']} Hz, {s['duration_s']} s",
        f"  rejected   {s['rejected_saturated']} saturated, {s['rejected_non_finite']} non-finite; "
        f"{s['duplicates']} duplicates, {s['reordered']} reordered dropped; "
        f"{s['gaps']} gaps (longest {s['longest_gap_s']} s); {s['resets']} resets",
        f"  mode       {s['mode']}{' (auto)' if s.get('mode_requested') == 'auto' else ''}; magnetometer "
        f"{s['magnetometer']}; declination {s['declination_deg']}°{_plus_minus(s['declination_sigma_deg'])} "
        f"({s['declination_source']})",
    ]
    d = s.get("delays")
    if d is not None and (d["gyro_ms"] or d.get("receiver_ms")):
        parts = []
        if d["gyro_ms"]:
            parts.append(f"gyro {d['gyro_ms']} ms, accelerometer {d['accel_ms']} ms late ({d['source']}): the "
                         f"attitude carried {'forward' if d['gyro_ms'] > 0 else 'back'} over it")
        if d.get("receiver_ms"):
            parts.append(f"receiver fixes {d['receiver_ms']} ms older than their stamps ({d['receiver_source']})")
        lines.append("  delays     " + "; ".join(parts))
    g = s.get("gnss")
    if g is not None:
        rate = f"{g['rate_hz']} Hz" if g["rate_hz"] is not None else "no rate"
        lines.append(f"  GNSS       {g['source'] or 'receiver'}: {g['fixes_read']} fixes read, {g['fixes_3d']} 3-D "
                     f"({rate}): "
                     f"{g['fixes_used']} used, {g['fixes_rejected']} rejected by the gate, "
                     f"{g['fixes_stale']} too late, {g['fixes_repeated']} repeated, "
                     f"{g['during_alignment']} during the alignment; {g['position_resets']} position resets, "
                     f"{g['gnss_restarts']} (re)starts of aiding")
        lost, disturbed, rejected = g["gnss_lost"], g["magnetometer_disturbed"], g["magnetometer_rejected"]
        blind = g["heading_unobservable"]
        lines.append(f"  lapses     GNSS aiding lost {lost['intervals']}× ({lost['seconds']} s in all) after it began; "
                     f"magnetometer disturbed {disturbed['intervals']}× ({disturbed['seconds']} s), "
                     f"rejected {rejected['intervals']}× ({rejected['seconds']} s); heading unobservable "
                     f"{blind['intervals']}× ({blind['seconds']} s)")
        sig = g["sigma_median_deg"]
        if sig["samples"]:
            lines.append(f"  σ          median 1σ roll {sig['roll']}°, pitch {sig['pitch']}°, yaw {sig['yaw']}° "
                         f"({sig['samples']} samples with the filter's covariance; CSV sigma_*_deg)")
        nis = g["velocity_nis"]
        if nis["terms"]:
            verdict = ("σ conservative on this log" if nis["mean"] < 0.5 else
                       "σ too small on this log" if nis["mean"] > 2.0 else "σ fits within a factor 2 in variance")
            lines.append(f"  consistency GNSS velocity ν²/S mean {nis['mean']} over {nis['terms']} terms (1 when the "
                         f"filter's noise model fits the log): {verdict}")
        learned = g.get("learned_noise")
        if learned:
            def ms(v):
                return "—" if v is None else f"{v} m/s"
            lag = pipeline.learned_receiver_lag_ms(s)
            lag_text = "—" if lag is None else f"{lag:.1f} ms"
            start = s.get("noise_start")
            started = ("" if not start else f"; started from ×{start['imu_noise_scale']} and "
                       f"{start['gyro_bias_walk_rad_s_sqrt_s']} rad/s/√s, the calibration's [aided]")
            compass = learned.get("compass_lag_ms")
            compass_text = "" if compass is None else f"; compass lag {compass} ms"
            correction = g.get("declination_correction_deg")
            compass_text += "" if correction is None else f"; declination {correction:+g}° from the model's"
            lines.append(f"  learned    IMU white noise ×{learned['imu_noise_scale']} of the defaults' variance; "
                         f"gyro bias walk {learned['gyro_bias_walk_rad_s_sqrt_s']} rad/s/√s; "
                         f"receiver velocity 1σ {ms(learned['vel_sigma_m_s'])} horizontal, "
                         f"{ms(learned['vel_d_sigma_m_s'])} vertical; receiver lag {lag_text} "
                         f"({pipeline.assumed_receiver_lag_ms(s):g} assumed){compass_text} (last run){started}")
    for k, run in enumerate(s["runs"]):
        label = f"  run {k + 1}    " if len(s["runs"]) > 1 else "  alignment  "
        if not run["aligned"]:
            lines.append(label + run["note"])
            continue
        rest = "ended by motion" if run["ended_by_motion"] else "full window at rest"
        bias = "bias from rest" if run["bias_from_rest"] else "bias from prior"
        lines.append(label + f"roll {run['roll_deg']:.2f}° pitch {run['pitch_deg']:.2f}° yaw "
                     f"{run['yaw_deg']:.2f}°{'' if run['has_heading'] else ' (no heading)'} over "
                     f"{run['alignment_samples']} samples, {rest}, {bias} "
                     f"{run['gyro_bias_deg_s']} °/s")
    lines += _compare_lines(s["compare"], "")
    sm = s.get("smoothed")
    if sm is not None:
        sig = sm["sigma_median_deg"]
        lines.append("  smoothed   NON-CAUSAL: each sample from the whole run, before and after it (CSV smoothed_*, "
                     f"MCAP /attitude/smoothed); {sm['method']}, "
                     + (f"{sm['epochs']} epochs" if sm["method"] != "forward-backward" else "the fused filter run back "
                        f"over {sm['epochs']} samples")
                     + (f"; median 1σ roll {sig['roll']}°, pitch {sig['pitch']}°, yaw {sig['yaw']}°"
                        if sig["samples"] else "")
                     + ("; the receiver never aided, so the smoothed attitude is the causal one (--mode fused "
                        "smooths without a receiver)" if sm["method"] != "forward-backward" and not sm["epochs"]
                        else ""))
        lines += _compare_lines(sm["compare"], "smoothed ")
    return "\n".join(lines)


def _plus_minus(sigma_deg: float | None) -> str:
    """" ± σ°" for a declination the model gave (its own error), nothing for one given or unknown."""
    return f" ± {sigma_deg}°" if sigma_deg else ""


def _compare_lines(compare: dict, prefix: str) -> list[str]:
    lines = []
    for name, d in compare.items():
        label = prefix + ("vs ATTITUDE" if name == "vehicle" else f"vs {d['reference']} (truth)")
        yaw = (f", yaw {d['yaw_rms_deg']:.3f}/{d['yaw_max_deg']:.3f}, total {d['total_rms_deg']:.3f}/"
               f"{d['total_max_deg']:.3f}" if d["yaw_rms_deg"] is not None else ", no heading compared")
        lines.append(f"  {label:<12} RMS/max deg over {d['samples']} samples: roll {d['roll_rms_deg']:.3f}/"
                     f"{d['roll_max_deg']:.3f}, pitch {d['pitch_rms_deg']:.3f}/{d['pitch_max_deg']:.3f}{yaw}")
    return lines


def _progress_bar(path: str, enabled: bool):
    if not enabled or not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=os.path.getsize(path), unit="B", unit_scale=True, desc=os.path.basename(path),
               leave=False, file=sys.stderr)

    def update(done: int) -> None:
        bar.update(done - bar.n)

    return bar, update


def _is_batch(args: argparse.Namespace) -> bool:
    return (len(args.input) > 1 or os.path.isdir(args.input[0]) or args.dask is not None
            or args.out_dir is not None or args.summary_table is not None)


def run(args: argparse.Namespace) -> int:
    if args.save_learned and _is_batch(args):
        raise ConfigError("--save-learned takes one log: each flight learns its own noise")
    if args.save_learned and (args.no_gnss or args.mode not in ("auto", "aided")):
        raise ConfigError(f"--save-learned keeps what aided mode learns: not with "
                          f"{'--no-gnss' if args.no_gnss else '--mode ' + args.mode}")
    if _is_batch(args):
        from bridge.replay import batch

        return batch.run(args)
    path = args.input[0]
    for out in args.output:
        if os.path.splitext(out)[1].lower() not in outputs.OUTPUT_FORMATS:
            raise ConfigError(f"-o {out}: unknown output format (use {', '.join(outputs.OUTPUT_FORMATS)})")
    if args.plot:
        from bridge.replay.plotting import load_pyplot

        load_pyplot()  # fail before the work when matplotlib is missing
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file" if not os.path.exists(path) else f"{path}: not a file")
    cal = calibfile.load(args.calib) if args.calib else None
    bar, update = _progress_bar(path, not args.no_progress)
    try:
        summary = pipeline.replay_into(path, args, cal, outputs.open_sinks(path, logformat.sniff(path), args.output,
                                                                     args.plot), update)
    finally:
        if bar is not None:
            bar.close()
    print(format_summary(summary))
    if args.summary_json:
        try:
            with open(args.summary_json, "w") as f:
                json.dump(summary, f, indent=2)
                f.write("\n")
        except OSError as exc:
            raise MavattError(f"cannot write {args.summary_json}: {exc.strerror or exc}") from exc
    if args.save_learned:
        save_learned(args.save_learned, path, summary)
    return 0


def save_learned(target: str, path: str, summary: dict) -> None:
    """``--save-learned``: the summary's learned process noise into ``target``'s ``[aided]``."""
    learned = (summary.get("gnss") or {}).get("learned_noise")
    if not learned:
        raise ConfigError(f"--save-learned: {path} taught the aided filter nothing (mode {summary['mode']}"
                          f"{'' if summary['mode'] != 'aided' else ', no fix used'}); {target} not written")
    calibfile.save_noise_start(target, NoiseStart.from_learned(learned, os.path.basename(path)))
    print(f"  saved      the learned noise as [aided] of {target}")
