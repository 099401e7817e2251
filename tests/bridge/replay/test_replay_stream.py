"""The streamed replay (bridge.replay.stream) against the whole log at once.

The reference here is the straightforward batch: scan the whole log, convert, apply the time
rules, run each run through ``estimate_batch``, carry its attitudes forward over the IMU's
low-pass delay and pair each reference with the nearest estimate of its run. The streamed
replay, cut into chunks of any size, must give its numbers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import cli
from bridge.logs import logscan
from bridge.logs.delays import sensor_delays
from bridge.replay import compare, pipeline
from bridge.replay.stream import Intervals
from estimator import latency
from estimator.attitude import EstimatorParams, estimate_batch

ROOT = Path(__file__).resolve().parents[3]
SAMPLE_FLIGHT = ROOT / "logs" / "sim_flight.tlog"


def args_for(path: Path, *options: str):
    return cli.build_parser().parse_args(["replay", str(path), *options])


def whole_log(path: Path, mode: str) -> tuple[np.ndarray, dict]:
    """(q_nb of every accepted sample, truth difference) computed on the whole log at once."""
    log = logscan.scan(str(path))
    vi = logscan.vehicle_imu(log, "auto")
    s = vi.samples
    decl = log.params.get((vi.sysid, "COMPASS_DEC"), 0.0)
    params = EstimatorParams(mode=mode, use_mag=s.has_mag, declination_rad=decl)
    rec = np.asarray(vi.stream.record_index)
    t_all = s.t_usec
    interval_s = float(np.median(np.concatenate([np.diff(t_all[vi.valid[run]]) for run in vi.runs]))) * 1e-6
    delay_s = sensor_delays(None, None, log.params, log.autopilots, vi.sysid, interval_s).gyro_s
    assert delay_s > 0.0  # the sample is an ArduPilot vehicle's: its IMU is low-passed
    q_parts, t_parts, aligned_parts, rec_first = [], [], [], []
    for run in vi.runs:
        idx = vi.valid[run]
        res = estimate_batch(t_all[idx], s.gyro_rad_s[idx], s.accel_m_s2[idx], s.mag_gauss[idx] if s.has_mag else None,
                             params)
        q_parts.append(latency.advance(res.q_nb, res.rate_rad_s, delay_s))
        t_parts.append(t_all[idx])
        aligned_parts.append(res.aligned)
        rec_first.append(int(rec[idx[0]]))
    truth = log.truth(vi.sysid)
    diff = None
    if truth is not None:
        ref_rec, ref_t, ref_q = np.asarray(truth.record_index), np.asarray(truth.t_usec), np.asarray(truth.q_nb)
        steps = np.concatenate([np.diff(t) for t in t_parts])
        tol = max(1.5 * float(np.median(steps)), 2000.0)
        bounds = rec_first[1:] + [np.iinfo(np.int64).max]
        est, ref = [], []
        for k, (t, q, al) in enumerate(zip(t_parts, q_parts, aligned_parts, strict=True)):
            sel = np.flatnonzero((ref_rec >= (rec_first[k] if k else 0)) & (ref_rec < bounds[k]))
            i_est, i_ref = compare.pair_by_time(t, ref_t[sel], tol)
            keep = al[i_est]
            est.append(q[i_est[keep]])
            ref.append(ref_q[sel[i_ref[keep]]])
        diff = compare.difference(truth.kind, np.concatenate(est), np.concatenate(ref), s.has_mag).as_dict()
    return np.concatenate(q_parts), diff


@pytest.mark.parametrize("mode", ["fused", "paper"])
@pytest.mark.parametrize("chunk_bytes", [None, 4096, 777])
def test_any_chunking_gives_the_whole_logs_numbers(mode: str, chunk_bytes: int | None) -> None:
    q_ref, diff_ref = whole_log(SAMPLE_FLIGHT, mode)
    result = pipeline.replay_file(str(SAMPLE_FLIGHT), args_for(SAMPLE_FLIGHT, "--mode", mode), None,
                                chunk_bytes=chunk_bytes)
    np.testing.assert_allclose(result.q_nb, q_ref, rtol=0, atol=1e-9)
    got = result.summary["compare"]["truth"]
    assert got["samples"] == diff_ref["samples"]
    for key, value in diff_ref.items():
        if isinstance(value, float):
            assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


def test_resets_duplicates_and_reordering_split_across_chunks(tmp_path: Path, log_builder) -> None:
    """Runs, time rules and the summary's counts do not depend on where the chunks end."""
    b = log_builder().heartbeat()
    for boot in (5_000_000, 1_000_000, 2_000_000):
        for k in range(400):
            t = boot + 10_000 * k
            b.raw_imu(t, gyro=(k % 3, 0, 1), acc=(0, 0, -1000))
            if k % 97 == 0:
                b.raw_imu(t)  # duplicate
            if k % 131 == 5:
                b.raw_imu(t - 30_000)  # reordered
    log = tmp_path / "messy.tlog"
    b.write(log)
    args = args_for(log, "--mode", "paper")
    whole = pipeline.replay_file(str(log), args, None)
    q_ref, _ = whole_log(log, "paper")
    np.testing.assert_allclose(whole.q_nb, q_ref, rtol=0, atol=1e-9)
    for chunk_bytes in (300, 1000, 5000):
        pieces = pipeline.replay_file(str(log), args, None, chunk_bytes=chunk_bytes)
        np.testing.assert_array_equal(pieces.t_usec, whole.t_usec)
        np.testing.assert_allclose(pieces.q_nb, whole.q_nb, rtol=0, atol=1e-12)
        assert pieces.summary == whole.summary


