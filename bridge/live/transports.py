"""Thin asyncio transports for MAVLink links, in pymavlink's connection-string syntax.

Connection strings (:func:`parse_connection`), as ``mavutil.mavlink_connection`` reads them:

==============================  =============================================================
``udpin:HOST:PORT``             bind and listen; replies go to every peer that sent a valid
                                frame (``udp:HOST:PORT`` and a bare ``HOST:PORT`` are the same)
``udpout:HOST:PORT``            send to HOST:PORT; replies from anywhere are read
``udpbcast:HOST:PORT``          like ``udpout`` to a broadcast address
``tcp:HOST:PORT``               TCP client; reconnects with backoff when the link drops
``tcpin:HOST:PORT``             TCP server; every connected client is a peer
``DEVICE[,BAUD]``               serial port (default 115200 baud); reopened with backoff when
                                it goes away (USB unplugged)
``FILE.tlog``                   a telemetry log played at its recorded speed (``speed``)
==============================  =============================================================

Port 0 asks the system for a free port (``udpin``, ``tcpin``); :attr:`Link.local_address`
tells which one it gave.

Every link turns bytes into :class:`~bridge.logs.codec.Frame` objects with the sans-I/O codec
(one codec per byte stream; a UDP datagram is parsed on its own) and hands them to a
callback: nothing here decides where a frame goes. Sending never blocks: a send to a link
that is down, or whose write buffer is over ``max_write_buffer`` bytes (a peer that does not
read), is dropped and counted in :class:`LinkStats`. Corrupt bytes are counted, never raised.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from bridge.errors import ConfigError, InputError, TransportError
from bridge.logs.codec import Frame, MavlinkCodec
from bridge.logs.tlog import TlogReader

logger = logging.getLogger(__name__)

__all__ = [
    "Endpoint",
    "Link",
    "LinkStats",
    "SerialPort",
    "TcpClient",
    "TcpServer",
    "TlogFile",
    "UdpIn",
    "UdpOut",
    "open_link",
    "parse_connection",
]

DEFAULT_BAUD = 115200
DEFAULT_MAX_WRITE_BUFFER = 256 * 1024
MAX_UDP_PEERS = 16
UDP_PEER_TIMEOUT_S = 30.0
UDP_RCVBUF = 1 << 21
TCP_SNDBUF = 128 * 1024
BACKOFF_INITIAL_S = 0.25
BACKOFF_MAX_S = 5.0

FrameCallback = Callable[["Link", object, list[Frame]], None]


# --------------------------------------------------------------------------- endpoints
@dataclass(frozen=True)
class UdpIn:
    host: str
    port: int
    kind: str = "udpin"

    def __str__(self) -> str:
        return f"udpin:{self.host}:{self.port}"


@dataclass(frozen=True)
class UdpOut:
    host: str
    port: int
    broadcast: bool = False
    kind: str = "udpout"

    def __str__(self) -> str:
        return f"{'udpbcast' if self.broadcast else 'udpout'}:{self.host}:{self.port}"


@dataclass(frozen=True)
class TcpClient:
    host: str
    port: int
    kind: str = "tcp"

    def __str__(self) -> str:
        return f"tcp:{self.host}:{self.port}"


@dataclass(frozen=True)
class TcpServer:
    host: str
    port: int
    kind: str = "tcpin"

    def __str__(self) -> str:
        return f"tcpin:{self.host}:{self.port}"


@dataclass(frozen=True)
class SerialPort:
    device: str
    baud: int = DEFAULT_BAUD
    kind: str = "serial"

    def __str__(self) -> str:
        return f"{self.device},{self.baud}"


@dataclass(frozen=True)
class TlogFile:
    path: str
    kind: str = "tlog"

    def __str__(self) -> str:
        return self.path


Endpoint = UdpIn | UdpOut | TcpClient | TcpServer | SerialPort | TlogFile

_PREFIXES = {"udpin": UdpIn, "udp": UdpIn, "udpout": UdpOut, "udpbcast": UdpOut, "tcp": TcpClient,
             "tcpin": TcpServer}
_LOG_SUFFIXES = (".tlog",)
_OTHER_LOGS = (".bin", ".ulg", ".log", ".px4log")


def _host_port(text: str, rest: str, *, allow_zero: bool) -> tuple[str, int]:
    """Split ``HOST:PORT`` (IPv6 as ``[ADDR]:PORT``); ConfigError with the whole string on failure."""
    if rest.startswith("["):
        end = rest.find("]")
        if end < 0 or rest[end + 1:end + 2] != ":":
            raise ConfigError(f"connection {text!r}: expected [IPV6]:PORT")
        host, port_text = rest[1:end], rest[end + 2:]
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise ConfigError(f"connection {text!r}: expected HOST:PORT after the prefix")
    if not host:
        raise ConfigError(f"connection {text!r}: missing host (use 0.0.0.0 to listen on all addresses)")
    if not port_text.isdigit():
        raise ConfigError(f"connection {text!r}: port {port_text!r} is not a number")
    port = int(port_text)
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        raise ConfigError(f"connection {text!r}: port must be in {low}..65535")
    return host, port


def parse_connection(text: str) -> Endpoint:
    """A pymavlink connection string → an :data:`Endpoint` (see the module docstring).

    Raises :class:`ConfigError` with a one-line message naming the string.
    """
    s = text.strip()
    if not s:
        raise ConfigError("empty connection string")
    prefix, sep, rest = s.partition(":")
    cls = _PREFIXES.get(prefix.lower()) if sep else None
    if cls is not None:
        listening = cls in (UdpIn, TcpServer)
        host, port = _host_port(s, rest, allow_zero=listening)
        if cls is UdpOut:
            return UdpOut(host, port, broadcast=prefix.lower() == "udpbcast")
        return cls(host, port)
    lower = s.lower()
    if lower.endswith(_LOG_SUFFIXES):
        return TlogFile(s)
    if lower.endswith(_OTHER_LOGS):
        raise ConfigError(f"connection {text!r}: only .tlog files can be played (not {os.path.splitext(s)[1]})")
    device, comma, baud_text = s.partition(",")
    if comma:
        if not baud_text.isdigit() or not 50 <= int(baud_text) <= 20_000_000:
            raise ConfigError(f"connection {text!r}: baud rate {baud_text!r} is not a number in 50..20000000")
        return SerialPort(device, int(baud_text))
    if ":" in s and not s.startswith("/") and not lower.startswith("com"):
        # pymavlink reads an unprefixed HOST:PORT as UDP input.
        host, port = _host_port(s, s, allow_zero=True)
        return UdpIn(host, port)
    if os.path.isfile(s):
        raise ConfigError(f"connection {text!r}: a file that is not a .tlog cannot be played")
    if s.startswith("/") or lower.startswith("com"):
        return SerialPort(s)
    raise ConfigError(f"connection {text!r}: not a connection string (udpin:HOST:PORT, udpout:HOST:PORT, "
                      "tcp:HOST:PORT, tcpin:HOST:PORT, DEVICE[,BAUD] or FILE.tlog)")


# --------------------------------------------------------------------------- links
@dataclass
class LinkStats:
    """Counters of one link (all peers)."""

    rx_bytes: int = 0
    rx_frames: int = 0
    rx_datagrams: int = 0
    bytes_skipped: int = 0  # bytes that were not part of a valid frame (garbage, bad CRC)
    bad_crc: int = 0
    tx_frames: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # sends dropped: link down, no peer yet, or write buffer full
    tx_errors: int = 0  # errors reported by the socket (e.g. ICMP port unreachable)
    connects: int = 0
    disconnects: int = 0
    codec_stats: list = field(default_factory=list, repr=False)


class _Framer:
    """One codec per byte stream, its counters added to the link's."""

    __slots__ = ("codec", "_skipped", "_bad", "_stats")

    def __init__(self, stats: LinkStats) -> None:
        self.codec = MavlinkCodec(keep_unknown=True)
        self._stats = stats
        self._skipped = 0
        self._bad = 0

    def _account(self) -> None:
        cs = self.codec.stats
        s = self._stats
        s.bytes_skipped += cs.bytes_skipped - self._skipped
        s.bad_crc += cs.bad_crc - self._bad
        self._skipped = cs.bytes_skipped
        self._bad = cs.bad_crc

    def stream(self, data: bytes) -> list[Frame]:
        frames = self.codec.feed(data)
        self._account()
        return frames

    def datagram(self, data: bytes) -> list[Frame]:
        """A whole datagram: frames never continue into the next one."""
        frames = self.codec.feed(data)
        if self.codec.buffered:
            frames += self.codec.finish()
        self._account()
        return frames


