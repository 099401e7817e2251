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
import math
import os
import sys
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridge import calibfile, compare, imu_messages, logformat, logscan, outputs, units
from bridge.errors import ConfigError, InputError, MavattError
from calib.model import Calibration
from estimator.attitude import MODES, EstimatorParams, estimate_batch

logger = logging.getLogger(__name__)

OUTPUT_FORMATS = (".csv", ".tlog", ".mcap")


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
    p.add_argument("--calib", metavar="FILE", help="calibration file (TOML) from `mavatt calib`")
    p.add_argument("--mode", choices=MODES, default="fused",
                   help="fused (default): drift-free, corrected by accelerometer and magnetometer; "
                        "paper: the paper's method (steps 1–5) with a rate-augmented filter; "
                        "paper-literal: the paper's Kalman filter exactly as printed")
    p.add_argument("--literal-tuning", choices=("static", "dynamic"), default="dynamic",
                   help="the paper's tuning for --mode paper-literal (default: dynamic)")
    p.add_argument("--imu", choices=imu_messages.IMU_CHOICES, default="auto",
                   help="IMU message to use (default auto: the highest rate with gyro and accel data)")
    p.add_argument("--no-mag", action="store_true", help="ignore the magnetometer (no absolute heading)")
    p.add_argument("--declination-deg", type=float, metavar="D",
                   help="magnetic declination, east positive (default: the calibration file's, else "
                        "the log's COMPASS_DEC parameter, else 0)")
    p.add_argument("--summary-json", metavar="FILE", help="also write the summary as JSON")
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


@dataclass
class ReplayResult:
    """Our estimate for every accepted sample, in arrival order, and the summary."""

    t_usec: NDArray[np.int64]
    q_nb: NDArray[np.float64]
    rate_rad_s: NDArray[np.float64]
    record_index: NDArray[np.int64]
    sysid: int
    summary: dict = field(default_factory=dict)
    # Per accepted sample, for the .mcap and plot outputs (None when not kept):
    gyro_rad_s: NDArray[np.float64] | None = None  # (N, 3) as logged, SI, body FRD
    accel_m_s2: NDArray[np.float64] | None = None  # (N, 3) after the calibration's bias
    mag_gauss: NDArray[np.float64] | None = None  # (N, 3) after the calibration's offset (zeros: none)
    bias_rad_s: NDArray[np.float64] | None = None  # (N, 3) the gyro bias the estimator removed
    innovation_rad_s: NDArray[np.float64] | None = None  # (N, 3) the rate filters' innovations
    aligned: NDArray[np.bool_] | None = None  # (N,) false while a run's alignment window fills
    vehicle: logscan.ReferenceTrack | None = None  # the vehicle's own ATTITUDE track
    truth: logscan.ReferenceTrack | None = None  # the simulator's true attitude, when logged


def _declination(args_deg: float | None, cal: Calibration | None, log: logscan.LogContents,
                 sysid: int) -> tuple[float, str]:
    if args_deg is not None:
        return args_deg, "--declination-deg"
    if cal is not None and cal.declination_deg is not None:
        return cal.declination_deg, "calibration file"
    compass_dec = log.params.get((sysid, "COMPASS_DEC"))
    if compass_dec is not None and math.isfinite(compass_dec):
        return math.degrees(compass_dec), "log COMPASS_DEC"
    ekf2_decl = log.params.get((sysid, "EKF2_MAG_DECL"))  # PX4, degrees
    if ekf2_decl is not None and math.isfinite(ekf2_decl):
        return ekf2_decl, "log EKF2_MAG_DECL"
    return 0.0, "none (0)"


