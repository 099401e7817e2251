"""``mavatt replay`` over many logs: in this process, in ``--jobs N`` processes, or as tasks on a
Dask distributed cluster (``--dask ADDRESS``), all through one per-log function,
:func:`process_log` (a log's path and the options → its summary row, outputs written).

A failing log becomes a row with its error (one line in the table) and never stops the batch;
the exit code is 0 when at least one log was replayed, 2 when none was.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass

from bridge import calibfile
from bridge.errors import ConfigError, InputError, MavattError, TransportError
from bridge.logs import logformat
from bridge.replay import outputs, pipeline

logger = logging.getLogger(__name__)

LOG_FORMATS = ("tlog", "dataflash", "ulog")
LOG_EXTENSIONS = (".tlog", ".bin", ".ulg")
OUT_FORMATS = ("csv", "tlog", "mcap")
TABLE_COLUMNS = (
    "file", "ok", "error", "imu", "sysid", "samples_read", "samples_used", "rate_hz", "duration_s",
    "rejected", "duplicates", "reordered", "gaps", "resets",
    "vehicle_roll_rms_deg", "vehicle_pitch_rms_deg", "vehicle_yaw_rms_deg", "vehicle_total_rms_deg",
    "truth_roll_rms_deg", "truth_pitch_rms_deg", "truth_yaw_rms_deg", "truth_total_rms_deg",
    # --smooth: the smoothed (non-causal) attitude's, empty without it
    "smoothed_vehicle_total_rms_deg", "smoothed_truth_roll_rms_deg", "smoothed_truth_pitch_rms_deg",
    "smoothed_truth_yaw_rms_deg", "smoothed_truth_total_rms_deg",
    # aided mode: the filter's self-check (mean ν²/S of its GNSS velocity innovations; 1 when its σ fits),
    # and the noise it learned (the IMU noise scale, the gyro bias walk, the receiver's horizontal velocity 1σ),
    # and the receiver's lag (ms; the assumed one and the learned correction)
    "gnss_velocity_nis", "gnss_imu_noise_scale", "gnss_gyro_bias_walk", "gnss_vel_sigma_m_s", "gnss_receiver_lag_ms",
    "elapsed_s",
)


@dataclass(frozen=True)
class ReplayOptions:
    """What the estimate of every log in a batch depends on (the replay flags; picklable)."""

    mode: str = "auto"
    literal_tuning: str = "dynamic"
    imu: str = "auto"
    no_mag: bool = False
    declination_deg: float | None = None
    calib: str | None = None  # path of the calibration file, read where the log is processed
    verbose: bool = False
    no_gnss: bool = False
    smooth: bool = False
    imu_delay_ms: float | None = None
    gnss_delay_ms: float | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ReplayOptions:
        calib = os.path.abspath(args.calib) if args.calib else None
        return cls(args.mode, args.literal_tuning, args.imu, args.no_mag, args.declination_deg, calib, args.verbose,
                   args.no_gnss, args.smooth, args.imu_delay_ms, args.gnss_delay_ms)


@dataclass(frozen=True)
class LogJob:
    """One log of a batch: its path (as the workers see it), how the table names it, and the
    paths of its outputs (format by extension) and figure."""

    path: str
    name: str
    outputs: tuple[str, ...] = ()
    plot: str | None = None


def process_log(job: LogJob, options: ReplayOptions) -> dict:
    """Replay one log and write its outputs. Never raises for a bad log: the row's ``error``
    holds the one-line reason. Row: ``file``, ``ok``, ``error``, ``summary`` (as
    ``--summary-json`` of a single log) and ``elapsed_s``."""
    start = time.perf_counter()
    row: dict = {"file": job.name, "ok": False, "error": None, "summary": None}
    try:
        if not os.path.isfile(job.path):
            raise InputError(f"{job.path}: no such file" if not os.path.exists(job.path) else f"{job.path}: not a file")
        cal = calibfile.load(options.calib) if options.calib else None
        for out in (*job.outputs, *([job.plot] if job.plot else [])):
            parent = os.path.dirname(out)
            if parent:
                os.makedirs(parent, exist_ok=True)
        sinks = outputs.open_sinks(job.path, logformat.sniff(job.path), list(job.outputs), job.plot)
        row.update(ok=True, summary=pipeline.replay_into(job.path, options, cal, sinks))
    except MavattError as exc:
        row["error"] = str(exc)
    except MemoryError:
        row["error"] = "out of memory"
    except Exception as exc:  # a batch boundary: one log's internal error must not stop the others
        logger.debug("internal error in %s", job.path, exc_info=True)
        row["error"] = f"internal error: {type(exc).__name__}: {exc}"
    row["elapsed_s"] = round(time.perf_counter() - start, 3)
    return row


def find_logs(inputs: Sequence[str]) -> list[tuple[str, str]]:
    """(path, name) of every log: each INPUT file as given, and below each INPUT directory
    (recursively, sorted) every file whose content is a tlog, DataFlash or ULog log, and every
    .tlog, .bin or .ulg file whatever its content (a damaged log is then reported, not
    skipped silently); ``name`` is the path below that directory, or the file name for a file
    given directly."""
    found: list[tuple[str, str]] = []
    for item in inputs:
        if not os.path.isdir(item):
            found.append((item, os.path.basename(item)))
            continue
        below = []
        for root, dirs, files in os.walk(item):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            for f in sorted(files):
                path = os.path.join(root, f)
                try:
                    kind = logformat.sniff(path)
                except InputError:
                    kind = "unreadable"
                if kind in LOG_FORMATS or os.path.splitext(f)[1].lower() in LOG_EXTENSIONS:
                    below.append((path, os.path.relpath(path, item)))
        if not below:
            raise InputError(f"{item}: no log (.tlog, .bin, .ulg by content) in this directory or below")
        found.extend(below)
    return found


def _format(value: str) -> str:
    return value.lower().lstrip(".")


def make_jobs(found: Iterable[tuple[str, str]], args: argparse.Namespace, absolute: bool) -> list[LogJob]:
    """Jobs with their output paths: ``--out-dir``/NAME-without-extension.FORMAT."""
    formats = [_format(o) for o in args.output]
    for o, f in zip(args.output, formats, strict=True):
        if f not in OUT_FORMATS:
            raise ConfigError(f"-o {o}: in a batch -o names a format ({', '.join(OUT_FORMATS)}) written per log "
                              "into --out-dir")
    plot = _format(args.plot) if args.plot else None
    if plot is not None and plot != "png":
        raise ConfigError(f"--plot {args.plot}: in a batch --plot is png, written per log into --out-dir")
    if (formats or plot) and not args.out_dir:
        raise ConfigError("per-log outputs in a batch need --out-dir DIR")
    if args.out_dir and not (formats or plot):
        raise ConfigError("--out-dir without -o FORMAT or --plot png writes nothing")
    jobs, targets = [], {}
    for path, name in found:
        stem = os.path.splitext(name)[0] if args.out_dir else ""
        base = os.path.join(args.out_dir, stem) if args.out_dir else ""
        outs = tuple(f"{base}.{f}" for f in dict.fromkeys(formats))
        png = f"{base}.png" if plot else None
        for target in (*outs, *([png] if png else [])):
            other = targets.setdefault(os.path.abspath(target), path)
            if other != path:
                raise ConfigError(f"{path} and {other} would both write {target}")
        if absolute:
            outs = tuple(os.path.abspath(o) for o in outs)
            png = os.path.abspath(png) if png else None
        jobs.append(LogJob(os.path.abspath(path) if absolute and os.path.exists(path) else path, name, outs, png))
    return jobs


class _Progress:
    """A bar over logs on a terminal (stderr), with the failures counted."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar = None
        self.failed = 0
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="log", desc="replay", file=sys.stderr, leave=False)

    def done(self, row: dict) -> None:
        if not row["ok"]:
            self.failed += 1
        if self.bar is not None:
            if self.failed:
                self.bar.set_postfix(failed=self.failed, refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _failed(job: LogJob, error: str) -> dict:
    return {"file": job.name, "ok": False, "error": error, "summary": None, "elapsed_s": None}


def _worker_init(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="mavatt: %(message)s",
                        stream=sys.stderr)


def run_local(jobs: list[LogJob], options: ReplayOptions, done: Callable[[dict], None]) -> list[dict]:
    """One log after the other in this process (per-log notes below WARNING are quiet unless -v)."""
    quiet = logging.getLogger("bridge")
    saved = quiet.level
    if not options.verbose:
        quiet.setLevel(logging.WARNING)
    rows = []
    try:
        for job in jobs:
            rows.append(process_log(job, options))
            done(rows[-1])
    finally:
        quiet.setLevel(saved)
    return rows


def run_processes(jobs: list[LogJob], options: ReplayOptions, n: int, done: Callable[[dict], None]) -> list[dict]:
    """``n`` worker processes (forkserver: fresh, thread-free processes that start fast)."""
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if "forkserver" in methods:
        ctx.set_forkserver_preload(["bridge.replay.batch"])
    rows: list[dict | None] = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init,
                             initargs=(options.verbose,)) as pool:
        futures = {pool.submit(process_log, job, options): k for k, job in enumerate(jobs)}
        for fut in as_completed(futures):
            k = futures[fut]
            try:
                rows[k] = fut.result()
            except Exception as exc:  # the worker died (BrokenProcessPool) or could not run the task
                rows[k] = _failed(jobs[k], f"worker failed: {type(exc).__name__}: {exc}")
            done(rows[k])
    return [r for r in rows if r is not None]


