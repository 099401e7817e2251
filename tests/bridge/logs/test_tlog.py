"""Tests of bridge.logs.tlog: writing, reading, resynchronisation and sniffing."""

from __future__ import annotations

import os
import random
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import ardupilotmega as v10
from pymavlink.dialects.v20 import ardupilotmega as v20

from bridge.errors import InputError
from bridge.logs.tlog import TlogReader, TlogRecord, TlogStats, TlogWriter, is_probably_tlog

T0 = 1_750_000_000_000_000  # Unix µs, mid 2025


def make_frames(n: int) -> list[bytes]:
    """n frames of mixed types and versions (v2, v1, signed v2)."""
    mav = v20.MAVLink(None, srcSystem=1, srcComponent=1)
    smav = v20.MAVLink(None, srcSystem=1, srcComponent=1)
    smav.signing.secret_key = b"k" * 32
    smav.signing.sign_outgoing = True
    v1mav = v10.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        kind = k % 5
        if kind == 0:
            msg = v20.MAVLink_heartbeat_message(2, 3, 81, k, 4, 3)
        elif kind == 1:
            msg = v20.MAVLink_attitude_message(k, 0.5, -0.25, 0.125 * k, 0.0, 1.0, -2.0)
        elif kind == 2:
            msg = v20.MAVLink_raw_imu_message(k * 1000, k, -k, 3, 4, 5, 6, 7, 8, 9, 0, 3000)
        elif kind == 3:
            v1mav.seq = k & 0xFF
            out.append(v10.MAVLink_attitude_message(k, 0.5, 0.5, 0.5, 0.0, 0.0, 1.0).pack(v1mav))
            continue
        else:
            smav.seq = k & 0xFF
            out.append(v20.MAVLink_system_time_message(T0 + k, k).pack(smav))
            continue
        mav.seq = k & 0xFF
        out.append(msg.pack(mav))
    return out


def heartbeats(n: int) -> list[bytes]:
    mav = v20.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        mav.seq = k & 0xFF
        out.append(v20.MAVLink_heartbeat_message(2, 3, 0, k, 4, 3).pack(mav))
    return out


def rec(t_usec: int, frame: bytes) -> bytes:
    return struct.pack(">Q", t_usec) + frame


def write_tlog(path: Path, frames: list[bytes], times: list[int] | None = None) -> bytes:
    times = times if times is not None else [T0 + 1000 * k for k in range(len(frames))]
    with TlogWriter(path) as w:
        for t, f in zip(times, frames, strict=True):
            w.write(t, f)
    return path.read_bytes()


def read_all(path: Path, **kw: int) -> tuple[list[TlogRecord], TlogStats]:
    reader = TlogReader(path, **kw)
    records = list(reader)
    return records, reader.stats


def is_subsequence(needle: list[bytes], hay: list[bytes]) -> bool:
    it = iter(hay)
    return all(any(x == y for y in it) for x in needle)


def accounted(records: list[TlogRecord], stats: TlogStats) -> int:
    return sum(8 + len(r.frame.buf) for r in records) + stats.bytes_skipped


