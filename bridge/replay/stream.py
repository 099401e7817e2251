"""The replay of one log, streamed: read a chunk, estimate its samples, hand them on, forget them.

Memory does not grow with the log (:class:`bridge.logs.logscan.StreamedLog` holds one chunk of a
tlog at a time; the estimator, the time rules and the comparisons carry only their state),
so a multi-GB tlog replays in the memory of a short one. What needs a view of the whole log
is decided on its first part (:data:`bridge.logs.logscan.DECIDE_BYTES`, so on the whole of any
shorter log): the vehicle and its IMU stream (``--imu auto``), the magnetometer's units, its
presence, the declination parameter and the pairing tolerance.

Per chunk, the chosen stream's samples are converted to SI (:func:`bridge.logs.imu_messages.to_si`),
the calibration's accelerometer bias and magnetometer offset removed, duplicates and
reordered samples dropped by the time rules (:class:`bridge.logs.timeline_batch.StreamClassifier`),
and each run (a flight-controller reset starts the next) goes through its own
:class:`estimator.attitude.AttitudeEstimator` in chunks, which gives the numbers of one batch
over the run. The outputs (:class:`bridge.replay.chunks.Sink`) receive every chunk's
estimates and references; the summary comes from running sums.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numba
import numpy as np
from numpy.typing import NDArray

from bridge.logs import contents, imu_messages, logscan, timeline, timeline_batch, units
from bridge.logs.delays import NO_DELAY, SensorDelays
from bridge.logs.imu_messages import RawStream
from bridge.logs.timeline import Verdict
from bridge.replay import compare
from bridge.replay.chunks import EstimateChunk, ReferenceChunk, Sink, StreamInfo
from bridge.replay.smoothing import SmoothedFusedRun, SmoothedRun, SmootherFiles
from calib.model import Calibration
from estimator import aided, latency, uncertainty
from estimator.attitude import AlignmentSummary, AttitudeEstimator, EstimatorParams, GyroModel
from estimator.gnss import GnssFixes

logger = logging.getLogger(__name__)

_INTERVAL_BINS = 1 << 20  # intervals (µs) counted exactly below ~1 s; longer ones share the last bin


@dataclass
class _Run:
    """One run between flight-controller resets: its estimator while it lasts, then what the
    summary needs of it (:meth:`end`), so that nothing of an ended run's chunks stays alive."""

    estimator: AttitudeEstimator | None
    first_time_usec: int
    samples: int = 0
    last_time_usec: int = 0
    summary: AlignmentSummary | None = None
    gnss_counts: aided.AidedCounts | None = None
    learned_noise: aided.LearnedNoise | None = None
    gnss_fixes_during_alignment: int = 0
    declination_rad: float = 0.0
    declination_sigma_rad: float = 0.0  # the model's error in it (0: given)
    declination_correction_rad: float = 0.0  # what the aided filter learned of that error
    aiding_started: bool = False  # aided mode: the receiver has aided this run
    smoothed: SmoothedRun | SmoothedFusedRun | None = None  # --smooth, the second pass: its smoothed attitude

    def end(self) -> None:
        e = self.estimator
        if e is None:
            return
        self.summary, self.gnss_fixes_during_alignment = e.summary, e.gnss_fixes_during_alignment
        self.gnss_counts = replace(e.gnss_counts) if e.gnss_counts is not None else None
        self.learned_noise = e.gnss_learned_noise
        self.declination_rad = e.current_declination_rad
        self.declination_sigma_rad = e.declination_sigma_rad
        self.declination_correction_rad = e.declination_correction_rad
        self.estimator = None


@dataclass
class Intervals:
    """How often a per-sample condition began, and for how long in all it held (from the first
    sample with it to the last of each stretch); stretches end at a run's end."""

    count: int = 0
    seconds: float = 0.0
    _on: bool = False
    _t_prev: int | None = None

    def add(self, t_usec: NDArray[np.int64], on: NDArray[np.bool_]) -> None:
        if not t_usec.size:
            return
        prev_on = np.concatenate([[self._on], on[:-1]])
        prev_t = np.concatenate([[t_usec[0] if self._t_prev is None else self._t_prev], t_usec[:-1]])
        self.count += int(np.count_nonzero(on & ~prev_on))
        self.seconds += float(np.sum((t_usec - prev_t)[on & prev_on])) * 1e-6
        self._on, self._t_prev = bool(on[-1]), int(t_usec[-1])

    def end_run(self) -> None:
        self._on, self._t_prev = False, None

    def as_dict(self) -> dict:
        return {"intervals": self.count, "seconds": round(self.seconds, 2)}


