"""Sample time of one IMU stream: duplicates, reordering, gaps and resets (SPEC §3).

Rules, applied to the samples of one (system id, IMU) in arrival order:

* a sample whose time equals the previous accepted sample's is a **duplicate**
  (a routing loop, two links): dropped and counted;
* a backward step of more than ``reset_backstep_usec`` (1 s) is a **reset** (the
  flight controller rebooted): the sample is accepted and starts a new run,
  for which the estimator starts again with a new alignment;
* a smaller backward step is **reordering**: dropped and counted;
* a forward step longer than ``gap_factor`` × the stream's typical interval is a
  **gap**: accepted and counted (the estimator bounds what it integrates over it).

:class:`SampleClock` decides one sample at a time (for a live link);
:func:`classify` runs it over an array (for logs).
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

RESET_BACKSTEP_USEC = 1_000_000


class Verdict(enum.IntEnum):
    ACCEPT = 0
    RESET = 1  # accepted, starts a new run
    DUPLICATE = 2
    REORDERED = 3


@dataclass
class TimeStats:
    """Counts over a stream."""

    accepted: int = 0
    duplicates: int = 0
    reordered: int = 0
    resets: int = 0
    gaps: int = 0
    longest_gap_usec: int = 0


@dataclass
class SampleClock:
    """Online classifier of one stream's sample times (µs)."""

    reset_backstep_usec: int = RESET_BACKSTEP_USEC
    gap_factor: float = 3.0
    stats: TimeStats = field(default_factory=TimeStats)
    _last: int | None = None
    _recent: deque = field(default_factory=lambda: deque(maxlen=64))
    _typical: float | None = None
    _since_median: int = 0

    def typical_interval_usec(self) -> float | None:
        """Median of the recent forward intervals (refreshed every 16 of them), or None
        before there are a few."""
        if len(self._recent) < 8:
            return None
        if self._typical is None or self._since_median >= 16:
            self._typical = float(np.median(self._recent))
            self._since_median = 0
        return self._typical

    def accept(self, t_usec: int) -> Verdict:
        last = self._last
        s = self.stats
        if last is None:
            verdict = Verdict.ACCEPT
        elif t_usec == last:
            s.duplicates += 1
            return Verdict.DUPLICATE
        elif t_usec < last - self.reset_backstep_usec:
            s.resets += 1
            self._recent.clear()
            self._typical = None
            verdict = Verdict.RESET
        elif t_usec < last:
            s.reordered += 1
            return Verdict.REORDERED
        else:
            step = t_usec - last
            typical = self.typical_interval_usec()
            if typical is not None and step > self.gap_factor * typical:
                s.gaps += 1
                s.longest_gap_usec = max(s.longest_gap_usec, step)
            else:
                self._recent.append(step)
                self._since_median += 1
            verdict = Verdict.ACCEPT
        s.accepted += 1
        self._last = t_usec
        return verdict


def classify(t_usec: ArrayLike, clock: SampleClock | None = None) -> tuple[NDArray[np.int8], TimeStats]:
    """Verdicts (N,) for a stream's times in arrival order, and the counts."""
    clock = clock or SampleClock()
    t = np.asarray(t_usec, dtype=np.int64)
    out = np.empty(t.size, dtype=np.int8)
    accept = clock.accept
    for k, value in enumerate(t.tolist()):
        out[k] = accept(value)
    return out, clock.stats


def runs(verdicts: NDArray[np.int8]) -> list[NDArray[np.int64]]:
    """Indices of the accepted samples, split into runs at each reset."""
    accepted = np.flatnonzero(verdicts <= Verdict.RESET)
    if accepted.size == 0:
        return []
    starts = np.flatnonzero(verdicts[accepted] == Verdict.RESET)
    return [r for r in np.split(accepted, starts) if r.size]
