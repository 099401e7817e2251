"""Tests of bridge.logs.codec: framing, resynchronisation, decode and pack."""

from __future__ import annotations

import random
import struct
import time

import pytest
from fastcrc.crc16 import mcrf4xx
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import ardupilotmega as v10
from pymavlink.dialects.v20 import ardupilotmega as v20

from bridge.logs.codec import (
    BAD,
    NEED_MORE,
    OK,
    CodecStats,
    Frame,
    MavlinkCodec,
    scan_frame,
)

SETTINGS = settings(derandomize=True, deadline=None, max_examples=150)


def v2_messages() -> list[v20.MAVLink_message]:
    """Several v2.0 message types, with float values exact in float32."""
    return [
        v20.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3),
        v20.MAVLink_attitude_message(123456, 0.5, -0.25, 3.0, 0.125, -1.5, 2.0),
        v20.MAVLink_attitude_quaternion_message(
            99, 1.0, 0.0, 0.0, 0.0, 0.5, 0.25, -0.75, [1.0, 0.0, 0.0, 0.0]
        ),
        v20.MAVLink_raw_imu_message(10**12, 1, -2, 3, -4, 5, -6, 7, -8, 9, 1, 3500),
        v20.MAVLink_param_value_message(b"ATC_RAT_RLL_P", 0.125, 9, 1354, 17),
        v20.MAVLink_statustext_message(6, b"EKF3 IMU0 is using GPS", 7, 0),
        v20.MAVLink_system_time_message(1_700_000_000_000_000, 0),
        v20.MAVLink_aoa_ssa_message(42, 1.5, -2.5),  # msgid 11020 > 255
    ]


def pack_v2(msgs: list[v20.MAVLink_message], *, sysid: int = 1, compid: int = 1) -> list[bytes]:
    """Pack with a fresh pymavlink MAVLink object, consecutive seq."""
    mav = v20.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    out = []
    for k, msg in enumerate(msgs):
        mav.seq = k & 0xFF
        out.append(msg.pack(mav))
    return out


def pack_v1(msgs: list[v10.MAVLink_message]) -> list[bytes]:
    """Pack MAVLink 1 frames with the v1.0 dialect."""
    mav = v10.MAVLink(None, srcSystem=7, srcComponent=190)
    out = []
    for k, msg in enumerate(msgs):
        mav.seq = k
        out.append(msg.pack(mav))
    return out


def pack_signed(msgs: list[v20.MAVLink_message]) -> list[bytes]:
    """Pack signed MAVLink 2 frames."""
    mav = v20.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 3
    mav.signing.timestamp = 1_000_000
    out = []
    for k, msg in enumerate(msgs):
        mav.seq = k
        out.append(msg.pack(mav))
    return out


def heartbeats(n: int, sysid: int = 1) -> list[bytes]:
    """n HEARTBEAT frames with distinct custom_mode and seq."""
    return pack_v2([v20.MAVLink_heartbeat_message(2, 3, 0, k, 4, 3) for k in range(n)], sysid=sysid)


def feed_all(codec: MavlinkCodec, stream: bytes, splits: list[int] | None = None) -> list[Frame]:
    """Feed stream cut at the given split points, then finish()."""
    cuts = [0, *sorted(splits or []), len(stream)]
    out: list[Frame] = []
    for a, b in zip(cuts, cuts[1:], strict=False):
        out += codec.feed(stream[a:b])
    out += codec.finish()
    return out


def bufs(frames: list[Frame]) -> list[bytes]:
    return [f.buf for f in frames]


def is_subsequence(needle: list[bytes], hay: list[bytes]) -> bool:
    it = iter(hay)
    return all(any(x == y for y in it) for x in needle)


def pymavlink_good(stream: bytes, step: int) -> list[bytes]:
    """Frames pymavlink's robust parse_buffer returns (BAD_DATA excluded)."""
    mav = v20.MAVLink(None)
    mav.robust_parsing = True
    out: list[bytes] = []
    for i in range(0, len(stream), step):
        for m in mav.parse_buffer(stream[i : i + step]) or []:
            if m.get_type() != "BAD_DATA":
                out.append(bytes(m.get_msgbuf()))
    for m in mav.parse_buffer(b"") or []:
        if m.get_type() != "BAD_DATA":
            out.append(bytes(m.get_msgbuf()))
    return out


# --------------------------------------------------------------------------- round trips


