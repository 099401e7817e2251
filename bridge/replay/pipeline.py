"""One log through the streamed pipeline into its sinks, and the summary of it: the replay
that ``mavatt replay`` runs for one log and each worker of a batch runs for each.

The log is read in chunks (:class:`bridge.logs.logscan.StreamedLog`), the IMU stream and the mode
chosen from its first part, the declination from the first source that has it (``--declination-deg``,
the calibration, the autopilot's parameter, the world magnetic model at the first fix), and the
estimate streamed (:class:`bridge.replay.stream.StreamReplay`) into the sinks' own thread.
"""

from __future__ import annotations

import argparse
import logging
import math
import os

from bridge.declination import NO_DECLINATION, WMM_AT_FIX, first_place, given_declination, resolve_mode
from bridge.errors import InputError
from bridge.logs import gnss_messages, logscan, units
from bridge.replay import stream as replay_stream
from bridge.replay.chunks import Collected, Collector, Sink, close_all
from bridge.replay.sink_thread import SinkThread
from calib.model import Calibration
from estimator import aided
from estimator.attitude import EstimatorParams

logger = logging.getLogger(__name__)


def replay_into(path: str, args: argparse.Namespace, cal: Calibration | None, sinks: list[Sink],
                progress=None, *, chunk_bytes: int | None = None, decide_bytes: int | None = None) -> dict:
    """Replay one log into ``sinks`` (:mod:`bridge.replay.stream`, bounded memory) and return
    its summary. On failure every sink is closed with None (it removes its file) and the
    error propagates. The sinks run in a thread of their own (:class:`bridge.replay.sink_thread.SinkThread`),
    overlapping the estimation. ``chunk_bytes``, ``decide_bytes``: see :class:`bridge.logs.logscan.StreamedLog`."""
    sinks = [SinkThread(sinks)] if sinks else []
    try:
        log = logscan.StreamedLog(path, progress, decide_bytes, chunk_bytes)
        scale = units.raw_scale(cal)
        setup = replay_stream.choose(log, args.imu, args.no_mag, scale)
        place = first_place(log.prefix.gnss.get(setup.sysid))
        mode = resolve_mode(args.mode, args.no_gnss, place is not None)
        log.decode_only(replay_stream.needed_msgids(setup) | (set(gnss_messages.GNSS_MSGIDS) if mode == "aided"
                                                                else set()))
        given = given_declination(args.declination_deg, cal, log.prefix.params, setup.sysid)
        declination_known = given is not None
        if given is not None:
            declination_deg, declination_source = given
        elif mode == "aided":  # the estimator takes it from the model at the first fix, causally
            declination_deg, declination_source = 0.0, WMM_AT_FIX
        else:
            dec = aided.declination_at(place, None) if place is not None else None
            declination_deg, declination_source = ((math.degrees(dec), WMM_AT_FIX) if dec is not None
                                                   else (0.0, NO_DECLINATION))
            declination_known = True
        params = EstimatorParams(mode=mode, literal_tuning=args.literal_tuning, use_mag=setup.use_mag,
                                 declination_rad=math.radians(declination_deg), declination_known=declination_known)
        model = cal.gyro if cal is not None else None
        log.forget_prefix()
        numbers = replay_stream.StreamReplay(log, setup, params, model, cal, scale, sinks).run()
        if numbers["samples_used"] == 0:
            raise InputError(f"{path}: no usable {setup.source.name.upper()} sample "
                             f"({numbers['rejected_saturated']} saturated, {numbers['rejected_non_finite']} "
                             "non-finite)")
    except BaseException:
        for sink in sinks:
            sink.close(None)
        raise
    gnss = numbers.get("gnss")
    if declination_source == WMM_AT_FIX and mode == "aided":
        if gnss is not None and gnss["declination_deg"] is not None and (gnss["fixes_used"] or
                                                                         gnss["during_alignment"]):
            declination_deg = gnss["declination_deg"]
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
    summary.update({k: v for k, v in numbers.items() if k not in ("runs", "compare", "has_heading", "gnss")})
    summary.update({
        "magnetometer": ("rescaled 1e-6 (µG)" if setup.magnetometer_factor != 1.0
                         else ("used" if setup.use_mag else "not used")),
        "declination_deg": round(declination_deg, 4),
        "declination_source": declination_source,
        "calibration": args.calib,
        "gnss": gnss,
        "runs": numbers["runs"],
        "compare": numbers["compare"],
    })
    close_all(sinks, summary)
    return summary


def replay_file(path: str, args: argparse.Namespace, cal: Calibration | None, progress=None,
                **chunking: int | None) -> Collected:
    """Replay one log into memory (a :class:`~bridge.replay.chunks.Collector`): every
    per-sample array and the summary. For tests, benchmarks and short logs; the CLI streams."""
    collector = Collector()
    replay_into(path, args, cal, [collector], progress, **chunking)
    return collector.result
