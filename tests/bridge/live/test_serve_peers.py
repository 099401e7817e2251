"""MAVLink peers for the ``serve`` tests: real loopback sockets, pymavlink packing and parsing.

A :class:`MavPeer` is what a vehicle or a ground station looks like from ``serve``: it packs
with pymavlink's generated ``MAVLink`` class and parses everything it receives with
pymavlink's own parser (``parse_buffer``, robust parsing), keeping each message and its raw
bytes. Nothing of mavatt is used on the peer side. The tests at the end check the peers
themselves.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.live import serve
from bridge.live.transports import UdpIn, UdpOut
from bridge.sim import command as sim
from bridge.sim import simulation

TIMEOUT_S = 10.0


async def wait_until(pred: Callable[[], object], timeout: float = TIMEOUT_S, step_s: float = 0.005) -> None:
    """Poll ``pred`` until it is true (bounded: fails after ``timeout``)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not pred():
        if loop.time() > deadline:
            raise TimeoutError(f"condition not met within {timeout} s")
        await asyncio.sleep(step_s)


def run(coro: Coroutine[Any, Any, Any], timeout: float = 30.0) -> Any:
    """Run a coroutine to completion with an overall time-out (the tests' event loop)."""
    return asyncio.run(asyncio.wait_for(coro, timeout))


class MavPeer:
    """A MAVLink endpoint whose messages are packed and parsed by pymavlink."""

    def __init__(self, sysid: int = 255, compid: int = 190, name: str = "peer") -> None:
        self.name = name
        self.sysid, self.compid = sysid, compid
        self.out = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[mav.MAVLink_message] = []
        self.raw: list[bytes] = []
        self._arrived = asyncio.Event()
        self._handlers: list[Callable[[mav.MAVLink_message], None]] = []
        self.datagrams = 0
        self.sent: list[bytes] = []  # every frame packed and sent by send(), in order

    # ------------------------------------------------------------------ receiving
    def _feed(self, data: bytes) -> None:
        msgs = self.parser.parse_buffer(data) or []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append(m)
            self.raw.append(bytes(m.get_msgbuf()))
            for h in self._handlers:
                h(m)
        if msgs:
            self._arrived.set()

    def on_message(self, handler: Callable[[mav.MAVLink_message], None]) -> None:
        self._handlers.append(handler)

    async def wait_for(self, pred: Callable[[mav.MAVLink_message], bool], timeout: float = TIMEOUT_S,
                       count: int = 1) -> list[mav.MAVLink_message]:
        """The first ``count`` received messages that satisfy ``pred`` (waits up to ``timeout``)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            found = [m for m in self.received if pred(m)]
            if len(found) >= count:
                return found[:count]
            left = deadline - loop.time()
            if left <= 0:
                raise TimeoutError(f"{self.name}: {len(found)} of {count} messages after {timeout} s; got "
                                   f"{sorted({m.get_type() for m in self.received})}")
            self._arrived.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._arrived.wait(), left)

    def of(self, name: str, sysid: int | None = None, compid: int | None = None) -> list[mav.MAVLink_message]:
        return [m for m in self.received if m.get_type() == name and (sysid is None or m.get_srcSystem() == sysid)
                and (compid is None or m.get_srcComponent() == compid)]

    # ------------------------------------------------------------------ sending
    def pack(self, msg: mav.MAVLink_message, sysid: int | None = None, compid: int | None = None) -> bytes:
        out = self.out
        out.srcSystem = self.sysid if sysid is None else sysid
        out.srcComponent = self.compid if compid is None else compid
        data = bytes(msg.pack(out))
        out.seq = (out.seq + 1) % 256  # as MAVLink.send does: one sequence over everything this peer sends
        return data

    def send(self, msg: mav.MAVLink_message, sysid: int | None = None, compid: int | None = None) -> bytes:
        data = self.pack(msg, sysid, compid)
        self.send_bytes(data)
        self.sent.append(data)
        return data

    def send_bytes(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def log_sent(self, data: bytes) -> None:
        self.sent.append(data)


class UdpPeer(MavPeer, asyncio.DatagramProtocol):
    """A UDP socket bound to 127.0.0.1 (port 0), sending to ``remote`` once set."""

    transport: asyncio.DatagramTransport

    @classmethod
    async def open(cls, remote: tuple[str, int] | None = None, **kw) -> UdpPeer:
        peer = cls(**kw)
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        if hasattr(socket, "SO_RCVBUFFORCE"):  # beyond rmem_max where allowed (root): fewer kernel drops
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUFFORCE, 1 << 22)
        sock.bind(("127.0.0.1", 0))
        await loop.create_datagram_endpoint(lambda: peer, sock=sock)
        peer.remote = remote
        return peer

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.datagrams += 1
        self._feed(data)

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP port unreachable before serve listens

    @property
    def port(self) -> int:
        return self.transport.get_extra_info("sockname")[1]

    def send_bytes(self, data: bytes) -> None:
        assert self.remote is not None, "no remote address"
        self.transport.sendto(data, self.remote)

    def close(self) -> None:
        self.transport.close()


class TcpPeer(MavPeer, asyncio.Protocol):
    """One end of a TCP connection (made by :func:`tcp_server` or :meth:`connect`)."""

    transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.connected.set()

    def data_received(self, data: bytes) -> None:
        self._feed(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.transport = None
        self.lost.set()

    def send_bytes(self, data: bytes) -> None:
        if self.transport is not None:
            self.transport.write(data)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    @classmethod
    async def connect(cls, port: int, **kw) -> TcpPeer:
        loop = asyncio.get_running_loop()
        _, peer = await loop.create_connection(lambda: cls.fresh(**kw), "127.0.0.1", port)
        return peer

    @classmethod
    def fresh(cls, **kw) -> TcpPeer:
        peer = cls(**kw)
        peer.connected = asyncio.Event()
        peer.lost = asyncio.Event()
        return peer


async def tcp_server(port: int = 0, **kw) -> tuple[asyncio.Server, list[TcpPeer]]:
    """A TCP server on 127.0.0.1; every accepted connection becomes a :class:`TcpPeer` in the list."""
    peers: list[TcpPeer] = []

    def factory() -> TcpPeer:
        peer = TcpPeer.fresh(**kw)
        peers.append(peer)
        return peer

    server = await asyncio.get_running_loop().create_server(factory, "127.0.0.1", port)
    return server, peers


# --------------------------------------------------------------------------- vehicle side
def heartbeat(autopilot: int = mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type: int = mav.MAV_TYPE_QUADROTOR):
    return mav.MAVLink_heartbeat_message(mav_type, autopilot, 0, 0, mav.MAV_STATE_STANDBY, 3)


def raw_imu_messages(n: int = 600, rate_hz: float = 100.0, seed: int = 1) -> list[mav.MAVLink_message]:
    """``n`` RAW_IMU messages of the simulated MPU-9250, as ArduPilot fills them: 40 % at rest (the
    alignment window ends at the turn), then −30° about x at −30 °/s, then rest."""
    motion = simulation.turntable(-30.0, -30.0, rest_before_s=0.4 * n / rate_hz,
                                  rest_after_s=max(0.6 * n / rate_hz - 1.2, 0.5), rate_hz=rate_hz)
    meas = simulation.measure(motion, simulation.ImuErrorModel.mpu9250(), seed)
    return sim.imu_message_list(meas, "raw_imu")[:n]


class Autopilot:
    """A vehicle peer's behaviour: HEARTBEAT on demand, acks SET_MESSAGE_INTERVAL, logs requests."""

    def __init__(self, peer: MavPeer, sysid: int = 1, compid: int = 1, *,
                 smi_result: int | None = mav.MAV_RESULT_ACCEPTED) -> None:
        self.peer, self.sysid, self.compid = peer, sysid, compid
        self.smi_result = smi_result
        self.requests: list[mav.MAVLink_message] = []
        peer.on_message(self._handle)

    def _handle(self, m: mav.MAVLink_message) -> None:
        t = m.get_type()
        if t == "COMMAND_LONG" and m.target_system == self.sysid:
            self.requests.append(m)
            if self.smi_result is not None:
                self.peer.send(mav.MAVLink_command_ack_message(m.command, self.smi_result, 0, 0, m.get_srcSystem(),
                                                               m.get_srcComponent()), self.sysid, self.compid)
        elif t in ("REQUEST_DATA_STREAM", "PARAM_REQUEST_READ") and m.target_system == self.sysid:
            self.requests.append(m)

    def heartbeat(self) -> bytes:
        return self.peer.send(heartbeat(), self.sysid, self.compid)

    def send(self, msg: mav.MAVLink_message) -> bytes:
        return self.peer.send(msg, self.sysid, self.compid)