def _raw_scale(cal: Calibration | None) -> units.RawScale:
    if cal is None or not cal.units.given:
        return units.ARDUPILOT_SCALE
    u = cal.units
    d = units.ARDUPILOT_SCALE
    return units.RawScale(
        accel_m_s2_per_count=u.accel_m_s2_per_count or d.accel_m_s2_per_count,
        gyro_rad_s_per_count=u.gyro_rad_s_per_count or d.gyro_rad_s_per_count,
        mag_gauss_per_count=u.mag_gauss_per_count or d.mag_gauss_per_count,
        truncated=False,
    )


def _compare_runs(track: logscan.ReferenceTrack | None, run_bounds: list[tuple[int, int, int, int]],
                  t: NDArray[np.int64], q: NDArray[np.float64], aligned: NDArray[np.bool_],
                  tolerance_usec: float, has_heading: bool) -> dict | None:
    """Pair a reference with our aligned outputs run by run (a reference belongs to the run
    whose records it lies among) and summarize the difference."""
    if track is None or not track.t_usec:
        return None
    ref_rec = np.asarray(track.record_index)
    ref_t = np.asarray(track.t_usec, dtype=np.int64)
    ref_q = np.asarray(track.q_nb)
    est_idx, ref_idx = [], []
    for k, (start, stop, rec_first, rec_next) in enumerate(run_bounds):
        in_run = (ref_rec >= (rec_first if k else 0)) & (ref_rec < rec_next)
        sel = np.flatnonzero(in_run)
        i_est, i_ref = compare.pair_by_time(t[start:stop], ref_t[sel], tolerance_usec)
        keep = aligned[start:stop][i_est]
        est_idx.append(start + i_est[keep])
        ref_idx.append(sel[i_ref[keep]])
    e = np.concatenate(est_idx) if est_idx else np.zeros(0, np.int64)
    r = np.concatenate(ref_idx) if ref_idx else np.zeros(0, np.int64)
    diff = compare.difference(track.kind, q[e], ref_q[r], has_heading)
    return diff.as_dict() if diff else None


