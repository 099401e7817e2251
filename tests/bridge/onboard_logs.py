"""Hand-made onboard logs for tests: a small ArduPilot DataFlash writer (the format as
``libraries/AP_Logger/LogStructure.h`` and pymavlink's DFReader define it)."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

HEAD = b"\xa3\x95"
STRUCT_CHARS = {"B": "B", "b": "b", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d", "Q": "Q",
                "q": "q", "n": "4s", "N": "16s", "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I", "L": "i"}
# name: (type id, format, columns) — the fields mavatt reads, with real ArduPilot formats for SIM,
# GPS and GPA (ArduPilot 4.7's AP_GPS/LogStructure.h, as in the shared SITL log).
TYPES = {
    "IMU": (163, "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "MAG": (111, "QBhhh", "TimeUS,I,MagX,MagY,MagZ"),
    "ATT": (72, "Qfff", "TimeUS,Roll,Pitch,Yaw"),
    "SIM": (77, "QccCfLLffff", "TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng,Q1,Q2,Q3,Q4"),
    "PARM": (32, "QNf", "TimeUS,Name,Value"),
    "GPS": (150, "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U"),
    "GPA": (151, "QBCCCCfBIHeHH", "TimeUS,I,VDop,HAcc,VAcc,SAcc,YAcc,VV,SMS,Delta,AEl,RTCMFU,RTCMFD"),
}
GPS_HOME = (-353632620, 1491652370, 58400)  # degE7, degE7, cm: ArduPilot SITL's CMAC
GPS_WEEK, GPS_MS0 = 2449, 33_504_000  # GPS week and ms of week at boot (December 2026)


def _struct(fmt: str) -> struct.Struct:
    return struct.Struct("<" + "".join(STRUCT_CHARS[c] for c in fmt))


def fmt_message(type_id: int, name: str, fmt: str, columns: str) -> bytes:
    length = 3 + _struct(fmt).size
    return HEAD + bytes([128]) + struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(),
                                             columns.encode())


def message(name: str, *values) -> bytes:
    type_id, fmt, _ = TYPES[name]
    return HEAD + bytes([type_id]) + _struct(fmt).pack(*values)


def gps_pair(t_usec: int, instance: int, status: int, lat: int, lng: int, alt_cm: int, spd: float, gcrs: float,
             vz: float, hacc_cm: int, vacc_cm: int, sacc_cm: int, sms: int, week: int = GPS_WEEK,
             vv: int = 1) -> bytes:
    """A GPS message and its GPA, as AP_GPS::Write_GPS logs them: one after the other, one TimeUS;
    GMS is the GPS time of week at ``sms`` (ms since boot)."""
    gms = GPS_MS0 + sms
    return (message("GPS", t_usec, instance, status, gms, week, 10, 121, lat, lng, alt_cm, spd, gcrs, vz, 0.0, 1)
            + message("GPA", t_usec, instance, 200, hacc_cm, vacc_cm, sacc_cm, 0.0, vv, sms, 200, alt_cm, 0, 0))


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
                  autodec: float | None = None, gps: bool = False) -> HandMadeLog:
    """``gps``: also GPS + GPA of receivers 0 and 1 at 5 Hz and ArduPilot's blend (instance 2),
    the vehicle moving north 2 m/s, east 1 m/s, up 0.5 m/s; receiver 0's first record is
    before its fix (Status 1, a garbage position, GPS week 0, accuracies 0), receiver 1 reports
    no vertical velocity (VV 0). ``extra["gps"]``: what each kept record says (SI, µs)."""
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
    fixes: list[dict] = []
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
        if gps and k % 80 in (20, 60):
            out += _gps_record(int(t[k]), 0 if k % 80 == 20 else 1, k, fixes)
            if k % 80 == 60:
                out += gps_pair(int(t[k]) + 7, 2, 6, *GPS_HOME, 0.0, 0.0, 0.0, 30, 40, 10, int(t[k]) // 1000 - 30)
    return HandMadeLog(bytes(out), t, offsets, gyro.astype(float), accel.astype(float),
                       np.asarray(mag_t, np.int64), np.asarray(mag_v, float), {"gps": fixes})


def _gps_record(t_usec: int, instance: int, k: int, fixes: list[dict]) -> bytes:
    """One receiver's GPS + GPA at IMU sample ``k``, its expected fix appended to ``fixes``."""
    first = instance == 0 and not fixes
    sms = t_usec // 1000 - 36 - instance  # the receiver's data came in 36 ms before it was logged
    dt_s = (t_usec - 1_000_000) / 1e6
    lat = GPS_HOME[0] + int(round(2.0 * dt_s / 111_320.0 * 1e7))
    lng = GPS_HOME[1] + int(round(1.0 * dt_s / 90_800.0 * 1e7))
    alt_cm = GPS_HOME[2] + int(round(50 * dt_s))
    if first:  # before the fix: what ArduPilot logs then
        lat, lng, alt_cm = -350020079, 1476414368, 57812
    spd, gcrs, vz = float(np.float32(np.hypot(2.0, 1.0))), float(np.float32(np.degrees(np.arctan2(1.0, 2.0)))), -0.5
    hacc, vacc, sacc = (0, 0, 0) if first else (35 + instance, 60, 15)
    vv = 0 if instance == 1 else 1
    fixes.append({"t_usec": sms * 1000, "t_arrival_usec": t_usec, "fix_type": 1 if first else 6 - instance,
                  "lat_deg": lat / 1e7, "lon_deg": lng / 1e7, "alt_m": alt_cm / 100,
                  "vel_ned_m_s": [spd * np.cos(np.radians(gcrs)), spd * np.sin(np.radians(gcrs)),
                                  np.nan if vv == 0 else float(np.float32(vz))],
                  "h_acc_m": hacc / 100 or np.nan, "v_acc_m": vacc / 100 or np.nan,
                  "speed_acc_m_s": sacc / 100 or np.nan, "receiver": instance,
                  "utc_usec": 0 if first else None})  # None: computed by the test from GWk/GMS
    return gps_pair(t_usec, instance, 1 if first else 6 - instance, lat, lng, alt_cm, spd, gcrs, vz, hacc, vacc,
                    sacc, sms, week=0 if first else GPS_WEEK, vv=vv)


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
