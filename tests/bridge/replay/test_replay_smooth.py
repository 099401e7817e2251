"""replay --smooth: the smoothed attitude beside the causal one (CSV, MCAP, summary), each run on
its own, the same however the smoother's files are read, and no temporary file left behind."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import build_parser
from bridge.errors import InputError
from bridge.logs.tlog import TlogReader
from bridge.replay import pipeline, smoothing
from estimator import fusion_batch, fusion_smoother
from estimator.attitude import AttitudeEstimator, EstimatorParams
from tests.bridge.replay_helpers import read_csv, read_mcap, twice_in_a_row

FLIGHT = ("--scenario", "flight", "--duration", "40", "--rate-hz", "100", "--seed", "5", "--compass-autodec")
CAUSAL_COLUMNS = 14  # time … rates, σ: what a replay without --smooth writes in aided mode


@pytest.fixture
def own_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A temporary directory of its own for the smoother's files, to see what is left in it."""
    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def test_smoothed_columns_channel_and_summary_beside_unchanged_causal_ones(sim_log, run_mavatt, tmp_path: Path,
                                                                          own_tmp: Path) -> None:
    log = sim_log("smooth_flight", *FLIGHT)
    plain, smooth = tmp_path / "plain", tmp_path / "smooth"
    r = run_mavatt("replay", log, "--no-progress", "-o", f"{plain}.csv", "-o", f"{plain}.mcap")
    assert r.rc == 0, r.err
    r = run_mavatt("replay", log, "--no-progress", "--smooth", "-o", f"{smooth}.csv", "-o", f"{smooth}.mcap",
                   "--summary-json", f"{smooth}.json")
    assert r.rc == 0, r.err
    assert "NON-CAUSAL" in r.out and "smoothed vs HIL_STATE_QUATERNION (truth)" in r.out
    assert not list(own_tmp.iterdir())  # the smoother's files are gone
    # CSV: the causal columns exactly as without --smooth, then the smoothed ones
    plain_lines = Path(f"{plain}.csv").read_text().splitlines()
    smooth_lines = Path(f"{smooth}.csv").read_text().splitlines()
    header = smooth_lines[0].split(",")
    assert header[:CAUSAL_COLUMNS] == plain_lines[0].split(",")
    assert header[CAUSAL_COLUMNS:] == [f"smoothed_{n}" for n in ("qw", "qx", "qy", "qz", "roll_deg", "pitch_deg",
                                                                  "yaw_deg", "sigma_roll_deg", "sigma_pitch_deg",
                                                                  "sigma_yaw_deg")]
    assert [line.split(",")[:CAUSAL_COLUMNS] for line in smooth_lines[1:]] == [line.split(",")
                                                                             for line in plain_lines[1:]]
    rows = read_csv(Path(f"{smooth}.csv"))
    sigma, sigma_s = rows[:, 11:14], rows[:, 21:24]
    known = np.isfinite(sigma[:, 0])
    assert known.mean() > 0.7 and np.array_equal(np.isfinite(sigma_s[:, 0]), known)
    assert np.all(sigma_s[known] <= sigma[known] * 1.01 + 1e-4)
    assert np.median(sigma_s[known, 2]) < 0.8 * np.median(sigma[known, 2])
    before = ~known  # before aiding starts the smoothed attitude is the causal one
    np.testing.assert_array_equal(rows[before, 14:18], rows[before, 1:5])
    # summary: the smoothed comparisons beat the causal ones against the truth
    s = json.loads(Path(f"{smooth}.json").read_text())
    sm = s["smoothed"]
    assert sm["non_causal"] is True and sm["epochs"] > 1000 and sm["sigma_median_deg"]["samples"] == known.sum()
    causal, smoothed = s["compare"]["truth"], sm["compare"]["truth"]
    assert smoothed["samples"] == causal["samples"]
    for axis in ("roll", "pitch", "yaw"):
        assert smoothed[f"{axis}_rms_deg"] < causal[f"{axis}_rms_deg"]
    # MCAP: the other channels as without --smooth, and /attitude/smoothed with the CSV's numbers
    a, b = read_mcap(Path(f"{plain}.mcap")), read_mcap(Path(f"{smooth}.mcap"))
    assert set(b) == set(a) | {"/attitude/smoothed"}
    for topic in a:
        assert a[topic] == b[topic]
    msgs = b["/attitude/smoothed"]
    assert len(msgs) == rows.shape[0] and {m[2] for m in msgs} == {"mavatt.SmoothedAttitude"}
    assert all(m[1]["non_causal"] is True for m in msgs)
    rot = np.array([[m[1]["rotation"][k] for k in "wxyz"] for m in msgs])
    np.testing.assert_allclose(rot, rows[:, 14:18], atol=1e-9)
    sig = [m[1]["sigma_deg"] for m in msgs]
    assert [s is None for s in sig] == (~known).tolist()


def replay(path: Path, *flags: str):
    args = build_parser().parse_args(["replay", str(path), "--no-progress", *flags])
    return pipeline.replay_file(str(path), args, None)


