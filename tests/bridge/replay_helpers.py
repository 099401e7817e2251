"""Helpers shared by the replay extras' tests (MCAP, plot, batch, Dask)."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import cli
from bridge.logs.codec import MavlinkCodec
from bridge.logs.tlog import TlogReader, TlogWriter

SHORT_FLIGHT = ("--scenario", "flight", "--duration", "12", "--circle-s", "0", "--rate-hz", "50")
SHORT_STATIONARY = ("--scenario", "stationary", "--duration", "4", "--rate-hz", "50")


def main_quiet(*argv: str | Path) -> tuple[int, str]:
    """``bridge.cli.main`` with stdout collected."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue()


def with_vehicle_attitude(src: Path, dst: Path, every: int = 2) -> list[tuple[int, float, float, float]]:
    """Copy a sim log, adding after every ``every``-th HIL_STATE_QUATERNION the vehicle's own
    ATTITUDE (the truth as Euler angles, 0.01 rad of roll offset so it differs from the truth).
    Returns (time_boot_ms, roll, pitch, yaw) of each ATTITUDE added."""
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    codec = MavlinkCodec()
    added = []
    seen = 0
    with TlogWriter(dst) as out:
        for record in TlogReader(src):
            buf = bytes(record.frame.buf)
            out.write(record.t_usec, buf)
            msgs = parser.parse_buffer(buf) or []
            for m in msgs:
                if m.get_type() != "HIL_STATE_QUATERNION":
                    continue
                seen += 1
                if seen % every:
                    continue
                w, x, y, z = m.attitude_quaternion
                roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)) + 0.01
                pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
                yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
                t_ms = m.time_usec // 1000
                att = mav.MAVLink_attitude_message(t_ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
                out.write(record.t_usec, codec.pack(att, sysid=1, compid=1))
                added.append((t_ms, roll, pitch, yaw))
    return added


def twice_in_a_row(src: Path, dst: Path) -> None:
    """The log, then the same log again as after a reboot (its times start over; host time goes on)."""
    records = [(r.t_usec, bytes(r.frame.buf)) for r in TlogReader(src)]
    shift = records[-1][0] - records[0][0] + 1_000_000
    with TlogWriter(dst) as out:
        for t, buf in records:
            out.write(t, buf)
        for t, buf in records:
            out.write(t + shift, buf)


def _not_json(name: str):
    raise ValueError(f"{name} is not JSON")


def read_mcap(path: Path) -> dict[str, list[tuple[int, dict, str]]]:
    """topic → [(log time ns, decoded JSON, schema name)] in file order, via the mcap package."""
    topics: dict[str, list[tuple[int, dict, str]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert message.publish_time == message.log_time
            json.loads(schema.data)
            doc = json.loads(message.data, parse_constant=_not_json)  # strict JSON: no NaN/Infinity
            topics.setdefault(channel.topic, []).append((message.log_time, doc, schema.name))
    return topics


def read_csv(path: Path) -> np.ndarray:
    """The CSV's rows as floats (N, 11; aided mode's σ columns make it 14)."""
    lines = path.read_text().splitlines()
    columns = len(lines[0].split(","))
    return np.array([[float(v) for v in line.split(",")] for line in lines[1:]]).reshape(-1, columns)
