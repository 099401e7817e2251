"""Transports: connection strings, and each link kind over real loopback sockets (and a pty)."""

from __future__ import annotations

import asyncio
import os
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.errors import ConfigError, TransportError
from bridge.live.transports import (
    SerialPort,
    TcpClient,
    TcpServer,
    TlogFile,
    UdpIn,
    UdpOut,
    open_link,
    parse_connection,
)
from tests.bridge.live.test_serve_peers import TcpPeer, UdpPeer, heartbeat, run, tcp_server, wait_until


@pytest.mark.parametrize("text, expected", [
    ("udpin:0.0.0.0:14550", UdpIn("0.0.0.0", 14550)),
    ("udp:127.0.0.1:14550", UdpIn("127.0.0.1", 14550)),
    ("127.0.0.1:14551", UdpIn("127.0.0.1", 14551)),
    ("udpin:127.0.0.1:0", UdpIn("127.0.0.1", 0)),
    ("udpout:127.0.0.1:14550", UdpOut("127.0.0.1", 14550)),
    ("udpbcast:192.168.1.255:14550", UdpOut("192.168.1.255", 14550, broadcast=True)),
    ("tcp:127.0.0.1:5760", TcpClient("127.0.0.1", 5760)),
    ("tcpin:0.0.0.0:5760", TcpServer("0.0.0.0", 5760)),
    ("tcpin:[::1]:5760", TcpServer("::1", 5760)),
    ("/dev/ttyACM0,115200", SerialPort("/dev/ttyACM0", 115200)),
    ("/dev/ttyUSB0,57600", SerialPort("/dev/ttyUSB0", 57600)),
    ("/dev/ttyACM0", SerialPort("/dev/ttyACM0", 115200)),
    ("COM3,57600", SerialPort("COM3", 57600)),
    ("flight.tlog", TlogFile("flight.tlog")),
    ("logs/Flight.TLOG", TlogFile("logs/Flight.TLOG")),
])
def test_connection_strings_parse_as_pymavlink_reads_them(text: str, expected: object) -> None:
    assert parse_connection(text) == expected
    assert str(parse_connection(str(expected))) == str(expected)


