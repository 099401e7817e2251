"""GNSS receiver fixes from ArduPilot DataFlash logs (GPS + GPA → estimator.gnss.GnssFixes): every
field's units and both times on hand-made logs (two receivers, the blend ignored, a record before
the fix, GPS without its GPA, the old GPS2/GPA2 types), the values against pymavlink's DFReader,
and the shared SITL .bin."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink import DFReader

from bridge.logs import dataflash, logscan
from bridge.logs.gnss_messages import gps_week_to_utc_usec
from estimator import geomag
from estimator.gnss import GnssFixes
from tests.bridge.onboard_logs import GPS_MS0, GPS_WEEK, STRUCT_CHARS, fmt_message, hand_made_bin

HOME = (-35.363262, 149.165237)


def write(tmp_path: Path, data: bytes, name: str = "log.bin") -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


@pytest.fixture(scope="module")
def with_gps():
    return hand_made_bin(n_imu=4000, gps=True)


def test_hand_made_fields_units_and_times(tmp_path, with_gps) -> None:
    log = logscan.scan_any(write(tmp_path, with_gps.data))
    assert list(log.gnss) == [1]
    f = log.gnss[1]
    expect = with_gps.extra["gps"]
    assert len(f) == len(expect) == 100  # 5 Hz from each receiver over 10 s; instance 2 (the blend) not used
    for name in ("t_usec", "t_arrival_usec", "fix_type", "receiver", "lat_deg", "lon_deg", "alt_m", "h_acc_m",
                 "v_acc_m", "speed_acc_m_s"):
        np.testing.assert_array_equal(getattr(f, name), [e[name] for e in expect], err_msg=name)
    np.testing.assert_allclose(f.vel_ned_m_s, [e["vel_ned_m_s"] for e in expect], rtol=1e-6)
    assert np.isnan(f.vel_ned_m_s[f.receiver == 1, 2]).all()  # VV 0: no vertical velocity
    np.testing.assert_allclose(f.vel_ned_m_s[f.receiver == 0, 2], -0.5, rtol=1e-6)  # VZ down positive: climbing
    np.testing.assert_allclose(f.vel_ned_m_s[:, :2], [[2.0, 1.0]] * len(f), rtol=1e-6)
    # SMS is when the receiver's data came in (ms, boot clock): ~36 ms before it was logged.
    np.testing.assert_array_equal(f.t_arrival_usec - f.t_usec, np.where(f.receiver == 0, 36_000, 37_000)
                                  + f.t_arrival_usec % 1000)
    # UTC from GWk/GMS (GPS time less 18 leap seconds); GWk 0 (before the fix) → 0.
    assert f.utc_usec[0] == 0 and f.fix_type[0] == 1 and not f.usable()[0]
    sms_ms = f.t_usec[1:] // 1000
    expect_utc = [round(geomag.unix_from_gps(GPS_WEEK, GPS_MS0 + int(ms)) * 1e6) for ms in sms_ms]
    np.testing.assert_array_equal(f.utc_usec[1:], expect_utc)
    assert f.usable()[1:].all()
    assert f.t_usec.dtype == f.t_arrival_usec.dtype == f.utc_usec.dtype == np.int64


def test_hand_made_equals_dfreader(tmp_path, with_gps) -> None:
    p = write(tmp_path, with_gps.data)
    rows = {"GPS": [], "GPA": []}
    r = DFReader.DFReader_binary(str(p))
    while (m := r.recv_match(type=["GPS", "GPA"])) is not None:
        if m.I < 2:
            rows[m.get_type()].append(m)
    f = logscan.scan_any(p).gnss[1]
    gps, gpa = rows["GPS"], rows["GPA"]
    np.testing.assert_array_equal(f.lat_deg, [m.Lat for m in gps])
    np.testing.assert_array_equal(f.lon_deg, [m.Lng for m in gps])
    np.testing.assert_array_equal(f.alt_m, [m.Alt for m in gps])
    np.testing.assert_array_equal(f.t_arrival_usec, [m.TimeUS for m in gps])
    np.testing.assert_array_equal(f.t_usec, [1000 * m.SMS for m in gpa])
    np.testing.assert_array_equal(f.h_acc_m, [m.HAcc or np.nan for m in gpa])
    np.testing.assert_array_equal(f.speed_acc_m_s, [m.SAcc or np.nan for m in gpa])
    np.testing.assert_allclose(f.vel_ned_m_s[:, 0], [m.Spd * math.cos(math.radians(m.GCrs)) for m in gps], rtol=1e-12)


def test_gps_without_its_gpa_takes_the_logging_time(tmp_path, with_gps) -> None:
    """A GPS whose GPA is lost (overwritten) or does not match (another TimeUS): the sample time is
    the GPS's TimeUS, the accuracies unknown; the other fixes are untouched."""
    data = bytearray(with_gps.data)
    gpa_type = bytes([0xA3, 0x95, 151])
    first = data.find(gpa_type, data.find(gpa_type) + 1)  # the second GPA: receiver 1's first
    data[first + 3] ^= 0x01  # its TimeUS one µs off
    whole = logscan.scan_any(write(tmp_path, with_gps.data)).gnss[1]
    f = logscan.scan_any(write(tmp_path, bytes(data), "changed.bin")).gnss[1]
    assert f.t_usec[1] == f.t_arrival_usec[1] and np.isnan([f.h_acc_m[1], f.v_acc_m[1], f.speed_acc_m_s[1]]).all()
    assert not np.isnan(f.vel_ned_m_s[1, 2])  # no GPA to say the vertical velocity is not valid
    keep = np.arange(len(f)) != 1
    for name in ("t_usec", "h_acc_m", "lat_deg", "utc_usec"):
        np.testing.assert_array_equal(getattr(f, name)[keep], getattr(whole, name)[keep], err_msg=name)


