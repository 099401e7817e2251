"""Fixtures for the bridge tests: running ``mavatt`` in process, simulated and hand-built logs."""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import cli, compile_notice
from bridge.logs.codec import MavlinkCodec

T_HOST0 = 1_767_225_600_000_000  # 2026-01-01 in Unix µs: host time of the hand-built records
LEVEL_ACC_MG = (0, 0, -1000)
SITL_MAG_MG = (224, 80, -528)  # ArduPilot SITL's field at CMAC, heading 353°, in RAW_IMU milligauss


@dataclass(frozen=True)
class CliRun:
    """What one ``mavatt`` command did: exit code, stdout and stderr."""

    rc: int
    out: str
    err: str

    @property
    def err_lines(self) -> list[str]:
        """stderr's lines, without the notice of a machine's first run that the kernels compile."""
        return [line for line in self.err.splitlines() if line.strip() and not compile_notice.is_notice(line)]


@pytest.fixture
def run_mavatt(capsys: pytest.CaptureFixture[str]) -> Callable[..., CliRun]:
    """``run_mavatt(*argv)`` runs ``bridge.cli.main`` and returns its exit code and output.

    The CLI configures logging with ``logging.basicConfig``, which does nothing while pytest's
    own handlers sit on the root logger. For the call the root logger is emptied, so the CLI's
    log lines reach (captured) stderr exactly as they would in a real process.
    """

    def run(*argv: str | Path) -> CliRun:
        capsys.readouterr()
        root = logging.getLogger()
        saved_handlers, saved_level = root.handlers[:], root.level
        root.handlers = []
        try:
            rc = cli.main([str(a) for a in argv])
        finally:
            root.handlers = saved_handlers
            root.setLevel(saved_level)
        captured = capsys.readouterr()
        return CliRun(rc, captured.out, captured.err)

    return run


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``sim_log(name, *sim_args)``: a log written by ``mavatt sim`` once per session and reused."""
    folder = tmp_path_factory.mktemp("sim_logs")
    made: dict[tuple[str, ...], Path] = {}

    def make(name: str, *argv: str) -> Path:
        key = (name, *argv)
        if key not in made:
            path = folder / f"{name}.tlog"
            assert not path.exists(), f"two sim logs named {name}"
            assert cli.main(["sim", "-o", str(path), *argv]) == 0
            made[key] = path
        return made[key]

    return make


@dataclass(frozen=True)
class RecordSpan:
    """Where one record sits in a tlog's bytes: [start, frame_start) is its timestamp."""

    start: int
    frame_start: int
    end: int
    msgid: int


def tlog_bytes(records: Iterable[tuple[int, bytes]]) -> tuple[bytes, list[RecordSpan]]:
    """The bytes of a tlog holding (host time µs, frame) records, and each record's span."""
    parts, spans, pos = [], [], 0
    for t_host, frame in records:
        parts.append(struct.pack(">Q", t_host) + frame)
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        spans.append(RecordSpan(pos, pos + 8, pos + 8 + len(frame), msgid))
        pos += 8 + len(frame)
    return b"".join(parts), spans


class LogBuilder:
    """Hand-built logs: messages packed as MAVLink 2 by :class:`MavlinkCodec`, one record each."""

    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.codec = MavlinkCodec()
        self.sysid, self.compid = sysid, compid
        self.records: list[tuple[int, bytes]] = []

    def add(self, msg: mav.MAVLink_message, t_host: int | None = None) -> LogBuilder:
        return self.add_frame(self.codec.pack(msg, sysid=self.sysid, compid=self.compid), t_host)

    def add_frame(self, frame: bytes, t_host: int | None = None) -> LogBuilder:
        """Append a record holding ``frame`` (host time: 1 ms after the previous record's by default)."""
        t_host = T_HOST0 + 1000 * len(self.records) if t_host is None else t_host
        self.records.append((t_host, bytes(frame)))
        return self

    def heartbeat(self) -> LogBuilder:
        return self.add(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      0, 0, mav.MAV_STATE_STANDBY, 3))

    def raw_imu(self, t_usec: int, acc: Sequence[int] = LEVEL_ACC_MG, gyro: Sequence[int] = (0, 0, 0),
                mag: Sequence[int] = SITL_MAG_MG) -> LogBuilder:
        return self.add(mav.MAVLink_raw_imu_message(t_usec, *acc, *gyro, *mag, 0, 0))

    def highres_imu(self, t_usec: int, acc: Sequence[float], gyro: Sequence[float],
                    mag: Sequence[float]) -> LogBuilder:
        return self.add(mav.MAVLink_highres_imu_message(t_usec, *acc, *gyro, *mag, 0.0, 0.0, 0.0, 0.0, 0x1FF, 0))

    def to_bytes(self) -> tuple[bytes, list[RecordSpan]]:
        """The tlog's bytes and where each record sits in them."""
        return tlog_bytes(self.records)

    def write(self, path: Path) -> list[RecordSpan]:
        data, spans = self.to_bytes()
        path.write_bytes(data)
        return spans


@pytest.fixture
def log_builder() -> Callable[..., LogBuilder]:
    """``log_builder(sysid=1, compid=1)``: a fresh :class:`LogBuilder`."""
    return LogBuilder