@pytest.mark.parametrize("text, words", [
    ("", "empty"),
    ("udpout:127.0.0.1", "HOST:PORT"),
    ("udpout:127.0.0.1:0", "port must be in 1..65535"),
    ("tcp:127.0.0.1:70000", "port must be in 1..65535"),
    ("udpin::14550", "missing host"),
    ("tcp:host:port", "not a number"),
    ("/dev/ttyACM0,fast", "baud rate"),
    ("flight.bin", "only .tlog"),
    ("nonsense", "not a connection string"),
    ("tcpin:[::1]5760", "[IPV6]:PORT"),
])
def test_bad_connection_strings_say_what_is_wrong(text: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_connection(text)
    assert words in str(err.value)
    assert "\n" not in str(err.value)


class Collect:
    """The frames a link delivers."""

    def __init__(self) -> None:
        self.frames: list = []
        self.peers: list = []
        self.event = asyncio.Event()

    def __call__(self, link, peer, frames) -> None:
        self.frames.extend(frames)
        self.peers.append(peer)
        self.event.set()

    async def wait(self, n: int, timeout: float = 5.0) -> None:
        deadline = asyncio.get_running_loop().time() + timeout
        while len(self.frames) < n:
            left = deadline - asyncio.get_running_loop().time()
            assert left > 0, f"{len(self.frames)} of {n} frames"
            self.event.clear()
            try:
                await asyncio.wait_for(self.event.wait(), left)
            except TimeoutError:
                pass


def test_udpin_learns_peers_only_from_valid_frames_and_counts_garbage() -> None:
    async def main() -> None:
        got = Collect()
        link = open_link(UdpIn("127.0.0.1", 0), "fc", got)
        await link.start()
        port = link.local_address[1]
        peer = await UdpPeer.open(("127.0.0.1", port))
        assert not link.can_send and not link.send(b"x")  # nobody to send to yet
        peer.send_bytes(b"\xfd\x09garbage" * 20)
        await asyncio.sleep(0.05)
        assert link.stats.bytes_skipped == 180 and not link.can_send
        frame = peer.pack(heartbeat(), 1, 1)
        peer.send_bytes(b"junk\xfe\x05" + frame + frame[:7])  # a valid frame between garbage and a stub
        peer.send_bytes(frame)
        await got.wait(2)
        assert [f.buf for f in got.frames] == [frame, frame]
        assert link.can_send and link.stats.rx_datagrams == 3
        assert link.send(frame)
        reply = await peer.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        assert reply[0].get_msgbuf() == frame
        await link.close()
        peer.close()

    run(main())


def test_udpout_survives_an_absent_listener_and_reads_replies() -> None:
    async def main() -> None:
        probe = await UdpPeer.open()
        dead_port = probe.port
        probe.close()  # nobody listens there now
        got = Collect()
        link = open_link(UdpOut("127.0.0.1", dead_port), "gcs", got)
        await link.start()
        frame = UdpPeer(1, 1).pack(heartbeat())
        for _ in range(20):
            assert link.send(frame)
            await asyncio.sleep(0.002)
        assert link.stats.tx_frames == 20 and link.state == "sending"
        await link.close()
        peer = await UdpPeer.open()
        link = open_link(UdpOut("127.0.0.1", peer.port), "gcs", got)
        await link.start()
        link.send(frame)
        await peer.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        peer.remote = link.local_address
        peer.send(heartbeat(), 255, 190)
        await got.wait(1)
        assert got.frames[0].sysid == 255
        await link.close()
        peer.close()

    run(main())


def test_tcp_client_reconnects_with_backoff_after_the_server_restarts() -> None:
    async def main() -> None:
        server, peers = await tcp_server()
        port = server.sockets[0].getsockname()[1]
        got = Collect()
        link = open_link(TcpClient("127.0.0.1", port), "fc", got, backoff_initial_s=0.05, backoff_max_s=0.2)
        await link.start()
        await asyncio.wait_for(link.connected_event.wait(), 5)
        await wait_until(lambda: peers)
        peers[0].send(heartbeat(), 1, 1)
        await got.wait(1)
        server.close()
        peers[0].close()
        await server.wait_closed()
        t0 = time.monotonic()
        while link.can_send and time.monotonic() - t0 < 5:
            await asyncio.sleep(0.01)
        assert not link.can_send and not link.send(b"\xfd")  # down: dropped and counted
        assert link.stats.tx_dropped == 1
        await asyncio.sleep(0.5)  # several failed attempts while nothing listens
        server, peers = await tcp_server(port)
        await asyncio.wait_for(link.connected_event.wait(), 5)
        await wait_until(lambda: peers)
        peers[0].send(heartbeat(), 1, 1)
        await got.wait(2)
        assert link.stats.connects == 2 and link.stats.disconnects == 1
        assert link.send(got.frames[0].buf)
        await peers[0].wait_for(lambda m: m.get_type() == "HEARTBEAT")
        await link.close()
        server.close()

    run(main())


def test_tcp_server_serves_several_clients() -> None:
    async def main() -> None:
        got = Collect()
        link = open_link(TcpServer("127.0.0.1", 0), "gcs", got)
        await link.start()
        port = link.local_address[1]
        a = await TcpPeer.connect(port, sysid=255)
        b = await TcpPeer.connect(port, sysid=254)
        for peer in (a, b):
            peer.send(heartbeat(mav_type=mav.MAV_TYPE_GCS))
        await got.wait(2)
        assert sorted(f.sysid for f in got.frames) == [254, 255]
        frame = UdpPeer(1, 1).pack(heartbeat())
        assert link.send(frame)
        for peer in (a, b):
            await peer.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1)
        a.close()
        await asyncio.wait_for(a.lost.wait(), 5)
        await link.close()
        await asyncio.wait_for(b.lost.wait(), 5)

    run(main())