def old_gps_types_bin() -> bytes:
    """A log from before ArduPilot 4.0: no instance column; the second receiver as GPS2/GPA2, with
    the older integer units (Spd cm/s 'E', GCrs cdeg 'e' → DFReader's multipliers)."""
    gps_fmt, gps_cols = "QBIHBcLLeEefB", "TimeUS,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,U"
    gpa_fmt, gpa_cols = "QCCCCBIH", "TimeUS,VDop,HAcc,VAcc,SAcc,VV,SMS,Delta"
    data = bytearray(fmt_message(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    types = {"IMU": (163, "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"), "GPS": (140, gps_fmt, gps_cols),
             "GPS2": (141, gps_fmt, gps_cols), "GPA": (142, gpa_fmt, gpa_cols), "GPA2": (143, gpa_fmt, gpa_cols)}
    for name, (type_id, fmt, cols) in types.items():
        data += fmt_message(type_id, name, fmt, cols)
    def msg(name: str, *values) -> bytes:
        type_id, fmt, _ = types[name]
        return b"\xa3\x95" + bytes([type_id]) + struct.pack("<" + "".join(STRUCT_CHARS[c] for c in fmt), *values)

    for k in range(20):
        t = 1_000_000 + 100_000 * k
        data += msg("IMU", t, 0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8)
        if k % 2 == 0:
            data += msg("GPS", t, 3, 1000 + t // 1000, 1934, 9, 150, -353632620, 1491652370, 58400, 300, 9000, 0.25, 1)
            data += msg("GPA", t, 200, 120, 180, 40, 1, t // 1000 - 50, 200)
        else:
            data += msg("GPS2", t, 4, 1000 + t // 1000, 1934, 9, 150, -353632000, 1491652000, 58500, 100, 18000, 0.0, 1)
            data += msg("GPA2", t, 200, 90, 130, 20, 0, t // 1000 - 60, 200)
    return bytes(data)


def test_old_gps2_types_are_the_second_receiver(tmp_path) -> None:
    f = logscan.scan_any(write(tmp_path, old_gps_types_bin())).gnss[1]
    assert len(f) == 20
    np.testing.assert_array_equal(f.receiver, np.arange(20) % 2)
    np.testing.assert_array_equal(f.t_arrival_usec - f.t_usec, np.where(f.receiver == 0, 50_000, 60_000))
    np.testing.assert_allclose(f.vel_ned_m_s[0], [0.0, 3.0, 0.25], atol=1e-9)  # 300 cm/s at 90.00°
    np.testing.assert_allclose(f.vel_ned_m_s[1, :2], [-1.0, 0.0], atol=1e-9)
    assert np.isnan(f.vel_ned_m_s[1, 2])  # GPA2's VV 0
    np.testing.assert_allclose(f.h_acc_m[:2], [1.2, 0.9])
    np.testing.assert_allclose(f.alt_m[:2], [584.0, 585.0])
    assert f.utc_usec[0] == gps_week_to_utc_usec(np.array([1934]), np.array([2000]))[0]  # 2017: 18 leap s


def test_gps_week_to_utc_matches_geomag() -> None:
    weeks = np.array([1000, 1500, 1700, 1934, 1933, 2449, 0])
    ms = np.array([0, 86_400_123, 604_799_999, 0, 604_799_000, 33_504_800, 5])
    got = gps_week_to_utc_usec(weeks, ms)
    for g, w, m in zip(got[:-1], weeks[:-1], ms[:-1], strict=True):
        assert g == round(geomag.unix_from_gps(int(w), int(m)) * 1e6)
    assert got[-1] == 0


# --------------------------------------------------------------------------- the shared SITL .bin
@pytest.fixture(scope="module")
def sitl_bin(shared_data) -> GnssFixes:
    path = shared_data / "sitl" / "sitl_copter_flight.bin"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    log = logscan.scan_any(path)
    assert list(log.gnss) == [1]
    return log.gnss[1]


def test_sitl_bin_fixes(sitl_bin) -> None:
    f = sitl_bin
    assert len(f) == 882  # 5 Hz over the 176 s from the first GPS record (9.8 s) to the end
    duration_s = (f.t_arrival_usec[-1] - f.t_arrival_usec[0]) / 1e6
    assert len(f) == pytest.approx(5 * duration_s + 1, abs=2)
    assert set(f.receiver) == {0}
    # The first record: before the fix, garbage position — kept, and not usable.
    assert f.fix_type[0] == 1 and f.utc_usec[0] == 0 and not f.usable()[0] and np.isnan(f.h_acc_m[0])
    usable = f.usable()
    assert usable[1:].all()
    k = int(np.argmax(usable))
    assert abs(f.lat_deg[k] - HOME[0]) < 1e-6 and abs(f.lon_deg[k] - HOME[1]) < 1e-6
    assert f.alt_m[k] == pytest.approx(584.09)
    delay_ms = (f.t_arrival_usec - f.t_usec) / 1e3
    assert 10 < delay_ms.min() and delay_ms.max() < 100  # measured 17-56 ms: SMS before TimeUS
    np.testing.assert_array_equal(f.h_acc_m[1:], 0.3)
    assert np.isnan(f.speed_acc_m_s).all()  # SITL logs SAcc 0
    speed = np.hypot(f.vel_ned_m_s[:, 0], f.vel_ned_m_s[:, 1])
    assert 5.5 < speed.max() < 6.0  # the 5.7 m/s south-west leg
    assert -3.0 < f.vel_ned_m_s[:, 2].min() < -2.0  # the climb (down positive)
    utc = f.utc_usec[1:]
    assert ((utc - f.t_usec[1:]).max() - (utc - f.t_usec[1:]).min()) < 1000  # one UTC clock
    assert geomag.decimal_year_from_unix(utc[0] / 1e6) == pytest.approx(2026.95, abs=0.01)


def test_sitl_bin_fix_times_on_the_imu_clock(shared_data, sitl_bin) -> None:
    log = logscan.scan_any(shared_data / "sitl" / "sitl_copter_flight.bin")
    imu_t = np.asarray(log.streams[(1, "imu0")].t_usec)
    f = sitl_bin
    assert imu_t[0] < f.t_usec[1] and f.t_arrival_usec[-1] < imu_t[-1]
    assert np.all(np.diff(f.t_usec) > 0) and np.all(np.diff(f.t_arrival_usec) > 0)


def test_bin_contents_reach_the_streamed_log(tmp_path, with_gps) -> None:
    p = write(tmp_path, with_gps.data)
    streamed = logscan.StreamedLog(p, decide_bytes=20_000, chunk_bytes=5000)
    assert len(streamed.prefix.gnss[1]) > 0
    parts = [c.gnss[1] for c in streamed.chunks() if 1 in c.gnss]
    assert len(parts) > 3
    whole = dataflash.scan(p).gnss[1]
    got = GnssFixes.concatenate(parts)
    for name in GnssFixes.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(got, name), getattr(whole, name), err_msg=name)


def test_a_corrupted_gps_format_is_not_used(tmp_path) -> None:
    """A FMT for GPS whose Lat column became text: counted as unusable, no fixes, no crash."""
    data = bytearray(hand_made_bin(n_imu=800, gps=True).data)
    at = data.find(b"QBBIHBcLLeffffB")
    data[at + 7] = ord("n")  # Lat: L (int32) → n (4 bytes of text)
    log = logscan.scan_any(write(tmp_path, bytes(data)))
    assert log.gnss == {} and log.stats.unknown_msgid == 1
    assert len(log.streams[(1, "imu0")].t_usec) == 800
