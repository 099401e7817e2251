"""``replay -o X.mcap``: one replay's estimate as an MCAP recording (SPEC §6), through
:class:`bridge.mcap_writer.McapRecorder` (the channels ``serve --record`` writes too).

Per accepted sample, in the CSV's order and with its values: ``/imu``, ``/attitude``,
``/attitude/euler``, ``/attitude/enu`` and ``/diagnostics``; per vehicle ATTITUDE record,
``/vehicle/attitude``. Log time = the sample's own time (boot time, ns).
"""

from __future__ import annotations

import os

import numpy as np

from bridge.mcap_writer import McapRecorder
from estimator import quaternion as quat


def write_replay_mcap(path: str | os.PathLike[str], result) -> int:
    """Write ``result`` (a :class:`bridge.replay.ReplayResult` with its per-sample arrays) to
    ``path``. Returns the number of messages written."""
    if result.gyro_rad_s is None:
        raise ValueError("the replay result holds no per-sample IMU data")
    sysid = result.sysid
    source = str(result.summary.get("imu", ""))
    roll, pitch, yaw = (np.rad2deg(a) for a in quat.to_euler(result.q_nb))
    t_list = result.t_usec.tolist()
    q_list = result.q_nb.tolist()
    euler = np.column_stack([roll, pitch, yaw]).tolist()
    gyro, accel, mag = result.gyro_rad_s.tolist(), result.accel_m_s2.tolist(), result.mag_gauss.tolist()
    bias, innov, rate = result.bias_rad_s.tolist(), result.innovation_rad_s.tolist(), result.rate_rad_s.tolist()
    aligned = result.aligned.tolist()
    with McapRecorder(path, chunk_size=1 << 20) as rec:  # a file, not a live link: larger chunks
        for k, t in enumerate(t_list):
            rec.imu(sysid, t, source, gyro[k], accel[k], mag[k])
            rec.attitude(sysid, t, q_list[k])
            rec.attitude_euler(sysid, t, *euler[k])
            rec.attitude_enu(sysid, t, q_list[k])
            rec.diagnostics(sysid, t, aligned[k], bias[k], innov[k], rate[k])
        track = result.vehicle
        if track is not None:
            for t, q in zip(track.t_usec, track.q_nb, strict=True):
                rec.vehicle_attitude(sysid, int(t), q)
        return rec.messages