def test_a_peer_that_never_reads_costs_drops_not_time() -> None:
    async def main() -> None:
        server, peers = await tcp_server()
        port = server.sockets[0].getsockname()[1]
        link = open_link(TcpClient("127.0.0.1", port), "gcs", Collect(), max_write_buffer=64 * 1024)
        await link.start()
        await asyncio.wait_for(link.connected_event.wait(), 5)
        await wait_until(lambda: peers)
        peers[0].transport.pause_reading()  # the ground station never reads
        frame = bytes(280)
        t0 = time.perf_counter()
        sent = sum(link.send(frame) for _ in range(200_000))  # 56 MB
        elapsed = time.perf_counter() - t0
        assert link.stats.tx_dropped > 0 and sent + link.stats.tx_dropped == 200_000
        assert elapsed < 5.0, elapsed  # never waits for the peer
        await link.close()
        server.close()

    run(main(), timeout=60)


def test_serial_port_on_a_pty(tmp_path: Path) -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)

    async def main() -> None:
        got = Collect()
        link = open_link(SerialPort(path, 115200), "fc", got)
        await link.start()
        await asyncio.wait_for(link.connected_event.wait(), 5)
        frame = UdpPeer(1, 1).pack(heartbeat())
        os.write(master, b"\x00garbage" + frame[:5])
        os.write(master, frame[5:] + frame)
        await got.wait(2)
        assert [f.buf for f in got.frames] == [frame, frame]
        assert link.stats.bytes_skipped == 8
        assert link.send(frame)
        loop = asyncio.get_running_loop()
        data = b""
        while len(data) < len(frame):
            data += await loop.run_in_executor(None, os.read, master, 1024)
        assert data == frame
        await link.close()

    try:
        run(main())
    finally:
        os.close(master)
        os.close(slave)


def test_a_missing_serial_device_is_retried_not_fatal() -> None:
    async def main() -> None:
        link = open_link(SerialPort("/dev/does-not-exist-mavatt"), "fc", Collect(), backoff_initial_s=0.02,
                         backoff_max_s=0.05)
        await link.start()
        await asyncio.sleep(0.2)
        assert link.state in ("disconnected", "connecting") and not link.send(b"x")
        await link.close()

    run(main())


def test_listening_on_a_busy_port_is_a_transport_error() -> None:
    async def main() -> None:
        a = open_link(TcpServer("127.0.0.1", 0), "a", Collect())
        await a.start()
        b = open_link(TcpServer("127.0.0.1", a.local_address[1]), "b", Collect())
        with pytest.raises(TransportError, match="cannot listen"):
            await b.start()
        await a.close()

    run(main())


def test_tlog_playback_keeps_the_recorded_pace(tmp_path: Path, log_builder) -> None:
    builder = log_builder()
    t0 = 1_767_225_600_000_000
    for k in range(6):
        builder.add(heartbeat(), t0 + k * 100_000)
    path = tmp_path / "paced.tlog"
    builder.write(path)

    async def play(speed: float) -> tuple[float, list[float]]:
        clocks: list[float] = []

        def on_frames(link, peer, frames) -> None:
            clocks.append(link.clock())

        link = open_link(TlogFile(str(path)), "fc", on_frames, speed=speed)
        start = time.monotonic()
        await link.start()
        await asyncio.wait_for(link.finished.wait(), 10)
        await link.close()
        return time.monotonic() - start, clocks

    elapsed, clocks = run(play(2.0))
    assert 0.2 <= elapsed < 1.0  # 0.5 s of log at twice the speed
    assert clocks == pytest.approx([(t0 + k * 100_000) * 1e-6 for k in range(6)])
    elapsed, _ = run(play(0.0))
    assert elapsed < 0.2
