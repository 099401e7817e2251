"""What a streaming replay hands its outputs, one piece of the log at a time.

``replay`` reads a log in chunks and never holds the whole of it: each chunk's accepted IMU
samples come out as an :class:`EstimateChunk` (our estimate with the inputs it came from) and
the chunk's reference attitudes of the same vehicle as :class:`ReferenceChunk` objects. Every
output (CSV, annotated tlog, MCAP, plot, or :class:`Collector` for callers that want arrays)
is a :class:`Sink` that receives them in log order, so memory stays bounded by the chunk size
whatever the log's length.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class StreamInfo:
    """What the outputs need to know before the first chunk."""

    input_path: str
    log_format: str  # "tlog", "dataflash" or "ulog" (bridge.logs.logformat.sniff)
    sysid: int
    imu: str  # the IMU source's name, e.g. "raw_imu", "imu0"
    has_mag: bool
    has_sigma: bool = False  # the chunks carry sigma_rad (aided mode)
    has_smoothed: bool = False  # the chunks carry smoothed_q_nb and smoothed_sigma_rad (--smooth)


@dataclass(frozen=True)
class EstimateChunk:
    """Consecutive accepted samples, in log order. (N,) and (N, 3) arrays, SI, body FRD.

    ``accel_m_s2`` and ``mag_gauss`` are after the calibration's bias and offset (zeros: no
    field); ``bias_rad_s`` is the gyro bias the estimator removed at each sample;
    ``aligned`` is false while a run's alignment window fills; ``record_index`` the input
    record each sample came from.
    """

    t_usec: NDArray[np.int64]
    record_index: NDArray[np.int64]
    q_nb: NDArray[np.float64]  # (N, 4) w, x, y, z
    rate_rad_s: NDArray[np.float64]
    gyro_rad_s: NDArray[np.float64]
    accel_m_s2: NDArray[np.float64]
    mag_gauss: NDArray[np.float64]
    bias_rad_s: NDArray[np.float64]
    innovation_rad_s: NDArray[np.float64]
    aligned: NDArray[np.bool_]
    # Aided mode only (None otherwise): velocity NED (m/s) and accelerometer bias (m/s²) after each
    # sample, NaN before aiding starts; the fix taken at each sample, if any: its verdict
    # (estimator.aided.FixVerdict, −1: none) and innovations (position m, velocity m/s; NED, (N, 6)).
    vel_n_m_s: NDArray[np.float64] | None = None
    accel_bias_m_s2: NDArray[np.float64] | None = None
    gnss_verdict: NDArray[np.int64] | None = None
    gnss_innovation: NDArray[np.float64] | None = None
    # estimator.aided.status of each sample: the receiver aiding, the magnetometer check's verdict
    aided_status: NDArray[np.int8] | None = None
    # 1σ of roll, pitch and yaw (N, 3) rad from the filter's covariance, NaN before aiding starts
    sigma_rad: NDArray[np.float64] | None = None
    # --smooth only: the smoothed attitude (N, 4) — non-causal, from the whole run — and its 1σ (N, 3)
    # (before aiding starts: the causal attitude, NaN)
    smoothed_q_nb: NDArray[np.float64] | None = None
    smoothed_sigma_rad: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.t_usec.size)

    def rows(self, s: slice | NDArray) -> EstimateChunk:
        """Rows ``s`` of every field (an index array, mask or slice)."""
        return EstimateChunk(**{f.name: None if (v := getattr(self, f.name)) is None else v[s]
                                for f in fields(EstimateChunk)})

    @property
    def aided(self) -> bool:
        return self.vel_n_m_s is not None


@dataclass(frozen=True)
class ReferenceChunk:
    """Reference attitudes of one kind (ATTITUDE, HIL_STATE_QUATERNION, …) found in one chunk."""

    kind: str
    record_index: NDArray[np.int64]
    t_usec: NDArray[np.int64]
    q_nb: NDArray[np.float64]  # (M, 4)


class Sink(Protocol):
    """An output of a replay. ``start`` once, then ``estimates``/``references`` in log order,
    then ``close`` with the summary — or with None when the replay failed, and the sink then
    removes what it wrote."""

    def start(self, info: StreamInfo) -> None: ...

    def estimates(self, chunk: EstimateChunk) -> None: ...

    def references(self, name: str, chunk: ReferenceChunk) -> None: ...  # name: "vehicle" or "truth"

    def close(self, summary: dict | None) -> None: ...


def close_all(sinks: list[Sink], summary: dict) -> None:
    """Close every sink with the summary; when one fails, the rest are closed as failed (their
    files removed) and the first error propagates."""
    for k, sink in enumerate(sinks):
        try:
            sink.close(summary)
        except BaseException:
            for rest in sinks[k + 1:]:
                rest.close(None)
            raise


@dataclass
class Collected:
    """A whole replay in memory: the concatenated :class:`EstimateChunk` fields, the
    reference tracks by name, and the summary."""

    info: StreamInfo
    summary: dict
    references: dict[str, ReferenceChunk]
    t_usec: NDArray[np.int64]
    record_index: NDArray[np.int64]
    q_nb: NDArray[np.float64]
    rate_rad_s: NDArray[np.float64]
    gyro_rad_s: NDArray[np.float64]
    accel_m_s2: NDArray[np.float64]
    mag_gauss: NDArray[np.float64]
    bias_rad_s: NDArray[np.float64]
    innovation_rad_s: NDArray[np.float64]
    aligned: NDArray[np.bool_]
    vel_n_m_s: NDArray[np.float64] | None = None  # aided mode only, as in EstimateChunk
    accel_bias_m_s2: NDArray[np.float64] | None = None
    gnss_verdict: NDArray[np.int64] | None = None
    gnss_innovation: NDArray[np.float64] | None = None
    aided_status: NDArray[np.int8] | None = None
    sigma_rad: NDArray[np.float64] | None = None
    smoothed_q_nb: NDArray[np.float64] | None = None  # --smooth only
    smoothed_sigma_rad: NDArray[np.float64] | None = None

    @property
    def sysid(self) -> int:
        return self.info.sysid

    @property
    def vehicle(self) -> ReferenceChunk | None:
        return self.references.get("vehicle")

    @property
    def truth(self) -> ReferenceChunk | None:
        return self.references.get("truth")


_ESTIMATE_FIELDS = tuple(f.name for f in fields(EstimateChunk))
_EMPTY_SHAPES = {"t_usec": ((0,), np.int64), "record_index": ((0,), np.int64), "q_nb": ((0, 4), np.float64),
                 "aligned": ((0,), np.bool_), "gnss_verdict": ((0,), np.int64), "gnss_innovation": ((0, 6), np.float64),
                 "aided_status": ((0,), np.int8), "smoothed_q_nb": ((0, 4), np.float64)}
_AIDED_FIELDS = ("vel_n_m_s", "accel_bias_m_s2", "gnss_verdict", "gnss_innovation", "aided_status", "sigma_rad",
                 "smoothed_q_nb", "smoothed_sigma_rad")


@dataclass
class Collector:
    """A sink that keeps everything (memory grows with the log: for tests, benchmarks and
    small logs). After ``close``, :attr:`result` holds the :class:`Collected` replay."""

    result: Collected | None = None
    _info: StreamInfo | None = None
    _parts: dict[str, list[np.ndarray]] = field(default_factory=lambda: {n: [] for n in _ESTIMATE_FIELDS})
    _refs: dict[str, list[ReferenceChunk]] = field(default_factory=dict)

    def start(self, info: StreamInfo) -> None:
        self._info = info

    def estimates(self, chunk: EstimateChunk) -> None:
        for name in _ESTIMATE_FIELDS:
            self._parts[name].append(getattr(chunk, name))

    def references(self, name: str, chunk: ReferenceChunk) -> None:
        self._refs.setdefault(name, []).append(chunk)

    def close(self, summary: dict | None) -> None:
        if summary is None or self._info is None:
            return
        arrays = {}
        for name, parts in self._parts.items():
            if name in _AIDED_FIELDS and any(p is None for p in parts):
                arrays[name] = None
                continue
            shape, dtype = _EMPTY_SHAPES.get(name, ((0, 3), np.float64))
            arrays[name] = np.concatenate(parts) if parts else np.zeros(shape, dtype)
        refs = {name: concat_references(parts) for name, parts in self._refs.items()}
        self.result = Collected(self._info, summary, refs, **arrays)


def concat_references(parts: list[ReferenceChunk]) -> ReferenceChunk:
    """One :class:`ReferenceChunk` from consecutive ones of the same kind."""
    return ReferenceChunk(parts[0].kind, np.concatenate([p.record_index for p in parts]),
                          np.concatenate([p.t_usec for p in parts]), np.concatenate([p.q_nb for p in parts]))
