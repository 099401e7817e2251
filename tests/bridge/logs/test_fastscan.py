"""The bulk tlog scan (bridge.logs.fastscan + logscan.scan_bulk) against the per-frame scan.

Both must give the same LogContents — streams, values, record indices, references, params,
GNSS fixes, message counts in first-seen order, reader stats — on clean logs, on the shared SITL logs, and
on a seeded corpus of damaged logs (random overwrites, inserted garbage, false frame starts
whose length runs over the following frames, truncated tails), read with chunk sizes that cut
records anywhere.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as v20
from pymavlink.generator.mavcrc import x25crc

from bridge.errors import InputError
from bridge.logs import contents, fastscan, logscan
from bridge.logs.tlog import TlogStats
from estimator.gnss import GnssFixes
from tests.bridge.logs.test_gnss_tlog import v1_base_frame

REPO = Path(__file__).resolve().parents[3]
LOGS = sorted((REPO / "logs").glob("*.tlog"))
T0 = 1_767_225_600_000_000


def assert_same(a: contents.LogContents, b: contents.LogContents) -> None:
    """Every field of two scans equal (values bit for bit, NaN equal to NaN)."""
    assert a.stats == b.stats
    assert a.decode_errors == b.decode_errors
    assert list(a.counts.items()) == list(b.counts.items())
    assert list(a.streams) == list(b.streams)
    for key in a.streams:
        for x, y in zip(a.streams[key].arrays(), b.streams[key].arrays(), strict=True):
            np.testing.assert_array_equal(x, y)
    assert list(a.references) == list(b.references)
    for key in a.references:
        ra, rb = a.references[key], b.references[key]
        assert ra.kind == rb.kind
        assert list(ra.record_index) == list(rb.record_index)
        assert list(ra.t_usec) == list(rb.t_usec)
        np.testing.assert_array_equal(np.asarray(ra.q_nb).reshape(-1, 4), np.asarray(rb.q_nb).reshape(-1, 4))
    assert list(a.params.items()) == list(b.params.items())
    assert a.autopilots == b.autopilots
    assert list(a.gnss) == list(b.gnss) and a.gnss_unplaced == b.gnss_unplaced
    for sysid in a.gnss:
        for name in GnssFixes.__dataclass_fields__:
            x, y = getattr(a.gnss[sysid], name), getattr(b.gnss[sysid], name)
            assert x.dtype == y.dtype, name
            np.testing.assert_array_equal(x, y, err_msg=f"gnss[{sysid}].{name}")


def mixed_frames(n: int, seed: int) -> list[bytes]:
    """Frames of every decoded type from two systems, in MAVLink 2, 1 and signed 2, with PARAM_VALUE,
    HEARTBEATs of a component that is no autopilot before the flight controller's,
    an unknown msgid, and payloads that end in zeros (truncated on the wire); GNSS fixes in boot
    and UNIX time, SYSTEM_TIME with and without a UNIX time, unknown speed/course, MAVLink 1
    frames of the GPS messages' base fields only."""
    rng = np.random.default_rng(seed)
    mavs = {s: v20.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 7)}
    v1 = v20.MAVLink(None, srcSystem=1, srcComponent=1)
    signer = v20.MAVLink(None, srcSystem=7, srcComponent=1)
    signer.signing.secret_key = b"s" * 32
    signer.signing.sign_outgoing = True
    out = []
    for k in range(n):
        sysid = 1 if rng.random() < 0.7 else 7
        t = 1000 * k
        a = [int(v) for v in rng.integers(-2000, 2000, 9)]
        f = [float(v) for v in rng.normal(0, 1, 9)]
        kind = k % 15
        gps_t = int(t + 3000 if rng.random() < 0.6 else 1_767_225_600_000_000 + t - int(rng.integers(0, 300_000)))
        vel, cog = (0xFFFF if rng.random() < 0.2 else int(v) for v in rng.integers(0, 3000, 2))
        position = [int(v) for v in rng.integers(-900_000_000, 900_000_000, 3)]  # lat, lon (degE7), alt (mm)
        accuracy = [int(v) for v in rng.integers(0, 3, 3)]  # h_acc, v_acc (mm), vel_acc (mm/s); 0 = unknown
        msgs = {
            0: v20.MAVLink_raw_imu_message(t, *a, 0, 0),
            1: v20.MAVLink_raw_imu_message(t, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0, 0),  # trailing zeros
            2: v20.MAVLink_scaled_imu_message(t // 1000, *a, 0),
            3: v20.MAVLink_scaled_imu2_message(t // 1000, *a, 0),
            4: v20.MAVLink_highres_imu_message(t, *f, 0.0, 0.0, 0.0, 0.0, 0x1FF, 0),
            5: v20.MAVLink_attitude_message(t // 1000, f[0], f[1], f[2], 0.0, 0.0, 0.0),
            6: v20.MAVLink_hil_state_quaternion_message(t, [1.0, f[0], f[1], f[2]], 0, 0, 0, 1, 2, 3,
                                                          0, 0, 0, 0, 0, 0, 0, 0),
            7: v20.MAVLink_sim_state_message(*f[:4], *f[4:7], *([0.0] * 14), 0, 0),
            8: v20.MAVLink_simstate_message(*f[:3], 0, 0, 0, 0, 0, 0, 5, 6),
            9: v20.MAVLink_param_value_message(b"COMPASS_DEC" if k % 24 == 9 else b"P%d" % (k % 5),
                                               f[0], 9, 10, k % 10),
            10: v20.MAVLink_heartbeat_message(2, (8, 3, 12)[(k // 15) % 3], 81, k, 4, 3),  # a gimbal's first
            11: v20.MAVLink_scaled_imu3_message(t // 1000, *a, 0),
            12: v20.MAVLink_gps_raw_int_message(gps_t, k % 7, *position, 121, 200, vel, cog, 10, 0, *accuracy, 0, 0),
            13: v20.MAVLink_gps2_raw_message(gps_t, 3, -353632700, 1491652300, 583_500, 90, 150, vel, cog, 12, 3, 40,
                                             0, 0, 700, 0, 50, 0),
            14: v20.MAVLink_system_time_message(0 if rng.random() < 0.3 else 1_767_225_600_000_000 + t, t // 1000),
        }
        msg = msgs[kind]
        r = rng.random()
        if r < 0.05 and kind in (12, 13):
            out.append(v1_base_frame(msg, sysid))
        elif r < 0.1 and kind in (0, 2, 5, 9, 10, 12, 13, 14):
            v1.seq = k & 0xFF
            v1.srcSystem = sysid
            out.append(_v1_pack(msg, v1))
        elif r < 0.2:
            signer.seq = k & 0xFF
            out.append(msg.pack(signer))
        elif r < 0.23:
            out.append(_unknown_frame(rng))
        else:
            m = mavs[sysid]
            m.seq = k & 0xFF
            out.append(msg.pack(m))
    return out


def _v1_pack(msg, mav) -> bytes:
    """``msg`` packed as a MAVLink 1 frame (with its extension fields, as pymavlink sends them)."""
    return msg.pack(mav, force_mavlink1=True)


def _unknown_frame(rng: np.random.Generator) -> bytes:
    """A MAVLink 2 frame with a msgid no dialect knows (cannot be CRC-checked)."""
    plen = int(rng.integers(1, 30))
    return bytes([0xFD, plen, 0, 0, 1, 1, 1, 0x21, 0x43, 0x0B]) + rng.bytes(plen + 2)


def tlog_bytes(frames: list[bytes]) -> bytes:
    return b"".join(struct.pack(">Q", T0 + 1000 * k) + f for k, f in enumerate(frames))


def damage(data: bytes, rng: np.random.Generator) -> bytes:
    """One of: random overwrites, inserted garbage, false frame starts, a truncated tail, or all."""
    b = bytearray(data)
    how = rng.integers(0, 5)
    if how in (0, 4):  # random overwrites
        for _ in range(int(rng.integers(1, 40))):
            p = int(rng.integers(0, len(b)))
            b[p:p + int(rng.integers(1, 8))] = rng.bytes(int(rng.integers(1, 8)))
    if how in (1, 4):  # inserted garbage, sometimes full of start bytes
        for _ in range(int(rng.integers(1, 10))):
            p = int(rng.integers(0, len(b)))
            junk = rng.bytes(int(rng.integers(1, 300)))
            if rng.random() < 0.5:
                junk = bytes(0xFD if x < 60 else 0xFE if x < 120 else x for x in junk)
            b[p:p] = junk
    if how in (2, 4):  # false starts whose length field runs over the following real frames
        for _ in range(int(rng.integers(1, 10))):
            p = int(rng.integers(0, len(b)))
            v2 = rng.random() < 0.5
            b[p:p] = bytes([0xFD, 255, 0, 0, 0, 1, 1, 27, 0, 0]) if v2 else bytes([0xFE, 200, 0, 1, 1, 0])
    if how in (3, 4):  # truncated tail
        del b[len(b) - int(rng.integers(1, 200)):]
    return bytes(b)


@pytest.mark.parametrize("path", LOGS, ids=[p.name for p in LOGS])
def test_sample_logs_equal(path: Path) -> None:
    assert_same(logscan.scan_bulk(path), logscan.scan_per_frame(path))


@pytest.mark.parametrize("name", ["sitl_copter_stationary.tlog", "sitl_copter_flight.tlog"])
def test_sitl_logs_equal(shared_data: Path, name: str) -> None:
    path = shared_data / "sitl" / name
    if not path.is_file():
        pytest.skip(f"{path} not found")
    assert_same(logscan.scan_bulk(path), logscan.scan_per_frame(path))


def test_mixed_clean_log_every_chunk_size(tmp_path: Path) -> None:
    path = tmp_path / "mixed.tlog"
    path.write_bytes(tlog_bytes(mixed_frames(600, seed=1)))
    reference = logscan.scan_per_frame(path)
    assert {"RAW_IMU", "SCALED_IMU", "HIGHRES_IMU", "ATTITUDE", "SIM_STATE", "SIMSTATE",
            "HIL_STATE_QUATERNION", "PARAM_VALUE", "GPS_RAW_INT", "GPS2_RAW", "SYSTEM_TIME"} <= set(reference.counts)
    assert reference.stats.unknown_msgid > 0 and len(reference.params) > 3
    assert set(reference.gnss) == {1, 7} and reference.gnss_unplaced > 0
    fixes = GnssFixes.concatenate(list(reference.gnss.values()))
    assert set(fixes.receiver) == {0, 1} and np.isnan(fixes.vel_ned_m_s[:, 0]).any()
    assert (fixes.utc_usec == 0).any() and (fixes.utc_usec != 0).any()
    chunks = list(fastscan.records(path, TlogStats()))
    v1 = sum(int(np.count_nonzero(c.header_len == 6)) for c in chunks)
    signed = sum(int(np.count_nonzero((c.header_len == 10) & (c.data[c.pos + 2] == 1))) for c in chunks)
    assert v1 > 10 and signed > 10  # MAVLink 1 and signed MAVLink 2 frames are in the mix
    gps_v1_base = sum(int(np.count_nonzero((c.header_len == 6) & (c.msgid == 24) & (c.length == 38))) for c in chunks)
    assert gps_v1_base > 0  # and GPS_RAW_INT without its extension fields
    for chunk in (1, 7, 64, 281, 4096, 1 << 20):
        assert_same(logscan.scan_bulk(path, chunk_bytes=chunk), reference)


@pytest.mark.parametrize("seed", range(40))
def test_damaged_logs_equal(tmp_path: Path, seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    data = damage(tlog_bytes(mixed_frames(300, seed)), rng)
    path = tmp_path / "damaged.tlog"
    path.write_bytes(data)
    reference = logscan.scan_per_frame(path)
    for chunk in (int(rng.integers(1, 600)), 1 << 20):
        assert_same(logscan.scan_bulk(path, chunk_bytes=chunk), reference)


def test_damage_is_seen(tmp_path: Path) -> None:
    """The corpus does exercise resynchronization: skipped bytes, bad frames and lost-then-found frames."""
    stats = []
    for seed in range(10):
        data = damage(tlog_bytes(mixed_frames(300, seed)), np.random.default_rng(1000 + seed))
        path = tmp_path / f"d{seed}.tlog"
        path.write_bytes(data)
        stats.append(logscan.scan_bulk(path).stats)
    assert sum(s.bytes_skipped > 0 for s in stats) >= 8
    assert sum(s.bad_frames > 0 for s in stats) >= 5
    assert any(s.truncated_tail for s in stats)


def test_false_start_over_real_frames_keeps_them(tmp_path: Path) -> None:
    """A 0xFD with length 255 right before real records: every real record is still found."""
    frames = mixed_frames(50, seed=3)
    clean = tlog_bytes(frames)
    first = 8 + len(frames[0])
    path = tmp_path / "false_start.tlog"
    path.write_bytes(clean[:first] + bytes([0xFD, 255, 0, 0, 0, 1, 1, 27, 0, 0]) + clean[first:])
    clean_path = tmp_path / "clean.tlog"
    clean_path.write_bytes(clean)
    log = logscan.scan_bulk(path)
    assert log.stats.records == logscan.scan_bulk(clean_path).stats.records
    assert log.stats.bytes_skipped == 10
    assert_same(log, logscan.scan_per_frame(path))


def test_random_bytes_and_empty(tmp_path: Path) -> None:
    path = tmp_path / "random.tlog"
    path.write_bytes(np.random.default_rng(5).bytes(50_000))
    for scan in (logscan.scan_bulk, logscan.scan_per_frame):
        with pytest.raises(InputError, match="no MAVLink records"):
            scan(path)
    with pytest.raises(InputError, match="cannot open tlog"):
        logscan.scan_bulk(tmp_path / "missing.tlog")


def test_wire_dtype_matches_pymavlink() -> None:
    """The structured dtype decodes a packed payload to pymavlink's own field values."""
    msg = v20.MAVLink_hil_state_quaternion_message(123456789, [0.5, -0.5, 0.25, 0.75], 1.0, 2.0, 3.0, -4, 5, 6,
                                                   -7, 8, 9, 10, 11, -12, 13, 14)
    mav = v20.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = msg.pack(mav)
    dt = fastscan.wire_dtype(msg.id)
    payload = frame[10:-2] + bytes(dt.itemsize - (len(frame) - 12))
    row = np.frombuffer(payload, dt)[0]
    for name in msg.fieldnames:
        np.testing.assert_array_equal(np.asarray(row[name], dtype=float), np.asarray(getattr(msg, name), dtype=float))


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=300), start=st.integers(0, 12), extra=st.integers(0, 255))
def test_sliced_crc_equals_pymavlinks_x25(data: bytes, start: int, extra: int) -> None:
    start = min(start, len(data))
    expected = x25crc(data[start:])
    expected.accumulate(bytes([extra]))
    buf = np.frombuffer(data, np.uint8)
    assert fastscan.crc_x25(buf, start, len(data), extra) == expected.crc
