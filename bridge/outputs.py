"""Replay outputs: CSV rows and an annotated copy of the input tlog (SPEC §6)."""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as dialect

from bridge.codec import MavlinkCodec
from bridge.errors import MavattError
from bridge.tlog import TlogReader, TlogWriter
from estimator import quaternion as quat

CSV_HEADER = "time_usec,qw,qx,qy,qz,roll_deg,pitch_deg,yaw_deg,p_rad_s,q_rad_s,r_rad_s"
CSV_FORMAT = "%d," + ",".join(["%.9f"] * 4) + "," + ",".join(["%.6f"] * 3) + "," + ",".join(["%.9g"] * 3)
MAV_COMP_ID_IMU = 200


def write_csv(path: str | os.PathLike[str], t_usec: NDArray[np.int64], q_nb: NDArray[np.float64],
              rate_rad_s: NDArray[np.float64]) -> None:
    """One row per accepted sample: time, q_nb (w, x, y, z), ZYX Euler (deg), filtered rates."""
    roll, pitch, yaw = (np.rad2deg(a) for a in quat.to_euler(q_nb))
    table = np.column_stack([t_usec.astype(float), q_nb, roll, pitch, yaw, rate_rad_s])
    try:
        with open(path, "w", newline="") as f:
            f.write(CSV_HEADER + "\n")
            # time_usec goes through float64: exact below 2⁵³ µs (285 years of boot time).
            np.savetxt(f, table, fmt=CSV_FORMAT, delimiter=",")
    except OSError as exc:
        raise MavattError(f"cannot write {os.fspath(path)}: {exc.strerror or exc}") from exc


def attitude_quaternion(t_usec: int, q_nb: NDArray[np.float64], rate: NDArray[np.float64]):
    """Our ATTITUDE_QUATERNION for a sample (time_boot_ms = the sample's time // 1000)."""
    return dialect.MAVLink_attitude_quaternion_message(
        (int(t_usec) // 1000) & 0xFFFFFFFF, *(float(v) for v in q_nb), *(float(v) for v in rate), [0.0] * 4
    )


def write_annotated_tlog(source: str | os.PathLike[str], path: str | os.PathLike[str], record_index: NDArray[np.int64],
                         t_usec: NDArray[np.int64], q_nb: NDArray[np.float64], rate_rad_s: NDArray[np.float64],
                         sysid: int, compid: int = MAV_COMP_ID_IMU) -> int:
    """Copy every record of ``source``; after the record of each accepted IMU sample, add ours.

    ``record_index`` (N,) increasing: the input record of each output row. Returns records written.
    """
    codec = MavlinkCodec()
    written = 0
    k = 0
    n = record_index.size
    with TlogWriter(path) as out:
        for index, record in enumerate(TlogReader(source)):
            out.write(record.t_usec, record.frame.buf)
            written += 1
            while k < n and record_index[k] == index:
                msg = attitude_quaternion(t_usec[k], q_nb[k], rate_rad_s[k])
                out.write(record.t_usec, codec.pack(msg, sysid=sysid, compid=compid))
                written += 1
                k += 1
    return written