def test_round_trip_v2_pack_feed_decode() -> None:
    codec = MavlinkCodec()
    msgs = v2_messages()
    stream = b"".join(codec.pack(m, sysid=1, compid=1) for m in msgs)
    frames = codec.feed(stream)
    assert len(frames) == len(msgs)
    assert codec.buffered == 0
    assert codec.stats == CodecStats(frames=len(msgs))
    for k, (frame, msg) in enumerate(zip(frames, msgs, strict=True)):
        assert frame.version == 2 and frame.known and not frame.signed
        assert (frame.sysid, frame.compid, frame.seq, frame.msgid) == (1, 1, k, msg.get_msgId())
        decoded = codec.decode(frame)
        assert decoded is not None
        assert decoded.get_type() == msg.get_type()
        assert decoded.to_dict() == msg.to_dict()
    assert codec.stats.decode_errors == 0


def test_v2_trailing_zero_truncation_is_valid() -> None:
    msg = v20.MAVLink_raw_imu_message(5, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    (buf,) = pack_v2([msg])
    assert buf[1] < msg.unpacker.size  # pymavlink really truncated the payload
    codec = MavlinkCodec()
    (frame,) = codec.feed(buf)
    assert frame.buf == buf
    decoded = codec.decode(frame)
    assert decoded is not None and decoded.time_usec == 5 and decoded.temperature == 0


def test_round_trip_v1() -> None:
    msgs = [
        v10.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3),
        v10.MAVLink_attitude_message(1, 0.5, -0.25, 3.0, 0.125, -1.5, 2.0),
        v10.MAVLink_raw_imu_message(77, 1, 2, 3, 4, 5, 6, 7, 8, 9),  # no extensions in v1
        v10.MAVLink_param_value_message(b"SYSID_THISMAV", 1.0, 9, 10, 2),
    ]
    frames_in = pack_v1(msgs)
    assert all(b[0] == 0xFE for b in frames_in)
    # pymavlink's v2.0 dialect with force_mavlink1 also sends the extension fields.
    mav = v20.MAVLink(None, srcSystem=7, srcComponent=190)
    frames_in.append(
        v20.MAVLink_raw_imu_message(78, 1, 2, 3, 4, 5, 6, 7, 8, 9, 2, 4000).pack(
            mav, force_mavlink1=True
        )
    )
    codec = MavlinkCodec()
    frames = codec.feed(b"".join(frames_in))
    assert bufs(frames) == frames_in
    assert all(f.version == 1 and f.known and (f.sysid, f.compid) == (7, 190) for f in frames)
    for frame, msg in zip(frames, msgs, strict=False):
        decoded = codec.decode(frame)
        assert decoded is not None
        assert {k: decoded.to_dict()[k] for k in msg.to_dict()} == msg.to_dict()
    last = codec.decode(frames[-1])
    assert last is not None and (last.id, last.temperature) == (2, 4000)


def test_signed_frames_pass_unchanged_and_decode() -> None:
    signed = pack_signed(v2_messages())
    assert all(b[2] & 1 for b in signed)
    codec = MavlinkCodec()
    frames = codec.feed(b"".join(signed))
    assert bufs(frames) == signed
    assert all(f.signed for f in frames)
    for frame, msg in zip(frames, v2_messages(), strict=True):
        decoded = codec.decode(frame)
        assert decoded is not None and decoded.to_dict() == msg.to_dict()
    assert codec.stats.decode_errors == 0


def test_pack_seq_per_source_and_explicit() -> None:
    codec = MavlinkCodec()
    hb = v20.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    seqs = []
    for sysid in (1, 2, 1, 1, 2):
        (frame,) = codec.feed(codec.pack(hb, sysid=sysid, compid=191))
        seqs.append((frame.sysid, frame.seq, frame.compid))
    assert seqs == [(1, 0, 191), (2, 0, 191), (1, 1, 191), (1, 2, 191), (2, 1, 191)]
    (frame,) = codec.feed(codec.pack(hb, sysid=1, compid=191, seq=255))
    assert frame.seq == 255
    (frame,) = codec.feed(codec.pack(hb, sysid=1, compid=191))
    assert frame.seq == 0  # wraps after the explicit 255
    assert codec.pack(hb, sysid=1, compid=1)[0] == 0xFD


