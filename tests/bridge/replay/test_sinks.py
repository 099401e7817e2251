"""The replay outputs as streaming sinks (bridge.replay.outputs, bridge.replay.mcap_out, bridge.replay.plotting): the
same files however the log is cut into chunks (empty chunks too), and the same bytes as the
whole-array writers they replace (kept here as reference implementations)."""

from __future__ import annotations

import dataclasses
import io
import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from bridge.errors import ConfigError, MavattError
from bridge.logs import attitude_message, fastscan, imu_messages, logscan
from bridge.logs.codec import MavlinkCodec
from bridge.logs.tlog import TlogReader, TlogStats, TlogWriter
from bridge.replay import outputs
from bridge.replay.chunks import EstimateChunk, ReferenceChunk, StreamInfo
from estimator import quaternion as quat
from tests.bridge.onboard_logs import hand_made_bin

ROOT = Path(__file__).resolve().parents[3]
SIM_FLIGHT = ROOT / "logs" / "sim_flight.tlog"
RAW_IMU, HIL_STATE_QUATERNION = 27, 115
SUMMARY = {"input": "flight.tlog", "mode": "fused", "imu": "raw_imu", "rate_hz": 50.0}


# --------------------------------------------------------------------------- test data


def tlog_replay(path: Path, keep: float = 0.9, seed: int = 0) -> tuple[EstimateChunk, dict[str, ReferenceChunk]]:
    """A stand-in for a replay of a tlog: its RAW_IMU records (a random ``keep`` of them accepted)
    with random estimates, and its HIL_STATE_QUATERNION as the truth and (every other) the vehicle."""
    rec, t, truth_rec, truth_t, truth_q = [], [], [], [], []
    for c in fastscan.records(path, TlogStats()):
        for msgid, r, tt in ((RAW_IMU, rec, t), (HIL_STATE_QUATERNION, truth_rec, truth_t)):
            sel = np.flatnonzero(c.msgid == msgid)
            if sel.size:
                p = fastscan.payloads(c, sel, msgid)
                r.append(c.first_record + sel)
                tt.append(p["time_usec"].astype(np.int64))
                if msgid == HIL_STATE_QUATERNION:
                    truth_q.append(p["attitude_quaternion"].astype(float))
    rng = np.random.default_rng(seed)
    rec, t = np.concatenate(rec), np.concatenate(t)
    accepted = np.sort(rng.choice(rec.size, int(keep * rec.size), replace=False))
    est = random_estimates(rec[accepted], t[accepted], rng)
    truth = ReferenceChunk("HIL_STATE_QUATERNION", np.concatenate(truth_rec), np.concatenate(truth_t),
                           np.concatenate(truth_q))
    vehicle = ReferenceChunk("ATTITUDE", truth.record_index[::2], truth.t_usec[::2] // 1000 * 1000,
                             truth.q_nb[::2] * np.array([1, 1, -1, 1]))
    return est, {"vehicle": vehicle, "truth": truth}


