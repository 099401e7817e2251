"""``serve`` gives replay's numbers on the same log; the CLI stops cleanly on signals with its recordings closed."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from pymavlink import mavutil

from bridge import cli
from bridge.live import serve
from bridge.live.transports import TcpClient, TlogFile
from tests.bridge.live.test_serve_peers import UdpPeer, heartbeat, raw_imu_messages, run, tcp_server

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def turntable_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """The paper's turntable at 100 Hz (25 s), and replay's CSV of it."""
    folder = tmp_path_factory.mktemp("serve_replay")
    log, csv = folder / "turntable.tlog", folder / "turntable.csv"
    assert cli.main(["sim", "--scenario", "turntable", "--rate-hz", "100", "-o", str(log)]) == 0
    assert cli.main(["replay", str(log), "-o", str(csv), "--no-progress"]) == 0
    return log, np.loadtxt(csv, delimiter=",", skiprows=1)


def test_serve_and_replay_agree_on_one_log(turntable_log: tuple[Path, np.ndarray], tmp_path: Path) -> None:
    log, rows = turntable_log

    async def main() -> tuple[list, serve.Service]:
        server, peers = await tcp_server()  # the ground station: serve connects to it
        gcs_port = server.sockets[0].getsockname()[1]
        config = serve.ServeConfig(fc=TlogFile(str(log)), gcs=(TcpClient("127.0.0.1", gcs_port),), speed=0.0,
                                   status_interval_s=0.0, record=str(tmp_path / "live.mcap"))
        service = await serve.serve(config)  # plays the log as fast as it can, then stops
        gcs = peers[0]
        aq = await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.get_srcComponent() == 200,
                                count=len(rows))
        server.close()
        return aq, service

    aq, service = run(main(), timeout=60)
    assert service.counters()["out_dropped"] == 0
    assert np.array_equal([m.time_boot_ms for m in aq], rows[:, 0].astype(np.int64) // 1000)
    q_serve = np.array([[m.q1, m.q2, m.q3, m.q4] for m in aq])
    # float32 on the wire against replay's 9 decimals: within 1e-6 in every component (SPEC §3).
    assert np.abs(q_serve - rows[:, 1:5]).max() < 1e-6
    # The live recording holds one /attitude per replay row, q_nb exactly as in the CSV.
    with open(tmp_path / "live.mcap", "rb") as f:
        att = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/attitude"])]
    q_rec = np.array([[a["rotation"][k] for k in "wxyz"] for a in att])
    assert q_rec.shape == (len(rows), 4) and np.abs(q_rec - rows[:, 1:5]).max() < 1e-8


def _serve_process(*argv: str) -> tuple[subprocess.Popen, int]:
    """``python -m bridge serve ...`` with a udpin vehicle link on port 0; returns it and the port."""
    proc = subprocess.Popen([sys.executable, "-m", "bridge", "serve", "--fc", "udpin:127.0.0.1:0", *argv],
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 30
    lines = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        lines.append(line)
        m = re.search(r"fc udpin:127\.0\.0\.1:0: listening on 127\.0\.0\.1:(\d+)", line)
        if m:
            return proc, int(m.group(1))
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError("serve did not start: " + "".join(lines))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_serve_cleanly_with_its_recordings_closed(tmp_path: Path, sig: signal.Signals) -> None:
    mcap_path, tlog_path = tmp_path / "live.mcap", tmp_path / "live.tlog"
    msgs = raw_imu_messages(150)

    async def peers() -> int:
        gcs = await UdpPeer.open(name="gcs")
        proc, port = await asyncio.get_running_loop().run_in_executor(None, lambda: _serve_process(
            "--gcs", f"udpout:127.0.0.1:{gcs.port}", "--imu", "raw_imu", "--record", str(mcap_path),
            "--tlog", str(tlog_path)))
        vehicle = await UdpPeer.open(("127.0.0.1", port), name="vehicle", sysid=1, compid=1)
        try:
            vehicle.send(heartbeat())
            await gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT")
            for k, m in enumerate(msgs):
                if k % 50 == 0:
                    vehicle.send(heartbeat())
                vehicle.send(m)
                await asyncio.sleep(0.002)
            await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", count=150)
            proc.send_signal(sig)
            rc = await asyncio.get_running_loop().run_in_executor(None, lambda: proc.wait(15))
            err = proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
        assert "Traceback" not in err, err
        assert "150 of 150 samples used" in err and "150 attitudes sent" in err
        return rc

    assert run(peers(), timeout=60) == 0
    with open(mcap_path, "rb") as f:
        summary = make_reader(f).get_summary()  # the summary is written only when the file is closed
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts["/attitude"] == counts["/imu"] == counts["/diagnostics"] == counts["/attitude/euler"] == 150
    assert counts["/attitude/enu"] == 150  # the channels replay -o X.mcap writes
    log = mavutil.mavlink_connection(str(tlog_path))
    seen: dict[tuple[int, str], int] = {}
    while (m := log.recv_match()) is not None:
        seen[(m.get_srcComponent(), m.get_type())] = seen.get((m.get_srcComponent(), m.get_type()), 0) + 1
    assert seen[(1, "RAW_IMU")] == 150 and seen[(200, "ATTITUDE_QUATERNION")] == 150
    assert seen[(200, "COMMAND_LONG")] >= 1  # our request to the vehicle is in the session log too


@pytest.mark.parametrize("argv, words", [
    (["--fc", "nonsense"], "not a connection string"),
    (["--fc", "udpin:127.0.0.1:0", "--gcs", "x.tlog"], "cannot be a file"),
    (["--fc", "udpin:127.0.0.1:0", "--compid", "0"], "--compid"),
    (["--fc", "udpin:127.0.0.1:0", "--compid", "1"], "autopilot's component"),
    (["--fc", "udpin:127.0.0.1:0", "--imu-rate", "0"], "--imu-rate"),
    (["--fc", "udpin:127.0.0.1:0", "--record", "x.csv"], ".mcap"),
    (["--fc", "missing.tlog"], "no such file"),
])
def test_bad_usage_is_one_line_and_exit_2(run_mavatt, argv: list[str], words: str) -> None:
    result = run_mavatt("serve", *argv)
    assert result.rc == 2 and words in result.err
    assert len(result.err_lines) == 1 and "Traceback" not in result.err

