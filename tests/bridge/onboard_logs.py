"""Hand-made onboard logs for tests: a small ArduPilot DataFlash writer (the format as
``libraries/AP_Logger/LogStructure.h`` and pymavlink's DFReader define it)."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

HEAD = b"\xa3\x95"
STRUCT_CHARS = {"B": "B", "b": "b", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d", "Q": "Q",
                "q": "q", "n": "4s", "N": "16s", "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I", "L": "i"}
# name: (type id, format, columns) — the fields mavatt reads, with real ArduPilot formats for SIM.
TYPES = {
    "IMU": (163, "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "MAG": (111, "QBhhh", "TimeUS,I,MagX,MagY,MagZ"),
    "ATT": (72, "Qfff", "TimeUS,Roll,Pitch,Yaw"),
    "SIM": (77, "QccCfLLffff", "TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng,Q1,Q2,Q3,Q4"),
    "PARM": (32, "QNf", "TimeUS,Name,Value"),
}


def _struct(fmt: str) -> struct.Struct:
    return struct.Struct("<" + "".join(STRUCT_CHARS[c] for c in fmt))


def fmt_message(type_id: int, name: str, fmt: str, columns: str) -> bytes:
    length = 3 + _struct(fmt).size
    return HEAD + bytes([128]) + struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(),
                                             columns.encode())


def message(name: str, *values) -> bytes:
    type_id, fmt, _ = TYPES[name]
    return HEAD + bytes([type_id]) + _struct(fmt).pack(*values)


def message_length(name: str) -> int:
    return 3 + _struct(TYPES[name][1]).size


@dataclass
class HandMadeLog:
    """A level vehicle at rest, 400 Hz IMU (one instance), MAG every 40 ms, ATT/SIM at 10 Hz."""

    data: bytes
    imu_t_usec: np.ndarray
    imu_offsets: list[int]  # byte offset of each IMU message
    gyro: np.ndarray
    accel: np.ndarray
    mag_t_usec: np.ndarray
    mag_mgauss: np.ndarray
    extra: dict = field(default_factory=dict)


def hand_made_bin(n_imu: int = 2000, seed: int = 0, compass_dec_rad: float = 0.1,
                  autodec: float | None = None) -> HandMadeLog:
    rng = np.random.default_rng(seed)
    out = bytearray(fmt_message(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    for name, (type_id, fmt, cols) in TYPES.items():
        out += fmt_message(type_id, name, fmt, cols)
    out += message("PARM", 0, b"COMPASS_DEC", compass_dec_rad)
    out += message("PARM", 0, b"SYSID_THISMAV", 1.0)
    if autodec is not None:
        out += message("PARM", 0, b"COMPASS_AUTODEC", autodec)
    t0 = 1_000_000
    t = t0 + 2500 * np.arange(n_imu, dtype=np.int64)
    gyro = rng.normal(0.0, 0.002, (n_imu, 3)).astype(np.float32)
    accel = (np.array([0.0, 0.0, -9.80665]) + rng.normal(0.0, 0.02, (n_imu, 3))).astype(np.float32)
    offsets = []
    mag_t, mag_v = [], []
    for k in range(n_imu):
        if k % 16 == 5:  # MAG every 40 ms, logged before the IMU of the same loop
            v = (200 + k // 16, -3, 400)
            out += message("MAG", int(t[k]) - 100, 0, *v)
            mag_t.append(int(t[k]) - 100)
            mag_v.append(v)
        offsets.append(len(out))
        out += message("IMU", int(t[k]), 0, *map(float, gyro[k]), *map(float, accel[k]))
        if k % 40 == 0:
            out += message("ATT", int(t[k]), 0.0, 0.0, 0.0)
            out += message("SIM", int(t[k]), 0, 0, 0, 584.0, -353632620, 1491652370, 1.0, 0.0, 0.0, 0.0)
    return HandMadeLog(bytes(out), t, offsets, gyro.astype(float), accel.astype(float),
                       np.asarray(mag_t, np.int64), np.asarray(mag_v, float))


def old_imu_types_bin(n: int) -> bytes:
    """A log from before ArduPilot 4.0: no instance field, the second IMU as its own type IMU2
    (gyro x 0.01 and 0.02 rad/s), ``n`` samples of each at 1 kHz."""
    body = struct.Struct("<Qffffff")
    data = bytearray(fmt_message(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    data += fmt_message(130, "IMU", "Qffffff", "TimeUS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
    data += fmt_message(131, "IMU2", "Qffffff", "TimeUS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
    for k in range(n):
        data += b"\xa3\x95\x82" + body.pack(1000 * k, 0.01, 0.0, 0.0, 0.0, 0.0, -9.8)
        data += b"\xa3\x95\x83" + body.pack(1000 * k, 0.02, 0.0, 0.0, 0.0, 0.0, -9.8)
    return bytes(data)
