"""What every log reader produces: the IMU streams, reference attitudes, parameters and GNSS
fixes of one log (:class:`LogContents`), or of one chunk of it (:class:`DecodedChunk`).

The tlog scan (:mod:`bridge.logs.logscan`), the DataFlash reader (:mod:`bridge.logs.dataflash`,
:mod:`bridge.logs.dataflash_stream`) and the ULog reader (:mod:`bridge.logs.ulog`) all fill
these, so the pipeline never asks which format it was given.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from bridge.logs.imu_messages import RawStream
from bridge.logs.tlog import TlogStats
from estimator.gnss import GnssFixes

# Truth, best first: MAVLink (tlog), then onboard logs (ArduPilot SITL's SIM, PX4 SITL's ground truth).
TRUTH_PRIORITY = ("HIL_STATE_QUATERNION", "SIM_STATE", "SIMSTATE", "SIM", "vehicle_attitude_groundtruth")


@dataclass
class ReferenceTrack:
    """Attitudes of one kind from one system: record index, time (µs) and q_nb (N, 4).

    ``q_nb`` is a list of (4,) arrays (built with :meth:`add`) or, from the bulk scan, one
    (N, 4) array; ``np.asarray(track.q_nb)`` is (N, 4) either way.
    """

    kind: str
    record_index: list[int] = field(default_factory=list)
    t_usec: list[int] = field(default_factory=list)
    q_nb: list[np.ndarray] | np.ndarray = field(default_factory=list)  # (4,) each, or (N, 4)

    def add(self, index: int, t_usec: int, q: np.ndarray) -> None:
        self.record_index.append(index)
        self.t_usec.append(t_usec)
        self.q_nb.append(q)

AUTOPILOT_ARDUPILOT, AUTOPILOT_PX4 = 3, 12  # MAV_AUTOPILOT


@dataclass
class LogContents:
    path: str
    stats: TlogStats
    decode_errors: int
    counts: Counter
    streams: dict[tuple[int, str], RawStream]
    references: dict[tuple[int, str], ReferenceTrack]
    params: dict[tuple[int, str], float]
    # Per system id, the GNSS receivers' fixes in arrival order (both receivers in one GnssFixes,
    # told apart by ``receiver``); ``gnss_unplaced``: tlog fixes in UNIX time dropped because no
    # SYSTEM_TIME placed them on the boot clock.
    gnss: dict[int, GnssFixes] = field(default_factory=dict)
    gnss_unplaced: int = 0
    # Per system id, its flight controller's (MAV_AUTOPILOT, MAV_TYPE) as its HEARTBEAT gives them
    # (a DataFlash log is ArduPilot's, a ULog PX4's; the type is 0 when the log does not say).
    autopilots: dict[int, tuple[int, int]] = field(default_factory=dict)

    def systems_with_imu(self) -> list[int]:
        """System ids with IMU data, the one with most samples first."""
        totals: Counter = Counter()
        for (sysid, _), s in self.streams.items():
            totals[sysid] += len(s.t_usec)
        return [sid for sid, _ in totals.most_common()]

    def truth(self, sysid: int) -> ReferenceTrack | None:
        for kind in TRUTH_PRIORITY:
            track = self.references.get((sysid, kind))
            if track is not None and track.t_usec:
                return track
        return None

    def found_types(self) -> str:
        names = [name for name, _ in self.counts.most_common(12)]
        more = len(self.counts) - len(names)
        return ", ".join(names) + (f" and {more} more" if more > 0 else "") if names else "no MAVLink messages"


@dataclass
class DecodedChunk:
    """What one chunk of a log holds for mavatt, decoded: per (sysid, IMU source name) the raw
    samples (t (N,) µs, fields (N, 9) in message units, record index (N,)), and per (sysid,
    reference kind) the attitudes (record index (M,), t (M,) µs, q_nb (M, 4)); per sysid the GNSS
    fixes that arrived in the chunk (:class:`~estimator.gnss.GnssFixes`, arrival order), and how
    many fixes could not be placed on the boot clock (a tlog's UNIX-time fixes before SYSTEM_TIME)."""

    streams: dict[tuple[int, str], tuple[np.ndarray, np.ndarray, np.ndarray]]
    references: dict[tuple[int, str], tuple[np.ndarray, np.ndarray, np.ndarray]]
    bytes_read: int
    gnss: dict[int, GnssFixes] = field(default_factory=dict)
    gnss_unplaced: int = 0