def test_choices_on_the_first_part_of_a_long_log(tmp_path: Path) -> None:
    """With the choices made on the first 64 KiB only, a homogeneous log replays the same."""
    args = args_for(SAMPLE_FLIGHT)
    whole = pipeline.replay_file(str(SAMPLE_FLIGHT), args, None)
    part = pipeline.replay_file(str(SAMPLE_FLIGHT), args, None, chunk_bytes=16384, decide_bytes=65536)
    np.testing.assert_allclose(part.q_nb, whole.q_nb, rtol=0, atol=1e-12)
    assert part.summary["imu"] == whole.summary["imu"]
    assert part.summary["samples_used"] == whole.summary["samples_used"]


def multi_imu_tlog(path: Path, n: int = 3000) -> None:
    """RAW_IMU and SCALED_IMU2 of one vehicle, SIM_STATE (timed by the latest IMU message of any
    type) after one or the other, ATTITUDE now and then."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from bridge.logs.codec import MavlinkCodec
    from bridge.logs.tlog import TlogWriter

    codec = MavlinkCodec()
    rng = np.random.default_rng(5)
    with TlogWriter(path) as out:
        for k in range(n):
            t = 1_000_000 + 5000 * k
            msgs = [mav.MAVLink_raw_imu_message(t, 0, 0, -1000, *rng.integers(-5, 5, 3), 200, 10, 400, 0, 0),
                    mav.MAVLink_scaled_imu2_message(t // 1000 + 2, 0, 0, -1000, 1, 2, 3, 200, 10, 400, 0)]
            if k % 2:
                msgs.reverse()  # SIM_STATE's latest IMU message is SCALED_IMU2 every other loop
            msgs.append(mav.MAVLink_sim_state_message(1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0, 0, 0, 0, 0, 0, 0,
                                                      0, 0, 0, 0, 0, 0, 0))
            if k % 10 == 0:
                msgs.append(mav.MAVLink_attitude_message(t // 1000, 0.01, 0.02, 0.03, 0, 0, 0))
            for m in msgs:
                out.write(1_700_000_000_000_000 + t, codec.pack(m, sysid=1, compid=1))


def test_decoding_only_the_chosen_stream_changes_nothing_it_reads(tmp_path: Path) -> None:
    path = tmp_path / "multi.tlog"
    multi_imu_tlog(path)
    full = list(logscan.ChunkScan(str(path), 20_000).chunks())
    narrow_scan = logscan.ChunkScan(str(path), 20_000, decode_only=frozenset({27, 30, 108, 22}))
    narrow = list(narrow_scan.chunks())
    assert len(full) == len(narrow) > 5
    for a, b in zip(full, narrow, strict=True):
        assert set(b.streams) == {(1, "raw_imu")} and (1, "scaled_imu2") in a.streams
        for x, y in zip(a.streams[(1, "raw_imu")], b.streams[(1, "raw_imu")], strict=True):
            np.testing.assert_array_equal(x, y)
        assert set(a.references) == set(b.references) == {(1, "SIM_STATE"), (1, "ATTITUDE")}
        for key in a.references:  # SIM_STATE times from the latest IMU message of either type
            for x, y in zip(a.references[key], b.references[key], strict=True):
                np.testing.assert_array_equal(x, y)
    t_sim = np.concatenate([c.references[(1, "SIM_STATE")][1] for c in narrow])
    assert np.any(t_sim % 5000 == 0) and np.any(t_sim % 5000 == 2000)  # both IMU types timed them


def test_a_replay_reads_only_what_it_uses(tmp_path: Path) -> None:
    path = tmp_path / "multi.tlog"
    multi_imu_tlog(path)
    full = pipeline.replay_file(str(path), args_for(path, "--imu", "raw_imu"), None, chunk_bytes=8192,
                              decide_bytes=1 << 30)
    streamed = pipeline.replay_file(str(path), args_for(path, "--imu", "raw_imu"), None, chunk_bytes=8192,
                                  decide_bytes=30_000)  # decode_only from the second part on
    assert streamed.summary == full.summary
    np.testing.assert_array_equal(streamed.q_nb, full.q_nb)


@settings(max_examples=60, deadline=None)
@given(flags=st.lists(st.booleans(), min_size=1, max_size=60), cuts=st.lists(st.integers(0, 60), max_size=5))
def test_intervals_are_the_same_however_the_samples_are_cut(flags: list[bool], cuts: list[int]) -> None:
    """Stretches of a per-sample flag, counted and timed over chunks, against a plain loop."""
    on = np.array(flags)
    t = np.cumsum(np.random.default_rng(len(flags)).integers(1, 20_000, on.size)).astype(np.int64)
    want_count = sum(1 for k in range(on.size) if on[k] and (k == 0 or not on[k - 1]))
    want_seconds = sum(int(t[k] - t[k - 1]) for k in range(1, on.size) if on[k] and on[k - 1]) * 1e-6
    got = Intervals()
    bounds = sorted({0, on.size, *(c for c in cuts if c <= on.size)})
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        got.add(t[a:b], on[a:b])
    assert got.count == want_count and got.seconds == pytest.approx(want_seconds, abs=1e-9)
    got.end_run()  # a new run: a stretch open at the end does not continue into it
    got.add(t[-1:] + 1, np.array([True]))
    assert got.count == want_count + 1