def replay_file(path: str, args: argparse.Namespace, cal: Calibration | None,
                progress=None) -> ReplayResult:
    """Read, estimate and summarize one log (no output files)."""
    log = logscan.scan_any(path, progress)
    imu = logscan.vehicle_imu(log, args.imu, _raw_scale(cal))
    sysid, stream, samples = imu.sysid, imu.stream, imu.samples
    _, _, record_index = stream.arrays()
    accel = samples.accel_m_s2
    mag = samples.mag_gauss
    if cal is not None:
        accel = accel - np.asarray(cal.accel_bias_m_s2)
        mag = np.where(np.any(mag != 0, axis=1, keepdims=True), mag - np.asarray(cal.mag_offset_gauss), 0.0)
    use_mag = not args.no_mag and samples.has_mag
    if not args.no_mag and not samples.has_mag:
        logger.info("no magnetometer data in %s: attitude without absolute heading", stream.source.name.upper())
    declination_deg, declination_source = _declination(args.declination_deg, cal, log, sysid)
    params = EstimatorParams(mode=args.mode, literal_tuning=args.literal_tuning, use_mag=use_mag,
                             declination_rad=math.radians(declination_deg))
    model = cal.gyro if cal is not None else None

    valid, run_list, tstats = imu.valid, imu.runs, imu.time_stats
    t_parts, q_parts, rate_parts, aligned_parts, rec_parts, run_info, bounds = [], [], [], [], [], [], []
    idx_parts, bias_parts, innov_parts = [], [], []
    offset = 0
    for k, run in enumerate(run_list):
        idx = valid[run]
        res = estimate_batch(samples.t_usec[idx], samples.gyro_rad_s[idx], accel[idx],
                             mag[idx] if use_mag else None, params, model)
        t_parts.append(samples.t_usec[idx])
        q_parts.append(res.q_nb)
        rate_parts.append(res.rate_rad_s)
        aligned_parts.append(res.aligned)
        rec_parts.append(record_index[idx])
        idx_parts.append(idx)
        bias_parts.append(res.bias_per_sample_rad_s if res.bias_per_sample_rad_s is not None
                          else np.broadcast_to(res.bias_rad_s, (idx.size, 3)))
        innov_parts.append(res.innovation_rad_s)
        next_rec = record_index[valid[run_list[k + 1][0]]] if k + 1 < len(run_list) else np.iinfo(np.int64).max
        bounds.append((offset, offset + idx.size, int(record_index[idx[0]]), int(next_rec)))
        offset += idx.size
        run_info.append(_run_summary(res, samples.t_usec[idx]))
    t = np.concatenate(t_parts)
    q = np.concatenate(q_parts)
    rates = np.concatenate(rate_parts)
    aligned = np.concatenate(aligned_parts)
    rec = np.concatenate(rec_parts)

    intervals = np.concatenate([np.diff(p) for p in t_parts]) if t.size > 1 else np.zeros(0)
    interval = float(np.median(intervals)) if intervals.size else float("nan")
    tolerance = max(1.5 * interval, 2000.0) if math.isfinite(interval) else 2000.0
    has_heading = use_mag and all(r["has_heading"] for r in run_info)
    comparisons = {}
    vehicle_track, truth_track = log.references.get((sysid, "ATTITUDE")), log.truth(sysid)
    for name, track in (("vehicle", vehicle_track), ("truth", truth_track)):
        diff = _compare_runs(track, bounds, t, q, aligned, tolerance, has_heading)
        if diff is not None:
            comparisons[name] = diff
    if "vehicle" in comparisons and has_heading and declination_source == "none (0)":
        logger.info("no declination known: the vehicle's ATTITUDE yaw is true heading, ours magnetic")

    summary = {
        "input": os.fspath(path),
        "mode": args.mode,
        "imu": stream.source.name,
        "sysid": sysid,
        "records": log.stats.records,
        "bytes_skipped": log.stats.bytes_skipped,
        "bad_frames": log.stats.bad_frames,
        "truncated_tail": log.stats.truncated_tail,
        "samples_read": int(samples.t_usec.size),
        "samples_used": int(t.size),
        "rate_hz": round(1e6 / interval, 2) if interval > 0 else None,
        "duration_s": round(float(sum((p[-1] - p[0]) for p in t_parts)) * 1e-6, 3),
        "rejected_saturated": samples.saturated,
        "rejected_non_finite": samples.non_finite,
        "duplicates": tstats.duplicates,
        "reordered": tstats.reordered,
        "resets": tstats.resets,
        "gaps": tstats.gaps,
        "longest_gap_s": round(tstats.longest_gap_usec * 1e-6, 3),
        "magnetometer": "rescaled 1e-6 (µG)" if samples.mag_rescaled else ("used" if use_mag else "not used"),
        "declination_deg": round(declination_deg, 4),
        "declination_source": declination_source,
        "calibration": args.calib,
        "runs": run_info,
        "compare": comparisons,
    }
    used = np.concatenate(idx_parts)
    return ReplayResult(t, q, rates, rec, sysid, summary, gyro_rad_s=samples.gyro_rad_s[used],
                        accel_m_s2=accel[used], mag_gauss=mag[used], bias_rad_s=np.concatenate(bias_parts),
                        innovation_rad_s=np.concatenate(innov_parts), aligned=aligned,
                        vehicle=vehicle_track, truth=truth_track)


