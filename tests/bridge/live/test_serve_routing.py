"""``serve`` over real loopback sockets: vehicle peer → serve → ground-station peers, and back.

Peers pack and parse with pymavlink (tests/bridge/live/test_serve_peers.py); serve runs in
process on the same event loop, every port chosen by the system (port 0).
"""

from __future__ import annotations

import asyncio
import random
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.live.transports import TcpClient, TcpServer, UdpIn, UdpOut
from bridge.logs import imu_messages
from bridge.logs.contents import AUTOPILOT_ARDUPILOT
from bridge.logs.delays import sensor_delays
from estimator import latency
from estimator.attitude import EstimatorParams, estimate_batch
from tests.bridge.live.test_serve_peers import (
    Autopilot,
    TcpPeer,
    UdpPeer,
    attitude_quaternion_q,
    heartbeat,
    raw_imu_messages,
    run,
    start_service,
    wait_until,
)

RAW = imu_messages.BY_NAME["raw_imu"]


def batch_estimate(msgs: list[mav.MAVLink_message]) -> np.ndarray:
    """What replay computes for these RAW_IMU messages of an ArduPilot quadrotor (one run, no
    calibration, mag used, carried forward over the default low-pass's delay less half the
    stream's interval)."""
    rows = [imu_messages.sample_row(m, RAW) for m in msgs]
    stream = imu_messages.RawStream(1, RAW, [r[0] for r in rows], [r[1] for r in rows], list(range(len(rows))))
    s = imu_messages.to_si(stream)
    res = estimate_batch(s.t_usec, s.gyro_rad_s, s.accel_m_s2, s.mag_gauss, EstimatorParams())
    interval_s = float(np.median(np.diff(s.t_usec))) * 1e-6
    delay = sensor_delays(None, None, {}, {1: (AUTOPILOT_ARDUPILOT, mav.MAV_TYPE_QUADROTOR)}, 1, interval_s)
    assert delay.gyro_s > 0.0
    return latency.advance(res.q_nb, res.rate_rad_s, delay.gyro_s)


async def stream_imu(ap: Autopilot, msgs: list, every: int = 20, pause_s: float = 0.001) -> list[bytes]:
    """Send the IMU messages (a HEARTBEAT before every ``every``-th); pause a little now and then."""
    sent = []
    for k, m in enumerate(msgs):
        if k % every == 0:
            sent.append(ap.heartbeat())
        sent.append(ap.send(m))
        if k % 10 == 9:
            await asyncio.sleep(pause_s)
    return sent


def test_vehicle_frames_reach_the_ground_station_unchanged_with_our_attitude_added() -> None:
    msgs = raw_imu_messages(300)

    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        ap = Autopilot(vehicle)
        sent = [ap.heartbeat()]
        await wait_until(lambda: service.router.live(1))
        # A signed frame (MAVLink 2 signing, as a vehicle with a key sends) and a v1 frame.
        signer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        signer.signing.secret_key = bytes(range(32))
        signer.signing.link_id = 3
        signer.signing.timestamp = 1_000_000
        signer.signing.sign_outgoing = True
        signed = bytes(mav.MAVLink_sys_status_message(*[0] * 13).pack(signer))
        assert signed[2] & 1 and len(signed) > 13 + 12
        vehicle.send_bytes(signed)
        sent.append(signed)
        v1 = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        sent.append(vehicle.pack(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3)))
        sent.append(bytes(mav.MAVLink_system_time_message(123, 456).pack(v1, force_mavlink1=True)))
        vehicle.send_bytes(sent[-2])
        vehicle.send_bytes(sent[-1])
        sent += await stream_imu(ap, msgs)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE", count=300)
        await gcs.wait_for(lambda m: m.get_type() == "RAW_IMU", count=300)
        from_vehicle = [r for r, m in zip(gcs.raw, gcs.received, strict=True) if m.get_srcComponent() == 1]
        acks = [d for d in vehicle.sent if d not in sent]  # the vehicle's answers to our requests
        assert acks and [d for d in from_vehicle if d not in acks] == sent  # in order, byte for byte
        assert set(acks) <= set(from_vehicle)  # its COMMAND_ACKs to us too: no gap in its sequence

        aq = gcs.of("ATTITUDE_QUATERNION", 1, 200)
        att = gcs.of("ATTITUDE", 1, 200)
        assert len(aq) == len(att) == 300
        assert [m.time_boot_ms for m in aq] == [m.time_usec // 1000 for m in msgs]
        q = np.array([attitude_quaternion_q(m) for m in aq])
        assert np.abs(q - batch_estimate(msgs)).max() < 1e-6  # replay's numbers
        assert max(abs(a.roll) for a in att) > 0.4  # the turn shows (−30° about x)
        # ours at 1 Hz once the vehicle is live: the stream may take less than the first second
        ours_hb = await gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT"
                                     and (m.get_srcSystem(), m.get_srcComponent()) == (1, 200))
        assert ours_hb and ours_hb[0].type == mav.MAV_TYPE_IMU and ours_hb[0].autopilot == mav.MAV_AUTOPILOT_INVALID

        # Uplink: the ground station's frames reach the vehicle unchanged.
        gcs.remote = service.gcs[0].local_address
        up = [gcs.send(heartbeat(mav.MAV_AUTOPILOT_INVALID, mav.MAV_TYPE_GCS)),
              gcs.send(mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))]
        await vehicle.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 400)
        assert [r for r, m in zip(vehicle.raw, vehicle.received, strict=True) if m.get_srcSystem() == 255] == up
        # Our own request for the IMU came first, from our component.
        smi = [m for m in vehicle.of("COMMAND_LONG", 1, 200) if m.command == 511]
        assert smi and smi[0].param1 == 27 and smi[0].param2 == 10_000
        await service.close()
        assert service.vehicles[1].stats.emitted == 300

    run(main())


