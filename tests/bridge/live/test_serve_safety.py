"""``serve`` safety and links: a stale vehicle, --replace-attitude as a ground station sees it, reconnection."""

from __future__ import annotations

import asyncio
import logging
import re

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.live.transports import TcpClient
from tests.bridge.live.test_serve_peers import (
    Autopilot,
    attitude_quaternion_q,
    heartbeats,
    raw_imu_messages,
    run,
    start_service,
    tcp_server,
    wait_until,
)


def test_silent_under_a_stale_vehicles_id_then_resumes(caplog: pytest.LogCaptureFixture) -> None:
    msgs = raw_imu_messages(700, rate_hz=100.0)

    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        ap = Autopilot(vehicle)
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        beating = asyncio.create_task(heartbeats(ap, stop, 0.2))
        await wait_until(lambda: service.router.live(1))
        marks: dict[str, float] = {}

        sent_at: dict[int, float] = {}

        async def imu(first: int, last: int) -> None:
            for m in msgs[first:last]:
                sent_at[m.time_usec // 1000] = loop.time()
                ap.send(m)
                await asyncio.sleep(0.01)

        await imu(0, 100)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", count=100)
        stop.set()
        await beating
        marks["last_hb"] = loop.time()
        n_hb_before = len(gcs.of("HEARTBEAT", 1, 200))
        await imu(100, 500)  # 4 s of IMU without HEARTBEAT (a vehicle whose autopilot hangs)
        marks["resume"] = loop.time()
        n_silent_window = len(gcs.received)
        n_hb_at_resume = len(gcs.of("HEARTBEAT", 1, 200))
        stop.clear()
        beating = asyncio.create_task(heartbeats(ap, stop, 0.2))
        await imu(500, 700)
        stop.set()
        await beating
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.time_boot_ms
                           == msgs[699].time_usec // 1000)
        ours = [(m.time_boot_ms, m) for m in gcs.of("ATTITUDE_QUATERNION", 1, 200)]
        t_silent = {m.time_usec // 1000 for m in msgs[100:500]}
        # Up to 3 s after the last HEARTBEAT we still send; after that nothing until it is back.
        after_hb = [sent_at[t] - marks["last_hb"] for t, _ in ours if t in t_silent]
        # checked every 50 ms; on a busy machine the event loop runs that check (and the samples)
        # late by up to a few hundred ms, which the bounds allow
        assert 2.5 < max(after_hb) <= 3.0 + 0.5
        assert max(sent_at.values()) > marks["last_hb"] + 3.5  # and samples kept coming meanwhile
        assert n_hb_at_resume - n_hb_before <= 4  # at most ~3 of our 1 Hz heartbeats while it was going stale
        assert len(gcs.of("HEARTBEAT", 1, 200)) > n_hb_at_resume  # and ours again after it returned
        assert n_silent_window > 0
        assert [t for t, _ in ours if t >= msgs[500].time_usec // 1000]  # resumed
        st = service.vehicles[1].stats
        surely_stale = sum(1 for t in t_silent if marks["last_hb"] + 3.5 < sent_at[t] < marks["resume"])
        assert st.suppressed >= surely_stale > 0
        await service.close()

    with caplog.at_level(logging.INFO, logger="bridge.live.serve"):
        run(main(), timeout=40)
    text = caplog.text
    # 3.0 s, reported by the 50 ms check; later by as much as a busy machine delays it (as above)
    assert re.search(r"no HEARTBEAT for 3\.[0-5] s: silent under its system id", text), text
    assert "HEARTBEAT back after" in text and "resuming" in text


def test_replace_attitude_keeps_the_autopilots_sequence_whole() -> None:
    msgs = raw_imu_messages(400, rate_hz=100.0)

    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu", replace_attitude=True)
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await wait_until(lambda: service.router.live(1))
        # The autopilot's own sequence: one counter over everything it sends, as ArduPilot does.
        sent = 1
        sent_attitudes = 0
        for k, m in enumerate(msgs):
            if k % 50 == 0:
                ap.heartbeat()
                sent += 1
            ap.send(m)
            sent += 1
            if k % 4 == 0:  # ATTITUDE at 25 Hz, ATTITUDE_QUATERNION too (as PX4 sends)
                t_ms = m.time_usec // 1000
                ap.send(mav.MAVLink_attitude_message(t_ms, 0.5, 0.5, 0.5, 0, 0, 0))
                ap.send(mav.MAVLink_attitude_quaternion_message(t_ms, 0.5, 0.5, 0.5, 0.5, 0, 0, 0, [0, 0, 0, 0]))
                sent += 2
                sent_attitudes += 2
            if k % 10 == 9:
                await asyncio.sleep(0.002)
        await gcs.wait_for(lambda m: (m.get_srcSystem(), m.get_srcComponent()) == (1, 1) and m.get_type()
                           != "COMMAND_ACK", count=sent)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.get_srcComponent() == 200,
                           count=400)
        # What a ground station sees from (1, 1): a sequence without a gap or a repeat ...
        comp1 = [m for m in gcs.received if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]
        seqs = [m.get_seq() for m in comp1]
        lost = sum(((b - a - 1) & 0xFF) for a, b in zip(seqs, seqs[1:], strict=False))
        assert lost == 0 and len(seqs) == len(set(zip(seqs, range(len(seqs)), strict=True)))
        assert all(((b - a) & 0xFF) == 1 for a, b in zip(seqs, seqs[1:], strict=False))
        # ... in which every attitude is ours (from the latest estimate), none the vehicle's 0.5s.
        att = [m for m in comp1 if m.get_type() == "ATTITUDE"]
        aq = [m for m in comp1 if m.get_type() == "ATTITUDE_QUATERNION"]
        assert len(att) + len(aq) == sent_attitudes and att and aq
        assert all(abs(m.roll - 0.5) > 1e-3 for m in att)
        assert all(abs(m.q1 - 0.5) > 1e-3 for m in aq)
        ours_200 = {m.time_boot_ms: attitude_quaternion_q(m) for m in gcs.of("ATTITUDE_QUATERNION", 1, 200)}
        for m in aq:
            assert np.allclose(attitude_quaternion_q(m), ours_200[m.time_boot_ms], atol=1e-7)
        assert len(ours_200) == 400  # and the full-rate stream stays under our component
        await service.close()

    run(main())


def test_reconnects_after_the_vehicles_tcp_server_restarts() -> None:
    msgs = raw_imu_messages(200)

    async def main() -> None:
        server, peers = await tcp_server()
        port = server.sockets[0].getsockname()[1]
        service, _, gcs = await start_service(imu="raw_imu", fc=TcpClient("127.0.0.1", port),
                                              backoff_initial_s=0.05, backoff_max_s=0.2)
        await wait_until(lambda: peers)
        ap = Autopilot(peers[0])
        ap.heartbeat()
        for m in msgs[:100]:
            ap.send(m)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", count=100)
        server.close()
        peers[0].close()  # the simulator restarts: its server goes away ...
        await server.wait_closed()
        await wait_until(lambda: not service.fc.can_send)
        await asyncio.sleep(0.4)
        server, peers = await tcp_server(port)  # ... and comes back on the same port
        await wait_until(lambda: peers and service.fc.can_send)
        ap = Autopilot(peers[0])
        ap.heartbeat()
        for m in msgs[100:]:
            ap.send(m)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", count=200)
        smi = await peers[0].wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 511)
        assert smi  # and the IMU is asked for again on the new connection
        assert service.fc.stats.connects == 2
        await service.close()
        server.close()

    run(main())
