"""GNSS receiver fixes from tlogs (GPS_RAW_INT, GPS2_RAW, SYSTEM_TIME → estimator.gnss.GnssFixes):
every field's units, sample and arrival times, UNIX vs boot time, unknown values, MAVLink 1 frames
without the extension fields, decode_only; the bulk and the per-frame scans alike; the shared SITL
tlogs."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav
from pymavlink.generator.mavcrc import x25crc

from bridge.logs import contents, gnss_messages, logscan
from bridge.logs.logscan import GNSS_MSGIDS, ChunkScan
from estimator.gnss import GnssFixes
from tests.bridge.conftest import LogBuilder

HOME = (-35.363262, 149.165237)
UNIX_MINUS_BOOT = 1_767_225_600_000_000  # the vehicle booted at 2026-01-01 00:00 UTC


def gps_raw_int(t_usec: int, *, fix: int = 3, lat: int = -353632620, lon: int = 1491652370, alt: int = 584_000,
                vel: int = 500, cog: int = 9000, h_acc: int = 1500, v_acc: int = 2500, vel_acc: int = 300):
    return mav.MAVLink_gps_raw_int_message(t_usec, fix, lat, lon, alt, 121, 200, vel, cog, 10, alt + 20_000,
                                           h_acc, v_acc, vel_acc, 0, 0)


def gps2_raw(t_usec: int, *, vel: int = 100, cog: int = 0xFFFF, h_acc: int = 700):
    return mav.MAVLink_gps2_raw_message(t_usec, 4, -353632700, 1491652300, 583_500, 90, 150, vel, cog, 12, 3, 40,
                                        0, 0, h_acc, 900, 50, 0)


def v1_base_frame(msg: mav.MAVLink_message, sysid: int = 1) -> bytes:
    """``msg`` as a MAVLink 1 frame of its base fields only (no MAVLink 2 extensions), as an
    autopilot speaking MAVLink 1 sends it."""
    packer = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    full = msg.pack(packer, force_mavlink1=True)
    base = {mav.MAVLINK_MSG_ID_GPS_RAW_INT: 30, mav.MAVLINK_MSG_ID_GPS2_RAW: 35}[msg.id]
    header = bytearray(full[:6])
    header[1] = base
    body = bytes(header) + full[6:6 + base]
    crc = x25crc(body[1:])
    crc.accumulate(bytes([msg.crc_extra]))
    return body + struct.pack("<H", crc.crc)


def hand_made(path: Path) -> None:
    b = LogBuilder(sysid=1)
    b.raw_imu(1_000_000)
    b.add(gps_raw_int(900_000))  # boot time, no SYSTEM_TIME yet: utc unknown
    b.add(gps_raw_int(UNIX_MINUS_BOOT + 950_000))  # UNIX time, no SYSTEM_TIME yet: cannot be placed
    b.add(mav.MAVLink_system_time_message(0, 1000))  # the autopilot does not know the time yet
    b.add(gps_raw_int(UNIX_MINUS_BOOT + 990_000))  # still cannot be placed
    b.raw_imu(1_200_000)
    b.add(mav.MAVLink_system_time_message(UNIX_MINUS_BOOT + 1_150_000, 1150))
    b.add(gps_raw_int(UNIX_MINUS_BOOT + 1_100_000, vel=0xFFFF, h_acc=0, v_acc=0, vel_acc=0))
    b.add(mav.MAVLink_scaled_imu2_message(1300, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0))  # any IMU type times arrival
    b.add(gps2_raw(1_250_000))
    b.add(mav.MAVLink_system_time_message(0, 1400))  # time lost again: UTC still from the last known
    b.add_frame(v1_base_frame(gps_raw_int(1_280_000, vel=1000, cog=18000)))
    other = LogBuilder(sysid=2)  # a second vehicle: its GPS, no IMU, no SYSTEM_TIME
    other.add(gps_raw_int(5_000_000, fix=0, lat=0, lon=0, alt=0))
    b.records.extend(other.records)
    b.write(path)


EXPECT_SYS1 = {  # t_usec, t_arrival_usec, fix_type, receiver, utc_usec
    "t_usec": [900_000, 1_100_000, 1_250_000, 1_280_000],
    "t_arrival_usec": [1_000_000, 1_200_000, 1_300_000, 1_300_000],
    "fix_type": [3, 3, 4, 3],
    "receiver": [0, 0, 1, 0],
    "utc_usec": [0, UNIX_MINUS_BOOT + 1_100_000, UNIX_MINUS_BOOT + 1_250_000, UNIX_MINUS_BOOT + 1_280_000],
}


def fixes_equal(a: GnssFixes, b: GnssFixes) -> None:
    for name in GnssFixes.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.fixture
def hand_log(tmp_path: Path) -> Path:
    path = tmp_path / "gnss.tlog"
    hand_made(path)
    return path


@pytest.mark.parametrize("scan", [logscan.scan_bulk, logscan.scan_per_frame])
def test_hand_made_fields_units_and_times(hand_log: Path, scan) -> None:
    log = scan(hand_log)
    assert list(log.gnss) == [1, 2]
    assert log.gnss_unplaced == 2
    f = log.gnss[1]
    for name, values in EXPECT_SYS1.items():
        np.testing.assert_array_equal(getattr(f, name), values, err_msg=name)
    assert f.t_usec.dtype == f.utc_usec.dtype == f.fix_type.dtype == np.int64
    np.testing.assert_array_equal(f.lat_deg, [-35.363262, -35.363262, -35.36327, -35.363262])
    np.testing.assert_array_equal(f.lon_deg, [149.165237, 149.165237, 149.16523, 149.165237])
    np.testing.assert_array_equal(f.alt_m, [584.0, 584.0, 583.5, 584.0])
    # 5 m/s at 90° (east); vel unknown; cog unknown; 10 m/s at 180° (south). Never a vertical velocity.
    np.testing.assert_allclose(f.vel_ned_m_s[0, :2], [0.0, 5.0], atol=1e-12)
    assert np.isnan(f.vel_ned_m_s[1:3, :2]).all()
    np.testing.assert_allclose(f.vel_ned_m_s[3, :2], [-10.0, 0.0], atol=1e-12)
    assert np.isnan(f.vel_ned_m_s[:, 2]).all()
    # mm → m, mm/s → m/s; 0 (or a MAVLink 1 frame without the extension fields) → NaN
    np.testing.assert_array_equal(f.h_acc_m, [1.5, np.nan, 0.7, np.nan])
    np.testing.assert_array_equal(f.v_acc_m, [2.5, np.nan, 0.9, np.nan])
    np.testing.assert_array_equal(f.speed_acc_m_s, [0.3, np.nan, 0.05, np.nan])
    np.testing.assert_array_equal(f.usable(), [True, True, True, True])
    g = log.gnss[2]
    assert len(g) == 1 and g.t_arrival_usec[0] == 0 and g.utc_usec[0] == 0 and not g.usable()[0]


@pytest.mark.parametrize("scan", [logscan.scan_bulk, logscan.scan_per_frame])
def test_a_system_time_from_before_a_reboot_places_nothing(tmp_path: Path, scan) -> None:
    """After a reboot the boot clock starts again: until the new boot's first SYSTEM_TIME the last
    boot's (sent at boot time 600 s) would put a UNIX fix 601 s off and date a boot-time fix by
    the wrong clock. The UNIX fix is dropped and counted, the boot-time one has no UTC."""
    rebooted = UNIX_MINUS_BOOT + 601_000_000  # the second boot began 601 s after the first
    b = LogBuilder(sysid=1)
    b.raw_imu(600_000_000)
    b.add(mav.MAVLink_system_time_message(UNIX_MINUS_BOOT + 600_000_000, 600_000))
    b.add(gps_raw_int(UNIX_MINUS_BOOT + 599_900_000))
    b.raw_imu(1_000_000)  # rebooted
    b.add(gps_raw_int(rebooted + 950_000))
    b.add(gps_raw_int(980_000))
    b.add(mav.MAVLink_system_time_message(rebooted + 1_100_000, 1100))
    b.raw_imu(1_200_000)
    b.add(gps_raw_int(rebooted + 1_150_000))
    b.add(gps_raw_int(1_160_000))
    path = tmp_path / "rebooted.tlog"
    b.write(path)
    log = scan(path)
    f = log.gnss[1]
    assert log.gnss_unplaced == 1
    np.testing.assert_array_equal(f.t_usec, [599_900_000, 980_000, 1_150_000, 1_160_000])
    np.testing.assert_array_equal(f.utc_usec, [UNIX_MINUS_BOOT + 599_900_000, 0, rebooted + 1_150_000,
                                               rebooted + 1_160_000])


def test_a_system_time_is_kept_without_a_reboot_to_doubt_it() -> None:
    """No IMU message yet (arrival 0: serve's look-ahead, a log's first fixes), or an IMU stream
    paused for 9 s: the latest SYSTEM_TIME (sent at boot time 600 s) places the UNIX fix."""
    gnss = gnss_messages.PerMessageGnss()
    gnss.system_time(1, UNIX_MINUS_BOOT + 600_000_000, 600_000)
    for arrival in (0, 591_000_000):
        fix = gnss.one(1, gps_raw_int(UNIX_MINUS_BOOT + 599_900_000), 0, arrival)
        assert fix is not None and fix.t_usec[0] == 599_900_000
        assert gnss.one(1, gps_raw_int(599_950_000), 0, arrival).utc_usec[0] == UNIX_MINUS_BOOT + 599_950_000
    assert gnss.one(1, gps_raw_int(UNIX_MINUS_BOOT + 599_900_000), 0, 589_000_000) is None  # 11 s: an earlier boot


def test_bulk_equals_per_frame_at_every_chunk_size(hand_log: Path) -> None:
    reference = logscan.scan_per_frame(hand_log)
    for chunk in (1, 17, 60, 333, 1 << 20):
        log = logscan.scan_bulk(hand_log, chunk_bytes=chunk)
        assert list(log.gnss) == list(reference.gnss) and log.gnss_unplaced == reference.gnss_unplaced
        for sysid in log.gnss:
            fixes_equal(log.gnss[sysid], reference.gnss[sysid])


def chunked_gnss(path: Path, decode_only: frozenset[int], chunk_bytes: int = 1 << 20, from_chunk: int = 0,
                 before: frozenset[int] | None = None) -> tuple[dict[int, GnssFixes], int]:
    """The GNSS of a ChunkScan that decodes ``before`` (None: everything) for the first ``from_chunk``
    chunks and ``decode_only`` from then on."""
    scan = ChunkScan(str(path), chunk_bytes, decode_only=before if from_chunk else decode_only)
    chunks = []
    for k, c in enumerate(scan.chunks(), start=1):
        chunks.append(c)
        if k == from_chunk:
            scan.decode_only = decode_only
    contents = scan.contents(chunks)
    return contents.gnss, contents.gnss_unplaced


def test_decode_only_decodes_gnss_when_asked_and_system_time_always(hand_log: Path) -> None:
    imu_only = frozenset({mav.MAVLINK_MSG_ID_RAW_IMU})
    gnss, unplaced = chunked_gnss(hand_log, imu_only)
    assert gnss == {} and unplaced == 0
    full = logscan.scan_bulk(hand_log)
    for only in (imu_only | GNSS_MSGIDS, imu_only | {gnss_messages.GPS_RAW_INT, gnss_messages.GPS2_RAW}):
        gnss, unplaced = chunked_gnss(hand_log, only)
        assert unplaced == full.gnss_unplaced
        fixes_equal(gnss[1], full.gnss[1])  # the UNIX-time fix placed: SYSTEM_TIME was decoded
    # GPS decoded only from a later chunk on: what comes is the full scan's last fixes, placed on the
    # boot clock and dated by the SYSTEM_TIMEs of the chunks decoded without GPS.
    n_chunks = len(list(ChunkScan(str(hand_log), 60).chunks()))
    for k in range(1, n_chunks):
        gnss, _ = chunked_gnss(hand_log, imu_only | GNSS_MSGIDS, chunk_bytes=60, from_chunk=k, before=imu_only)
        tail = gnss.get(1, GnssFixes.empty())
        fixes_equal(tail, full.gnss[1].take(slice(len(full.gnss[1]) - len(tail), None)))


def test_gnss_msgids() -> None:
    assert GNSS_MSGIDS == {24, 124, 2} and GNSS_MSGIDS <= logscan.DECODED
    assert (mav.MAVLINK_MSG_ID_GPS_RAW_INT, mav.MAVLINK_MSG_ID_GPS2_RAW, mav.MAVLINK_MSG_ID_SYSTEM_TIME) == (24, 124, 2)


def test_unix_or_boot_time_by_magnitude() -> None:
    n = 4
    cols = {name: np.zeros(n, kind) for name, kind in gnss_messages.COLUMNS.items()}
    cols["time_usec"] = np.array([0, 10**15 - 1, 10**15, 2**64 - 1], np.uint64)
    z64, z32, yes = np.zeros(n, np.uint64), np.zeros(n, np.uint32), np.ones(n, bool)
    unix = np.full(n, 5 * 10**15, np.uint64)
    boot = np.full(n, 1000, np.uint32)
    fixes, dropped = gnss_messages.fixes(cols, np.zeros(n, np.int64), np.zeros(n, np.int64), unix, boot, yes,
                                         unix, boot, yes)
    assert dropped == 0
    offset = 5 * 10**15 - 1_000_000
    np.testing.assert_array_equal(fixes.t_usec[:3], [0, 10**15 - 1, 10**15 - offset])
    np.testing.assert_array_equal(fixes.utc_usec[:3], [offset, 10**15 - 1 + offset, 10**15])
    assert np.isnan(fixes.h_acc_m).all() and np.isnan(fixes.vel_ned_m_s[:, 2]).all()
    _, dropped = gnss_messages.fixes(cols, np.zeros(n, np.int64), np.zeros(n, np.int64), z64, z32, yes,
                                     z64, z32, ~yes)
    assert dropped == 2  # the two UNIX times, with a SYSTEM_TIME of time_unix_usec 0


# --------------------------------------------------------------------------- the shared SITL tlogs
@pytest.fixture(scope="module")
def sitl_flight(shared_data: Path) -> contents.LogContents:
    path = shared_data / "sitl" / "sitl_copter_flight.tlog"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return logscan.scan_bulk(path)


def test_sitl_flight_tlog_fixes(sitl_flight: contents.LogContents) -> None:
    log = sitl_flight
    assert list(log.gnss) == [1] and log.gnss_unplaced == 0
    f = log.gnss[1]
    assert len(f) == log.counts["GPS_RAW_INT"] == 640  # 5 Hz over 127.9 s: only the receiver's messages
    assert (np.diff(f.t_usec) == 200_000).all() and set(f.receiver) == {0}
    # ArduPilot's time_usec is boot time (its last fix), ~0.16 s before the IMU time it arrives at.
    delay_s = (f.t_arrival_usec - f.t_usec) / 1e6
    assert 0.1 < delay_s.min() and delay_s.max() < 0.3 and abs(np.median(delay_s) - 0.164) < 0.002
    imu_t = np.asarray(log.streams[(1, "raw_imu")].t_usec)
    assert np.isin(f.t_arrival_usec, imu_t).all()
    usable = f.usable()
    assert usable.all() and (f.fix_type == 6).all()
    assert abs(f.lat_deg[0] - HOME[0]) < 1e-6 and abs(f.lon_deg[0] - HOME[1]) < 1e-6
    assert f.alt_m[0] == pytest.approx(584.09)
    np.testing.assert_array_equal(f.h_acc_m, 0.3)  # SITL reports 300 mm, and vel_acc 0 (unknown)
    assert np.isnan(f.speed_acc_m_s).all()
    speed = np.hypot(f.vel_ned_m_s[:, 0], f.vel_ned_m_s[:, 1])
    assert 5.0 < speed.max() < 6.0  # the 5 m/s and (4, 4) m/s legs
    # UTC through SYSTEM_TIME once one came (the first ones before it: 0); SITL's clock is 2026-12.
    known = f.utc_usec != 0
    assert known[2:].all() and not known[:2].any()
    off = f.utc_usec[known] - f.t_usec[known]
    assert off.max() - off.min() < 2000 and 1.79e15 < off[0] < 1.80e15


def test_sitl_stationary_tlog_fixes(shared_data: Path) -> None:
    path = shared_data / "sitl" / "sitl_copter_stationary.tlog"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    f = logscan.scan_bulk(path).gnss[1]
    assert len(f) == 450
    local_m = np.hypot((f.lat_deg - HOME[0]) * 111_000, (f.lon_deg - HOME[1]) * 111_000 * math.cos(math.radians(35.4)))
    assert local_m.max() < 0.5  # at rest at home
