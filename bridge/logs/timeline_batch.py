"""The time rules of :mod:`bridge.logs.timeline` over a whole stream, compiled with numba.

:func:`bridge.logs.timeline.classify` runs :class:`~bridge.logs.timeline.SampleClock` once per sample
in Python (~6 µs a sample: a median of the recent intervals every 16 of them). :func:`classify`
here is the same state machine in one compiled loop, with the same verdicts and counts (a test
compares them on streams with duplicates, reordering, gaps and resets):

* Δ = t_k − t_last = 0: duplicate (dropped); t_k < t_last − 1 s: reset (accepted, new run);
  −1 s ≤ Δ < 0: reordered (dropped);
* Δ > 0: a gap when Δ > ``gap_factor`` × τ, τ the median of the last 64 non-gap forward
  intervals, recomputed every 16 of them and only once there are 8; non-gaps join the window.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from bridge.logs.timeline import RESET_BACKSTEP_USEC, TimeStats, Verdict

_WINDOW = 64


# Slots of the carried state (an int64 array, so one compiled call can update it in place).
_N_RECENT, _HEAD, _SINCE_MEDIAN, _HAVE_LAST, _LAST, _STATE_LEN = 0, 1, 2, 3, 4, 5


@numba.njit(cache=True, nogil=True)
def _classify(t, reset_backstep, gap_factor, out, counts, ring, state, typical):  # pragma: no cover - compiled
    """Verdicts into ``out`` (N,); counts = accepted, duplicates, reordered, resets, gaps, longest gap (µs).

    The state carried between calls: ``ring`` (64,) recent intervals, ``state`` (5,) (see the
    slots above) and ``typical`` (1,) the median interval (< 0: none).
    """
    n_recent = state[_N_RECENT]
    head = state[_HEAD]
    since_median = state[_SINCE_MEDIAN]
    have_last = state[_HAVE_LAST] != 0
    last = state[_LAST]
    typ = typical[0]
    for k in range(t.size):
        v = t[k]
        if not have_last:
            verdict = 0
        elif v == last:
            counts[1] += 1
            out[k] = 2
            continue
        elif v < last - reset_backstep:
            counts[3] += 1
            n_recent = 0
            head = 0
            typ = -1.0
            verdict = 1
        elif v < last:
            counts[2] += 1
            out[k] = 3
            continue
        else:
            step = v - last
            have_typical = False
            if n_recent >= 8:
                if typ < 0.0 or since_median >= 16:
                    typ = np.median(ring[:n_recent])
                    since_median = 0
                have_typical = True
            if have_typical and step > gap_factor * typ:
                counts[4] += 1
                counts[5] = max(counts[5], step)
            else:
                # deque(maxlen=64).append: the oldest value drops out; the median ignores order.
                ring[head] = step
                head = (head + 1) % _WINDOW
                n_recent = min(n_recent + 1, _WINDOW)
                since_median += 1
            verdict = 0
        counts[0] += 1
        last = v
        have_last = True
        out[k] = verdict
    state[_N_RECENT] = n_recent
    state[_HEAD] = head
    state[_SINCE_MEDIAN] = since_median
    state[_HAVE_LAST] = 1 if have_last else 0
    state[_LAST] = last
    typical[0] = typ


class StreamClassifier:
    """The time rules over a stream that arrives in pieces: :meth:`classify` each piece in
    order; the verdicts and :attr:`stats` equal those of one :func:`classify` over the whole."""

    def __init__(self, reset_backstep_usec: int = RESET_BACKSTEP_USEC, gap_factor: float = 3.0) -> None:
        self._reset_backstep = np.int64(reset_backstep_usec)
        self._gap_factor = float(gap_factor)
        self._counts = np.zeros(6, dtype=np.int64)
        self._ring = np.empty(_WINDOW, np.int64)
        self._state = np.zeros(_STATE_LEN, np.int64)
        self._typical = np.full(1, -1.0)

    def classify(self, t_usec: ArrayLike) -> NDArray[np.int8]:
        """Verdicts (:class:`bridge.logs.timeline.Verdict` values) for the next times (µs) in arrival order."""
        t = np.ascontiguousarray(t_usec, dtype=np.int64)
        out = np.empty(t.size, dtype=np.int8)
        _classify(t, self._reset_backstep, self._gap_factor, out, self._counts, self._ring, self._state,
                  self._typical)
        return out

    @property
    def stats(self) -> TimeStats:
        return TimeStats(*(int(c) for c in self._counts))


def classify(t_usec: ArrayLike, reset_backstep_usec: int = RESET_BACKSTEP_USEC, gap_factor: float = 3.0
             ) -> tuple[NDArray[np.int8], TimeStats]:
    """Verdicts (N,) (:class:`bridge.logs.timeline.Verdict` values) for a stream's times (µs) in
    arrival order, and the counts — as :func:`bridge.logs.timeline.classify` gives them."""
    clf = StreamClassifier(reset_backstep_usec, gap_factor)
    return clf.classify(t_usec), clf.stats


assert (Verdict.ACCEPT, Verdict.RESET, Verdict.DUPLICATE, Verdict.REORDERED) == (0, 1, 2, 3)
