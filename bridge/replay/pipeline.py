"""One log through the streamed pipeline into its sinks, and the summary of it: the replay
that ``mavatt replay`` runs for one log and each worker of a batch runs for each.

The log is read in chunks (:class:`bridge.logs.logscan.StreamedLog`), the IMU stream and the mode
chosen from its first part, the declination from the first source that has it (``--declination-deg``,
the calibration, the autopilot's parameter, the world magnetic model at the first fix), and the
estimate streamed (:class:`bridge.replay.stream.StreamReplay`) into the sinks' own thread.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import os
from dataclasses import dataclass

from bridge.declination import NO_DECLINATION, WMM_AT_FIX, first_place, given_declination, resolve_mode
from bridge.errors import ConfigError, InputError
from bridge.logs import gnss_messages, logscan, units
from bridge.logs.delays import SensorDelays, sensor_delays
from bridge.replay import stream as replay_stream
from bridge.replay.chunks import Collected, Collector, Sink, close_all
from bridge.replay.sink_thread import SinkThread
from bridge.replay.smoothing import SmootherFiles, grown_log_error
from calib.model import Calibration
from estimator import aided
from estimator.attitude import EstimatorParams

logger = logging.getLogger(__name__)


@dataclass
class _Prepared:
    """A log opened for a streamed replay, with the choices made on its first part."""

    log: logscan.StreamedLog
    setup: replay_stream.Setup
    mode: str
    scale: units.RawScale
    params: EstimatorParams
    declination_deg: float
    declination_source: str
    declination_sigma_deg: float | None  # 1σ: the model's error in its declination, 0 given, None unknown
    delays: SensorDelays


def _prepare(path: str, args: argparse.Namespace, cal: Calibration | None, progress, decide_bytes: int | None,
             chunk_bytes: int | None) -> _Prepared:
    log = logscan.StreamedLog(path, progress, decide_bytes, chunk_bytes)
    scale = units.raw_scale(cal)
    setup = replay_stream.choose(log, args.imu, args.no_mag, scale)
    place = first_place(log.prefix.gnss.get(setup.sysid))
    mode = resolve_mode(args.mode, args.no_gnss, place is not None)
    if getattr(args, "smooth", False) and mode not in ("aided", "fused"):
        raise ConfigError(f"{path}: --smooth smooths the aided and fused filters, not {mode} mode")
    log.decode_only(replay_stream.needed_msgids(setup) | (set(gnss_messages.GNSS_MSGIDS) if mode == "aided"
                                                            else set()))
    given = given_declination(args.declination_deg, cal, log.prefix.params, setup.sysid)
    declination_known = given is not None
    if given is not None:
        (declination_deg, declination_source), declination_sigma_deg = given, 0.0
    elif mode == "aided":  # the estimator takes it from the model at the first fix, causally
        declination_deg, declination_source, declination_sigma_deg = 0.0, WMM_AT_FIX, None
    else:
        ef = aided.earth_field_at(place, None) if place is not None else None
        declination_deg, declination_source = ((ef.declination_deg, WMM_AT_FIX) if ef is not None
                                               else (0.0, NO_DECLINATION))
        declination_sigma_deg = ef.declination_sigma_deg if ef is not None else None
        declination_known = True
    params = EstimatorParams(mode=mode, literal_tuning=args.literal_tuning, use_mag=setup.use_mag,
                             declination_rad=math.radians(declination_deg), declination_known=declination_known)
    if cal is not None:
        params = cal.tuned(params)
    delays = sensor_delays(getattr(args, "imu_delay_ms", None), getattr(args, "gnss_delay_ms", None),
                           log.prefix.params, log.prefix.autopilots, setup.sysid, setup.interval_usec * 1e-6)
    log.forget_prefix()
    return _Prepared(log, setup, mode, scale, params, declination_deg, declination_source, declination_sigma_deg,
                     delays)


def _halves(progress, second: bool, size: int):
    """Progress over the file of ``size`` bytes for each of --smooth's two passes: the first half, the second."""
    if progress is None:
        return None
    return lambda done: progress(done // 2 + (size // 2 if second else 0))


@contextlib.contextmanager
def _warnings_once():
    """--smooth's first pass meets every warning the second will give again: keep it quiet."""
    root = logging.getLogger("bridge")
    level = root.level
    root.setLevel(max(logging.ERROR, level))
    try:
        yield
    finally:
        root.setLevel(level)


def replay_into(path: str, args: argparse.Namespace, cal: Calibration | None, sinks: list[Sink],
                progress=None, *, chunk_bytes: int | None = None, decide_bytes: int | None = None) -> dict:
    """Replay one log into ``sinks`` (:mod:`bridge.replay.stream`, bounded memory) and return
    its summary. On failure every sink is closed with None (it removes its file) and the
    error propagates. The sinks run in a thread of their own (:class:`bridge.replay.sink_thread.SinkThread`),
    overlapping the estimation. ``chunk_bytes``, ``decide_bytes``: see :class:`bridge.logs.logscan.StreamedLog`.

    ``args.smooth``: the log is replayed twice (:mod:`bridge.replay.smoothing`): first to record
    the filter for the smoother, then into the sinks with the smoothed attitude."""
    sinks = [SinkThread(sinks)] if sinks else []
    smooth = getattr(args, "smooth", False)
    smoothing = None
    model = cal.gyro if cal is not None else None
    try:
        if smooth:
            size = os.path.getsize(path)
            with _warnings_once():
                first = _prepare(path, args, cal, _halves(progress, False, size), decide_bytes, chunk_bytes)
                smoothing = SmootherFiles(first.mode, first.params.max_dt_s)
                replay_stream.StreamReplay(first.log, first.setup, first.params, model, cal, first.scale, [],
                                           record_to=smoothing, delays=first.delays).run()
                del first  # the first pass's log and its read-ahead buffers, before the second pass
            smoothing.smooth()
            if os.path.getsize(path) != size:  # still being written: the second pass would read another log
                raise grown_log_error()
            progress = _halves(progress, True, size)
        prep = _prepare(path, args, cal, progress, decide_bytes, chunk_bytes)
        log, setup, mode = prep.log, prep.setup, prep.mode
        declination_deg, declination_source = prep.declination_deg, prep.declination_source
        declination_sigma_deg = prep.declination_sigma_deg
        numbers = replay_stream.StreamReplay(log, setup, prep.params, model, cal, prep.scale, sinks,
                                             smoothed_from=smoothing, delays=prep.delays).run()
        if numbers["samples_used"] == 0:
            raise InputError(f"{path}: no usable {setup.source.name.upper()} sample "
                             f"({numbers['rejected_saturated']} saturated, {numbers['rejected_non_finite']} "
                             "non-finite)")
    except BaseException:
        for sink in sinks:
            sink.close(None)
        raise
    finally:
        if smoothing is not None:
            smoothing.close()
    gnss = numbers.get("gnss")
    if declination_source == WMM_AT_FIX and mode == "aided":
        if gnss is not None and gnss["declination_deg"] is not None and (gnss["fixes_used"] or
                                                                         gnss["during_alignment"]):
            declination_deg, declination_sigma_deg = gnss["declination_deg"], gnss["declination_sigma_deg"]
        else:
            declination_source = NO_DECLINATION
    if declination_source == NO_DECLINATION and setup.use_mag:
        logger.warning("no declination known (no --declination-deg, calibration or parameter, and no GNSS "
                       "fix): heading is magnetic, the vehicle's own yaw is true heading")
    st = log.stats
    summary = {
        "input": os.fspath(path),
        "mode": mode,
        "mode_requested": args.mode,
        "imu": setup.source.name,
        "sysid": setup.sysid,
        "records": st.records,
        "bytes_skipped": st.bytes_skipped,
        "bad_frames": st.bad_frames,
        "truncated_tail": st.truncated_tail,
    }
    summary.update({k: v for k, v in numbers.items() if k not in ("runs", "compare", "has_heading", "gnss",
                                                                  "smoothed")})
    summary.update({
        "magnetometer": ("rescaled 1e-6 (µG)" if setup.magnetometer_factor != 1.0
                         else ("used" if setup.use_mag else "not used")),
        "declination_deg": round(declination_deg, 4),
        "declination_source": declination_source,
        "declination_sigma_deg": None if declination_sigma_deg is None else round(declination_sigma_deg, 3),
        "delays": _delays(prep.delays, mode),
        "calibration": args.calib,
        "noise_start": None if cal is None or cal.noise_start is None else dataclasses.asdict(cal.noise_start),
        "gnss": gnss,
        "smoothed": numbers["smoothed"],
        "runs": numbers["runs"],
        "compare": numbers["compare"],
    })
    close_all(sinks, summary)
    return summary


def _delays(d: SensorDelays, mode: str) -> dict:
    """The summary's ``delays``: the IMU's, and the receiver's where aided mode reads its fixes."""
    out = {"gyro_ms": round(d.gyro_s * 1e3, 2), "accel_ms": round(d.accel_s * 1e3, 2), "source": d.source}
    if mode == "aided":
        out.update(receiver_ms=round(d.receiver_s * 1e3, 2), receiver_source=d.receiver_source)
    return out


def assumed_receiver_lag_ms(summary: dict) -> float:
    """The receiver lag a replay assumed (ms; the summary's ``delays``, 0 without one)."""
    return (summary.get("delays") or {}).get("receiver_ms") or 0.0


def learned_receiver_lag_ms(summary: dict) -> float | None:
    """The receiver lag aided mode ended with (ms): the one assumed plus the correction learned
    (``gnss.learned_noise``); None where nothing was learned."""
    correction = ((summary.get("gnss") or {}).get("learned_noise") or {}).get("receiver_lag_correction_ms")
    return None if correction is None else round(assumed_receiver_lag_ms(summary) + correction, 1)


def replay_file(path: str, args: argparse.Namespace, cal: Calibration | None, progress=None,
                **chunking: int | None) -> Collected:
    """Replay one log into memory (a :class:`~bridge.replay.chunks.Collector`): every
    per-sample array and the summary. For tests, benchmarks and short logs; the CLI streams."""
    collector = Collector()
    replay_into(path, args, cal, [collector], progress, **chunking)
    return collector.result