def test_pack_rejects_bad_input() -> None:
    codec = MavlinkCodec()
    with pytest.raises(TypeError):
        codec.pack(v10.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3), sysid=1, compid=1)
    with pytest.raises(ValueError):
        codec.pack(v20.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3), sysid=256, compid=1)
    with pytest.raises(ValueError):
        codec.pack(v20.MAVLink_heartbeat_message(300, 3, 0, 0, 4, 3), sysid=1, compid=1)


def test_decode_error_counted_not_raised() -> None:
    codec = MavlinkCodec()
    (good,) = heartbeats(1)
    broken = Frame(good[:-3], 2, 0, 1, 1, 0, False, True)  # length no longer matches
    assert codec.decode(broken) is None
    assert codec.stats.decode_errors == 1
    unknown = Frame(good, 2, 0, 1, 1, 0xABCDEF, False, False)
    assert codec.decode(unknown) is None
    assert codec.stats.decode_errors == 1


# --------------------------------------------------------------------------- scan_frame


def test_scan_frame_statuses() -> None:
    (hb,) = heartbeats(1)
    (v1,) = pack_v1([v10.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)])
    assert scan_frame(hb, 0) == (OK, len(hb))
    assert scan_frame(memoryview(b"xx" + v1), 2) == (OK, len(v1))
    assert scan_frame(hb[:5], 0) == (NEED_MORE, 0)
    assert scan_frame(hb[:-1], 0) == (NEED_MORE, len(hb))
    corrupt = bytearray(hb)
    corrupt[-1] ^= 0xFF
    assert scan_frame(bytes(corrupt), 0) == (BAD, 0)
    bad_flags = bytearray(hb)
    bad_flags[2] = 0x02
    assert scan_frame(bytes(bad_flags), 0) == (BAD, 0)
    too_long = bytes([0xFD, 200, 0, 0, 0, 1, 1, 0, 0, 0])  # HEARTBEAT is at most 9 bytes
    assert scan_frame(too_long, 0) == (BAD, 0)
    v1_wrong_len = bytes([0xFE, 5, 0, 1, 1, 0])  # v1 HEARTBEAT must be 9 bytes
    assert scan_frame(v1_wrong_len, 0) == (BAD, 0)
    assert scan_frame(b"\x00" + hb, 0) == (BAD, 0)


def unknown_frame(msgid: int = 0xABCDEF, payload: bytes = b"\x01\x02\x03") -> bytes:
    """A v2 frame with a msgid not in the dialect (CRC with an arbitrary extra)."""
    body = bytes([len(payload), 0, 0, 9, 1, 1]) + msgid.to_bytes(3, "little") + payload
    return b"\xfd" + body + struct.pack("<H", mcrf4xx(body + b"\x00"))


def test_scan_frame_unknown_msgid() -> None:
    buf = unknown_frame()
    assert scan_frame(buf, 0) == (BAD, 0)
    assert scan_frame(buf, 0, keep_unknown=True) == (OK, len(buf))
    assert scan_frame(buf[:-1], 0, keep_unknown=True) == (NEED_MORE, len(buf))


# --------------------------------------------------------------------------- stream parsing


def mixed_stream() -> list[bytes]:
    """v2, v1 and signed frames."""
    frames = pack_v2(v2_messages())
    frames[3:3] = pack_v1([v10.MAVLink_attitude_message(1, 0.5, -0.25, 3.0, 0.125, -1.5, 2.0)])
    frames += pack_signed(v2_messages()[:3])
    return frames


def test_every_split_point_gives_same_frames() -> None:
    frames_in = mixed_stream()
    stream = b"".join(frames_in)
    for k in range(len(stream) + 1):
        codec = MavlinkCodec()
        assert bufs(feed_all(codec, stream, [k])) == frames_in, k
        assert codec.stats.bytes_skipped == 0
    codec = MavlinkCodec()
    out = [f for i in range(len(stream)) for f in codec.feed(stream[i : i + 1])]
    assert bufs(out) == frames_in


def test_garbage_between_frames() -> None:
    rng = random.Random(1)
    frames_in = mixed_stream()
    garbage = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))) for _ in frames_in]
    garbage[2] = b"\xfd\xfe\xfd\xfe\xfe"  # start bytes that cannot be frames
    stream = b"".join(g + f for g, f in zip(garbage, frames_in, strict=True))
    codec = MavlinkCodec()
    out = bufs(feed_all(codec, stream))
    assert out == frames_in
    assert codec.stats.bytes_skipped == sum(map(len, garbage))
    assert codec.stats.frames == len(frames_in)


