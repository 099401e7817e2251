"""The whole chain without hardware: ``mavatt sim --out`` → ``serve`` → a ground station (and MAVProxy)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.util
import math
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import sim, sim_live, simulation
from bridge.transports import UdpIn
from estimator import quaternion as quat
from tests.bridge.test_serve_peers import UdpPeer, run, start_service, wait_until


def sim_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    return parser.parse_args(list(argv))


def live_sim(*argv: str) -> sim_live.LiveVehicle:
    args = sim_args("--out", "udpout:127.0.0.1:9", *argv)
    motion = sim.motion_for(args)
    meas = simulation.measure(motion, simulation.ImuErrorModel.mpu9250(), args.seed)
    return sim.live_vehicle(args, motion, meas)


def test_sim_out_and_o_are_exclusive_and_the_tlog_mode_is_unchanged() -> None:
    with pytest.raises(SystemExit):
        sim_args("--out", "udpout:127.0.0.1:14550", "-o", "x.tlog")
    with pytest.raises(SystemExit):
        sim_args()
    assert sim_args("-o", "x.tlog").out is None


def test_live_vehicle_answers_stream_requests_like_ardupilot() -> None:
    v = live_sim("--scenario", "stationary", "--duration", "2", "--rate-hz", "200", "--stream-hz", "4")
    sent = [m.get_type() for k in range(400) for m in v.sample(k)]
    assert 7 <= sent.count("RAW_IMU") <= 9  # 4 Hz of a 200 Hz sensor over 2 s
    assert sent.count("HIL_STATE_QUATERNION") == sent.count("RAW_IMU") and 19 <= sent.count("ATTITUDE") <= 21
    smi = mav.MAVLink_command_long_message(1, 1, 511, 0, 27, 10_000, 0, 0, 0, 0, 0)
    ack = v.handle(smi)
    assert ack[0].result == mav.MAV_RESULT_ACCEPTED and (ack[0].target_system, ack[0].target_component) == (0, 0)
    v2 = live_sim("--scenario", "stationary", "--duration", "2", "--rate-hz", "200")
    v2.handle(smi)
    imu = [m for k in range(400) for m in v2.sample(k) if m.get_type() == "RAW_IMU"]
    assert len(imu) == 200  # 100 Hz
    highres = mav.MAVLink_command_long_message(1, 1, 511, 0, 105, 10_000, 0, 0, 0, 0, 0)
    assert v.handle(highres)[0].result == mav.MAV_RESULT_FAILED  # it sends RAW_IMU, not HIGHRES_IMU
    rds = mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_RAW_SENSORS, 50, 1)
    assert v.handle(rds) == [] and v.imu_interval_us == pytest.approx(20_000)
    param = v.handle(mav.MAVLink_param_request_read_message(1, 1, b"COMPASS_DEC", -1))
    assert param[0].param_id == "COMPASS_DEC" and param[0].param_value == pytest.approx(math.radians(12.797), abs=1e-4)
    other = mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert v.handle(other)[0].result == mav.MAV_RESULT_UNSUPPORTED
    assert v.handle(mav.MAVLink_command_long_message(5, 1, 511, 0, 27, 1, 0, 0, 0, 0, 0)) == []  # not for it


def test_sim_live_through_serve_raises_the_imu_rate_and_estimates_the_attitude() -> None:
    vehicle = live_sim("--scenario", "stationary", "--duration", "6", "--rate-hz", "200", "--stream-hz", "4",
                       "--attitude-deg", "10", "-5", "30")

    async def main() -> None:
        service, _, gcs = await start_service()
        port = service.fc.local_address[1]
        task = asyncio.create_task(sim_live.run_live(f"udpout:127.0.0.1:{port}", vehicle))
        aq = await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.get_srcComponent() == 200,
                                count=250, timeout=8)
        planner = service.vehicles[1].planner
        assert planner.source.name == "raw_imu" and planner.measured_hz > 80  # raised from 4 Hz to 100
        gcs.remote = service.gcs[0].local_address  # a QGroundControl-like request for raw sensors at 2 Hz
        gcs.send(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_RAW_SENSORS, 2, 1))
        await asyncio.sleep(1.0)
        assert vehicle.imu_interval_us == pytest.approx(10_000)  # re-asserted right after it
        stats = await asyncio.wait_for(task, 10)
        await service.close()
        assert stats.requests >= 3
        q_true = quat.from_euler(*np.radians([10.0, -5.0, 30.0]))
        q = np.array([aq[-1].q1, aq[-1].q2, aq[-1].q3, aq[-1].q4])
        # The estimate while aligning at rest, against the truth: within 2° (MPU-9250 errors, magnetic yaw
        # with the declination from COMPASS_DEC).
        assert float(np.degrees(quat.angle_between(q, q_true))) < 2.0

    run(main(), timeout=30)


@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed")
def test_mavproxy_as_a_real_ground_station() -> None:
    """MAVProxy, headless, connects to serve as its master and forwards to a pymavlink listener."""
    vehicle_sim = live_sim("--scenario", "stationary", "--duration", "12", "--rate-hz", "100", "--stream-hz", "4")

    async def main() -> None:
        listener = await UdpPeer.open(name="behind-mavproxy")
        service, _, _ = await start_service(gcs=(UdpIn("127.0.0.1", 0),))
        gcs_port = service.gcs[0].local_address[1]
        fc_port = service.fc.local_address[1]
        proc = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{gcs_port}",
             f"--out=udpout:127.0.0.1:{listener.port}", "--daemon", "--non-interactive", "--no-state",
             "--default-modules=", "--streamrate=4"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        task = asyncio.create_task(sim_live.run_live(f"udpout:127.0.0.1:{fc_port}", vehicle_sim))
        try:
            aq = await listener.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION"
                                         and m.get_srcComponent() == 200, count=100, timeout=20)
            assert all(m.get_srcSystem() == 1 for m in aq)
            # MAVProxy asked for all streams at 4 Hz (REQUEST_DATA_STREAM): serve forwarded it and put the IMU back.
            await wait_until(lambda: service.vehicles[1].planner.reasserts >= 1, timeout=15)
            await asyncio.sleep(0.5)
            assert vehicle_sim.imu_interval_us == pytest.approx(10_000)
            assert service.router.stats.forwarded_up > 0
            assert listener.of("RAW_IMU", 1, 1)  # the vehicle's own frames came through MAVProxy too
        finally:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5)
            if proc.poll() is None:
                proc.kill()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            await service.close()

    run(main(), timeout=60)
