"""``mavatt replay --plot FILE.png``: a valid PNG is written (nothing shown); without matplotlib,
exit 2 with the extra to install."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tests.bridge.replay_helpers import SHORT_STATIONARY

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_plot_writes_a_png(tmp_path: Path, sim_log, run_mavatt) -> None:
    pytest.importorskip("matplotlib")
    log = sim_log("plot_stationary", *SHORT_STATIONARY)
    png = tmp_path / "replay.png"
    res = run_mavatt("replay", log, "--plot", png, "--no-progress")
    assert res.rc == 0, res.err
    data = png.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR" and int.from_bytes(data[16:20], "big") >= 600  # width in pixels
    assert len(data) > 20_000  # nine panels of curves, not an empty canvas
    assert "IMU" in res.out  # the summary is still printed


def test_without_matplotlib_exit_2_naming_the_extra(tmp_path: Path, sim_log, run_mavatt,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    log = sim_log("plot_stationary", *SHORT_STATIONARY)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    png = tmp_path / "replay.png"
    res = run_mavatt("replay", log, "--plot", png)
    assert res.rc == 2
    assert res.err_lines == ["mavatt replay: error: --plot needs matplotlib: install mavatt[plot]"]
    assert not png.exists() and res.out == ""


def test_a_batch_plots_each_log_into_the_out_dir(tmp_path: Path, sim_log, run_mavatt) -> None:
    pytest.importorskip("matplotlib")
    log = sim_log("plot_stationary", *SHORT_STATIONARY)
    res = run_mavatt("replay", log, "--out-dir", tmp_path / "out", "--plot", "png", "--no-progress")
    assert res.rc == 0, res.err
    assert (tmp_path / "out" / "plot_stationary.png").read_bytes()[:8] == PNG_SIGNATURE