def random_estimates(record_index: np.ndarray, t_usec: np.ndarray, rng: np.random.Generator) -> EstimateChunk:
    n = record_index.size
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[::7] *= -1
    vec = [rng.normal(0, 1, (n, 3)) * 10.0 ** rng.integers(-9, 3, (n, 3)) for _ in range(6)]
    vec[5][rng.random(n) < 0.2] = 0.0  # samples without a magnetometer field
    return EstimateChunk(t_usec=t_usec, record_index=record_index, q_nb=q, rate_rad_s=vec[0], gyro_rad_s=vec[1],
                         accel_m_s2=vec[2], mag_gauss=vec[5], bias_rad_s=vec[3], innovation_rad_s=vec[4],
                         aligned=np.arange(n) >= min(60, n // 3))


def cut(est: EstimateChunk, refs: dict[str, ReferenceChunk], bounds: list[int]):
    """The replay as chunks of the log between the record indices ``bounds`` (equal bounds: an
    empty chunk): [(EstimateChunk, {name: ReferenceChunk})]."""
    edges = [0, *bounds, np.iinfo(np.int64).max]
    pieces = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (est.record_index >= lo) & (est.record_index < hi)
        piece = est.rows(sel)
        ref_pieces = {}
        for name, r in refs.items():
            s = (r.record_index >= lo) & (r.record_index < hi)
            if s.any():
                ref_pieces[name] = ReferenceChunk(r.kind, r.record_index[s], r.t_usec[s], r.q_nb[s])
        pieces.append((piece, ref_pieces))
    return pieces


def feed(sink, info: StreamInfo, pieces, summary: dict | None = SUMMARY) -> None:
    """What the replay core does with a sink."""
    sink.start(info)
    for est, refs in pieces:
        sink.estimates(est)
        for name, r in refs.items():
            sink.references(name, r)
    sink.close(summary)


def splits(n_records: int) -> list[list[int]]:
    """One chunk, fixed cuts (with empty chunks and a cut at the first record) and random ones."""
    rng = np.random.default_rng(1)
    return [[], [0, 0, 1, 2, 2, n_records // 3, n_records // 3, n_records - 1, n_records, n_records + 5],
            sorted(rng.integers(0, n_records, 40).tolist()), list(range(0, n_records, 97))]


@pytest.fixture(scope="module")
def flight():
    est, refs = tlog_replay(SIM_FLIGHT)
    info = StreamInfo(str(SIM_FLIGHT), "tlog", 1, "raw_imu", True)
    return info, est, refs


@pytest.fixture(scope="module")
def damaged(tmp_path_factory: pytest.TempPathFactory):
    """sim_flight.tlog with garbage, stray start bytes, a record cut short and a truncated tail."""
    data = bytearray(SIM_FLIGHT.read_bytes())
    starts = []
    for c in fastscan.records(SIM_FLIGHT, TlogStats()):
        starts.extend((c.pos - 8).tolist())  # the file is one chunk
    rng = np.random.default_rng(7)
    for k, at in enumerate(sorted(rng.choice(starts[10:-10], 12, replace=False).tolist(), reverse=True)):
        junk = [bytes(rng.integers(0, 256, 37, dtype=np.uint8)), b"\xfd\x09\x00", b"\xfe" * 5,
                bytes(data[at:at + 30])][k % 4]  # the last: a copy of a record's start, cut short
        data[at:at] = junk
    data += data[starts[5]:starts[5] + 20]  # truncated tail
    path = tmp_path_factory.mktemp("damaged") / "damaged.tlog"
    path.write_bytes(bytes(data))
    stats = TlogStats()
    list(fastscan.records(path, stats))
    assert stats.bad_frames and stats.bytes_skipped and stats.truncated_tail
    est, refs = tlog_replay(path, keep=0.8, seed=3)
    return StreamInfo(str(path), "tlog", 1, "raw_imu", True), est, refs


# --------------------------------------------------------------------------- reference writers (before streaming)


def old_annotated_tlog(source, path, record_index, t_usec, q_nb, rate_rad_s, sysid, compid=200) -> None:
    codec = MavlinkCodec()
    k, n = 0, record_index.size
    with TlogWriter(path) as out:
        for index, record in enumerate(TlogReader(source)):
            out.write(record.t_usec, record.frame.buf)
            while k < n and record_index[k] == index:
                msg = attitude_message.attitude_quaternion(t_usec[k], q_nb[k], rate_rad_s[k])
                out.write(record.t_usec, codec.pack(msg, sysid=sysid, compid=compid))
                k += 1


def old_onboard_tlog(source, path, result, imu: str) -> None:
    log = logscan.scan_any(source)
    stream = log.streams[(result.sysid, imu)]
    samples = imu_messages.to_si(stream)
    _, _, rec = stream.arrays()
    first: dict[int, int] = {}
    for i, r in enumerate(rec.tolist()):
        first.setdefault(r, i)
    pick = np.array([first[r] for r in result.record_index.tolist()], dtype=np.int64)
    t = result.t_usec
    base = int(os.path.getmtime(source) * 1e6) - int(t.max())
    instance = int(imu[3:]) if imu.startswith("imu") and imu[3:].isdigit() else 0
    active = dialect.MAV_STATE_ACTIVE
    hb_vehicle = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_GENERIC, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0,
                                                   0, active, 3)
    hb_ours = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_IMU, dialect.MAV_AUTOPILOT_INVALID, 0, 0, active, 3)
    codec = MavlinkCodec()
    sysid = result.sysid
    next_heartbeat = None
    g, a, m = samples.gyro_rad_s[pick], samples.accel_m_s2[pick], samples.mag_gauss[pick]
    fields = 0x3F | (0x1C0 if samples.has_mag else 0)
    with TlogWriter(path) as out:
        for k in range(t.size):
            tk = int(t[k])
            rec_t = max(base + tk, 0)
            if next_heartbeat is None or tk >= next_heartbeat or tk < next_heartbeat - 2_000_000:
                out.write(rec_t, codec.pack(hb_vehicle, sysid=sysid, compid=1))
                out.write(rec_t, codec.pack(hb_ours, sysid=sysid, compid=200))
                next_heartbeat = tk + 1_000_000
            imu_msg = dialect.MAVLink_highres_imu_message(
                tk, *(float(v) for v in a[k]), *(float(v) for v in g[k]), *(float(v) for v in m[k]),
                0.0, 0.0, 0.0, 0.0, fields, instance)
            out.write(rec_t, codec.pack(imu_msg, sysid=sysid, compid=1))
            msg = attitude_message.attitude_quaternion(tk, result.q_nb[k], result.rate_rad_s[k])
            out.write(rec_t, codec.pack(msg, sysid=sysid, compid=200))


def old_mcap(path, est: EstimateChunk, vehicle: ReferenceChunk | None, sysid: int, source: str) -> None:
    from bridge.logs.mcap_writer import McapRecorder

    roll, pitch, yaw = (np.rad2deg(a) for a in quat.to_euler(est.q_nb))
    euler = np.column_stack([roll, pitch, yaw]).tolist()
    q = est.q_nb.tolist()
    with McapRecorder(path, chunk_size=1 << 20) as rec:
        for k, t in enumerate(est.t_usec.tolist()):
            rec.imu(sysid, t, source, est.gyro_rad_s[k], est.accel_m_s2[k], est.mag_gauss[k])
            rec.attitude(sysid, t, q[k])
            rec.attitude_euler(sysid, t, *euler[k])
            rec.attitude_enu(sysid, t, q[k])
            nav = ((est.vel_n_m_s[k], est.accel_bias_m_s2[k], int(est.aided_status[k]), np.rad2deg(est.sigma_rad[k]))
                   if est.aided else None)
            rec.diagnostics(sysid, t, bool(est.aligned[k]), est.bias_rad_s[k], est.innovation_rad_s[k],
                            est.rate_rad_s[k], nav)
            if est.aided and est.gnss_verdict[k] >= 0:
                rec.gnss_fix(sysid, t, int(est.gnss_verdict[k]), est.gnss_innovation[k, :3], est.gnss_innovation[k, 3:])
        if vehicle is not None:
            for t, qv in zip(vehicle.t_usec.tolist(), vehicle.q_nb, strict=True):
                rec.vehicle_attitude(sysid, t, qv)


def mcap_messages(path: Path) -> dict[str, list[tuple[int, int, int, bytes]]]:
    """topic → [(log time, publish time, sequence, data)] in file order, read with the mcap package."""
    from mcap.reader import make_reader

    topics: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, m in make_reader(f).iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            topics.setdefault(channel.topic, []).append((m.log_time, m.publish_time, m.sequence, m.data))
    return topics


# --------------------------------------------------------------------------- CSV


def test_csv_is_savetxt_of_the_table_however_cut(tmp_path: Path, flight) -> None:
    info, est, refs = flight
    table = outputs.csv_rows(est)
    expected = io.StringIO()
    expected.write(outputs.CSV_HEADER + "\n")
    np.savetxt(expected, table, fmt=outputs.CSV_FORMAT, delimiter=",")
    expected = expected.getvalue().encode()
    for k, bounds in enumerate(splits(6423)):
        out = tmp_path / f"{k}.csv"
        feed(outputs.CsvSink(out), info, cut(est, refs, bounds))
        assert out.read_bytes() == expected, bounds


# --------------------------------------------------------------------------- annotated tlog


@pytest.mark.parametrize("source_chunk", [1000, outputs.SOURCE_CHUNK_BYTES])
@pytest.mark.parametrize("log", ["flight", "damaged"])
def test_annotated_tlog_is_the_reference_copy(tmp_path: Path, request, monkeypatch, log: str,
                                              source_chunk: int) -> None:
    info, est, refs = request.getfixturevalue(log)
    monkeypatch.setattr(outputs, "SOURCE_CHUNK_BYTES", source_chunk)
    ref = tmp_path / "ref.tlog"
    old_annotated_tlog(info.input_path, ref, est.record_index, est.t_usec, est.q_nb, est.rate_rad_s, info.sysid)
    expected = ref.read_bytes()
    n_records = TlogStats()
    list(fastscan.records(info.input_path, n_records))
    for k, bounds in enumerate(splits(n_records.records)):
        out = tmp_path / f"{k}.tlog"
        sink = outputs.AnnotatedTlogSink(out)
        feed(sink, info, cut(est, refs, bounds))
        assert out.read_bytes() == expected, bounds
        assert sink.records_written == n_records.records + len(est)


def test_annotated_tlog_several_samples_of_one_record(tmp_path: Path, flight) -> None:
    """Samples sharing a record (split across chunks too) all follow it, in order."""
    info, est, _ = flight
    rec = est.record_index[:40].repeat(3)
    est3 = random_estimates(rec, est.t_usec[:40].repeat(3), np.random.default_rng(4))
    ref = tmp_path / "ref.tlog"
    old_annotated_tlog(info.input_path, ref, est3.record_index, est3.t_usec, est3.q_nb, est3.rate_rad_s, 1)
    for bounds in ([], [int(rec[4]), int(rec[30])]):
        pieces = []
        for piece, _ in cut(est3, {}, bounds):
            half = len(piece) // 2 + 1  # a record's samples in two chunks
            for s in (slice(0, half), slice(half, None)):
                pieces.append((piece.rows(s), {}))
        out = tmp_path / "out.tlog"
        feed(outputs.AnnotatedTlogSink(out), info, pieces)
        assert out.read_bytes() == ref.read_bytes()


def test_annotated_tlog_rejects_samples_beyond_the_input(tmp_path: Path, flight) -> None:
    info, est, _ = flight
    late = est.rows(slice(-3, None))
    late = EstimateChunk(**{**late.__dict__, "record_index": late.record_index + 10_000})
    sink = outputs.AnnotatedTlogSink(tmp_path / "out.tlog")
    sink.start(info)
    with pytest.raises(MavattError, match=r"^cannot write .*out\.tlog: .* ends at record 6423"):
        sink.estimates(late)
    sink.close(None)
    assert not (tmp_path / "out.tlog").exists()


def test_attitude_quaternion_frames_are_the_codecs() -> None:
    rng = np.random.default_rng(5)
    n = 600
    t = rng.integers(-5_000, 2**45, n)
    q = rng.normal(size=(n, 4))
    rate = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-40, 5, (n, 3))
    rate[::5] = 0.0  # trailing zeros dropped from the payload
    q[::9] = 0.0
    q[3, 0], q[4, 1], rate[6, 2], rate[7, 0] = np.nan, -np.nan, np.inf, -0.0
    q[8, 1] = 3.4028235e38  # rounds to FLT_MAX: packable
    seq = np.arange(n) + 250
    frames, lengths = outputs.attitude_quaternion_frames(t, q, rate, seq, 7, 200)
    codec = MavlinkCodec()
    for k in range(n):
        expected = codec.pack(attitude_message.attitude_quaternion(t[k], q[k], rate[k]), sysid=7, compid=200,
                              seq=int(seq[k]) & 0xFF)
        assert frames[k, :lengths[k]].tobytes() == expected, k
    with pytest.raises(OverflowError, match="float too large"):  # as the codec raises
        outputs.attitude_quaternion_frames(t[:2], np.array([[1e39, 0, 0, 0]] * 2), rate[:2], seq[:2], 7, 200)


