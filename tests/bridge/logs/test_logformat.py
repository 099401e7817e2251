"""Log formats recognized by content (tlog, DataFlash, ULog), whatever the extension; empty and
foreign files exit 2 with one line."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import cli
from bridge.logs import logformat, logscan
from bridge.logs.codec import MavlinkCodec
from bridge.logs.tlog import TlogWriter
from tests.bridge.onboard_logs import hand_made_bin

ULOG_HEADER = b"ULog\x01\x12\x35\x01" + (123).to_bytes(8, "little")


def small_tlog(path) -> None:
    codec = MavlinkCodec()
    with TlogWriter(path) as w:
        for k in range(50):
            msg = mav.MAVLink_highres_imu_message(10_000 * k, 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4,
                                                  0.0, 0.0, 0.0, 0.0, 0x1FF, 0)
            w.write(1_700_000_000_000_000 + 10_000 * k, codec.pack(msg, sysid=1, compid=1))


@pytest.mark.parametrize("name", ["a.tlog", "a.bin", "a.ulg", "noext"])
def test_sniff_by_content_not_extension(tmp_path, name):
    p = tmp_path / name
    small_tlog(p)
    assert logformat.sniff(p) == "tlog"
    p.write_bytes(hand_made_bin(n_imu=10).data)
    assert logformat.sniff(p) == "dataflash"
    p.write_bytes(ULOG_HEADER + b"\x00" * 40)
    assert logformat.sniff(p) == "ulog"
    p.write_bytes(b"")
    assert logformat.sniff(p) == "empty"
    p.write_bytes(b"hello, this is a text file, not a log\n" * 10)
    assert logformat.sniff(p) == "unknown"


def test_scan_any_on_tlog_is_scan(tmp_path):
    p = tmp_path / "x.bin"  # a tlog with a DataFlash extension
    small_tlog(p)
    a, b = logscan.scan_any(p), logscan.scan(p)
    assert list(a.streams) == list(b.streams) == [(1, "highres_imu")]
    np.testing.assert_array_equal(a.streams[(1, "highres_imu")].arrays()[0], b.streams[(1, "highres_imu")].arrays()[0])


@pytest.mark.parametrize("content, words", [
    (b"", "empty file"),
    (b"just some text\n", "not a telemetry log"),
    (bytes(np.random.default_rng(3).integers(0, 256, 100_000, dtype=np.uint8)), "not a telemetry log"),
    (b"\xa3\x95\x80" + bytes(200), "not a telemetry log"),  # a DataFlash start that is not a FMT-of-FMT
])
def test_empty_or_foreign_file_exits_2_with_one_line(tmp_path, content, words, capsys):
    p = tmp_path / "flight.bin"
    p.write_bytes(content)
    rc = cli.main(["replay", str(p), "--no-progress"])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0] and "Traceback" not in captured.err
