"""The polling event loop of ``serve --spin-ms``: same results as asyncio's, timers still fire,
and it sleeps once the sockets have been quiet for the spin time."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from bridge import cli
from bridge.live import spinloop


async def echo_round_trips(n: int) -> list[bytes]:
    """``n`` datagrams through a loopback UDP echo served by this loop."""
    loop = asyncio.get_running_loop()

    class Echo(asyncio.DatagramProtocol):
        def connection_made(self, transport) -> None:
            self.transport = transport

        def datagram_received(self, data, addr) -> None:
            self.transport.sendto(data, addr)

    transport, _ = await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.setblocking(False)
    got = []
    try:
        for k in range(n):
            await loop.sock_sendto(client, b"x%d" % k, ("127.0.0.1", port))
            got.append(await asyncio.wait_for(loop.sock_recv(client, 64), 2.0))
    finally:
        client.close()
        transport.close()
    return got


def test_datagrams_and_timers_as_with_asyncio() -> None:
    async def main() -> tuple[list[bytes], float]:
        start = time.monotonic()
        await asyncio.sleep(0.05)
        slept = time.monotonic() - start
        return await echo_round_trips(200), slept

    got, slept = spinloop.run(main(), spin_s=0.005)
    assert got == [b"x%d" % k for k in range(200)]
    assert 0.05 <= slept < 1.0


def test_it_sleeps_when_the_sockets_are_quiet() -> None:
    async def main() -> tuple[float, float]:
        await echo_round_trips(5)
        cpu0, wall0 = time.process_time(), time.monotonic()
        await asyncio.sleep(0.5)  # nothing arrives: after the spin time the selector blocks
        return time.process_time() - cpu0, time.monotonic() - wall0

    cpu, wall = spinloop.run(main(), spin_s=0.02)
    assert wall >= 0.5
    assert cpu < 0.25, f"spent {cpu:.3f} s of CPU in a 0.5 s quiet spell"


def test_it_polls_while_datagrams_keep_coming() -> None:
    """Within the spin time of the last event the loop never sleeps: CPU ≈ wall time."""
    async def main() -> float:
        loop = asyncio.get_running_loop()
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        a.setblocking(False)
        b.setblocking(False)
        loop.add_reader(b.fileno(), b.recv, 64)
        cpu0 = time.process_time()
        for _ in range(40):  # a datagram every 5 ms for 0.2 s, spin time 50 ms
            a.send(b"x")
            await asyncio.sleep(0.005)
        loop.remove_reader(b.fileno())
        a.close()
        b.close()
        return time.process_time() - cpu0

    assert spinloop.run(main(), spin_s=0.05) > 0.1


def test_spin_ms_out_of_range_is_a_one_line_error(capsys) -> None:
    assert cli.main(["serve", "--fc", "udpin:127.0.0.1:0", "--spin-ms", "-1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--spin-ms" in err


def test_negative_spin_rejected() -> None:
    with pytest.raises(ValueError):
        spinloop.SpinningSelector(-1.0)