def test_several_ground_stations_and_vehicles_each_with_its_own_estimator() -> None:
    msgs1 = raw_imu_messages(200, seed=1)
    msgs2 = raw_imu_messages(200, seed=2)

    async def main() -> None:
        gcs_a = await UdpPeer.open(name="gcs_a")
        gcs_b = await UdpPeer.open(name="gcs_b")
        service, vehicle, _ = await start_service(
            imu="raw_imu", gcs=(UdpOut("127.0.0.1", gcs_a.port), UdpOut("127.0.0.1", gcs_b.port),
                                TcpServer("127.0.0.1", 0)))
        gcs_c = await TcpPeer.connect(service.gcs[2].local_address[1], name="gcs_c", sysid=254)
        await wait_until(lambda: service.gcs[2].can_send)
        ap1, ap2 = Autopilot(vehicle, sysid=1), Autopilot(vehicle, sysid=2)
        ap1.heartbeat()
        ap2.heartbeat()
        await wait_until(lambda: service.router.live(1) and service.router.live(2))
        for k in range(200):
            if k % 20 == 0:
                ap1.heartbeat()
                ap2.heartbeat()
            ap1.send(msgs1[k])
            ap2.send(msgs2[k])
            if k % 10 == 9:
                await asyncio.sleep(0.002)
        for peer in (gcs_a, gcs_b, gcs_c):
            for sysid, msgs in ((1, msgs1), (2, msgs2)):
                aq = await peer.wait_for(lambda m, s=sysid: m.get_type() == "ATTITUDE_QUATERNION"
                                         and m.get_srcSystem() == s, count=200)
                q = np.array([attitude_quaternion_q(m) for m in aq])
                assert np.abs(q - batch_estimate(msgs)).max() < 1e-6, (peer.name, sysid)
        # Every ground station's uplink reaches the vehicle; nothing goes from one ground station to another.
        gcs_a.remote = service.gcs[0].local_address
        gcs_b.remote = service.gcs[1].local_address
        for peer, sysid in ((gcs_a, 250), (gcs_b, 251), (gcs_c, 254)):
            peer.send(heartbeat(mav.MAV_AUTOPILOT_INVALID, mav.MAV_TYPE_GCS), sysid, 190)
        await vehicle.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() >= 250, count=3)
        await asyncio.sleep(0.05)
        for peer in (gcs_a, gcs_b, gcs_c):
            assert not [m for m in peer.received if m.get_srcSystem() >= 250]
        await service.close()

    run(main())


