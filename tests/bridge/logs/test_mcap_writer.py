"""MCAP recordings: written by McapRecorder, read back with the ``mcap`` package's reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from bridge.errors import MavattError
from bridge.logs.mcap_writer import McapRecorder
from estimator import quaternion as quat


def read(path: Path) -> list[tuple[str, str, str, int, dict]]:
    """(topic, schema name, message encoding, log time ns, decoded JSON) in file order."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and message.publish_time == message.log_time
            json.loads(schema.data)  # the schema itself is JSON
            out.append((channel.topic, schema.name, channel.message_encoding, message.log_time,
                        json.loads(message.data)))
    return out


def test_channels_schemas_and_times_as_the_spec_says(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    q = [0.9, 0.1, -0.2, 0.3]
    with McapRecorder(path) as rec:
        for k in range(3):
            t = 1_000_000 + 5000 * k
            rec.imu(1, t, "raw_imu", [0.01, 0.02, 0.03], [0.0, 0.0, -9.8], [0.2, 0.05, -0.5])
            rec.attitude(1, t, q)
            rec.diagnostics(1, t, k > 0, [1e-3, 2e-3, 3e-3], [0.0, 0.1, 0.2], [0.5, 0.6, 0.7])
        rec.vehicle_attitude(1, 1_004_000, [1.0, 0.0, 0.0, 0.0])
    rows = read(path)
    assert len(rows) == 10
    topics = {r[0]: r[1] for r in rows}
    assert topics == {"/imu": "mavatt.Imu", "/attitude": "foxglove.FrameTransform",
                      "/diagnostics": "mavatt.Diagnostics", "/vehicle/attitude": "foxglove.FrameTransform"}
    assert all(r[2] == "json" for r in rows)
    att = [r for r in rows if r[0] == "/attitude"]
    assert [r[3] for r in att] == [1_000_000_000, 1_005_000_000, 1_010_000_000]  # log time = sample time, ns
    doc = att[1][4]
    assert doc["parent_frame_id"] == "ned" and doc["child_frame_id"] == "body_frd"
    assert doc["rotation"] == {"x": 0.1, "y": -0.2, "z": 0.3, "w": 0.9}  # Foxglove's order, q_nb exactly
    assert doc["timestamp"] == {"sec": 1, "nsec": 5_000_000}
    assert doc["translation"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    imu = [r for r in rows if r[0] == "/imu"][0][4]
    assert imu["gyro_rad_s"] == [0.01, 0.02, 0.03] and imu["source"] == "raw_imu" and imu["sysid"] == 1
    diag = [r for r in rows if r[0] == "/diagnostics"]
    assert [d[4]["aligned"] for d in diag] == [False, True, True]
    veh = [r for r in rows if r[0] == "/vehicle/attitude"][0]
    assert veh[4]["child_frame_id"] == "vehicle_body_frd" and veh[3] == 1_004_000_000


def test_a_second_vehicle_gets_its_own_topics_and_frames(tmp_path: Path) -> None:
    path = tmp_path / "two.mcap"
    with McapRecorder(path) as rec:
        rec.attitude(3, 2_000_000, [1, 0, 0, 0])
        rec.attitude(7, 2_000_000, [0, 1, 0, 0])
        rec.imu(7, 2_000_000, "highres_imu", [0, 0, 0], [0, 0, -9.8], [0, 0, 0])
    rows = read(path)
    assert [(r[0], r[4].get("child_frame_id")) for r in rows] == [
        ("/attitude", "body_frd"), ("/sys7/attitude", "body_frd_sys7"), ("/sys7/imu", None)]


def test_summary_and_statistics_are_written_on_close(tmp_path: Path) -> None:
    path = tmp_path / "stats.mcap"
    rec = McapRecorder(path, chunk_size=1024)
    for k in range(500):
        rec.attitude(1, 1_000_000 + k * 1000, [1, 0, 0, 0])
    rec.close()
    rec.close()  # idempotent
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 500
    assert summary.statistics.message_start_time == 1_000_000_000
    assert len(summary.chunk_indexes) > 1  # small chunks
    with pytest.raises(ValueError):
        rec.attitude(1, 0, [1, 0, 0, 0])


def test_an_unwritable_path_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(MavattError, match="cannot write"):
        McapRecorder(tmp_path / "missing" / "x.mcap")


def test_euler_and_the_enu_view_for_foxglove(tmp_path: Path) -> None:
    path = tmp_path / "views.mcap"
    yaw = np.radians(30.0)
    q_nb = quat.from_euler(np.radians(10.0), 0.0, yaw)  # banked right, heading 030
    with McapRecorder(path) as rec:
        rec.attitude_euler(1, 1_000_000, 10.0, 0.0, 30.0)
        rec.attitude_enu(1, 1_000_000, q_nb)
    rows = {r[0]: r for r in read(path)}
    assert rows["/attitude/euler"][1] == "mavatt.Euler"
    enu = rows["/attitude/enu"][4]
    assert (enu["parent_frame_id"], enu["child_frame_id"]) == ("enu", "body_flu")
    r = enu["rotation"]
    q_enu_flu = np.array([r["w"], r["x"], r["y"], r["z"]])
    # Body forward (x of FLU = x of FRD) points along heading 030 in ENU: east sin 30°, north cos 30°.
    assert quat.rotate(q_enu_flu, [1.0, 0.0, 0.0]) == pytest.approx([np.sin(yaw), np.cos(yaw), 0.0], abs=1e-9)
    # Left (+y FLU = −y FRD) and up (+z FLU = −z FRD): their NED images, re-expressed in ENU.
    for v_flu, v_frd in (([0.0, 1.0, 0.0], [0.0, -1.0, 0.0]), ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0])):
        ned = quat.rotate(q_nb, v_frd)
        assert quat.rotate(q_enu_flu, v_flu) == pytest.approx([ned[1], ned[0], -ned[2]], abs=1e-9)
