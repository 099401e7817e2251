"""serve compiles or loads every kernel of its per-sample path before a link opens."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge.live import warmup
from estimator.attitude import EstimatorParams

REPO = Path(__file__).resolve().parents[3]

# In a fresh process: the kernels loaded or compiled by the service's warm-up, then those
# present after the service has played a log (IMU, GNSS, declination: a live link's path).
PLAY_AFTER_WARM_UP = """
import asyncio, gc, json, sys
from numba.core.registry import CPUDispatcher
from bridge.live import serve
from bridge.live.transports import TlogFile

def kernels():
    gc.unfreeze()  # serve freezes what it allocated at start: get_objects() would not see it
    return sorted(f"{d.py_func.__module__}.{d.py_func.__qualname__}{sig}"
                  for d in gc.get_objects() if isinstance(d, CPUDispatcher) for sig in d.signatures)

config = serve.ServeConfig(fc=TlogFile(sys.argv[1]), gcs=(), speed=0.0, status_interval_s=0.0)
serve.Service(config).warm_up()
before = kernels()
service = asyncio.run(serve.serve(config))
used = service.vehicles[1].stats.used
print(json.dumps({"before": before, "after": kernels(), "used": used}))
"""


@pytest.mark.parametrize("log", ["sim_flight.tlog", "sim_stationary.tlog"])
def test_playing_a_log_after_the_warm_up_loads_no_kernel(log: str) -> None:
    done = subprocess.run([sys.executable, "-c", PLAY_AFTER_WARM_UP, str(REPO / "logs" / log)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["used"] > 1000  # the log played
    assert sorted(set(result["after"]) - set(result["before"])) == []


@pytest.mark.parametrize("mode", ["aided", "fused", "paper", "paper-literal"])
def test_the_made_up_vehicle_aligns_and_runs_every_path_of_its_mode(mode: str) -> None:
    est = warmup.warm_up(EstimatorParams(mode=mode))
    assert est.aligned
    assert est.summary.ended_by_motion  # the turn ends the window: the samples after go through phase 2
    if mode == "aided":
        counts = est.gnss_counts
        assert counts.fixes_used == int(warmup.TURN_S * warmup.RATE_HZ / warmup.FIX_EVERY) and counts.mag_used > 0
    # level at rest, the field's declination (atan2 east/north) as its yaw
    a = est.summary.alignment
    assert max(abs(a.roll_rad), abs(a.pitch_rad)) < np.radians(0.5)
    n, e, _ = warmup.FIELD_NED_GAUSS
    assert abs(a.yaw_rad + np.arctan2(e, n)) < np.radians(0.5)