def test_each_run_of_a_rebooted_log_is_smoothed_on_its_own(sim_log, tmp_path: Path) -> None:
    """(The declination given: the second copy's first fixes are dated by the first boot's clock, so
    the World Magnetic Model would be looked up at another fix than in the first copy.)"""
    log = sim_log("smooth_flight", *FLIGHT)
    twice = tmp_path / "twice.tlog"
    twice_in_a_row(log, twice)
    flags = ("--smooth", "--declination-deg", "12.67")
    one, two = replay(log, *flags), replay(twice, *flags)
    assert len(two.summary["runs"]) == 2
    n = one.t_usec.size
    assert two.t_usec.size == 2 * n
    for half in (slice(0, n), slice(n, 2 * n)):
        np.testing.assert_array_equal(two.smoothed_q_nb[half], one.smoothed_q_nb)
        np.testing.assert_array_equal(two.smoothed_sigma_rad[half], one.smoothed_sigma_rad)


def test_the_blocks_the_files_are_read_in_do_not_matter(sim_log, monkeypatch: pytest.MonkeyPatch) -> None:
    log = sim_log("smooth_flight", *FLIGHT)
    whole = replay(log, "--smooth")
    monkeypatch.setattr(smoothing, "BLOCK_EPOCHS", 7)
    blocks = replay(log, "--smooth")
    np.testing.assert_array_equal(blocks.smoothed_q_nb, whole.smoothed_q_nb)
    np.testing.assert_array_equal(blocks.smoothed_sigma_rad, whole.smoothed_sigma_rad)
    np.testing.assert_array_equal(blocks.q_nb, whole.q_nb)


def test_smooth_needs_a_filter_it_can_smooth(sim_log, run_mavatt, tmp_path: Path, own_tmp: Path) -> None:
    log = sim_log("smooth_flight", *FLIGHT)
    r = run_mavatt("replay", log, "--no-progress", "--smooth", "--mode", "paper")
    assert r.rc != 0 and len(r.err_lines) == 1 and "--smooth" in r.err and "paper" in r.err
    assert not list(own_tmp.iterdir())


def test_aided_smoothing_without_a_receiver_says_it_smoothed_nothing(sim_log, run_mavatt) -> None:
    """Aided mode on a log without fixes runs as fused and has no epoch to smooth: the summary says
    so rather than show the causal figures again as smoothed ones."""
    log = sim_log("smooth_no_gnss", *FLIGHT, "--no-gnss")
    r = run_mavatt("replay", log, "--no-progress", "--smooth", "--mode", "aided")
    assert r.rc == 0, r.err
    assert "0 epochs; the receiver never aided, so the smoothed attitude is the causal one" in r.out
    r = run_mavatt("replay", log, "--no-progress", "--smooth", "--mode", "fused")
    assert r.rc == 0 and "NON-CAUSAL" in r.out and "never aided" not in r.out


def test_no_temporary_file_is_left_when_an_output_fails(sim_log, run_mavatt, tmp_path: Path, own_tmp: Path) -> None:
    log = sim_log("smooth_flight", *FLIGHT)
    r = run_mavatt("replay", log, "--no-progress", "--smooth", "-o", tmp_path / "no" / "such" / "dir.csv")
    assert r.rc != 0 and "cannot write" in r.err
    assert not list(own_tmp.iterdir())


def test_fused_mode_is_smoothed_forwards_and_backwards(sim_log, run_mavatt, tmp_path: Path, own_tmp: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Without GNSS: the causal columns as a plain fused replay's, the smoothed ones (σ: nan, the
    fused filter has no covariance) closer to the truth; the same however the samples are read back."""
    log = sim_log("smooth_flight", *FLIGHT)
    plain, smooth = tmp_path / "plain.csv", tmp_path / "smooth.csv"
    assert run_mavatt("replay", log, "--no-progress", "--no-gnss", "-o", plain).rc == 0
    r = run_mavatt("replay", log, "--no-progress", "--no-gnss", "--smooth", "-o", smooth,
                   "--summary-json", tmp_path / "s.json")
    assert r.rc == 0, r.err
    assert "forward-backward" in r.out and not list(own_tmp.iterdir())
    plain_lines, smooth_lines = plain.read_text().splitlines(), smooth.read_text().splitlines()
    assert smooth_lines[0].split(",")[:11] == plain_lines[0].split(",")
    assert [line.split(",")[:11] for line in smooth_lines[1:]] == [line.split(",") for line in plain_lines[1:]]
    rows = read_csv(smooth)
    assert rows.shape[1] == 21 and np.isnan(rows[:, 18:21]).all()
    s = json.loads((tmp_path / "s.json").read_text())
    causal, smoothed = s["compare"]["truth"], s["smoothed"]["compare"]["truth"]
    assert s["smoothed"]["method"] == "forward-backward" and s["smoothed"]["epochs"] == rows.shape[0]
    tilt = lambda d: np.hypot(d["roll_rms_deg"], d["pitch_rms_deg"])  # noqa: E731
    assert tilt(smoothed) < tilt(causal)
    whole = replay(log, "--no-gnss", "--smooth")
    monkeypatch.setattr(smoothing, "BLOCK_SAMPLES", 7)
    blocks = replay(log, "--no-gnss", "--smooth")
    np.testing.assert_array_equal(blocks.smoothed_q_nb, whole.smoothed_q_nb)
    np.testing.assert_allclose(whole.smoothed_q_nb, rows[:, 11:15], atol=1e-9)


def test_fused_smoothing_runs_the_forward_filter_once(sim_log, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The second pass takes the fused filter's outputs from the recording pass: over a rebooted
    log (two runs) the fused filter steps forwards over as many samples as in a plain replay (and
    backwards over each run), and the causal attitude is the plain replay's."""
    log = tmp_path / "twice.tlog"
    twice_in_a_row(sim_log("smooth_flight", *FLIGHT), log)
    steps, backward = [], []
    run_into, run_backward = fusion_batch.FusionState.run_into, fusion_smoother.run_backward
    monkeypatch.setattr(fusion_batch.FusionState, "run_into",
                        lambda self, gyro, *rest: steps.append(len(gyro)) or run_into(self, gyro, *rest))
    monkeypatch.setattr(fusion_smoother, "run_backward",
                        lambda state, gyro, *rest: backward.append(len(gyro)) or run_backward(state, gyro, *rest))
    plain = replay(log, "--no-gnss")
    forward, steps[:] = sum(steps), []
    smooth = replay(log, "--no-gnss", "--smooth")
    assert forward > 0 and sum(backward) > 0
    assert sum(steps) - sum(backward) == forward
    np.testing.assert_array_equal(smooth.q_nb, plain.q_nb)


