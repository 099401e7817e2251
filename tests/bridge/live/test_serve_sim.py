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

from bridge.live.transports import UdpIn
from bridge.sim import command as sim
from bridge.sim import live as sim_live
from bridge.sim import simulation
from estimator import quaternion as quat
from tests.bridge.live.test_serve_peers import UdpPeer, run, start_service, wait_until


def sim_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    return parser.parse_args(list(argv))


def live_sim(*argv: str, gnss: bool = False) -> sim_live.LiveVehicle:
    """The live vehicle of ``mavatt sim --out ... ARGV``; with its receiver (as ``run`` makes it) if ``gnss``."""
    args = sim_args("--out", "udpout:127.0.0.1:9", *argv)
    motion = sim.motion_for(args)
    meas = simulation.measure(motion, simulation.ImuErrorModel.mpu9250(), args.seed)
    return sim.live_vehicle(args, motion, meas, sim.gnss_for(args, motion) if gnss else None)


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
    assert param[0].param_id == "COMPASS_DEC"
    assert param[0].param_value == pytest.approx(math.radians(simulation.earth_field_at().declination_deg), abs=1e-6)
    other = mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert v.handle(other)[0].result == mav.MAV_RESULT_UNSUPPORTED
    assert v.handle(mav.MAVLink_command_long_message(5, 1, 511, 0, 27, 1, 0, 0, 0, 0, 0)) == []  # not for it


def sent_types(v: sim_live.LiveVehicle, samples: range) -> list[object]:
    return [m for k in samples for m in v.sample(k)]


def test_live_vehicle_sends_each_fix_when_it_arrives_and_system_time() -> None:
    v = live_sim("--scenario", "flight", "--duration", "30", "--circle-s", "0", "--rate-hz", "100", gnss=True)
    assert v.gnss is not None
    out, sent_at = [], []
    for k in range(len(v.t_usec)):
        for m in v.sample(k):
            out.append(m)
            if m.get_type() == "GPS_RAW_INT":
                sent_at.append(v.t_usec[k])
    gps = [m for m in out if m.get_type() == "GPS_RAW_INT"]
    assert abs(len(gps) - 150) <= 3 and v.stats.fixes_sent == len(gps) == len(v.gnss.t_usec)
    assert set(np.diff([m.time_usec for m in gps]).tolist()) == {200_000}
    lag_s = (np.array(sent_at) - [m.time_usec for m in gps]) * 1e-6  # stamped 0.12 s after its sample (the driver)
    assert lag_s.min() >= 0.06 and lag_s.max() <= 0.10 + 0.01  # with the first sensor sample after it arrived
    sys_time = [m for m in out if m.get_type() == "SYSTEM_TIME"]
    assert len(sys_time) == 30 and sys_time[0].time_unix_usec == 0  # before the first fix: no clock yet
    assert all(m.time_unix_usec == sim.EPOCH_USEC + m.time_boot_ms * 1000 for m in sys_time[1:])


def test_live_vehicle_with_compass_autodec_has_two_parameters() -> None:
    v = live_sim("--scenario", "stationary", "--duration", "1", "--compass-autodec", gnss=True)
    listed = v.handle(mav.MAVLink_param_request_list_message(1, 1))
    assert [(m.param_id, m.param_value, m.param_index, m.param_count) for m in listed] == [
        ("COMPASS_DEC", 0.0, 0, 2), ("COMPASS_AUTODEC", 1.0, 1, 2)]
    by_name = v.handle(mav.MAVLink_param_request_read_message(1, 1, b"COMPASS_AUTODEC", -1))
    by_index = v.handle(mav.MAVLink_param_request_read_message(1, 1, b"", 1))
    assert by_name == by_index == [listed[1]]
    assert v.handle(mav.MAVLink_param_request_read_message(1, 1, b"NOPE", -1)) == []
    assert v.handle(mav.MAVLink_param_request_read_message(1, 1, b"", 2)) == []
    assert len(live_sim("--scenario", "stationary", "--duration", "1").params) == 1  # the default: COMPASS_DEC