class Link:
    """A MAVLink link: delivers frames to ``on_frames(link, peer, frames)``; ``send`` never blocks.

    ``name`` labels the link in logs (``fc``, ``gcs1``, ...). Subclasses implement
    :meth:`start`, :meth:`send` and :meth:`close`.
    """

    endpoint: Endpoint

    def __init__(self, endpoint: Endpoint, name: str, on_frames: FrameCallback, *,
                 max_write_buffer: int = DEFAULT_MAX_WRITE_BUFFER) -> None:
        self.endpoint = endpoint
        self.name = name
        self.on_frames = on_frames
        self.max_write_buffer = max_write_buffer
        self.stats = LinkStats()
        self.state = "closed"
        self._closing = False

    @property
    def label(self) -> str:
        return f"{self.name} {self.endpoint}"

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port) of a listening link, else None."""
        return None

    @property
    def can_send(self) -> bool:
        """True when a send would reach a peer now."""
        return False

    def clock(self) -> float:
        """The link's time in seconds: monotonic host time (a tlog: the log's own time)."""
        return time.monotonic()

    async def start(self) -> None:
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        raise NotImplementedError

    async def close(self) -> None:
        self._closing = True
        self.state = "closed"

    def _deliver(self, peer: object, frames: list[Frame]) -> None:
        if frames:
            self.stats.rx_frames += len(frames)
            self.on_frames(self, peer, frames)

    def _count_sent(self, n_bytes: int, n_copies: int = 1) -> None:
        self.stats.tx_frames += n_copies
        self.stats.tx_bytes += n_bytes * n_copies


# ----------------------------------------------------------------- UDP
class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: _UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.link._datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable (nobody listening yet) and the like: counted, not fatal.
        self.link.stats.tx_errors += 1
        logger.debug("%s: %s", self.link.label, exc)

    def connection_lost(self, exc: Exception | None) -> None:
        if exc is not None:
            logger.debug("%s: socket closed: %s", self.link.label, exc)


class _UdpLink(Link):
    """Shared UDP machinery: one socket, one codec (datagrams are parsed one by one)."""

    def __init__(self, endpoint: UdpIn | UdpOut, name: str, on_frames: FrameCallback, **kw) -> None:
        super().__init__(endpoint, name, on_frames, **kw)
        self._transport: asyncio.DatagramTransport | None = None
        self._framer = _Framer(self.stats)

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        sock = self._transport.get_extra_info("socket")
        return sock.getsockname()[:2] if sock is not None else None

    def _grow_buffers(self) -> None:
        """A larger receive buffer than the system's default (~200 KB): a burst at 1 kHz must not
        overflow it while a recording is written. The kernel caps it at net.core.rmem_max."""
        sock = self._transport.get_extra_info("socket") if self._transport is not None else None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF)

    def _datagram(self, data: bytes, addr: tuple) -> None:
        s = self.stats
        s.rx_bytes += len(data)
        s.rx_datagrams += 1
        frames = self._framer.datagram(data)
        if frames:
            self._valid_from(addr)
            self._deliver(addr, frames)

    def _valid_from(self, addr: tuple) -> None:
        """A datagram with at least one valid frame came from ``addr``."""

    def _buffer_full(self) -> bool:
        t = self._transport
        return t is None or t.is_closing() or t.get_write_buffer_size() > self.max_write_buffer

    async def close(self) -> None:
        await super().close()
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class UdpInLink(_UdpLink):
    """``udpin``: bound socket; sends go to every peer that sent a valid frame recently."""

    def __init__(self, endpoint: UdpIn, name: str, on_frames: FrameCallback, **kw) -> None:
        super().__init__(endpoint, name, on_frames, **kw)
        self._peers: dict[tuple, float] = {}  # addr -> last time a valid frame came from it

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        try:
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self), local_addr=(ep.host, ep.port), reuse_port=False)
        except OSError as exc:
            raise TransportError(f"{self.label}: cannot listen: {exc.strerror or exc}") from exc
        self._grow_buffers()
        self.state = "listening"

    @property
    def peers(self) -> list[tuple]:
        return list(self._peers)

    @property
    def can_send(self) -> bool:
        return bool(self._peers) and self._transport is not None

    def _valid_from(self, addr: tuple) -> None:
        now = time.monotonic()
        peers = self._peers
        if addr not in peers:
            if len(peers) >= MAX_UDP_PEERS:
                oldest = min(peers, key=peers.__getitem__)
                del peers[oldest]
            logger.info("%s: peer %s:%d", self.label, addr[0], addr[1])
            self.stats.connects += 1
            self.state = "connected"
        peers[addr] = now

    def send(self, data: bytes) -> bool:
        peers = self._peers
        if not peers or self._buffer_full():
            self.stats.tx_dropped += 1
            return False
        if len(peers) > 1:
            limit = time.monotonic() - UDP_PEER_TIMEOUT_S
            for addr in [a for a, t in peers.items() if t < limit]:
                if len(peers) > 1:
                    del peers[addr]
        sendto = self._transport.sendto
        for addr in peers:
            sendto(data, addr)
        self._count_sent(len(data), len(peers))
        return True


class UdpOutLink(_UdpLink):
    """``udpout``/``udpbcast``: sends to a fixed address; reads replies from anywhere."""

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        try:
            infos = await loop.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM)
        except OSError as exc:
            raise TransportError(f"{self.label}: cannot resolve {ep.host}: {exc.strerror or exc}") from exc
        family, _, _, _, addr = infos[0]
        self._addr = addr
        try:
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self), family=family, allow_broadcast=ep.broadcast)
        except OSError as exc:
            raise TransportError(f"{self.label}: cannot open a socket: {exc.strerror or exc}") from exc
        self._grow_buffers()
        self.state = "sending"

    @property
    def can_send(self) -> bool:
        return self._transport is not None

    def send(self, data: bytes) -> bool:
        if self._buffer_full():
            self.stats.tx_dropped += 1
            return False
        self._transport.sendto(data, self._addr)
        self._count_sent(len(data))
        return True


# ----------------------------------------------------------------- streams (TCP, serial)
class _StreamProtocol(asyncio.Protocol):
    """One byte stream (a TCP connection or a serial port) of a link."""

    def __init__(self, link: _StreamLink) -> None:
        self.link = link
        self.framer = _Framer(link.stats)
        self.transport: asyncio.Transport | None = None
        self.lost = asyncio.get_running_loop().create_future()
        self.peer: object = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        with contextlib.suppress(OSError, AttributeError):
            sock = transport.get_extra_info("socket")
            if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                # Bound what the kernel queues for a slow peer (Linux autotunes it to ~4 MB, seconds of
                # telemetry): past this, our own bounded buffer fills and sends are dropped and counted.
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, TCP_SNDBUF)
        self.peer = transport.get_extra_info("peername") or self.link.endpoint
        self.link._connected(self)

    def data_received(self, data: bytes) -> None:
        self.link.stats.rx_bytes += len(data)
        frames = self.framer.stream(data)
        if frames:
            self.link._deliver(self.peer, frames)

    def eof_received(self) -> bool:
        return False  # close the transport

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._disconnected(self, exc)
        if not self.lost.done():
            self.lost.set_result(exc)

    def write(self, data: bytes) -> bool:
        t = self.transport
        if t is None or t.is_closing() or t.get_write_buffer_size() > self.link.max_write_buffer:
            return False
        t.write(data)
        return True


class _StreamLink(Link):
    """Links made of byte streams: zero or more connected :class:`_StreamProtocol`."""

    def __init__(self, endpoint: Endpoint, name: str, on_frames: FrameCallback, *,
                 backoff_initial_s: float = BACKOFF_INITIAL_S, backoff_max_s: float = BACKOFF_MAX_S,
                 **kw) -> None:
        super().__init__(endpoint, name, on_frames, **kw)
        self._conns: list[_StreamProtocol] = []
        self._task: asyncio.Task | None = None
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.connected_event = asyncio.Event()

    @property
    def can_send(self) -> bool:
        return bool(self._conns)

    def _connected(self, conn: _StreamProtocol) -> None:
        self._conns.append(conn)
        self.stats.connects += 1
        self.state = "connected"
        self.connected_event.set()

    def _disconnected(self, conn: _StreamProtocol, exc: Exception | None) -> None:
        if conn in self._conns:
            self._conns.remove(conn)
            self.stats.disconnects += 1
        if not self._conns:
            self.connected_event.clear()
            if not self._closing:
                self.state = "disconnected"
        if not self._closing:
            why = f": {exc}" if exc else ""
            logger.warning("%s: link lost%s", self.label, why)

    def send(self, data: bytes) -> bool:
        conns = self._conns
        if not conns:
            self.stats.tx_dropped += 1
            return False
        sent = 0
        for conn in conns:
            if conn.write(data):
                sent += 1
            else:
                self.stats.tx_dropped += 1
        self._count_sent(len(data), sent)
        return sent > 0

    async def close(self) -> None:
        await super().close()
        if self._task is not None:
            self._task.cancel()
            await asyncio.wait([self._task], timeout=2.0)
            self._task = None
        conns = list(self._conns)
        for conn in conns:
            if conn.transport is not None:
                conn.transport.close()  # flushes what is buffered, then reports connection_lost
        if conns:
            await asyncio.wait([conn.lost for conn in conns], timeout=1.0)
        self._conns.clear()

    async def _open(self) -> _StreamProtocol:
        raise NotImplementedError

    async def _reconnect_loop(self) -> None:
        """Open the stream; when it drops, reopen it with exponential backoff, until closed."""
        delay = self.backoff_initial_s
        failures = 0
        while not self._closing:
            self.state = "connecting"
            try:
                conn = await self._open()
            except (OSError, TransportError) as exc:
                failures += 1
                log = logger.warning if failures == 1 else logger.debug
                log("%s: cannot connect (%s); retrying in %.2g s", self.label, _reason(exc), delay)
                self.state = "disconnected"
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, self.backoff_max_s)
                continue
            if self._closing:
                if conn.transport is not None:
                    conn.transport.close()
                return
            logger.info("%s: connected%s", self.label, f" after {failures + 1} attempts" if failures else "")
            failures = 0
            delay = self.backoff_initial_s
            await asyncio.shield(conn.lost)  # close() waits on it too, for the last bytes to flush
            if not self._closing:
                await asyncio.sleep(delay)


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


class TcpClientLink(_StreamLink):
    """``tcp:HOST:PORT``: a TCP client that reconnects with backoff."""

    async def start(self) -> None:
        self._task = asyncio.create_task(self._reconnect_loop(), name=f"{self.name}-connect")

    async def _open(self) -> _StreamProtocol:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        async with asyncio.timeout(5.0):  # not wait_for: in 3.11 it can swallow a cancellation
            _, proto = await loop.create_connection(lambda: _StreamProtocol(self), ep.host, ep.port)
        return proto


class TcpServerLink(_StreamLink):
    """``tcpin:HOST:PORT``: a TCP server; every client is a peer."""

    def __init__(self, endpoint: TcpServer, name: str, on_frames: FrameCallback, **kw) -> None:
        super().__init__(endpoint, name, on_frames, **kw)
        self._server: asyncio.Server | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        try:
            self._server = await loop.create_server(lambda: _StreamProtocol(self), ep.host, ep.port)
        except OSError as exc:
            raise TransportError(f"{self.label}: cannot listen: {exc.strerror or exc}") from exc
        self.state = "listening"

    def _connected(self, conn: _StreamProtocol) -> None:
        super()._connected(conn)
        logger.info("%s: client %s", self.label, conn.peer)

    def _disconnected(self, conn: _StreamProtocol, exc: Exception | None) -> None:
        super()._disconnected(conn, exc)
        if not self._conns and not self._closing:
            self.state = "listening"

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._server is None or not self._server.sockets:
            return None
        return self._server.sockets[0].getsockname()[:2]

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        await super().close()
        if self._server is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None


class SerialLink(_StreamLink):
    """``DEVICE[,BAUD]``: a serial port (pyserial-asyncio-fast), reopened with backoff."""

    async def start(self) -> None:
        self._task = asyncio.create_task(self._reconnect_loop(), name=f"{self.name}-serial")

    async def _open(self) -> _StreamProtocol:
        import serial  # pyserial, a dependency of pyserial-asyncio-fast
        import serial_asyncio_fast

        loop = asyncio.get_running_loop()
        ep = self.endpoint
        try:
            _, proto = await serial_asyncio_fast.create_serial_connection(
                loop, lambda: _StreamProtocol(self), ep.device, baudrate=ep.baud)
        except serial.SerialException as exc:
            raise TransportError(str(exc)) from exc
        return proto


# ----------------------------------------------------------------- tlog playback
class TlogPlayerLink(Link):
    """A .tlog played at its recorded speed × ``speed`` (0: as fast as possible).

    Frames are delivered in record order with their original bytes; :meth:`clock` is the
    log's own time (the latest record's timestamp, s), so time-outs judged by it behave as
    they did when the log was recorded, whatever the speed. Sends are dropped (counted).
    """

    def __init__(self, endpoint: TlogFile, name: str, on_frames: FrameCallback, *, speed: float = 1.0,
                 **kw) -> None:
        super().__init__(endpoint, name, on_frames, **kw)
        if not speed >= 0.0:
            raise ConfigError(f"--speed must be >= 0, got {speed}")
        self.speed = speed
        self.finished = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._log_time_s = 0.0
        self._reader: TlogReader | None = None
        self.records = 0

    def clock(self) -> float:
        return self._log_time_s

    async def start(self) -> None:
        try:
            self._reader = TlogReader(self.endpoint.path, chunk_size=1 << 16)
        except InputError as exc:
            raise TransportError(f"{self.label}: {exc}") from exc
        self.state = "playing"
        self._task = asyncio.create_task(self._play(), name=f"{self.name}-play")

    async def _play(self) -> None:
        loop = asyncio.get_running_loop()
        t0_log: int | None = None
        t0_wall = loop.time()
        batch: list[Frame] = []
        batch_t = -1
        since_yield = 0
        try:
            for record in self._reader:
                if record.t_usec != batch_t and batch:
                    self._deliver(None, batch)
                    batch = []
                if record.t_usec != batch_t:
                    batch_t = record.t_usec
                    if t0_log is None:
                        t0_log = record.t_usec
                    self._log_time_s = record.t_usec * 1e-6
                    if self.speed > 0.0:
                        due = t0_wall + (record.t_usec - t0_log) * 1e-6 / self.speed
                        wait = due - loop.time()
                        if wait > 0.0005:
                            await asyncio.sleep(wait)
                            since_yield = 0
                    since_yield += 1
                    if since_yield >= 64:
                        since_yield = 0
                        await asyncio.sleep(0)
                    if self._closing:
                        return
                self.stats.rx_bytes += len(record.frame.buf) + 8
                self.records += 1
                batch.append(record.frame)
            if batch:
                self._deliver(None, batch)
        finally:
            if self._reader is not None:
                self.stats.bytes_skipped = self._reader.stats.bytes_skipped
                self.stats.bad_crc = self._reader.stats.bad_frames
            self.state = "finished"
            self.finished.set()

    def send(self, data: bytes) -> bool:
        self.stats.tx_dropped += 1
        return False

    async def close(self) -> None:
        await super().close()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None


def open_link(endpoint: Endpoint, name: str, on_frames: FrameCallback, *, speed: float = 1.0,
              backoff_initial_s: float = BACKOFF_INITIAL_S, backoff_max_s: float = BACKOFF_MAX_S,
              max_write_buffer: int = DEFAULT_MAX_WRITE_BUFFER) -> Link:
    """The :class:`Link` for an endpoint (not started: ``await link.start()``).

    ``speed`` applies to a played tlog, the backoff to links that reconnect (TCP, serial).
    """
    kw = {"max_write_buffer": max_write_buffer}
    backoff = {"backoff_initial_s": backoff_initial_s, "backoff_max_s": backoff_max_s}
    if isinstance(endpoint, UdpIn):
        return UdpInLink(endpoint, name, on_frames, **kw)
    if isinstance(endpoint, UdpOut):
        return UdpOutLink(endpoint, name, on_frames, **kw)
    if isinstance(endpoint, TcpClient):
        return TcpClientLink(endpoint, name, on_frames, **kw, **backoff)
    if isinstance(endpoint, TcpServer):
        return TcpServerLink(endpoint, name, on_frames, **kw)
    if isinstance(endpoint, SerialPort):
        return SerialLink(endpoint, name, on_frames, **kw, **backoff)
    if isinstance(endpoint, TlogFile):
        return TlogPlayerLink(endpoint, name, on_frames, speed=speed, **kw)
    raise ConfigError(f"unsupported endpoint {endpoint!r}")