def _dask_client(address: str):
    try:
        from distributed import Client
    except ImportError as exc:
        raise ConfigError("--dask needs dask.distributed: install mavatt[dask]") from exc
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise TransportError(f"--dask {address}: cannot reach the scheduler ({exc})") from exc


def run_dask(client, jobs: list[LogJob], options: ReplayOptions, done: Callable[[dict], None]) -> list[dict]:
    """Each log a task on the cluster behind ``client`` (a distributed.Client); the workers read
    the logs and write the outputs at the paths given, so both must be reachable from them."""
    from distributed import as_completed as dask_completed

    futures = client.map(process_log, jobs, options=options, pure=False,
                         key=[f"mavatt-replay-{k}-{os.path.basename(j.path)}" for k, j in enumerate(jobs)])
    index = {f.key: k for k, f in enumerate(futures)}
    rows: list[dict | None] = [None] * len(jobs)
    for fut in dask_completed(futures):
        k = index[fut.key]
        try:
            rows[k] = fut.result()
        except Exception as exc:  # the task itself failed (worker lost, KilledWorker, unpicklable result)
            rows[k] = _failed(jobs[k], f"task failed: {type(exc).__name__}: {exc}")
        done(rows[k])
        fut.release()
    return [r for r in rows if r is not None]


