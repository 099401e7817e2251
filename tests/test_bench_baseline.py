"""The textbook error-state filter that bench/flights.py holds aided mode against.

A yardstick has to be right before it can measure anything: on a simulated flight with a
receiver, given each fix at its own sample time, it must hold the attitude to a fraction of
a degree; and fed the same fixes only when they arrive (0.1–0.3 s late) it must be worse, or
the bench would not be measuring what it claims to.
"""

from __future__ import annotations

import sys

import numpy as np

from bridge.sim import simulation as simu
from estimator import quaternion as quat
from tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
import textbook_eskf  # noqa: E402


def inclination_heading_rms_deg(q: np.ndarray, q_true: np.ndarray) -> tuple[float, float]:
    e = quat.multiply(q, quat.conjugate(q_true))
    w, z = e[:, 0], e[:, 3]
    incl = 2.0 * np.arccos(np.clip(np.hypot(w, z), 0.0, 1.0))
    head = 2.0 * np.arctan2(np.abs(z), np.abs(w))
    return float(np.degrees(np.sqrt(np.mean(incl**2)))), float(np.degrees(np.sqrt(np.mean(head**2))))


def test_the_textbook_filter_tracks_a_flight_and_pays_for_late_fixes() -> None:
    field = simu.earth_field_at()
    motion = simu.flight(duration_s=50.0, rate_hz=100.0, seed=2, circle_s=15.0, field_ned_gauss=field.ned_gauss)
    meas = simu.measure(motion, simu.ImuErrorModel.mpu9250(), seed=2)
    fixes = simu.measure_gnss(motion, simu.GnssReceiverParams(), seed=2).fixes
    start = int(np.searchsorted(meas.t_usec, meas.t_usec[0] + 8e6))  # inside the level hover
    scored = slice(start + 500, None)
    runs = {}
    for fix_time in ("sample", "arrival"):
        q = textbook_eskf.run(meas.t_usec, meas.gyro_rad_s, meas.accel_m_s2, meas.mag_gauss, fixes, start, fix_time)
        assert np.isnan(q[:start]).all() and np.isfinite(q[start:]).all()
        runs[fix_time] = inclination_heading_rms_deg(q[scored], motion.q_nb[scored])
    assert runs["sample"][0] < 0.4 and runs["sample"][1] < 1.0
    assert runs["arrival"][0] > 1.5 * runs["sample"][0]
