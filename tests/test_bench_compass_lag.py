"""bench/compass_lag.py: how old a log's compass field is, against the simulator's truth."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from estimator import quaternion as quat
from tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
import compass_lag  # noqa: E402


def test_the_age_that_fits_best_is_the_age_the_fields_were_given() -> None:
    """Fields read 60 ms before their stamps from a vehicle turning and rocking (truth at 10 Hz,
    as SITL's SIM), with an offset and a little noise: the misfit is least at 60 ms (within 3), the
    truth between its samples interpolated at a constant rate."""
    rng = np.random.default_rng(4)

    def attitude(t_usec):  # the truth, in closed form
        s = np.asarray(t_usec) * 1e-6
        return quat.from_euler(0.3 * np.sin(0.7 * s), 0.2 * np.sin(0.5 * s + 1.0), 0.9 * s)

    t_truth = np.arange(0.0, 60e6, 1e5)
    q = attitude(t_truth)
    t_mag = t_truth[5:-5]
    field_n = np.array([230.0, 50.0, -520.0])  # mG, a southern field's dip
    q_then = attitude(t_mag - 60e3)
    offset = np.array([5.0, 13.0, -18.0])
    mag = quat.rotate(quat.conjugate(q_then), field_n) + offset + rng.normal(0.0, 0.3, (len(t_mag), 3))
    rms, best = compass_lag.best_age_ms(t_truth, q, t_mag, mag)
    assert best == pytest.approx(60.0, abs=3.0)
    assert rms.min() < 0.5 < rms.max()


def test_sitl_s_compass_age_is_what_the_filter_learns(shared_data) -> None:
    """ArduPilot SITL's onboard log: the truth fits its fields best about 50 ms before their
    stamps (SIM_MAG_DELAY 0: the age is the SITL compass driver's own), and the aided filter,
    which sees the field held over the IMU samples that follow, learns the same within 10 ms."""
    path = shared_data / "sitl" / "sitl_copter_flight.bin"
    _, best = compass_lag.best_age_ms(*compass_lag.read(path)[:4])
    assert 35.0 < best < 65.0
    assert compass_lag.learned_age_ms(path) == pytest.approx(best, abs=10.0)
