"""Fused mode on one real BROAD trial (skipped without ../shared/data): a regression bound.

The full comparison with VQF and the other public filters is bench/broad.py; this
only catches a change that makes fused clearly worse on real sensor data.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimator import quaternion as quat
from estimator.attitude import EstimatorParams, estimate_batch
from estimator.attitude_error import rms_errors

h5py = pytest.importorskip("h5py")

TRIAL = "02_undisturbed_slow_rotation_B.hdf5"
Q_NED_ENU = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
Q_S_FRD = np.array([0.0, 1.0, 0.0, 0.0])
FLIP = np.array([1.0, -1.0, -1.0])  # sensor frame → FRD (180° about x)


@pytest.fixture(scope="module")
def trial(shared_data):
    path = shared_data / "broad" / TRIAL
    if not path.exists():
        pytest.skip(f"{TRIAL} not in the shared data")
    with h5py.File(path, "r") as f:
        rate = float(f.attrs["sampling_rate"])
        d = {k: f[k][()] for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}
    t = 1_000_000 + np.round(np.arange(d["imu_gyr"].shape[0]) * 1e6 / rate).astype(np.int64)
    truth = quat.multiply(quat.multiply(Q_NED_ENU, d["opt_quat"]), Q_S_FRD)
    scored = d["movement"].astype(bool) & np.all(np.isfinite(d["opt_quat"]), axis=1)
    return t, d["imu_gyr"] * FLIP, d["imu_acc"] * FLIP, d["imu_mag"] * FLIP / 100.0, truth, scored


@pytest.mark.parametrize(("use_mag", "bound_deg"), [(True, 1.7), (False, 1.1)])
def test_fused_on_a_real_trial(trial, use_mag, bound_deg):
    # Measured: 1.41° (9-D) and 0.77° (6-D, heading-aligned); VQF: 1.38° and 0.63°.
    t, gyr, acc, mag, truth, scored = trial
    out = estimate_batch(t, gyr, acc, mag, EstimatorParams(mode="fused", use_mag=use_mag))
    r = rms_errors(out.q_nb[scored], truth[scored], heading_aligned=not use_mag)
    assert r.total_deg < bound_deg
    assert r.inclination_deg < 0.6