def _rms(d: dict | None, axis: str) -> float | None:
    return None if d is None else d.get(f"{axis}_rms_deg")


def flat_row(row: dict) -> dict:
    """The row as ``--summary-table`` holds it (TABLE_COLUMNS)."""
    s = row.get("summary") or {}
    cmp = s.get("compare", {})
    flat = {"file": row["file"], "ok": row["ok"], "error": row["error"], "imu": s.get("imu"),
            "sysid": s.get("sysid"), "samples_read": s.get("samples_read"), "samples_used": s.get("samples_used"),
            "rate_hz": s.get("rate_hz"), "duration_s": s.get("duration_s"),
            "rejected": (s["rejected_saturated"] + s["rejected_non_finite"]) if s else None,
            "duplicates": s.get("duplicates"), "reordered": s.get("reordered"), "gaps": s.get("gaps"),
            "resets": s.get("resets"), "elapsed_s": row.get("elapsed_s")}
    gnss = s.get("gnss") or {}
    flat["gnss_velocity_nis"] = (gnss.get("velocity_nis") or {}).get("mean")
    learned = gnss.get("learned_noise") or {}
    flat["gnss_imu_noise_scale"] = learned.get("imu_noise_scale")
    flat["gnss_gyro_bias_walk"] = learned.get("gyro_bias_walk_rad_s_sqrt_s")
    flat["gnss_vel_sigma_m_s"] = learned.get("vel_sigma_m_s")
    flat["gnss_receiver_lag_ms"] = pipeline.learned_receiver_lag_ms(s)
    smoothed = (s.get("smoothed") or {}).get("compare", {})
    for ref in ("vehicle", "truth"):
        for axis in ("roll", "pitch", "yaw", "total"):
            flat[f"{ref}_{axis}_rms_deg"] = _rms(cmp.get(ref), axis)
            flat[f"smoothed_{ref}_{axis}_rms_deg"] = _rms(smoothed.get(ref), axis)
    return {k: flat[k] for k in TABLE_COLUMNS}


def _rms_cell(d: dict | None) -> str:
    if d is None:
        return "-"
    if d.get("total_rms_deg") is not None:
        return f"{d['total_rms_deg']:.3f}"
    return f"{math.hypot(d['roll_rms_deg'], d['pitch_rms_deg']):.3f} tilt"