def test_live_vehicle_honours_gps_raw_int_and_system_time_rate_requests() -> None:
    argv = ("--scenario", "stationary", "--duration", "10", "--rate-hz", "50")
    smi = mav.MAVLink_command_long_message

    def count(v: sim_live.LiveVehicle, kind: str) -> int:
        return sum(m.get_type() == kind for m in sent_types(v, range(len(v.t_usec))))

    v = live_sim(*argv, gnss=True)
    assert v.handle(smi(1, 1, 511, 0, 24, 1_000_000, 0, 0, 0, 0, 0))[0].result == mav.MAV_RESULT_ACCEPTED
    assert 9 <= count(v, "GPS_RAW_INT") <= 10  # 1 Hz of a 5 Hz receiver
    v = live_sim(*argv, gnss=True)
    v.handle(smi(1, 1, 511, 0, 24, 20_000, 0, 0, 0, 0, 0))  # 50 Hz: more than it has, every fix once
    assert count(v, "GPS_RAW_INT") == len(v.gnss.t_usec)
    v = live_sim(*argv, gnss=True)
    v.handle(smi(1, 1, 511, 0, 24, -1, 0, 0, 0, 0, 0))
    v.handle(smi(1, 1, 511, 0, 2, 500_000, 0, 0, 0, 0, 0))  # SYSTEM_TIME at 2 Hz
    kinds = [m.get_type() for m in sent_types(v, range(len(v.t_usec)))]
    assert kinds.count("GPS_RAW_INT") == 0 and 19 <= kinds.count("SYSTEM_TIME") <= 20
    v.handle(smi(1, 1, 511, 0, 24, 0, 0, 0, 0, 0, 0))  # back to the default
    assert v.gnss_interval_us == pytest.approx(200_000)
    # REQUEST_DATA_STREAM: EXTENDED_STATUS carries GPS_RAW_INT, EXTRA3 SYSTEM_TIME, ALL both and the IMU.
    v = live_sim(*argv, gnss=True)
    v.handle(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1))
    assert v.gnss_interval_us == pytest.approx(500_000) and v.imu_interval_us == pytest.approx(250_000)
    assert 19 <= count(v, "GPS_RAW_INT") <= 20
    v.handle(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_EXTRA3, 0, 0))
    assert v.system_time_interval_us is None
    v.handle(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_ALL, 10, 1))
    assert v.gnss_interval_us == v.system_time_interval_us == v.imu_interval_us == pytest.approx(100_000)
    # Without a receiver it has no GPS_RAW_INT to set.
    plain = live_sim(*argv)
    assert plain.handle(smi(1, 1, 511, 0, 24, 1_000_000, 0, 0, 0, 0, 0))[0].result == mav.MAV_RESULT_FAILED
    assert count(plain, "GPS_RAW_INT") == count(plain, "SYSTEM_TIME") == 0


def test_sim_live_through_serve_raises_the_imu_rate_and_estimates_the_attitude() -> None:
    vehicle = live_sim("--scenario", "stationary", "--duration", "6", "--rate-hz", "200", "--stream-hz", "4",
                       "--attitude-deg", "10", "-5", "30", gnss=True)

    async def main() -> None:
        service, _, gcs = await start_service()
        port = service.fc.local_address[1]
        task = asyncio.create_task(sim_live.run_live(f"udpout:127.0.0.1:{port}", vehicle))
        aq = await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.get_srcComponent() == 200,
                                count=250, timeout=8)
        gps = await gcs.wait_for(lambda m: m.get_type() == "GPS_RAW_INT", count=3, timeout=3)
        assert gps[-1].fix_type >= 3 and gps[-1].get_srcComponent() == 1  # the receiver's fixes, forwarded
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