def pymavlink_tlog(path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[list[bytes], int]:
    """Frames (non-BAD_DATA) and BAD_DATA count from pymavlink's mavlink_connection loop."""
    from pymavlink import mavutil

    monkeypatch.setenv("MAVLINK20", "1")  # mavutil sets it globally; restore it afterwards
    conn = mavutil.mavlink_connection(str(path))
    good: list[bytes] = []
    bad = 0
    try:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                bad += 1
            else:
                good.append(bytes(msg.get_msgbuf()))
    finally:
        conn.close()
    return good, bad


# --------------------------------------------------------------------------- basics


def test_write_then_read_round_trip(tmp_path: Path) -> None:
    frames = make_frames(40)
    times = [T0 + 997 * k for k in range(40)]
    times[10] = 5  # a clock reset: timestamps are not checked
    times[11] = T0 - 10**9
    path = tmp_path / "a.tlog"
    data = write_tlog(path, frames, times)
    records, stats = read_all(path)
    assert [(r.t_usec, r.frame.buf) for r in records] == list(zip(times, frames, strict=True))
    assert {r.frame.version for r in records} == {1, 2}
    assert sum(r.frame.signed for r in records) == 8
    assert stats == TlogStats(records=40, bytes_total=len(data))
    assert is_probably_tlog(path)


def test_writer_rejects_bad_timestamp_and_closed(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path / "w.tlog")
    with pytest.raises(ValueError):
        w.write(-1, heartbeats(1)[0])
    with pytest.raises(ValueError):
        w.write(1 << 64, heartbeats(1)[0])
    w.close()
    w.close()
    with pytest.raises(ValueError):
        w.write(0, heartbeats(1)[0])


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.tlog"
    path.write_bytes(b"")
    records, stats = read_all(path)
    assert records == [] and stats == TlogStats()
    assert not is_probably_tlog(path)


def test_missing_and_unreadable_paths(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot open tlog"):
        TlogReader(tmp_path / "nope.tlog")
    with pytest.raises(InputError):
        TlogReader(tmp_path)  # a directory
    assert not is_probably_tlog(tmp_path / "nope.tlog")


def test_random_garbage_file(tmp_path: Path) -> None:
    rng = random.Random(7)
    path = tmp_path / "garbage.tlog"
    path.write_bytes(rng.randbytes(300_000))
    records, stats = read_all(path)
    assert records == []
    assert stats.bytes_skipped == stats.bytes_total == 300_000
    assert stats.bad_frames > 0
    assert not is_probably_tlog(path)


def test_raw_stream_is_not_a_tlog(tmp_path: Path) -> None:
    path = tmp_path / "raw.mavlink"
    path.write_bytes(b"".join(make_frames(50)))
    assert not is_probably_tlog(path)


# --------------------------------------------------------------------------- resync


def test_corrupted_regions_recover_intact_records(tmp_path: Path) -> None:
    frames = make_frames(300)
    path = tmp_path / "c.tlog"
    data = bytearray(write_tlog(path, frames))
    rng = random.Random(3)
    damaged: set[int] = set()
    offsets = []
    pos = 0
    for f in frames:
        offsets.append((pos, pos + 8 + len(f)))
        pos += 8 + len(f)
    for _ in range(12):
        start = rng.randrange(len(data) - 40)
        length = rng.randrange(1, 40)
        data[start : start + length] = rng.randbytes(length)
        damaged.update(
            k for k, (a, b) in enumerate(offsets) if a + 8 < start + length and start < b
        )
    path.write_bytes(bytes(data))
    records, stats = read_all(path)
    intact = [f for k, f in enumerate(frames) if k not in damaged]
    assert damaged and len(intact) < len(frames)
    assert is_subsequence(intact, [r.frame.buf for r in records])
    assert accounted(records, stats) == stats.bytes_total == len(data)
    assert stats.bad_frames >= 1
    small, small_stats = read_all(path, chunk_size=7)
    assert small == records and small_stats == stats


def test_truncated_tail_mid_frame(tmp_path: Path) -> None:
    frames = make_frames(10)
    path = tmp_path / "t.tlog"
    data = write_tlog(path, frames)
    path.write_bytes(data[:-5])
    records, stats = read_all(path)
    assert [r.frame.buf for r in records] == frames[:-1]
    assert stats.truncated_tail
    assert stats.bytes_skipped == 8 + len(frames[-1]) - 5
    assert stats.bad_frames == 0


def test_truncated_tail_after_garbage(tmp_path: Path) -> None:
    frames = make_frames(5)
    path = tmp_path / "t.tlog"
    data = write_tlog(path, frames[:4])
    path.write_bytes(data + b"\x01\x02\x03" + rec(T0, frames[4])[:-3])
    records, stats = read_all(path)
    assert [r.frame.buf for r in records] == frames[:4]
    assert stats.truncated_tail
    assert stats.bytes_skipped == 3 + 8 + len(frames[4]) - 3


def test_start_bytes_in_timestamps(tmp_path: Path) -> None:
    frames = heartbeats(6)
    ts = int.from_bytes(bytes([0x00, 0x06, 0x3D, 0xFD, 0xFE, 0xFD, 0xFE, 0xFD]), "big")
    path = tmp_path / "ts.tlog"
    write_tlog(path, frames, [ts + k for k in range(6)])
    records, stats = read_all(path)
    assert len(records) == 6 and stats.bad_frames == 0  # in sync, timestamps are not scanned
    # After garbage the reader is out of sync: the start bytes inside the next timestamp are
    # candidates that fail a few bytes before the real frame; it must still be found.
    data = rec(ts, frames[0]) + b"\x42" * 5
    data += b"".join(rec(ts + k, f) for k, f in enumerate(frames[1:], 1))
    path.write_bytes(data)
    records, stats = read_all(path)
    assert [r.frame.buf for r in records] == frames
    assert [r.t_usec for r in records] == [ts + k for k in range(6)]
    assert stats.bytes_skipped == 5 and stats.bad_frames >= 1


def test_truncated_tail_mid_timestamp(tmp_path: Path) -> None:
    frames = make_frames(4)
    path = tmp_path / "t.tlog"
    data = write_tlog(path, frames)
    path.write_bytes(data + struct.pack(">Q", T0)[:5])
    records, stats = read_all(path)
    assert [r.frame.buf for r in records] == frames
    assert stats.truncated_tail and stats.bytes_skipped == 5


def test_false_start_pymavlink_loses_frames_reader_keeps_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    frames = heartbeats(30)
    # A stray record: a timestamp and 0xFD + a HEARTBEAT header claiming 200 bytes. pymavlink
    # reads the claimed 212 bytes as one (bad) frame, swallowing the next 7 records.
    false = struct.pack(">Q", T0 + 2500) + bytes([0xFD, 200, 0, 0, 0, 1, 1, 0, 0, 0])
    body = b"".join(rec(T0 + 1000 * k, f) for k, f in enumerate(frames))
    cut = 3 * (8 + len(frames[0]))
    path = tmp_path / "false_start.tlog"
    path.write_bytes(body[:cut] + false + body[cut:])

    records, stats = read_all(path)
    assert [r.frame.buf for r in records] == frames
    assert [r.t_usec for r in records] == [T0 + 1000 * k for k in range(30)]
    assert stats == TlogStats(
        records=30, bytes_total=len(body) + len(false), bytes_skipped=len(false), bad_frames=1
    )

    theirs, bad = pymavlink_tlog(path, monkeypatch)
    assert bad >= 1
    assert len(theirs) < len(frames)
    assert is_subsequence(theirs, frames)
    lost = [f for f in frames if f not in theirs]
    assert frames[3] in lost  # the record right after the false start


def test_exact_stats_simple_case(tmp_path: Path) -> None:
    f = heartbeats(4)
    corrupt = bytearray(f[2])
    corrupt[12] ^= 0x01  # payload byte: CRC fails
    assert 0xFD not in f[2][1:] and 0xFE not in f[2][1:]
    garbage = b"\x11\x22\x33\x44\x55"
    data = rec(T0, f[0]) + garbage + rec(T0 + 1, f[1]) + rec(T0 + 2, bytes(corrupt))
    data += rec(T0 + 3, f[3]) + rec(T0 + 4, f[0])[:-2]
    path = tmp_path / "s.tlog"
    path.write_bytes(data)
    for chunk_size in (1, 7, 1 << 20):
        records, stats = read_all(path, chunk_size=chunk_size)
        assert [(r.t_usec, r.frame.buf) for r in records] == [
            (T0, f[0]),
            (T0 + 1, f[1]),
            (T0 + 3, f[3]),
        ]
        assert stats == TlogStats(
            records=3,
            bytes_total=len(data),
            bytes_skipped=len(garbage) + 8 + len(f[2]) + 8 + len(f[0]) - 2,
            bad_frames=1,
            unknown_msgid=0,
            truncated_tail=True,
        ), chunk_size


def test_unknown_msgid_record_counted_and_dropped(tmp_path: Path) -> None:
    f = heartbeats(2)
    body = bytes([3, 0, 0, 9, 1, 1]) + (0xABCDEF).to_bytes(3, "little") + b"\x01\x02\x03"
    unk = b"\xfd" + body + b"\x00\x00"
    data = rec(T0, f[0]) + rec(T0 + 1, unk) + rec(T0 + 2, f[1])
    path = tmp_path / "u.tlog"
    path.write_bytes(data)
    records, stats = read_all(path)
    assert [r.frame.buf for r in records] == f
    assert stats.unknown_msgid == 1 and stats.bytes_skipped == 8 + len(unk)


@pytest.mark.parametrize("seed", range(4))
def test_chunk_boundaries_identical(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    parts = []
    for k, f in enumerate(make_frames(60)):
        if rng.random() < 0.3:
            parts.append(rng.randbytes(rng.randrange(1, 30)))
        if rng.random() < 0.1:
            parts.append(struct.pack(">Q", T0) + bytes([0xFD, 250, 0, 0, 0, 1, 1, 110, 0, 0]))
        parts.append(rec(T0 + k, f))
    path = tmp_path / "chunks.tlog"
    path.write_bytes(b"".join(parts) + rng.randbytes(11))
    big, big_stats = read_all(path)
    for chunk_size in (1, 7, 64, 281):
        small, small_stats = read_all(path, chunk_size=chunk_size)
        assert small == big, chunk_size
        assert small_stats == big_stats, chunk_size
    assert accounted(big, big_stats) == big_stats.bytes_total


@settings(derandomize=True, deadline=None, max_examples=60)
@given(data=st.binary(max_size=3000), chunk=st.integers(1, 500))
def test_random_bytes_never_raise(
    tmp_path_factory: pytest.TempPathFactory, data: bytes, chunk: int
) -> None:
    path = tmp_path_factory.mktemp("h") / "r.tlog"
    path.write_bytes(data)
    records, stats = read_all(path, chunk_size=chunk)
    assert accounted(records, stats) == stats.bytes_total == len(data)
    assert read_all(path) == (records, stats)


def test_iteration_is_repeatable(tmp_path: Path) -> None:
    path = tmp_path / "r.tlog"
    write_tlog(path, make_frames(5))
    reader = TlogReader(path)
    assert list(reader) == list(reader)
    assert reader.stats.records == 5


# --------------------------------------------------------------------------- real log


def test_sitl_record_count_matches_pymavlink(shared_data: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = shared_data / "sitl" / "sitl_copter_stationary.tlog"
    if not path.exists():
        pytest.skip(f"{path} not present")
    records, stats = read_all(path)
    theirs, bad = pymavlink_tlog(path, monkeypatch)
    assert bad == 0
    assert len(records) == len(theirs)
    assert stats.records == len(records)
    assert stats.bytes_skipped == 0 and stats.bytes_total == os.path.getsize(path)