@pytest.mark.parametrize("mode", ["aided", "fused"])
def test_a_log_that_grows_between_the_passes_is_an_error_not_a_wrong_answer(mode, sim_log, tmp_path: Path,
                                                                          own_tmp: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """A log still being written: the second pass would meet samples the first did not record —
    the smoother knows nothing of them, and fused mode has no filter state to go on from — so it
    stops with a clear error; nothing is left behind."""
    whole = sim_log("smooth_flight", *FLIGHT)
    frames = [len(r.frame.buf) for r in TlogReader(whole)]
    cut = sum(8 + size for size in frames[:len(frames) * 3 // 5])  # a record: 8-byte time stamp, frame
    data = whole.read_bytes()
    log = tmp_path / "growing.tlog"
    log.write_bytes(data[:cut])

    def grow() -> None:
        with open(log, "ab") as f:
            f.write(data[cut:])

    smooth = smoothing.SmootherFiles.smooth
    monkeypatch.setattr(smoothing.SmootherFiles, "smooth", lambda self: (smooth(self), grow()))
    with pytest.raises(InputError, match="grew between --smooth's two passes"):
        replay(log, "--mode", mode, "--smooth")
    assert not list(own_tmp.iterdir())


@pytest.mark.parametrize("mode", ["aided", "fused"])
def test_the_second_pass_refuses_samples_and_runs_the_first_did_not_record(mode) -> None:
    """Growth the size check cannot see (the log grew while the second pass read it): a sample
    later than the run's last recorded one, or a run more than were recorded, is an InputError."""
    t = 1_000_000 + 10_000 * np.arange(400)
    gyro, accel, mag = np.zeros((400, 3)), np.tile([0.0, 0.0, -9.80665], (400, 1)), np.tile([0.2, 0.0, -0.5], (400, 1))
    est = AttitudeEstimator(EstimatorParams(mode=mode), record_smoother=mode == "aided")
    res = est.update_batch(t, gyro, accel, mag)
    files = smoothing.SmootherFiles(mode)
    try:
        files.record(0, est, t, gyro, accel, mag, res.q_nb, res.bias_per_sample_rad_s)
        files.end_run(0, est)
        files.smooth()
        run = files.run(0)
        cov = np.full((1, 6), np.nan)
        if mode == "fused":
            assert run.forward(t.size) is not None
            with pytest.raises(InputError, match="grew"):
                run.forward(1)
        else:
            run.samples(t[-1:], res.q_nb[-1:], cov)
            with pytest.raises(InputError, match="grew"):
                run.samples(t[-1:] + 10_000, res.q_nb[-1:], cov)
        with pytest.raises(InputError, match="grew"):
            files.run(1)
    finally:
        files.close()


def test_a_batch_table_holds_the_smoothed_comparisons(sim_log, run_mavatt, tmp_path: Path) -> None:
    import csv

    log = sim_log("smooth_flight", *FLIGHT)
    table = tmp_path / "fleet.csv"
    r = run_mavatt("replay", log, log, "--no-progress", "--smooth", "--summary-table", table)
    assert r.rc == 0, r.err
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == 2
    for row in rows:
        assert float(row["smoothed_truth_total_rms_deg"]) < float(row["truth_total_rms_deg"])
    plain = tmp_path / "plain.csv"
    assert run_mavatt("replay", log, log, "--no-progress", "--summary-table", plain).rc == 0
    assert all(row["smoothed_truth_total_rms_deg"] == "" for row in csv.DictReader(plain.open()))