def _run_summary(res, t_usec: NDArray[np.int64]) -> dict:
    s = res.summary
    info = {"first_time_usec": int(t_usec[0]), "samples": int(t_usec.size)}
    if s is None:
        info.update(aligned=False, has_heading=False, note="log ends inside the alignment window")
        return info
    al = s.alignment
    info.update(
        aligned=True,
        alignment_samples=s.samples,
        ended_by_motion=s.ended_by_motion,
        bias_from_rest=s.bias_from_rest,
        roll_deg=round(math.degrees(al.roll_rad), 4),
        pitch_deg=round(math.degrees(al.pitch_rad), 4),
        yaw_deg=round(math.degrees(al.yaw_rad), 4),
        has_heading=al.has_heading,
        near_gimbal_lock=al.near_gimbal_lock,
        gyro_bias_deg_s=[round(math.degrees(b), 5) for b in s.bias_rad_s],
    )
    return info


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
        f"  mode       {s['mode']}; magnetometer {s['magnetometer']}; declination {s['declination_deg']}° "
        f"({s['declination_source']})",
    ]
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
    for name, d in s["compare"].items():
        label = "vs ATTITUDE" if name == "vehicle" else f"vs {d['reference']} (truth)"
        yaw = (f", yaw {d['yaw_rms_deg']:.3f}/{d['yaw_max_deg']:.3f}, total {d['total_rms_deg']:.3f}/"
               f"{d['total_max_deg']:.3f}" if d["yaw_rms_deg"] is not None else ", no heading compared")
        lines.append(f"  {label:<12} RMS/max deg over {d['samples']} samples: roll {d['roll_rms_deg']:.3f}/"
                     f"{d['roll_max_deg']:.3f}, pitch {d['pitch_rms_deg']:.3f}/{d['pitch_max_deg']:.3f}{yaw}")
    return "\n".join(lines)


def _progress_bar(path: str, enabled: bool):
    if not enabled or not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=os.path.getsize(path), unit="B", unit_scale=True, desc=os.path.basename(path),
               leave=False, file=sys.stderr)

    def update(done: int) -> None:
        bar.update(done - bar.n)

    return bar, update


def write_outputs(path: str, result: ReplayResult, out_paths: list[str], plot: str | None, imu: str) -> None:
    """Write ``result`` of the log at ``path`` to each of ``out_paths`` (format by extension) and
    the figure to ``plot``."""
    for out in out_paths:
        ext = os.path.splitext(out)[1].lower()
        if ext == ".csv":
            outputs.write_csv(out, result.t_usec, result.q_nb, result.rate_rad_s)
        elif ext == ".mcap":
            from bridge.mcap_out import write_replay_mcap

            write_replay_mcap(out, result)
        elif logformat.sniff(path) in ("dataflash", "ulog"):
            outputs.write_onboard_tlog(path, out, result, imu if imu != "auto" else result.summary["imu"])
        else:
            outputs.write_annotated_tlog(path, out, result.record_index, result.t_usec,
                                         result.q_nb, result.rate_rad_s, result.sysid)
    if plot:
        from bridge.plotting import plot_replay

        plot_replay(plot, result)


def _is_batch(args: argparse.Namespace) -> bool:
    return (len(args.input) > 1 or os.path.isdir(args.input[0]) or args.dask is not None
            or args.out_dir is not None or args.summary_table is not None)


def run(args: argparse.Namespace) -> int:
    if _is_batch(args):
        from bridge import batch

        return batch.run(args)
    path = args.input[0]
    for out in args.output:
        if os.path.splitext(out)[1].lower() not in OUTPUT_FORMATS:
            raise ConfigError(f"-o {out}: unknown output format (use {', '.join(OUTPUT_FORMATS)})")
    if args.plot:
        from bridge.plotting import _matplotlib

        _matplotlib()  # fail before the work when matplotlib is missing
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file" if not os.path.exists(path) else f"{path}: not a file")
    cal = calibfile.load(args.calib) if args.calib else None
    bar, update = _progress_bar(path, not args.no_progress)
    try:
        result = replay_file(path, args, cal, update)
    finally:
        if bar is not None:
            bar.close()
    write_outputs(path, result, args.output, args.plot, args.imu)
    print(format_summary(result.summary))
    if args.summary_json:
        try:
            with open(args.summary_json, "w") as f:
                json.dump(result.summary, f, indent=2)
                f.write("\n")
        except OSError as exc:
            raise MavattError(f"cannot write {args.summary_json}: {exc.strerror or exc}") from exc
    return 0