def test_bad_crc_frame_counted_and_skipped() -> None:
    f0, f1, f2 = pack_v2([v20.MAVLink_heartbeat_message(2, 3, 0, k, 4, 3) for k in range(3)])
    assert 0xFD not in f1[1:] and 0xFE not in f1[1:]
    corrupt = bytearray(f1)
    corrupt[12] ^= 0x01  # a payload byte
    codec = MavlinkCodec()
    out = bufs(feed_all(codec, f0 + bytes(corrupt) + f2))
    assert out == [f0, f2]
    assert codec.stats == CodecStats(frames=2, bytes_skipped=len(f1), bad_crc=1)


def test_false_start_before_valid_frames_pymavlink_loses_them() -> None:
    frames_in = heartbeats(21)
    # 0xFD + a plausible header for FILE_TRANSFER_PROTOCOL (msgid 110) claiming 250 bytes:
    # its claimed span covers the next dozen real frames.
    false = bytes([0xFD, 250, 0, 0, 0, 1, 1, 110, 0, 0])
    stream = frames_in[0] + false + b"".join(frames_in[1:])
    for step in (1, 13, len(stream)):
        codec = MavlinkCodec()
        out = []
        for i in range(0, len(stream), step):
            out += codec.feed(stream[i : i + step])
        assert bufs(out) == frames_in, step  # found without finish(): the span completed
        assert codec.stats.bytes_skipped == len(false)
        theirs = pymavlink_good(stream, step)
        assert len(theirs) < len(frames_in) - 5, step  # pymavlink swallows the span
        assert is_subsequence(theirs, frames_in)


def test_stray_start_bytes_pymavlink_loses_frames() -> None:
    frames_in = heartbeats(12)
    stream = frames_in[0] + b"\xfd\xc8" + b"".join(frames_in[1:])  # 0xFD, len 200
    codec = MavlinkCodec()
    assert bufs(feed_all(codec, stream)) == frames_in
    assert len(pymavlink_good(stream, 64)) < len(frames_in)


def test_false_start_at_end_of_stream_recovered_by_finish() -> None:
    frames_in = heartbeats(3)
    false = bytes([0xFD, 250, 0, 0, 0, 1, 1, 110, 0, 0])
    stream = frames_in[0] + false + frames_in[1] + frames_in[2]
    codec = MavlinkCodec()
    assert bufs(codec.feed(stream)) == frames_in[:1]  # the false start still waits
    assert codec.buffered == len(stream) - len(frames_in[0])
    assert bufs(codec.finish()) == frames_in[1:]
    assert codec.stats.bytes_skipped == len(false)
    assert codec.buffered == 0
    # flush() instead drops the held bytes and counts them.
    codec = MavlinkCodec()
    codec.feed(stream)
    assert codec.flush() == len(stream) - len(frames_in[0])
    assert codec.stats.bytes_skipped == len(stream) - len(frames_in[0])


def test_single_stray_start_byte_right_before_frame() -> None:
    # A 1-byte payload frame from compid 110: a stray 0xFD before it reads as a header with
    # len 0xFD, incompat 0x01 (signed) and msgid 110, claiming 278 bytes, so it waits.
    msgs = [v20.MAVLink_heartbeat_message(0, 0, 0, 5 + k, 0, 0) for k in range(3)]
    frames_in = pack_v2(msgs, sysid=1, compid=110)
    assert all(f[1] == 1 for f in frames_in)
    stream = b"\xfd" + b"".join(frames_in)
    codec = MavlinkCodec()
    assert codec.feed(stream) == []
    assert bufs(codec.finish()) == frames_in  # resolved at end of stream
    assert codec.stats.bytes_skipped == 1
    more = heartbeats(20)
    codec = MavlinkCodec()
    assert bufs(feed_all(codec, stream + b"".join(more))) == frames_in + more
    assert codec.stats.bytes_skipped == 1
    assert len(pymavlink_good(stream + b"".join(more), 50)) < len(frames_in + more) - 5


def test_truncated_frame_at_end_then_flush() -> None:
    frames_in = heartbeats(4)
    tail = frames_in[3][:-4]
    codec = MavlinkCodec()
    out = codec.feed(b"".join(frames_in[:3]) + tail)
    assert bufs(out) == frames_in[:3]
    assert codec.buffered == len(tail)
    assert codec.flush() == len(tail)
    assert codec.stats == CodecStats(frames=3, bytes_skipped=len(tail))
    assert codec.flush() == 0
    # The codec is usable for a new stream afterwards.
    assert bufs(codec.feed(frames_in[3])) == frames_in[3:]