def format_table(rows: Sequence[dict]) -> str:
    """One line per log: file, samples used, rate, duration, resets, RMS attitude difference
    (deg; total, or roll/pitch only as "tilt" without heading) to the vehicle's ATTITUDE and to
    the truth; a failed log shows its error instead."""
    width = max([len("FILE"), *(len(r["file"]) for r in rows)])
    lines = [f"{'FILE':<{width}}  {'SAMPLES':>8}  {'RATE_HZ':>8}  {'DUR_S':>8}  {'RESETS':>6}  "
             f"{'VS_VEHICLE_RMS_DEG':>18}  {'VS_TRUTH_RMS_DEG':>16}"]
    for r in rows:
        if not r["ok"]:
            lines.append(f"{r['file']:<{width}}  error: {r['error']}")
            continue
        s = r["summary"]
        lines.append(f"{r['file']:<{width}}  {s['samples_used']:>8}  {s['rate_hz']!s:>8}  {s['duration_s']:>8.1f}  "
                     f"{s['resets']:>6}  {_rms_cell(s['compare'].get('vehicle')):>18}  "
                     f"{_rms_cell(s['compare'].get('truth')):>16}")
    return "\n".join(lines)


def write_table(path: str, rows: Sequence[dict]) -> None:
    """``--summary-table``: CSV (stdlib) or Parquet (pyarrow), by extension."""
    flat = [flat_row(r) for r in rows]
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".parquet":
            try:
                import pyarrow as pa
                import pyarrow.parquet as pq
            except ImportError as exc:
                raise ConfigError("--summary-table .parquet needs pyarrow: install mavatt[dask]") from exc
            pq.write_table(pa.Table.from_pylist(flat, schema=_arrow_schema(pa)), path)
        else:
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=TABLE_COLUMNS)
                w.writeheader()
                w.writerows({k: "" if v is None else v for k, v in r.items()} for r in flat)
    except OSError as exc:
        raise MavattError(f"cannot write {path}: {exc.strerror or exc}") from exc


def _arrow_schema(pa):
    types = {"file": pa.string(), "ok": pa.bool_(), "error": pa.string(), "imu": pa.string()}
    ints = {"sysid", "samples_read", "samples_used", "rejected", "duplicates", "reordered", "gaps", "resets"}
    return pa.schema([(c, types.get(c, pa.int64() if c in ints else pa.float64())) for c in TABLE_COLUMNS])


def _check_table_path(path: str | None) -> None:
    if path and os.path.splitext(path)[1].lower() not in (".csv", ".parquet"):
        raise ConfigError(f"--summary-table {path}: use FILE.csv or FILE.parquet")


def run(args: argparse.Namespace) -> int:
    """``mavatt replay`` with several logs: the table on stdout, exit 0 when any log replayed."""
    if args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: must be at least 1")
    _check_table_path(args.summary_table)
    if args.plot:
        from bridge.replay.plotting import load_pyplot

        load_pyplot()
    if args.calib:
        calibfile.load(args.calib)  # a bad calibration file fails the batch once, up front
    options = ReplayOptions.from_args(args)
    client = None
    if args.dask is not None:
        if not args.verbose:
            logging.getLogger("distributed").setLevel(logging.WARNING)
        client = _dask_client(args.dask)
    try:
        local = [i for i in args.input if os.path.exists(i)]
        remote = [i for i in args.input if not os.path.exists(i)]
        found = find_logs(args.input) if client is None or not remote else (
            find_logs(local) + client.submit(find_logs, remote, pure=False).result())
        jobs = make_jobs(found, args, absolute=client is not None)
        started = time.perf_counter()
        progress = _Progress(len(jobs), not args.no_progress)
        try:
            if client is not None:
                rows = run_dask(client, jobs, options, progress.done)
            elif args.jobs > 1 and len(jobs) > 1:
                rows = run_processes(jobs, options, min(args.jobs, len(jobs)), progress.done)
            else:
                rows = run_local(jobs, options, progress.done)
        finally:
            progress.close()
        elapsed = time.perf_counter() - started
    finally:
        if client is not None:
            client.close()
    ok = sum(r["ok"] for r in rows)
    how = f"on {args.dask}" if client is not None else (f"in {min(args.jobs, len(jobs))} processes"
                                                         if args.jobs > 1 and len(jobs) > 1 else "in this process")
    print(format_table(rows))
    print(f"{len(rows)} logs: {ok} replayed, {len(rows) - ok} failed, {elapsed:.1f} s {how}")
    if args.summary_json:
        try:
            with open(args.summary_json, "w") as f:
                json.dump({"logs": rows}, f, indent=2)
                f.write("\n")
        except OSError as exc:
            raise MavattError(f"cannot write {args.summary_json}: {exc.strerror or exc}") from exc
    if args.summary_table:
        write_table(args.summary_table, rows)
    if not ok:
        raise InputError(f"no log replayed ({len(rows)} failed)")
    return 0
