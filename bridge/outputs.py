"""Replay outputs: CSV rows, an annotated copy of the input tlog (SPEC §6), and a tlog made from an
onboard log (DataFlash .bin, ULog .ulg): its IMU as HIGHRES_IMU plus our ATTITUDE_QUATERNION."""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as dialect

from bridge import csvfast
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
            # csvfast writes the bytes np.savetxt(f, table, fmt=CSV_FORMAT, delimiter=",") would, ~30× faster.
            csvfast.write_table(f, table, CSV_FORMAT)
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


HEARTBEAT_PERIOD_USEC = 1_000_000
AUTOPILOT_BY_FORMAT = {"dataflash": dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, "ulog": dialect.MAV_AUTOPILOT_PX4}


def write_onboard_tlog(source: str | os.PathLike[str], path: str | os.PathLike[str], result, imu: str) -> int:
    """A tlog from an onboard log, for tlog tools: per accepted sample of ``result`` (a
    :class:`bridge.replay.ReplayResult`), the IMU sample as logged as HIGHRES_IMU (SI floats,
    mag in gauss; from the autopilot's component 1) and our ATTITUDE_QUATERNION (component 200),
    with a HEARTBEAT from each component once a second of log time.

    Record timestamps: the onboard log has boot time only, so the last sample is put at the
    input file's modification time and the others before it by their boot-time differences.
    Returns records written.
    """
    from bridge import imu_messages, logformat, logscan

    log = logscan.scan_any(source)
    stream = log.streams[(result.sysid, imu)]
    samples = imu_messages.to_si(stream)
    _, _, rec = stream.arrays()
    first: dict[int, int] = {}
    for i, r in enumerate(rec.tolist()):
        first.setdefault(r, i)
    pick = np.array([first[r] for r in result.record_index.tolist()], dtype=np.int64)
    t = result.t_usec
    if t.size == 0:
        raise MavattError(f"cannot write {os.fspath(path)}: no accepted sample")
    base = int(os.path.getmtime(source) * 1e6) - int(t.max())
    instance = int(imu[3:]) if imu.startswith("imu") and imu[3:].isdigit() else 0
    autopilot = AUTOPILOT_BY_FORMAT.get(logformat.sniff(source), dialect.MAV_AUTOPILOT_GENERIC)
    active = dialect.MAV_STATE_ACTIVE
    hb_vehicle = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_GENERIC, autopilot, 0, 0, active, 3)
    hb_ours = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_IMU, dialect.MAV_AUTOPILOT_INVALID, 0, 0, active, 3)
    codec = MavlinkCodec()
    sysid = result.sysid
    written = 0
    next_heartbeat = None
    g, a, m = samples.gyro_rad_s[pick], samples.accel_m_s2[pick], samples.mag_gauss[pick]
    fields = 0x3F | (0x1C0 if samples.has_mag else 0)
    try:
        with TlogWriter(path) as out:
            for k in range(t.size):
                tk = int(t[k])
                rec_t = max(base + tk, 0)
                if next_heartbeat is None or tk >= next_heartbeat or tk < next_heartbeat - 2 * HEARTBEAT_PERIOD_USEC:
                    out.write(rec_t, codec.pack(hb_vehicle, sysid=sysid, compid=1))
                    out.write(rec_t, codec.pack(hb_ours, sysid=sysid, compid=MAV_COMP_ID_IMU))
                    written += 2
                    next_heartbeat = tk + HEARTBEAT_PERIOD_USEC
                imu_msg = dialect.MAVLink_highres_imu_message(
                    tk, *(float(v) for v in a[k]), *(float(v) for v in g[k]), *(float(v) for v in m[k]),
                    0.0, 0.0, 0.0, 0.0, fields, instance)
                out.write(rec_t, codec.pack(imu_msg, sysid=sysid, compid=1))
                msg = attitude_quaternion(tk, result.q_nb[k], result.rate_rad_s[k])
                out.write(rec_t, codec.pack(msg, sysid=sysid, compid=MAV_COMP_ID_IMU))
                written += 2
    except OSError as exc:
        raise MavattError(f"cannot write {os.fspath(path)}: {exc.strerror or exc}") from exc
    return written