async def heartbeats(ap: Autopilot, stop: asyncio.Event, period_s: float = 0.2) -> None:
    """HEARTBEAT every ``period_s`` until ``stop``."""
    while not stop.is_set():
        ap.heartbeat()
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), period_s)


async def start_service(**overrides) -> tuple[serve.Service, UdpPeer, UdpPeer]:
    """``serve`` in process: vehicle peer → udpin (port 0), serve → udpout to a ground-station peer."""
    gcs = await UdpPeer.open(name="gcs", sysid=255, compid=190)
    cfg = dict(fc=UdpIn("127.0.0.1", 0), gcs=(UdpOut("127.0.0.1", gcs.port),), status_interval_s=0.0)
    cfg.update(overrides)
    service = serve.Service(serve.ServeConfig(**cfg))
    await service.start()
    vehicle = None
    if isinstance(service.config.fc, UdpIn):
        vehicle = await UdpPeer.open(("127.0.0.1", service.fc.local_address[1]), name="vehicle", sysid=1,
                                     compid=1)
    return service, vehicle, gcs


def attitude_quaternion_q(m: mav.MAVLink_message) -> np.ndarray:
    return np.array([m.q1, m.q2, m.q3, m.q4])


# --------------------------------------------------------------------------- the peers' own tests
def test_udp_peers_exchange_pymavlink_frames() -> None:
    async def main() -> None:
        a = await UdpPeer.open(name="a", sysid=7, compid=3)
        b = await UdpPeer.open(("127.0.0.1", a.port), name="b")
        data = b.send(heartbeat(), 9, 4)
        got = await a.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        assert (got[0].get_srcSystem(), got[0].get_srcComponent()) == (9, 4)
        assert a.raw == [data]
        with contextlib.suppress(TimeoutError):
            await a.wait_for(lambda m: m.get_type() == "ATTITUDE", timeout=0.05)
            raise AssertionError("no ATTITUDE was sent")
        a.close()
        b.close()

    run(main())


def test_raw_imu_messages_are_a_rest_then_a_turn() -> None:
    msgs = raw_imu_messages(400)
    assert len(msgs) == 400 and all(m.get_type() == "RAW_IMU" for m in msgs)
    gyro_x = np.array([m.xgyro for m in msgs])
    assert abs(gyro_x[:50]).max() < 40 and abs(gyro_x).max() > 300  # mrad/s: rest, then ~−0.5 rad/s