# --------------------------------------------------------------------------- onboard log → tlog


@pytest.fixture(scope="module")
def onboard(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("onboard") / "flight.bin"
    path.write_bytes(hand_made_bin(n_imu=3000).data)
    log = logscan.scan_any(path)
    stream = log.streams[(1, "imu0")]
    t, _, rec = stream.arrays()
    rng = np.random.default_rng(6)
    keep = np.sort(rng.choice(t.size, 2500, replace=False))
    t = t[keep]
    t[1500:] -= 3_500_000  # a reboot: time goes back
    est = random_estimates(rec[keep], t, rng)
    return StreamInfo(str(path), "dataflash", 1, "imu0", True), est


def test_onboard_tlog_is_the_reference(tmp_path: Path, onboard, monkeypatch) -> None:
    info, est = onboard
    monkeypatch.setattr(outputs, "_ONBOARD_BLOCK", 700)  # several blocks
    ref = tmp_path / "ref.tlog"
    result = SimpleNamespace(sysid=1, record_index=est.record_index, t_usec=est.t_usec, q_nb=est.q_nb,
                             rate_rad_s=est.rate_rad_s)
    old_onboard_tlog(info.input_path, ref, result, "imu0")
    for k, bounds in enumerate([[], [0, 0, int(est.record_index[1000]), int(est.record_index[2400])]]):
        out = tmp_path / f"{k}.tlog"
        sink = outputs.OnboardTlogSink(out)
        feed(sink, info, cut(est, {}, bounds))
        assert out.read_bytes() == ref.read_bytes()
        assert sink.records_written == len(list(TlogReader(out)))


def test_onboard_tlog_without_samples_is_an_error(tmp_path: Path, onboard) -> None:
    info, _ = onboard
    sink = outputs.OnboardTlogSink(tmp_path / "out.tlog")
    with pytest.raises(MavattError, match="no accepted sample"):
        feed(sink, info, [])
    assert not (tmp_path / "out.tlog").exists()


# --------------------------------------------------------------------------- MCAP


def test_mcap_is_the_recorders_messages_however_cut(tmp_path: Path, flight, monkeypatch) -> None:
    pytest.importorskip("mcap")
    from bridge.replay import mcap_out
    from bridge.replay.mcap_out import McapSink

    info, est, refs = flight
    ref = tmp_path / "ref.mcap"
    old_mcap(ref, est, refs["vehicle"], info.sysid, info.imu)
    expected = mcap_messages(ref)
    assert len(expected["/imu"]) == len(est) and len(expected["/vehicle/attitude"]) == 1500
    first = None
    for k, bounds in enumerate(splits(6423)[:3]):
        monkeypatch.setattr(mcap_out, "FORMAT_BLOCK", [8192, 257, 40][k])  # formatted in blocks
        out = tmp_path / f"{k}.mcap"
        sink = McapSink(out)
        feed(sink, info, cut(est, refs, bounds))
        got = mcap_messages(out)
        assert got == expected  # per topic: times, sequence numbers and JSON bytes
        assert sink.messages == 5 * len(est) + 1500
        first = first or out.read_bytes()
        assert out.read_bytes() == first  # the same file whatever the chunks
    # vehicle attitudes sit among the samples by record: the file is in log order
    from mcap.reader import make_reader

    with open(tmp_path / "0.mcap", "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert np.all(np.diff(times) >= -20_000_000)


def with_aided_fields(est: EstimateChunk, seed: int = 5) -> EstimateChunk:
    """``est`` as aided mode gives it: velocity and accelerometer bias (NaN before aiding starts), a
    fix taken now and then with its verdict and innovations (NaN where not formed: no vertical
    velocity, a stale or no-fix verdict)."""
    rng = np.random.default_rng(seed)
    n = len(est)
    vel, ba = rng.normal(0, 3, (n, 3)), rng.normal(0, 0.05, (n, 3))
    vel[: n // 3] = ba[: n // 3] = np.nan
    verdict = np.where(rng.random(n) < 0.02, rng.integers(0, 6, n), -1)
    innov = rng.normal(0, 0.5, (n, 6))
    innov[:, 5] = np.nan
    innov[verdict < 0] = np.nan
    innov[(verdict == 3) | (verdict == 4)] = np.nan
    status = (rng.random(n) < 0.7) | (rng.integers(0, 4, n) << 1)  # aided.status: every flag and verdict
    sigma = np.abs(rng.normal(0, 0.01, (n, 3)))
    sigma[: n // 3] = np.nan
    return dataclasses.replace(est, vel_n_m_s=vel, accel_bias_m_s2=ba, gnss_verdict=verdict.astype(np.int64),
                               gnss_innovation=innov, aided_status=status.astype(np.int8), sigma_rad=sigma)


def test_aided_mcap_is_the_recorders_messages_however_cut(tmp_path: Path, flight, monkeypatch) -> None:
    from bridge.replay import mcap_out
    from bridge.replay.mcap_out import McapSink

    info, est, refs = flight
    est = with_aided_fields(est)
    ref = tmp_path / "ref.mcap"
    old_mcap(ref, est, refs["vehicle"], info.sysid, info.imu)
    expected = mcap_messages(ref)
    n_fix = int((est.gnss_verdict >= 0).sum())
    assert len(expected["/gnss"]) == n_fix > 50
    first = None
    for k, bounds in enumerate(splits(6423)[:3]):
        monkeypatch.setattr(mcap_out, "FORMAT_BLOCK", [8192, 257, 40][k])
        out = tmp_path / f"{k}.mcap"
        sink = McapSink(out)
        feed(sink, info, cut(est, refs, bounds))
        assert mcap_messages(out) == expected
        assert sink.messages == 5 * len(est) + 1500 + n_fix
        first = first or out.read_bytes()
        assert out.read_bytes() == first
    doc = json.loads(expected["/diagnostics"][0][3])
    assert doc["vel_n_m_s"] is None and doc["accel_bias_m_s2"] is None
    docs = [json.loads(m[3]) for m in expected["/diagnostics"]]
    assert {d["magnetometer"] for d in docs} == {"none", "used", "disturbed", "rejected"}
    assert {d["gnss_aiding"] for d in docs} == {True, False}


def test_mcap_json_special_values(tmp_path: Path, flight) -> None:
    from bridge.replay.mcap_out import McapSink

    info, est, refs = flight
    small = est.rows(slice(0, 20))
    small.gyro_rad_s[1] = [np.nan, np.inf, -np.inf]
    small.q_nb[2] = [np.nan, 0.0, -0.0, 1.0]
    small.t_usec[3] = -1234
    ref, out = tmp_path / "ref.mcap", tmp_path / "out.mcap"
    old_mcap(ref, small, None, 3, 'odd "name" %s')
    feed(McapSink(out), StreamInfo(info.input_path, "tlog", 3, 'odd "name" %s', True), [(small, {})])
    assert mcap_messages(out) == mcap_messages(ref)
    doc = json.loads(mcap_messages(out)["/imu"][0][3])
    assert doc["source"] == 'odd "name" %s' and doc["sysid"] == 3


# --------------------------------------------------------------------------- plot


def test_plot_sink_writes_a_png(tmp_path: Path, flight, monkeypatch) -> None:
    pytest.importorskip("matplotlib")
    from bridge.replay import plotting

    monkeypatch.setattr(plotting, "MAX_POINTS", 300)  # decimation kicks in on this log
    info, est, refs = flight
    png = tmp_path / "replay.png"
    sink = plotting.PlotSink(png)
    feed(sink, info, cut(est, refs, splits(6423)[2]))
    assert sink._samples.step > 1 and sink._samples.columns()[0].size <= 300
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_plot_sink_draws_the_aided_panels(tmp_path: Path, flight, monkeypatch) -> None:
    pytest.importorskip("matplotlib")
    from bridge.replay import plotting

    info, est, refs = flight
    est = with_aided_fields(est)
    drawn = {}
    real_draw = plotting.draw

    def spy(path, samples, refs, summary, **kw):
        drawn.update(kw)
        real_draw(path, samples, refs, summary, **kw)

    monkeypatch.setattr(plotting, "draw", spy)
    png = tmp_path / "aided.png"
    feed(plotting.PlotSink(png), info, cut(est, refs, splits(6423)[1]))
    t_nav, vel, ba, status = drawn["nav"]
    assert t_nav.size == len(est) and np.isnan(vel[0]).all() and np.isfinite(vel[-1]).all()
    np.testing.assert_array_equal(status, est.aided_status)
    t_fix, verdict, innov = drawn["fixes"]
    np.testing.assert_array_equal(t_fix, est.t_usec[est.gnss_verdict >= 0])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_spans_are_the_stretches_of_consecutive_samples() -> None:
    from bridge.replay.plotting import spans

    t = np.arange(10.0)
    on = np.array([1, 1, 0, 0, 1, 0, 1, 1, 1, 0], bool)
    assert spans(t, on) == [(0.0, 1.0), (4.0, 4.0), (6.0, 8.0)]
    assert spans(t, np.zeros(10, bool)) == [] and spans(t, np.ones(10, bool)) == [(0.0, 9.0)]


def test_decimation_keeps_every_step_th_sample_however_cut(monkeypatch) -> None:
    from bridge.replay import plotting

    monkeypatch.setattr(plotting, "MAX_POINTS", 50)
    x = np.arange(1037)
    kept = []
    for bounds in ([], [0, 3, 3, 400, 401, 1000], list(range(0, 1037, 7))):
        d = plotting.Decimated()
        for lo, hi in zip([0, *bounds], [*bounds, x.size], strict=True):
            d.add(x[lo:hi])
        assert 50 <= d._columns()[0].size <= 100
        np.testing.assert_array_equal(d._columns()[0], x[::d.step])
        kept.append(d.columns()[0])
    assert all(np.array_equal(k, kept[0]) for k in kept) and kept[0].size <= 50


# --------------------------------------------------------------------------- failures


def sinks_for(tmp_path: Path, log_format: str = "tlog"):
    pytest.importorskip("matplotlib")
    paths = [str(tmp_path / n) for n in ("a.csv", "a.tlog", "a.mcap")]
    return outputs.open_sinks(str(SIM_FLIGHT), log_format, paths, str(tmp_path / "a.png"))


def test_open_sinks_chooses_by_extension(tmp_path: Path) -> None:
    from bridge.replay.mcap_out import McapSink
    from bridge.replay.plotting import PlotSink

    kinds = [type(s) for s in sinks_for(tmp_path)]
    assert kinds == [outputs.CsvSink, outputs.AnnotatedTlogSink, McapSink, PlotSink]
    assert type(sinks_for(tmp_path, "ulog")[1]) is outputs.OnboardTlogSink
    assert not list(tmp_path.iterdir())  # nothing written before start
    with pytest.raises(ConfigError, match="unknown output format"):
        outputs.open_sinks(str(SIM_FLIGHT), "tlog", [str(tmp_path / "a.txt")], None)
    with pytest.raises(ConfigError, match="is the input log"):
        outputs.open_sinks(str(SIM_FLIGHT), "tlog", [str(SIM_FLIGHT)], None)


def test_a_failed_replay_leaves_no_file(tmp_path: Path, flight) -> None:
    info, est, refs = flight
    sinks = sinks_for(tmp_path)
    pieces = cut(est, refs, [3000])
    for sink in sinks:
        sink.start(info)
        sink.estimates(pieces[0][0])
        for name, r in pieces[0][1].items():
            sink.references(name, r)
    assert {p.name for p in tmp_path.iterdir()} == {"a.csv", "a.tlog", "a.mcap"}
    for sink in sinks:
        sink.close(None)
    assert not list(tmp_path.iterdir())


def test_all_sinks_from_one_replay(tmp_path: Path, flight) -> None:
    info, est, refs = flight
    for sink in sinks_for(tmp_path):
        feed(sink, info, cut(est, refs, [1000, 4000]))
    assert {p.name for p in tmp_path.iterdir()} == {"a.csv", "a.tlog", "a.mcap", "a.png"}


def test_write_errors_are_one_line(tmp_path: Path, flight) -> None:
    info, est, refs = flight
    missing = tmp_path / "no" / "such"
    for name in ("a.csv", "a.tlog", "a.mcap"):
        sink = outputs.open_sinks(info.input_path, "tlog", [str(missing / name)], None)[0]
        with pytest.raises(MavattError, match=rf"^cannot write {missing / name}: No such file or directory$"):
            sink.start(info)
        sink.close(None)
    if os.path.exists("/dev/full"):  # a device that is always full: writes fail with ENOSPC
        sink = outputs.CsvSink("/dev/full")
        sink.start(info)
        with pytest.raises(MavattError, match=r"^cannot write /dev/full: No space left on device$"):
            sink.estimates(est)
            sink.close(SUMMARY)
        sink.close(None)
        assert os.path.exists("/dev/full")  # a failed replay removes regular files only
    pytest.importorskip("matplotlib")
    from bridge.replay.plotting import PlotSink

    sink = PlotSink(missing / "a.png")
    feed(sink, info, [], summary=None)  # nothing drawn for a failed replay
    with pytest.raises(MavattError, match=rf"^cannot write {missing / 'a.png'}: No such file or directory$"):
        feed(sink, info, cut(est, refs, []))
