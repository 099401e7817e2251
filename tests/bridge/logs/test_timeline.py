"""Sample-time rules of one IMU stream (SPEC §3): duplicates, reordering, resets, gaps."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.logs.timeline import RESET_BACKSTEP_USEC, SampleClock, TimeStats, Verdict, classify, runs

A, R, D, RO = Verdict.ACCEPT, Verdict.RESET, Verdict.DUPLICATE, Verdict.REORDERED


def steady(n: int, start: int = 1_000_000, step: int = 10_000) -> list[int]:
    return [start + k * step for k in range(n)]


def test_a_steady_stream_is_accepted_whole() -> None:
    verdicts, stats = classify(steady(100))
    assert verdicts.tolist() == [A] * 100
    assert stats == TimeStats(accepted=100)
    assert [r.tolist() for r in runs(verdicts)] == [list(range(100))]


def test_duplicates_are_dropped_and_counted() -> None:
    t = [0, 10, 10, 20, 20, 20, 30]
    verdicts, stats = classify(t)
    assert verdicts.tolist() == [A, A, D, A, D, D, A]
    assert (stats.accepted, stats.duplicates, stats.reordered, stats.resets) == (4, 3, 0, 0)


def test_a_duplicate_is_judged_against_the_previous_accepted_sample() -> None:
    # 20 after the dropped 15 repeats the last *accepted* time: a duplicate, not a step forward
    verdicts, _ = classify([10, 20, 15, 20, 30])
    assert verdicts.tolist() == [A, A, RO, D, A]


def test_small_backward_steps_are_reordering_dropped_and_counted() -> None:
    t = [0, 10_000, 20_000, 15_000, 30_000, 25_000, 29_999, 40_000, 40_000 - RESET_BACKSTEP_USEC + 1]
    verdicts, stats = classify(t)
    assert verdicts.tolist() == [A, A, A, RO, A, RO, RO, A, RO]
    assert (stats.accepted, stats.reordered, stats.resets) == (5, 4, 0)


def test_a_backward_jump_of_more_than_a_second_is_a_reset_starting_a_new_run() -> None:
    first = steady(50, start=5_000_000)
    second = steady(30, start=1_000_000)  # the flight controller rebooted: its clock starts again
    verdicts, stats = classify(first + second)
    assert verdicts[50] == R
    assert stats.resets == 1 and stats.accepted == 80 and stats.reordered == 0
    parts = runs(verdicts)
    assert [p.tolist() for p in parts] == [list(range(50)), list(range(50, 80))]


def test_exactly_one_second_back_is_reordering_not_a_reset() -> None:
    verdicts, stats = classify([3_000_000, 2_000_000, 1_999_999])
    assert verdicts.tolist() == [A, RO, R]
    assert stats.resets == 1 and stats.reordered == 1


def test_gaps_are_accepted_and_counted_with_the_longest() -> None:
    t = steady(20)
    t += [t[-1] + 50_000] + [t[-1] + 50_000 + 10_000 * k for k in range(1, 10)]
    t += [t[-1] + 120_000, t[-1] + 130_000, t[-1] + 165_000]  # 120 ms, then 10 and 35 ms
    verdicts, stats = classify(t)
    assert np.all(verdicts == A)
    assert stats.gaps == 3
    assert stats.longest_gap_usec == 120_000
    # a step of up to 3 intervals is no gap
    _, stats = classify(steady(20) + [steady(20)[-1] + 30_000])
    assert stats.gaps == 0


def test_no_gap_is_judged_before_the_stream_has_a_typical_interval() -> None:
    _, stats = classify([0, 10_000, 500_000, 510_000])
    assert stats.gaps == 0 and stats.accepted == 4


def test_online_clock_and_batch_classify_agree() -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.choice([0, 5_000, 5_000, 5_000, -2_000, 40_000, -3_000_000], 3000)) + 10**9
    clock = SampleClock()
    online = [clock.accept(int(v)) for v in t]
    batch, stats = classify(t)
    assert batch.tolist() == online
    assert stats == clock.stats


def reference_verdicts(times: list[int]) -> list[Verdict]:
    """The rules of SPEC §3 written out plainly."""
    out, last = [], None
    for t in times:
        if last is None or t > last:
            out.append(A)
        elif t == last:
            out.append(D)
            continue
        elif last - t > 1_000_000:
            out.append(R)
        else:
            out.append(RO)
            continue
        last = t
    return out


steps = st.one_of(st.just(0), st.integers(1, 20_000), st.integers(-1_000_000, -1),
                  st.integers(-5_000_000, -1_000_001), st.integers(20_001, 3_000_000))


@settings(max_examples=300, deadline=None)
@given(start=st.integers(0, 10**10), deltas=st.lists(steps, max_size=200))
def test_property_every_sample_is_accounted_for_and_runs_increase(start: int, deltas: list[int]) -> None:
    times = [int(v) for v in start + np.cumsum([0, *deltas])]
    verdicts, stats = classify(times)
    assert verdicts.tolist() == reference_verdicts(times)
    n = len(times)
    accepted = np.flatnonzero(verdicts <= R)
    dropped = np.flatnonzero(verdicts > R)
    assert sorted(accepted.tolist() + dropped.tolist()) == list(range(n))  # accepted ∪ dropped = all
    assert stats.accepted == accepted.size
    assert stats.accepted + stats.duplicates + stats.reordered == n
    assert stats.duplicates == np.count_nonzero(verdicts == D)
    assert stats.reordered == np.count_nonzero(verdicts == RO)
    parts = runs(verdicts)
    assert len(parts) == stats.resets + 1
    assert np.concatenate(parts).tolist() == accepted.tolist()
    arr = np.asarray(times)
    for part in parts:
        assert np.all(np.diff(arr[part]) > 0)  # strictly increasing inside a run
    for a, b in zip(parts, parts[1:], strict=False):
        assert arr[b[0]] < arr[a[-1]] - RESET_BACKSTEP_USEC  # each run starts with a reset
    assert 0 <= stats.gaps < max(stats.accepted, 1)
    assert (stats.longest_gap_usec > 0) == (stats.gaps > 0)


def test_empty_stream() -> None:
    verdicts, stats = classify([])
    assert verdicts.size == 0 and stats == TimeStats() and runs(verdicts) == []


def test_a_day_of_flights_many_resets() -> None:
    """40 boots of the flight controller, each clock starting near 1 s, with one duplicate each."""
    rng = np.random.default_rng(5)
    times, expected_lengths = [], []
    for _ in range(40):
        n = int(rng.integers(1500, 2500))
        boot = int(rng.integers(800_000, 1_500_000))
        flight = steady(n, start=boot, step=20_000)
        flight.insert(n // 2, flight[n // 2 - 1])
        times += flight
        expected_lengths.append(n)
    verdicts, stats = classify(times)
    assert stats.resets == 39 and stats.duplicates == 40 and stats.reordered == 0
    assert stats.accepted == sum(expected_lengths) and stats.gaps == 0
    parts = runs(verdicts)
    assert [p.size for p in parts] == expected_lengths
    arr = np.asarray(times)
    assert all(np.all(np.diff(arr[p]) == 20_000) for p in parts)
