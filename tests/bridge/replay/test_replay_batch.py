"""``mavatt replay`` over several logs: a directory searched by content, one table line per log,
failures reported and skipped, per-log outputs in --out-dir, --jobs N equal to one process."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from bridge.replay import batch
from tests.bridge.replay_helpers import SHORT_FLIGHT, SHORT_STATIONARY


@pytest.fixture
def fleet(tmp_path: Path, sim_log) -> Path:
    """logs/a/flight.tlog, logs/b/rest.dat (a tlog by content), logs/b/broken.tlog (garbage),
    logs/notes.txt (not a log: ignored)."""
    root = tmp_path / "logs"
    (root / "a").mkdir(parents=True)
    (root / "b").mkdir()
    shutil.copy(sim_log("batch_flight", *SHORT_FLIGHT), root / "a" / "flight.tlog")
    shutil.copy(sim_log("batch_rest", *SHORT_STATIONARY), root / "b" / "rest.dat")
    (root / "b" / "broken.tlog").write_bytes(np.random.default_rng(3).integers(0, 256, 5000, np.uint8).tobytes())
    (root / "notes.txt").write_text("flight notes\n")
    return root


def table_lines(out: str) -> dict[str, str]:
    return {line.split()[0]: line for line in out.splitlines()[1:-1]}


def test_a_directory_is_a_batch_with_one_line_per_log(fleet: Path, tmp_path: Path, run_mavatt) -> None:
    js = tmp_path / "all.json"
    res = run_mavatt("replay", fleet, "--summary-json", js, "--no-progress")
    assert res.rc == 0, res.err
    lines = table_lines(res.out)
    assert set(lines) == {"a/flight.tlog", "b/broken.tlog", "b/rest.dat"}
    assert "error: " in lines["b/broken.tlog"] and "not a telemetry log" in lines["b/broken.tlog"]
    cells = lines["a/flight.tlog"].split()
    assert cells[1] == "600" and float(cells[2]) == 50.0  # samples, rate
    assert float(cells[-1]) < 10  # RMS vs the simulator's truth, degrees
    assert res.out.splitlines()[-1].startswith("3 logs: 2 replayed, 1 failed")
    rows = json.loads(js.read_text())["logs"]
    assert [r["file"] for r in rows] == ["a/flight.tlog", "b/broken.tlog", "b/rest.dat"]
    assert [r["ok"] for r in rows] == [True, False, True]
    assert rows[0]["summary"]["samples_used"] == 600 and rows[1]["summary"] is None


def test_per_log_outputs_equal_single_runs(fleet: Path, tmp_path: Path, run_mavatt) -> None:
    out = tmp_path / "out"
    res = run_mavatt("replay", fleet, "--out-dir", out, "-o", "csv", "-o", ".mcap", "--jobs", "2", "--no-progress")
    assert res.rc == 0, res.err
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == [
        "a/flight.csv", "a/flight.mcap", "b/rest.csv", "b/rest.mcap"]
    single = tmp_path / "single.csv"
    assert run_mavatt("replay", fleet / "a" / "flight.tlog", "-o", single).rc == 0
    assert (out / "a" / "flight.csv").read_bytes() == single.read_bytes()


def test_jobs_2_gives_the_same_rows_as_one_process(fleet: Path, tmp_path: Path, run_mavatt) -> None:
    rows = {}
    for jobs in ("1", "2"):
        js = tmp_path / f"j{jobs}.json"
        res = run_mavatt("replay", fleet, "--jobs", jobs, "--summary-json", js, "--no-progress")
        assert res.rc == 0, res.err
        rows[jobs] = [{k: v for k, v in r.items() if k != "elapsed_s"} for r in json.loads(js.read_text())["logs"]]
        assert ("in 2 processes" if jobs == "2" else "in this process") in res.out.splitlines()[-1]
    assert rows["1"] == rows["2"]


def test_summary_table_csv_and_parquet(fleet: Path, tmp_path: Path, run_mavatt) -> None:
    table = tmp_path / "fleet.csv"
    assert run_mavatt("replay", fleet, "--summary-table", table, "--no-progress").rc == 0
    with open(table, newline="") as f:
        got = list(csv.DictReader(f))
    assert [r["file"] for r in got] == ["a/flight.tlog", "b/broken.tlog", "b/rest.dat"]
    assert tuple(got[0]) == batch.TABLE_COLUMNS
    assert got[0]["ok"] == "True" and got[0]["samples_used"] == "600" and float(got[0]["truth_total_rms_deg"]) < 10
    assert got[1]["ok"] == "False" and got[1]["error"] and got[1]["samples_used"] == ""
    pq = pytest.importorskip("pyarrow.parquet")
    parquet = tmp_path / "fleet.parquet"
    assert run_mavatt("replay", fleet, "--summary-table", parquet, "--no-progress").rc == 0
    t = pq.read_table(parquet).to_pylist()
    assert [r["file"] for r in t] == [r["file"] for r in got]
    assert t[0]["samples_used"] == 600 and t[1]["samples_used"] is None
    assert t[0]["truth_total_rms_deg"] == pytest.approx(float(got[0]["truth_total_rms_deg"]))
    assert t[2]["truth_total_rms_deg"] is None and got[2]["truth_total_rms_deg"] == ""  # all inside the alignment


def test_several_files_and_none_succeeding(fleet: Path, tmp_path: Path, run_mavatt) -> None:
    res = run_mavatt("replay", fleet / "b" / "broken.tlog", tmp_path / "missing.tlog", "--no-progress")
    assert res.rc == 2
    lines = table_lines(res.out)
    assert set(lines) == {"broken.tlog", "missing.tlog"} and "no such file" in lines["missing.tlog"]
    assert res.err_lines == ["mavatt replay: error: no log replayed (2 failed)"]


@pytest.mark.parametrize(("argv", "message"), [
    (["-o", "csv"], "per-log outputs in a batch need --out-dir DIR"),
    (["--out-dir", "x"], "--out-dir without -o FORMAT or --plot png writes nothing"),
    (["--out-dir", "x", "-o", "x.csv"], "in a batch -o names a format"),
    (["--jobs", "0"], "--jobs 0: must be at least 1"),
    (["--summary-table", "t.json"], "use FILE.csv or FILE.parquet"),
])
def test_bad_batch_usage_exits_2(fleet: Path, run_mavatt, argv: list[str], message: str) -> None:
    res = run_mavatt("replay", fleet, *argv)
    assert res.rc == 2 and res.out == ""
    assert len(res.err_lines) == 1 and message in res.err_lines[0]


def test_two_logs_with_one_output_name_are_refused(fleet: Path, tmp_path: Path, run_mavatt) -> None:
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(fleet / "a" / "flight.tlog", other / "flight.tlog")
    res = run_mavatt("replay", fleet / "a" / "flight.tlog", other / "flight.tlog", "--out-dir", tmp_path / "o",
                     "-o", "csv")
    assert res.rc == 2 and "would both write" in res.err