def test_no_uplink_keeps_the_ground_stations_out_but_still_requests_the_imu() -> None:
    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu", uplink=False)
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await vehicle.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 511)
        gcs.remote = service.gcs[0].local_address
        gcs.send(heartbeat(mav.MAV_AUTOPILOT_INVALID, mav.MAV_TYPE_GCS))
        gcs.send(mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        await wait_until(lambda: service.router.stats.dropped_uplink == 2)
        assert not [m for m in vehicle.received if m.get_srcSystem() == 255]
        await service.close()

    run(main())


def test_garbage_and_hostile_datagrams_never_stall_it_and_every_valid_frame_is_routed() -> None:
    rng = random.Random(7)
    msgs = raw_imu_messages(200)

    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        ap = Autopilot(vehicle)
        good: list[bytes] = [ap.heartbeat()]
        await wait_until(lambda: service.router.live(1))
        hostile_gcs = await UdpPeer.open(service.gcs[0].local_address, name="hostile")
        valid_hb = vehicle.pack(heartbeat())
        for k, m in enumerate(msgs):
            frame = vehicle.pack(m)
            kind = k % 8
            if kind == 0:
                vehicle.send_bytes(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
            elif kind == 1:
                vehicle.send_bytes(b"\xfd\xff\x00\x00\x00\x01\x01\x1b\x00\x00" + bytes(40))  # length runs over
            elif kind == 2:
                bad = bytearray(frame)
                bad[-1] ^= 0xFF  # bad CRC
                vehicle.send_bytes(bytes(bad))
            elif kind == 3:
                vehicle.send_bytes(frame[: len(frame) // 2])  # truncated
            elif kind == 4:
                vehicle.send_bytes(bytes(65000))  # a large datagram of zeros
            elif kind == 5:
                vehicle.send_bytes(b"\xfe\xfd" * 200)  # start bytes only
            hostile_gcs.send_bytes(bytes(rng.getrandbits(8) for _ in range(200)) + b"\xfd\x30")
            # A valid frame behind a false start in the same datagram, and one alone.
            vehicle.send_bytes(b"\xfd\x20\x00" + frame)
            good.append(frame)
            if k % 25 == 0:
                vehicle.send_bytes(valid_hb)
                good.append(valid_hb)
            if k % 10 == 9:
                await asyncio.sleep(0.002)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", count=200)
        await gcs.wait_for(lambda m: m.get_srcComponent() == 1 and m.get_type() != "COMMAND_ACK", count=len(good))
        assert [r for r, m in zip(gcs.raw, gcs.received, strict=True)
                if m.get_srcComponent() == 1 and m.get_type() != "COMMAND_ACK"] == good
        c = service.counters()
        assert c["fc_bytes_skipped"] > 65000 * 25 and c["gcs_bytes_skipped"] >= 200 * 200
        assert service.router.stats.forwarded_up == 0  # the hostile ground station sent no valid frame
        await service.close()

    run(main(), timeout=60)


def test_a_ground_station_that_never_reads_does_not_delay_the_others() -> None:
    msgs = raw_imu_messages(400)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # accepted sockets inherit it
        listener.bind(("127.0.0.1", 0))
        stuck: list[asyncio.Transport] = []

        class NeverReads(asyncio.Protocol):
            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                transport.pause_reading()
                stuck.append(transport)

        server = await loop.create_server(NeverReads, sock=listener)
        fast = await UdpPeer.open(name="fast")
        service, vehicle, _ = await start_service(
            imu="raw_imu", gcs=(TcpClient("127.0.0.1", listener.getsockname()[1]), UdpOut("127.0.0.1", fast.port)),
            max_write_buffer=16 * 1024)
        await wait_until(lambda: stuck and service.gcs[0].can_send)
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await wait_until(lambda: service.router.live(1))
        blob = vehicle.pack(mav.MAVLink_file_transfer_protocol_message(0, 0, 0, list(range(1, 252))))
        assert len(blob) == 266  # 254-byte payload, not trimmed
        sent_at: dict[int, float] = {}
        delays: list[float] = []
        fast.on_message(lambda m: delays.append(time.perf_counter() - sent_at[m.time_usec])
                        if m.get_type() == "RAW_IMU" else None)
        for m in msgs:
            for _ in range(4):
                vehicle.send_bytes(blob)  # 450 KB in all: more than the stuck station's buffers hold
            sent_at[m.time_usec] = time.perf_counter()
            ap.send(m)
            await asyncio.sleep(0.001)
        await fast.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", count=400)
        # Blocked behind the stuck station, the fast one would see nothing once the stuck buffers
        # filled (the stuck station never reads: messages lost, or delays as long as the test).
        # Bounds that a busy machine's scheduling (median 0.06 s, max 0.13 s seen with both cores
        # loaded by other work) does not reach; the latency itself is bench/serve_latency.py's.
        assert len(delays) == 400, len(delays)
        assert float(np.median(delays)) < 0.5 and max(delays) < 2.0, np.percentile(delays, [50, 99, 100])
        assert service.counters()["out_dropped"] > 0  # the stuck one's queue filled: its sends dropped, counted
        assert service.gcs[0].stats.tx_dropped > 0 and service.gcs[1].stats.tx_dropped == 0
        await service.close()
        server.close()

    run(main(), timeout=60)


def test_a_ground_stations_low_stream_request_is_followed_by_ours() -> None:
    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        ap = Autopilot(vehicle)
        ap.heartbeat()

        def imu_smi(m: mav.MAVLink_message) -> bool:
            return m.get_type() == "COMMAND_LONG" and m.command == 511 and m.param1 == 27

        await vehicle.wait_for(imu_smi)
        # the rest of the first burst: the receiver's streams, the declination parameters
        await vehicle.wait_for(lambda m: m.get_type() == "PARAM_REQUEST_READ", count=4)
        gcs.remote = service.gcs[0].local_address
        n_before = len(vehicle.received)
        gcs.send(mav.MAVLink_request_data_stream_message(1, 1, 1, 2, 1))  # QGroundControl: raw sensors at 2 Hz
        await vehicle.wait_for(imu_smi, count=2)
        later = [m for m in vehicle.received[n_before:] if m.get_type() != "PARAM_REQUEST_READ"]  # the delays'
        tail = [(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in later]
        assert tail[:2] == [("REQUEST_DATA_STREAM", 255, 190), ("COMMAND_LONG", 1, 200)]
        smi = later[1]
        assert (smi.param1, smi.param2, smi.target_system, smi.target_component) == (27, 10_000, 1, 1)
        gcs.send(mav.MAVLink_request_data_stream_message(1, 1, 1, 200, 1))  # raising it: left alone
        await vehicle.wait_for(lambda m: m.get_type() == "REQUEST_DATA_STREAM" and m.req_message_rate == 200)
        await asyncio.sleep(0.1)
        assert len([m for m in vehicle.of("COMMAND_LONG", 1, 200) if imu_smi(m)]) == 2
        await service.close()

    run(main())


@pytest.mark.parametrize("imu, refused, expect", [
    ("raw_imu", mav.MAV_RESULT_UNSUPPORTED, "REQUEST_DATA_STREAM"),
    ("auto", mav.MAV_RESULT_FAILED, "RAW_IMU"),
])
def test_refused_requests_fall_back(imu: str, refused: int, expect: str) -> None:
    async def main() -> None:
        service, vehicle, gcs = await start_service(imu=imu)
        ap = Autopilot(vehicle, smi_result=refused)
        ap.heartbeat()
        if expect == "REQUEST_DATA_STREAM":
            rds = await vehicle.wait_for(lambda m: m.get_type() == "REQUEST_DATA_STREAM" and m.get_srcComponent()
                                         == 200 and m.req_stream_id == 1)
            assert (rds[0].req_stream_id, rds[0].req_message_rate, rds[0].start_stop) == (1, 100, 1)
        else:
            smi = await vehicle.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 511
                                         and m.param1 in (105, 27), count=2)
            assert [m.param1 for m in smi] == [105, 27]  # HIGHRES_IMU refused, then RAW_IMU, at once
            assert service.vehicles[1].planner.source.name == "raw_imu"
        # The receiver's requests were refused as well, each ACK taken for its own request: their streams.
        gnss = await vehicle.wait_for(lambda m: m.get_type() == "REQUEST_DATA_STREAM" and m.get_srcComponent() == 200
                                      and m.req_stream_id in (2, 12), count=2)
        assert sorted((m.req_stream_id, m.req_message_rate) for m in gnss) == [(2, 5), (12, 1)]
        await service.close()

    run(main())


def test_a_command_to_our_component_is_answered_not_forwarded() -> None:
    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        Autopilot(vehicle).heartbeat()
        await wait_until(lambda: service.router.live(1))
        gcs.remote = service.gcs[0].local_address
        gcs.send(mav.MAVLink_command_long_message(1, 200, 512, 0, 148, 0, 0, 0, 0, 0, 0))
        ack = await gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcComponent() == 200)
        assert (ack[0].get_srcSystem(), ack[0].get_srcComponent(), ack[0].command, ack[0].result) == (
            1, 200, 512, mav.MAV_RESULT_UNSUPPORTED)
        assert (ack[0].target_system, ack[0].target_component) == (255, 190)
        await asyncio.sleep(0.05)
        assert not [m for m in vehicle.received if m.get_srcSystem() == 255]
        await service.close()

    run(main())


def test_a_gcs_on_udpin_gets_traffic_once_it_has_spoken() -> None:
    async def main() -> None:
        service, vehicle, _ = await start_service(imu="raw_imu", gcs=(UdpIn("127.0.0.1", 0),))
        ap = Autopilot(vehicle)
        gcs = await UdpPeer.open(service.gcs[0].local_address, name="gcs")
        ap.heartbeat()
        await wait_until(lambda: service.router.live(1))
        assert not gcs.received
        gcs.send(heartbeat(mav.MAV_AUTOPILOT_INVALID, mav.MAV_TYPE_GCS))
        await wait_until(lambda: service.gcs[0].can_send)
        ap.heartbeat()
        await gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1)
        await service.close()

    run(main())


def test_out_rate_thins_our_attitude_by_sample_time() -> None:
    msgs = raw_imu_messages(300)

    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu", out_rate_hz=20.0)
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await wait_until(lambda: service.router.live(1))
        await stream_imu(ap, msgs)
        await gcs.wait_for(lambda m: m.get_type() == "RAW_IMU", count=300)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE" and m.get_srcComponent() == 200, count=60)
        times = [m.time_boot_ms for m in gcs.of("ATTITUDE_QUATERNION", 1, 200)]
        assert len(times) == 60 and set(np.diff(times)) == {50}  # every 5th sample of 100 Hz
        await service.close()

    run(main())
