"""DataFlash logs read stretch by stretch (bridge.logs.dataflash_stream) against the whole-log read
(dataflash.scan): the same samples, held magnetometer, references, GNSS fixes and stats for any
stretch size, on hand-made logs (MAG logged before or after later IMU messages, GPS + GPA of two
receivers, damaged, cut off, old IMU2 types) and the shared SITL log; and a replay that streams
gives the whole log's numbers."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bridge.errors import InputError
from bridge.logs import dataflash
from bridge.logs.dataflash_stream import DataFlashStream
from bridge.replay import pipeline
from estimator.gnss import GnssFixes
from tests.bridge.damage import OPS, mangle
from tests.bridge.onboard_logs import TYPES, fmt_message, hand_made_bin, message, message_length, old_imu_types_bin

# (decide_bytes, chunk_bytes): the first part always covers these logs' FMT and PARM block.
SIZES = [(1 << 30, 1 << 20), (4096, 777), (2000, 5000), (20_000, 64), (2000, 1)]


def late_mag_bin(n_imu: int = 1200) -> bytes:
    """400 Hz IMU; each MAG sample logged three IMU messages after its own time has passed."""
    out = bytearray(fmt_message(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    for name, (type_id, fmt, cols) in TYPES.items():
        out += fmt_message(type_id, name, fmt, cols)
    out += message("PARM", 0, b"SYSID_THISMAV", 3.0)
    for k in range(n_imu):
        t = 1_000_000 + 2500 * k
        out += message("IMU", t, 0, 0.001 * (k % 7), 0.0, 0.0, 0.0, 0.0, -9.8)
        if k % 16 == 8:
            out += message("MAG", t - 3 * 2500 - 50, 0, 200 + k // 16, -3, 400)
        if k % 40 == 0:
            out += message("ATT", t, 1.0, 2.0, float(k % 360))
    return bytes(out)


def damaged_bin() -> bytes:
    log = hand_made_bin(n_imu=1500, seed=4)
    data = bytearray(log.data)
    start, length = log.imu_offsets[700], 3 * message_length("IMU")
    data[start:start + length] = np.random.default_rng(2).integers(0, 0xA3, length, dtype=np.uint8).tobytes()
    data[log.imu_offsets[1100] + 2] = 72  # a corrupted type byte
    return bytes(data[:log.imu_offsets[-1] + 17])  # cut inside the last IMU message


def damaged_gps_bin() -> bytes:
    """GPS + GPA of two receivers; a GPA's type byte corrupted (its GPS has no GPA then), a GPS
    overwritten, a block of noise over a GPS/GPA pair, cut inside a GPA."""
    data = bytearray(hand_made_bin(n_imu=3000, seed=5, gps=True).data)
    gps, gpa = bytes([0xA3, 0x95, TYPES["GPS"][0]]), bytes([0xA3, 0x95, TYPES["GPA"][0]])
    starts = [i for i in range(len(data)) if data.startswith(gpa, i)]
    data[starts[3] + 2] = TYPES["ATT"][0]
    at = data.find(gps, starts[10])
    data[at + 3:at + 30] = np.random.default_rng(3).integers(0, 0xA3, 27, dtype=np.uint8).tobytes()
    at = data.find(gps, starts[20])
    data[at:at + 60] = np.random.default_rng(4).integers(0, 0xA3, 60, dtype=np.uint8).tobytes()
    return bytes(data[:starts[-2] + 20])


LOGS = {
    "hand made": lambda: hand_made_bin(n_imu=1500).data,
    "late MAG": late_mag_bin,
    "old IMU2 types": lambda: old_imu_types_bin(300),
    "damaged and cut": damaged_bin,
    "GPS two receivers": lambda: hand_made_bin(n_imu=2400, gps=True).data,
    "GPS damaged": damaged_gps_bin,
}


def streamed(path: Path, decide: int, chunk: int) -> tuple[DataFlashStream, dict, dict]:
    """Every chunk of a streamed read, concatenated per stream and per reference key."""
    stream = DataFlashStream(path, None, decide, chunk)
    streams: dict = {}
    refs: dict = {}
    gnss: dict = {}
    for c in [stream.first_chunk, *stream.chunks()]:
        for key, arrays in c.streams.items():
            streams.setdefault(key, []).append(arrays)
        for key, arrays in c.references.items():
            refs.setdefault(key, []).append(arrays)
        for sysid, fixes in c.gnss.items():
            assert len(fixes)  # a chunk without fixes has no entry
            gnss.setdefault(sysid, []).append(fixes)
    join = {key: [np.concatenate(p) for p in zip(*parts, strict=True)] for key, parts in streams.items()}
    join_refs = {key: [np.concatenate(p) for p in zip(*parts, strict=True)] for key, parts in refs.items()}
    stream.gnss = {sysid: GnssFixes.concatenate(parts) for sysid, parts in gnss.items()}
    return stream, join, join_refs


def assert_streamed_equals_scan(path: Path, decide: int, chunk: int,
                                params: tuple[tuple[int, str], ...] | None = None, held_mag: bool = True) -> None:
    """``params``: the parameters to compare (None: all; a real log changes some in flight, and
    the streamed read takes them from its first part); ``held_mag``: compare the held
    magnetometer too (equal while MAG time goes forward)."""
    whole = dataflash.scan(path)
    stream, streams, refs = streamed(path, decide, chunk)
    assert set(streams) == set(whole.streams)
    for key, (t, values, ordinal) in streams.items():
        wt, wv, wo = whole.streams[key].arrays()
        np.testing.assert_array_equal(t, wt)
        np.testing.assert_array_equal(values[:, :6], wv[:, :6])
        if held_mag:
            np.testing.assert_array_equal(values[:, 6:], wv[:, 6:])
        np.testing.assert_array_equal(ordinal, wo)
    assert set(refs) == set(whole.references)
    for key, (ordinal, t, q) in refs.items():
        track = whole.references[key]
        np.testing.assert_array_equal(ordinal, track.record_index)
        np.testing.assert_array_equal(t, track.t_usec)
        np.testing.assert_array_equal(q, np.asarray(track.q_nb).reshape(-1, 4))
    assert list(stream.gnss) == list(whole.gnss)
    for sysid, fixes in stream.gnss.items():
        for name in GnssFixes.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(fixes, name), getattr(whole.gnss[sysid], name), err_msg=name)
    assert stream.stats == whole.stats
    if params is None:
        assert stream.prefix.params == whole.params  # every PARM of these logs comes first
    else:
        assert {k: stream.prefix.params.get(k) for k in params} == {k: whole.params.get(k) for k in params}


# The late MAG samples come ~150 bytes after IMU messages of later time: stretches shorter than
# that lag are not enough look-ahead (the reader's stretches are megabytes).
CASES = [(name, d, c) for name in LOGS for d, c in SIZES if name != "late MAG" or c >= 777]


@pytest.mark.parametrize("name, decide, chunk", CASES)
def test_any_stretch_size_reads_what_the_whole_log_read_gives(tmp_path, name, decide, chunk) -> None:
    path = tmp_path / "log.bin"
    path.write_bytes(LOGS[name]())
    assert_streamed_equals_scan(path, decide, chunk)


def test_no_intact_message_is_one_error_line(tmp_path) -> None:
    path = tmp_path / "noise.bin"
    # A DataFlash start whose FMT body hides another message start: not accepted, nothing else is.
    path.write_bytes(b"\xa3\x95\x80\x80\x59" + b"\xa3\x95" + bytes(300))
    with pytest.raises(InputError, match="not a DataFlash log"):
        DataFlashStream(path, None, 64, 64)


def test_abandoned_chunks_close_the_reader(tmp_path) -> None:
    path = tmp_path / "log.bin"
    path.write_bytes(hand_made_bin(n_imu=1500).data)
    stream = DataFlashStream(path, None, 4096, 4096)
    chunks = stream.chunks()
    next(chunks)
    chunks.close()
    assert stream.reader._buf.closed


def test_shared_sitl_log_streamed(shared_data, tmp_path) -> None:
    src = shared_data / "sitl/sitl_copter_flight.bin"
    if not src.is_file():
        pytest.skip(f"{src} not found")
    path = tmp_path / "head.bin"
    with open(src, "rb") as f:
        path.write_bytes(f.read(3_000_000))
    keys = tuple((1, name) for name in ("SYSID_THISMAV", "COMPASS_DEC", "COMPASS_AUTODEC"))
    assert_streamed_equals_scan(path, 300_000, 250_000, keys)


def test_replay_of_a_streamed_bin_equals_the_whole_read(tmp_path) -> None:
    path = tmp_path / "flight.bin"
    path.write_bytes(hand_made_bin(n_imu=6000).data)
    args = argparse.Namespace(imu="auto", no_mag=False, mode="fused", no_gnss=False, literal_tuning="dynamic",
                              declination_deg=None, calib=None)
    whole = pipeline.replay_file(str(path), args, None)
    parts = pipeline.replay_file(str(path), args, None, chunk_bytes=3000, decide_bytes=20_000)
    assert parts.summary == whole.summary
    for name in ("t_usec", "record_index", "q_nb", "rate_rad_s", "mag_gauss", "bias_rad_s", "aligned"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name), err_msg=name)
    for key in whole.references:
        np.testing.assert_array_equal(parts.references[key].q_nb, whole.references[key].q_nb)


_BASE = hand_made_bin(n_imu=3000, seed=9, gps=True).data  # with GPS + GPA: the fuzz reaches the GNSS path


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1),
       ops=OPS,
       cut=st.one_of(st.none(), st.integers(0, 200_000)), decide=st.sampled_from([20_000, 1 << 30]),
       chunk=st.sampled_from([97, 4096, 1 << 20]))
# a deletion that leaves SIM's FMT with Q1 but not Q2-Q4: its Euler angles are read instead
@example(seed=0, ops=[("delete", 418, 37)], cut=None, decide=20_000, chunk=97)
def test_mangled_logs_read_streamed_as_read_whole(tmp_path_factory, seed, ops, cut, decide, chunk) -> None:
    path = tmp_path_factory.mktemp("mangled") / "log.bin"
    path.write_bytes(mangle(_BASE, ops, seed, cut))
    try:
        dataflash.scan(path)
    except InputError:
        with pytest.raises(InputError):
            streamed(path, decide, chunk)
        return
    reader = dataflash.DataFlashReader(path)
    try:
        window = reader.take()
        ordinal, t = (np.concatenate(p) for p in zip(*[
            (o, r["TimeUS"].astype(np.int64) if r.size else np.zeros(0, np.int64))
            for o, r in (reader.messages(name, window) for name in ("IMU", "IMU2", "IMU3", "MAG"))], strict=True))
    finally:
        reader.close()
    # Garbage in a message's time may break the order of time in the log: then the held
    # magnetometer may differ (the streamed read looks for it among earlier stretches' latest
    # sample, this stretch's and the next's; the whole read among all).
    forward = bool(np.all(np.diff(t[np.argsort(ordinal, kind="stable")]) >= 0))
    assert_streamed_equals_scan(path, decide, chunk, params=(), held_mag=forward)