def test_unknown_msgid_in_sync() -> None:
    known = heartbeats(2)
    unk = unknown_frame()
    stream = known[0] + unk + known[1]
    codec = MavlinkCodec()
    assert bufs(feed_all(codec, stream)) == known
    assert codec.stats.unknown_msgid == 1
    assert codec.stats.bytes_skipped == len(unk)

    codec = MavlinkCodec(keep_unknown=True)
    out = feed_all(codec, stream)
    assert bufs(out) == [known[0], unk, known[1]]
    assert [f.known for f in out] == [True, False, True]
    assert out[1].msgid == 0xABCDEF
    assert codec.stats.unknown_msgid == 1 and codec.stats.bytes_skipped == 0

    # Out of sync (after garbage) an unknown frame cannot be trusted.
    codec = MavlinkCodec(keep_unknown=True)
    out = feed_all(codec, known[0] + b"\x00\x01" + unk + known[1])
    assert bufs(out) == known


def test_bounded_buffer_on_1mb_of_start_bytes() -> None:
    (hb,) = heartbeats(1)
    for byte in (b"\xfd", b"\xfe"):
        codec = MavlinkCodec()
        t0 = time.perf_counter()
        out = []
        for _ in range(16):
            out += codec.feed(byte * 65536)
            assert codec.buffered <= 280
        out += codec.feed(hb)
        assert time.perf_counter() - t0 < 10.0
        assert bufs(out) == [hb]
        assert codec.stats.bytes_skipped == 1 << 20


def test_max_buffer_bounds_a_waiting_candidate() -> None:
    false = bytes([0xFD, 250, 0, 0, 0, 1, 1, 110, 0, 0])
    frames_in = heartbeats(3)
    stream = false + b"".join(frames_in)
    codec = MavlinkCodec(max_buffer=32)
    out = []
    for i in range(len(stream)):
        out += codec.feed(stream[i : i + 1])
        assert codec.buffered <= 33
    assert bufs(out) == frames_in  # found without finish(): the wait was cut short
    codec = MavlinkCodec()
    assert codec.feed(stream) == []  # the default waits for the claimed 262 bytes


# --------------------------------------------------------------------------- properties


FRAME_POOL = mixed_stream() + heartbeats(4, sysid=9)


@SETTINGS
@given(data=st.binary(max_size=2000), splits=st.lists(st.integers(0, 2000), max_size=6))
def test_random_bytes_never_raise_and_bytes_are_accounted(data: bytes, splits: list[int]) -> None:
    codec = MavlinkCodec()
    out = feed_all(codec, data, [min(s, len(data)) for s in splits])
    assert codec.stats.frames == len(out)
    assert sum(len(f.buf) for f in out) + codec.stats.bytes_skipped == len(data)
    assert bufs(out) == bufs(feed_all(MavlinkCodec(), data))


@SETTINGS
@given(
    parts=st.lists(
        st.tuples(st.binary(max_size=60), st.sampled_from(FRAME_POOL)), min_size=1, max_size=10
    ),
    tail=st.binary(max_size=60),
    data=st.data(),
)
def test_frames_in_garbage_all_recovered(
    parts: list[tuple[bytes, bytes]], tail: bytes, data: st.DataObject
) -> None:
    stream = b"".join(g + f for g, f in parts) + tail
    splits = data.draw(st.lists(st.integers(0, len(stream)), max_size=5))
    codec = MavlinkCodec()
    out = bufs(feed_all(codec, stream, splits))
    embedded = [f for _, f in parts]
    assert is_subsequence(embedded, out)
    assert sum(map(len, out)) + codec.stats.bytes_skipped == len(stream)


@SETTINGS
@given(
    frames=st.lists(st.sampled_from(FRAME_POOL), min_size=1, max_size=8),
    false_len=st.integers(0, 255),
    false_id=st.sampled_from([0, 22, 30, 110, 126, 233, 11020]),
)
def test_false_start_never_hides_frames(frames: list[bytes], false_len: int, false_id: int) -> None:
    false = bytes([0xFD, false_len, 0, 0, 0, 1, 1]) + false_id.to_bytes(3, "little")
    stream = false + b"".join(frames)
    codec = MavlinkCodec()
    assert bufs(feed_all(codec, stream, [len(stream) // 2])) == frames
