"""``mavatt replay DIR --dask ADDRESS``: the same per-log work as tasks on a Dask distributed
cluster (a LocalCluster of two worker processes on 127.0.0.1) gives the local run's rows."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.bridge.replay_helpers import SHORT_FLIGHT, SHORT_STATIONARY


@pytest.fixture
def fleet(tmp_path: Path, sim_log) -> Path:
    root = tmp_path / "logs"
    (root / "x").mkdir(parents=True)
    shutil.copy(sim_log("dask_flight", *SHORT_FLIGHT), root / "flight.tlog")
    shutil.copy(sim_log("dask_rest", *SHORT_STATIONARY), root / "x" / "rest.tlog")
    (root / "x" / "broken.bin").write_bytes(np.random.default_rng(5).integers(0, 256, 3000, np.uint8).tobytes())
    return root


def rows_of(path: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "elapsed_s"} for r in json.loads(path.read_text())["logs"]]


@pytest.mark.timeout(120)
def test_dask_cluster_gives_the_local_rows(fleet: Path, tmp_path: Path, run_mavatt) -> None:
    distributed = pytest.importorskip("distributed")
    local_json, dask_json = tmp_path / "local.json", tmp_path / "dask.json"
    res = run_mavatt("replay", fleet, "--summary-json", local_json, "--no-progress")
    assert res.rc == 0, res.err
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=40) as cluster:
        res_d = run_mavatt("replay", fleet, "--dask", cluster.scheduler_address, "--summary-json", dask_json,
                           "--summary-table", tmp_path / "fleet.csv", "--out-dir", tmp_path / "out", "-o", "csv",
                           "--no-progress")
    assert res_d.rc == 0, res_d.err
    assert rows_of(dask_json) == rows_of(local_json)
    assert [r["ok"] for r in rows_of(dask_json)] == [True, False, True]
    # the same table lines as the local run (only the last line, with the time, differs)
    assert res_d.out.splitlines()[:-1] == res.out.splitlines()[:-1]
    assert f"on {cluster.scheduler_address}" in res_d.out.splitlines()[-1]
    assert (tmp_path / "out" / "flight.csv").is_file() and (tmp_path / "out" / "x" / "rest.csv").is_file()
    assert len((tmp_path / "fleet.csv").read_text().splitlines()) == 4


def test_without_dask_exit_2_naming_the_extra(fleet: Path, run_mavatt, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)
    res = run_mavatt("replay", fleet, "--dask", "tcp://127.0.0.1:8786")
    assert res.rc == 2 and res.out == ""
    assert res.err_lines == ["mavatt replay: error: --dask needs dask.distributed: install mavatt[dask]"]
