"""The message mavatt sends: ATTITUDE_QUATERNION, one per estimate, from component 200
(MAV_COMP_ID_IMU) — the same in a replay's tlog and on ``serve``'s link (SPEC §6)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as dialect

MAV_COMP_ID_IMU = dialect.MAV_COMP_ID_IMU  # 200


def attitude_quaternion(t_usec: int, q_nb: NDArray[np.float64], rate: NDArray[np.float64]):
    """Our ATTITUDE_QUATERNION for a sample (time_boot_ms = the sample's time // 1000)."""
    return dialect.MAVLink_attitude_quaternion_message(
        (int(t_usec) // 1000) & 0xFFFFFFFF, *(float(v) for v in q_nb), *(float(v) for v in rate), [0.0] * 4
    )