class SigmaMedians:
    """The median 1σ of roll, pitch and yaw over a replay, in bounded memory: a histogram per
    axis with 200 log-spaced bins a decade from 10⁻⁴° to 10³° (a median within 1.2 %)."""

    EDGES_DEG = np.logspace(-4.0, 3.0, 1401)

    def __init__(self) -> None:
        self.counts = np.zeros((3, self.EDGES_DEG.size + 1), np.int64)

    def add(self, sigma_rad: NDArray[np.float64]) -> None:
        known = np.all(np.isfinite(sigma_rad), axis=1)
        for axis in range(3):
            bins = np.searchsorted(self.EDGES_DEG, np.degrees(sigma_rad[known, axis]))
            self.counts[axis] += np.bincount(bins, minlength=self.counts.shape[1])

    def as_dict(self) -> dict:
        n = int(self.counts[0].sum())
        out: dict = {"samples": n}
        for axis, name in enumerate(("roll", "pitch", "yaw")):
            if not n:
                out[name] = None
                continue
            k = int(np.searchsorted(np.cumsum(self.counts[axis]), (n + 1) // 2))
            lo, hi = self.EDGES_DEG[max(k - 1, 0)], self.EDGES_DEG[min(k, self.EDGES_DEG.size - 1)]
            out[name] = float(f"{math.sqrt(lo * hi):.3g}")  # the bin's geometric centre
        return out


@dataclass
class _Counts:
    samples_read: int = 0
    saturated: int = 0
    non_finite: int = 0
    intervals: NDArray[np.int64] = field(default_factory=lambda: np.zeros(_INTERVAL_BINS, np.int64))

    def add_intervals(self, steps: NDArray[np.int64]) -> None:
        _count_into(self.intervals, np.ascontiguousarray(steps, np.int64))

    def median_interval(self) -> float:
        """np.median of every forward interval within runs (exact unless the median is ≥ ~1 s)."""
        n = int(self.intervals.sum())
        if n == 0:
            return float("nan")
        cum = np.cumsum(self.intervals)
        lo = int(np.searchsorted(cum, (n - 1) // 2, side="right"))
        hi = int(np.searchsorted(cum, n // 2, side="right"))
        return 0.5 * (lo + hi)


@numba.njit(cache=True, nogil=True)
def _count_into(counts, steps):  # pragma: no cover - compiled
    """counts[step clipped to the bins] += 1 for each step (a histogram that never reallocates)."""
    last = counts.size - 1
    for s in steps:
        counts[max(0, min(s, last))] += 1


@dataclass(frozen=True)
class Setup:
    """The choices made on the log's first part (see the module docstring)."""

    sysid: int
    source: imu_messages.ImuSource  # the chosen stream's message
    magnetometer_factor: float
    use_mag: bool
    tolerance_usec: float
    interval_usec: float  # the stream's median sample interval on the log's first part (NaN: none)
    truth_kind: str | None  # the key of the truth track (its name in the summary: the track's kind)
    kind_names: dict[str, str]  # reference key → name as the log calls it (onboard logs: ATT, …)


def choose(log: logscan.StreamedLog, imu: str, no_mag: bool, scale: units.RawScale) -> Setup:
    """The vehicle, its stream and the rest of :class:`Setup` from the log's first part."""
    prefix = log.prefix
    sysid, _, stream = logscan.choose_vehicle_stream(prefix, imu)
    factor = imu_messages.mag_factor(stream)
    if factor != 1.0:
        logger.warning("HIGHRES_IMU magnetometer reads ~10⁶ too large (ArduPilot before 2026 sends µG): "
                       "rescaled by 1e-6")
    samples = imu_messages.to_si(stream, scale, factor)
    valid_t = samples.t_usec[samples.valid]
    verdicts, _ = timeline_batch.classify(valid_t)
    steps = [np.diff(valid_t[r]) for r in timeline.runs(verdicts)]
    steps_all = np.concatenate(steps) if steps else np.zeros(0, np.int64)
    interval = float(np.median(steps_all)) if steps_all.size else float("nan")
    tolerance = max(1.5 * interval, 2000.0) if math.isfinite(interval) else 2000.0
    if not no_mag and not samples.has_mag:
        logger.info("no magnetometer data in %s: attitude without absolute heading", stream.source.name.upper())
    truth = prefix.truth(sysid)
    truth_key = next((k for k in contents.TRUTH_PRIORITY if prefix.references.get((sysid, k)) is truth), None)
    names = {key: track.kind for (sid, key), track in prefix.references.items() if sid == sysid}
    return Setup(sysid, stream.source, factor, not no_mag and samples.has_mag, tolerance, interval, truth_key, names)


def needed_msgids(setup: Setup) -> set[int]:
    """The MAVLink messages a replay with ``setup`` reads: its IMU stream's, ATTITUDE and the
    truth's (every truth message while none was seen on the log's first part)."""
    truth = ({logscan.TRUTH_MSGIDS[setup.truth_kind]} if setup.truth_kind in logscan.TRUTH_MSGIDS
             else set(logscan.TRUTH_MSGIDS.values()))
    return {setup.source.msgid, logscan.ATTITUDE} | truth


class StreamReplay:
    """Replays one log into ``sinks``: :meth:`run` returns the summary's numbers (a dict).

    ``--smooth`` (aided and fused modes; :mod:`bridge.replay.smoothing`): with ``record_to`` each
    run is recorded for the smoother; with ``smoothed_from`` (the smoothed records of the same
    log) every estimate carries its smoothed attitude and σ, and the summary their numbers.
    ``delays``: how late the IMU samples and the receiver's fixes are (:mod:`bridge.logs.delays`):
    the estimators run on the IMU's own clock (each fix compared with the state that saw its
    instant), and every attitude they give, causal and smoothed, is carried forward to its stamp."""

    def __init__(self, log: logscan.StreamedLog, setup: Setup, params: EstimatorParams, model: GyroModel | None,
                 cal: Calibration | None, scale: units.RawScale, sinks: list[Sink], *,
                 record_to: SmootherFiles | None = None, smoothed_from: SmootherFiles | None = None,
                 delays: SensorDelays = NO_DELAY) -> None:
        self.log = log
        self._delays = delays
        self._record_to = record_to
        self._smoothed_from = smoothed_from
        self.setup = setup
        self.params = params
        self.model = model
        self.scale = scale
        self.sinks = sinks
        self._accel_bias = np.asarray(cal.accel_bias_m_s2) if cal is not None else None
        self._mag_offset = np.asarray(cal.mag_offset_gauss) if cal is not None else None
        self._clock = timeline_batch.StreamClassifier()
        self._pairings = {"vehicle": compare.StreamPairing(setup.tolerance_usec),
                          "truth": compare.StreamPairing(setup.tolerance_usec)}
        # the smoothed attitude's comparisons, beside the causal ones
        self._smoothed_pairings = ({name: compare.StreamPairing(setup.tolerance_usec) for name in self._pairings}
                                   if smoothed_from is not None else {})
        self._runs: list[_Run] = []
        self._counts = _Counts()
        self._truth_kind = setup.truth_kind
        self._aided = params.mode == "aided"
        self._gnss = GnssFixes.empty()  # the current chunk's fixes, until its samples take them
        self._gnss_received = 0
        self._receivers: set[int] = set()
        self._gnss_usable = 0
        self._gnss_span_usec: list[int] = []  # first and last arrival of a usable fix
        # aided mode: stretches without the receiver's aiding once it had begun, and of the
        # magnetometer found disturbed or rejected
        self._intervals = {name: Intervals() for name in ("gnss_lost", "magnetometer_disturbed",
                                                           "magnetometer_rejected", "heading_unobservable")}
        self._sigma = SigmaMedians()
        self._smoothed_sigma = SigmaMedians()
        self._velocity_nis = [0.0, 0]  # aided.velocity_nis summed over the chunks: Σ ν²/S, terms

    def run(self) -> dict:
        s = self.setup
        info = StreamInfo(self.log.path, self.log.format, s.sysid, s.source.name, s.use_mag, self._aided,
                          self._smoothed_from is not None)
        for sink in self.sinks:
            sink.start(info)
        for chunk in self.log.chunks():
            if self._aided:
                self._take_gnss(chunk.gnss.get(s.sysid))
            part = chunk.streams.get((s.sysid, s.source.name))
            if part is not None:
                est = self._estimate(*part)
                for sink in self.sinks:  # none while recording for the smoother (est None)
                    sink.estimates(est)
            if self._record_to is None:  # the recording pass has no outputs and its numbers go unread
                self._references(chunk)
        return self._numbers()

    def _take_gnss(self, fixes: GnssFixes | None) -> None:
        """The chunk's receiver fixes (arrival order), held for its samples (:meth:`_gnss_for`)."""
        if fixes is None or not len(fixes):
            return
        self._gnss_received += len(fixes)
        self._receivers.update(np.unique(fixes.receiver).tolist())
        usable = fixes.usable()
        n_usable = int(usable.sum())
        if n_usable:
            self._gnss_usable += n_usable
            arrivals = fixes.t_arrival_usec[usable]
            if not self._gnss_span_usec:
                self._gnss_span_usec = [int(arrivals[0]), int(arrivals[-1])]
            self._gnss_span_usec[1] = int(arrivals[-1])
        self._gnss = GnssFixes.concatenate([self._gnss, fixes]) if len(self._gnss) else fixes

    def _gnss_for(self, t_first: int, t_last: int, last_piece: bool) -> GnssFixes | None:
        """The held fixes of one run's piece of samples [t_first, t_last] (all that remain, for the
        chunk's last piece: later ones wait for the next chunk's samples in the run's queue). A
        reset inside a chunk splits it into pieces. When the receiver's times went back with it
        (a reboot: arrival more than ``RESET_BACKSTEP_USEC`` before an earlier one), the fixes up
        to that point are the ended run's; otherwise arrival times tell the runs apart: those that
        arrived up to the piece's last sample. A fix from before a piece's first sample that no
        earlier piece took belongs to the run that was cut (dropped)."""
        held = self._gnss
        if not self._aided or not len(held):
            return None
        if last_piece:
            self._gnss = GnssFixes.empty()
            return held
        arrival = held.t_arrival_usec
        back = np.flatnonzero(arrival[1:] < np.maximum.accumulate(arrival)[:-1] - timeline.RESET_BACKSTEP_USEC)
        n = int(back[0]) + 1 if back.size else int(np.searchsorted(arrival, t_last, side="left"))
        first = int(np.searchsorted(arrival[:n], t_first, side="left"))
        self._gnss = held.take(slice(n, None))
        return held.take(slice(first, n))

    def _estimate(self, t_usec: NDArray[np.int64], values: NDArray[np.float64],
                  record_index: NDArray[np.int64]) -> EstimateChunk | None:
        """The chunk's samples of the chosen stream, through the time rules and the estimators
        (None while recording for the smoother: nothing to give)."""
        samples = imu_messages.to_si(RawStream(self.setup.sysid, self.setup.source, t_usec, values,
                                               record_index), self.scale, self.setup.magnetometer_factor)
        c = self._counts
        c.samples_read += t_usec.size
        c.saturated += samples.saturated
        c.non_finite += samples.non_finite
        valid = np.flatnonzero(samples.valid)
        verdicts = self._clock.classify(samples.t_usec[valid])
        keep = verdicts <= Verdict.RESET
        used = valid[keep]
        # A reset starts a new run; so does the first sample of all.
        starts = np.flatnonzero(verdicts[keep] == Verdict.RESET)
        if not self._runs and used.size and (starts.size == 0 or starts[0] != 0):
            starts = np.concatenate([[0], starts])
        # Every sample of a chunk is used, in the common case: then no copies.
        pick = (lambda a: a) if used.size == t_usec.size else (lambda a: a[used])
        accel = pick(samples.accel_m_s2)
        mag = pick(samples.mag_gauss)
        if self._accel_bias is not None:
            accel = accel - self._accel_bias
            mag = np.where(np.any(mag != 0, axis=1, keepdims=True), mag - self._mag_offset, 0.0)
        t = pick(samples.t_usec)
        gyro = pick(samples.gyro_rad_s)
        rec = pick(record_index)
        pieces = []
        bounds = np.concatenate([[0], starts, [used.size]]).astype(np.int64)
        last = max((k for k in range(bounds.size - 1) if bounds[k] < bounds[k + 1]), default=-1)
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
            if a == b:
                continue
            if a in starts:
                self._start_run(int(t[a]), int(rec[a]))
            gnss = self._gnss_for(int(t[a]), int(t[b - 1]), k == last)
            pieces.append(self._run_piece(t[a:b], gyro[a:b], accel[a:b], mag[a:b], gnss))
        if self._record_to is not None:
            return None
        if len(pieces) == 1:
            fields = pieces[0]
        elif pieces:
            fields = {name: np.concatenate([p[name] for p in pieces]) for name in pieces[0]}
        else:
            fields = self._empty_fields()
        return EstimateChunk(t, rec, gyro_rad_s=gyro, accel_m_s2=accel, mag_gauss=mag, **fields)

    def _empty_fields(self) -> dict[str, np.ndarray]:
        """The estimate's fields of no sample (:meth:`_run_piece`'s, for a chunk without any)."""
        v3, v4 = np.zeros((0, 3)), np.zeros((0, 4))
        out = {"q_nb": v4, "rate_rad_s": v3, "innovation_rad_s": v3, "bias_rad_s": v3, "aligned": np.zeros(0, bool)}
        if self._aided:
            out.update(vel_n_m_s=v3, accel_bias_m_s2=v3, gnss_verdict=np.zeros(0, np.int64),
                       gnss_innovation=np.zeros((0, 6)), aided_status=np.zeros(0, np.int8), sigma_rad=v3)
        if self._smoothed_from is not None:
            out.update(smoothed_q_nb=v4, smoothed_sigma_rad=v3)
        return out

    def _start_run(self, t_usec: int, record: int) -> None:
        if self._runs:
            logger.debug("run %d starts at record %d (IMU time went back)", len(self._runs) + 1, record)
            self._end_run()
            for stretch in self._intervals.values():
                stretch.end_run()
        estimator = AttitudeEstimator(self.params, self.model,
                                      record_smoother=self._record_to is not None and self._aided)
        estimator.set_imu_delay(self._delays.gyro_s)
        self._runs.append(_Run(estimator, t_usec, 0, t_usec))
        if self._smoothed_from is not None:
            self._runs[-1].smoothed = self._smoothed_from.run(len(self._runs) - 1)
        for p in (*self._pairings.values(), *self._smoothed_pairings.values()):
            p.start_run(record)

    def _end_run(self) -> None:
        run = self._runs[-1]
        if self._record_to is not None and run.estimator is not None:
            self._record_to.end_run(len(self._runs) - 1, run.estimator)
        run.end()

    def _run_piece(self, t, gyro, accel, mag, gnss: GnssFixes | None = None) -> dict[str, np.ndarray] | None:
        """One run's piece of samples through its estimator: the :class:`EstimateChunk` fields it
        gives; while recording for the smoother, only the record."""
        run = self._runs[-1]
        steps = np.diff(t) if run.samples == 0 else np.diff(np.concatenate([[run.last_time_usec], t]))
        self._counts.add_intervals(steps)
        run.samples += t.size
        run.last_time_usec = int(t[-1])
        delay = self._delays
        if gnss is not None:
            gnss = gnss.lagged(delay.fix_shift_usec)
        # fused --smooth's second pass: the filter's outputs as the first pass recorded them
        fused = run.smoothed.forward(t.size) if isinstance(run.smoothed, SmoothedFusedRun) else None
        res = run.estimator.update_batch(t, gyro, accel, mag if self.params.use_mag else None, gnss, fused)
        if self._record_to is not None:
            used_mag = mag if self.params.use_mag else np.zeros_like(mag)
            self._record_to.record(len(self._runs) - 1, run.estimator, t, gyro, accel, used_mag, res.q_nb,
                                   res.bias_per_sample_rad_s)
            return None
        q = latency.advance(res.q_nb, res.rate_rad_s, delay.gyro_s)
        for p in self._pairings.values():
            p.estimates(t, q, res.aligned)
        out = {"q_nb": q, "rate_rad_s": res.rate_rad_s, "innovation_rad_s": res.innovation_rad_s,
               "bias_rad_s": res.bias_per_sample_rad_s, "aligned": res.aligned}
        if self._aided:
            out.update(self._aided_fields(run, t, res))
        if run.smoothed is not None:
            cov = res.attitude_cov if self._aided else np.full((t.size, 6), np.nan)
            q_s, cov_s = run.smoothed.samples(t, res.q_nb, cov)
            q_s = latency.advance(q_s, res.rate_rad_s, delay.gyro_s)
            sigma_s = uncertainty.euler_sigma(q_s, cov_s)
            self._smoothed_sigma.add(sigma_s)
            for p in self._smoothed_pairings.values():
                p.estimates(t, q_s, res.aligned)
            out.update(smoothed_q_nb=q_s, smoothed_sigma_rad=sigma_s)
        return out

    def _aided_fields(self, run: _Run, t: NDArray[np.int64], res) -> dict[str, np.ndarray]:
        self._stretches(run, t, res.status)
        # each fix taken at the first sample stamped after its arrival (the last one, if several)
        verdict = np.full(t.size, -1, np.int64)
        innovation = np.full((t.size, 6), np.nan)
        ev = res.gnss_events
        if len(ev):
            total, n = aided.velocity_nis(ev)
            self._velocity_nis[0] += total
            self._velocity_nis[1] += n
            at = np.minimum(np.searchsorted(t, ev.t_arrival_usec, side="right"), t.size - 1)
            verdict[at] = ev.verdict
            innovation[at] = np.column_stack([ev.pos_innovation_m, ev.vel_innovation_m_s])
        sigma = uncertainty.euler_sigma(res.q_nb, res.attitude_cov)
        self._sigma.add(sigma)
        return {"vel_n_m_s": res.vel_n_m_s, "accel_bias_m_s2": res.accel_bias_m_s2, "gnss_verdict": verdict,
                "gnss_innovation": innovation, "aided_status": res.status, "sigma_rad": sigma}

    def _stretches(self, run: _Run, t: NDArray[np.int64], status: NDArray[np.int8]) -> None:
        found = aided.lapses(status, run.aiding_started)
        run.aiding_started = found.aiding_started
        for name, stretch in self._intervals.items():
            stretch.add(t, getattr(found, name))

    def _references(self, chunk: contents.DecodedChunk) -> None:
        sysid = self.setup.sysid
        if self._truth_kind is None:
            self._truth_kind = next((k for k in contents.TRUTH_PRIORITY if (sysid, k) in chunk.references), None)
        for name, kind in (("vehicle", "ATTITUDE"), ("truth", self._truth_kind)):
            part = chunk.references.get((sysid, kind)) if kind is not None else None
            if part is None:
                continue
            rec, t, q = part
            label = self.setup.kind_names.get(kind, kind)
            self._pairings[name].references(label, rec, t, q)
            if self._smoothed_pairings:
                self._smoothed_pairings[name].references(label, rec, t, q)
            ref = ReferenceChunk(label, rec, t, q)
            for sink in self.sinks:
                sink.references(name, ref)
        for pairing in (*self._pairings.values(), *self._smoothed_pairings.values()):
            pairing.chunk_done()

    def _numbers(self) -> dict:
        """The summary's counts, runs and comparisons (:func:`bridge.replay.command.replay_into` adds the rest)."""
        c = self._counts
        stats = self._clock.stats
        if self._runs:
            self._end_run()
        runs = [_run_summary(r) for r in self._runs]
        has_heading = self.params.use_mag and all(r["has_heading"] for r in runs)
        interval = c.median_interval()
        comparisons = _finish(self._pairings, has_heading)
        smoothed = None
        if self._smoothed_from is not None:
            smoothed = {"non_causal": True, "method": ("Rauch–Tung–Striebel" if self._aided else "forward-backward"),
                        "epochs": self._smoothed_from.epochs,
                        "compare": _finish(self._smoothed_pairings, has_heading),
                        "sigma_median_deg": self._smoothed_sigma.as_dict()}
        return {
            "samples_read": c.samples_read,
            "samples_used": sum(r.samples for r in self._runs),
            "rate_hz": round(1e6 / interval, 2) if interval > 0 else None,
            "duration_s": round(sum(r.last_time_usec - r.first_time_usec for r in self._runs) * 1e-6, 3),
            "rejected_saturated": c.saturated,
            "rejected_non_finite": c.non_finite,
            "duplicates": stats.duplicates,
            "reordered": stats.reordered,
            "resets": stats.resets,
            "gaps": stats.gaps,
            "longest_gap_s": round(stats.longest_gap_usec * 1e-6, 3),
            "runs": runs,
            "compare": comparisons,
            "has_heading": has_heading,
            "gnss": self._gnss_numbers() if self._aided else None,
            "smoothed": smoothed,
        }

    def _gnss_numbers(self) -> dict:
        """What aided mode made of the receiver's fixes, over every run."""
        totals: dict[str, int] = {}
        for r in self._runs:
            for name, value in vars(r.gnss_counts).items():
                totals[name] = totals.get(name, 0) + value
            totals["during_alignment"] = totals.get("during_alignment", 0) + r.gnss_fixes_during_alignment
        span = self._gnss_span_usec
        rate = ((self._gnss_usable - 1) / ((span[1] - span[0]) * 1e-6)
                if span and self._gnss_usable > 1 and span[1] > span[0] else None)
        last = self._runs[-1] if self._runs else None
        nis, terms = self._velocity_nis
        learned = [r.learned_noise for r in self._runs if r.learned_noise is not None]
        return {"source": gnss_source(self.log.format, self._receivers), "fixes_read": self._gnss_received,
                "fixes_3d": self._gnss_usable,
                "rate_hz": round(rate, 2) if rate is not None else None, **totals,
                **{name: stretch.as_dict() for name, stretch in self._intervals.items()},
                "sigma_median_deg": self._sigma.as_dict(),
                "velocity_nis": {"mean": round(nis / terms, 3) if terms else None, "terms": terms},
                "learned_noise": _learned_noise_dict(learned[-1]) if learned else None,
                "declination_deg": None if last is None else round(math.degrees(last.declination_rad), 4),
                "declination_sigma_deg": None if last is None else round(math.degrees(last.declination_sigma_rad), 3),
                "declination_correction_deg": (round(math.degrees(last.declination_correction_rad), 3)
                                               if last is not None and last.declination_sigma_rad else None)}


def _learned_noise_dict(n: aided.LearnedNoise) -> dict:
    """The last run's learned noise, for the summary (None where not learned)."""
    def rounded(v: float, digits: int) -> float | None:
        return round(v, digits) if math.isfinite(v) else None
    return {"imu_noise_scale": rounded(n.imu_noise_scale, 4), "vel_sigma_m_s": rounded(n.vel_sigma_m_s, 3),
            "vel_d_sigma_m_s": rounded(n.vel_d_sigma_m_s, 3),
            "gyro_bias_walk_rad_s_sqrt_s": float(f"{n.gyro_bias_walk_rad_s_sqrt_s:.3g}"),
            "receiver_lag_correction_ms": rounded(n.receiver_lag_correction_s * 1e3, 1),
            "compass_lag_ms": rounded(n.compass_lag_s * 1e3, 1)}


# The receiver messages each log format holds (receiver 0, receiver 1), as the summary names them.
_RECEIVER_MESSAGES = {"tlog": ("GPS_RAW_INT", "GPS2_RAW"), "dataflash": ("GPS+GPA", "GPS[1]+GPA[1]"),
                      "ulog": ("vehicle_gps_position/sensor_gps", "")}


def gnss_source(log_format: str, receivers: set[int]) -> str | None:
    """The receiver messages a replay read, by name ("GPS_RAW_INT", "GPS_RAW_INT and GPS2_RAW", ...)."""
    names = _RECEIVER_MESSAGES.get(log_format, ("GNSS", "GNSS 2"))
    found = [names[min(r, 1)] for r in sorted(receivers) if names[min(r, 1)]]
    return " and ".join(dict.fromkeys(found)) or None


def _finish(pairings: dict[str, compare.StreamPairing], has_heading: bool) -> dict:
    """The comparisons of the pairings that found a reference."""
    out = {}
    for name, pairing in pairings.items():
        diff = pairing.finish(has_heading)
        if diff is not None:
            out[name] = diff.as_dict()
    return out


def _run_summary(run: _Run) -> dict:
    s = run.summary
    info = {"first_time_usec": run.first_time_usec, "samples": run.samples}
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

