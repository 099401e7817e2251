"""``serve`` with a GNSS receiver: it asks for GPS_RAW_INT and SYSTEM_TIME, feeds each fix to the
estimator with the next IMU sample, runs aided (auto) or fused (--no-gnss), and takes the
declination in replay's order — over real loopback sockets with pymavlink peers and the
simulated live vehicle (``mavatt sim --out``)."""

from __future__ import annotations

import asyncio
import json
import math
import re

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import cli
from bridge.declination import NO_DECLINATION, WMM_AT_FIX
from bridge.live import serve
from bridge.live.transports import TcpClient, TlogFile
from bridge.logs import gnss_messages
from bridge.sim import command as sim
from bridge.sim import live as sim_live
from bridge.sim import simulation
from estimator import aided, latency
from estimator import quaternion as quat
from estimator.attitude import AttitudeEstimator
from estimator.gnss import GnssFixes
from tests.bridge.live.test_serve_peers import Autopilot, raw_imu_messages, run, start_service, tcp_server, wait_until
from tests.bridge.live.test_serve_sim import live_sim, sim_args

GPS_RAW_INT, SYSTEM_TIME, SMI = 24, 2, 511
EXTENDED_STATUS = 2
UNIX_AT_BOOT_USEC = 1_767_225_600_000_000  # 2026-01-01: the vehicle's UNIX time at boot time 0
LAT_E7, LON_E7, ALT_MM = -353632620, 1491652370, 584_000  # ArduPilot SITL's home


@pytest.fixture(scope="module", autouse=True)
def compiled_estimator() -> None:
    """Run each mode's compiled kernels once before any socket opens: a cold numba cache compiles for
    seconds, which would stall the service's event loop past the vehicle's 3 s liveness timeout."""
    fix = GnssFixes(np.array([900_000]), np.array([1_000_000]), np.array([3]), np.array([LAT_E7 / 1e7]),
                    np.array([LON_E7 / 1e7]), np.array([584.0]), np.zeros((1, 3)), np.array([1.0]), np.array([2.0]),
                    np.array([0.3]), np.array([0]), np.array([UNIX_AT_BOOT_USEC + 900_000]))
    for mode in ("aided", "fused"):
        est = AttitudeEstimator(serve.EstimatorParams(mode=mode, align_window_s=0.2))
        for k in range(100):
            est.update(10_000 * (k + 1), np.zeros(3), np.array([0.0, 0.0, -9.8]), np.array([0.2, 0.0, 0.4]),
                       fix if k == 60 else None)


class RecordingEstimator(AttitudeEstimator):
    """The estimator, keeping each update's time and the fixes passed with it."""

    made: list[RecordingEstimator] = []

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.calls: list[tuple[int, GnssFixes | None]] = []
        RecordingEstimator.made.append(self)

    def update(self, t_usec, gyro_rad_s, accel_m_s2, mag_gauss=None, gnss=None):
        self.calls.append((int(t_usec), gnss))
        return super().update(t_usec, gyro_rad_s, accel_m_s2, mag_gauss, gnss)


@pytest.fixture
def recording(monkeypatch: pytest.MonkeyPatch) -> type[RecordingEstimator]:
    RecordingEstimator.made = []
    monkeypatch.setattr(serve, "AttitudeEstimator", RecordingEstimator)
    return RecordingEstimator


def gps_raw_int(time_usec: int, fix_type: int = 3, north_m: float = 0.0) -> mav.MAVLink_gps_raw_int_message:
    lat = LAT_E7 + int(round(north_m / 111_320.0 * 1e7))
    return mav.MAVLink_gps_raw_int_message(time_usec, fix_type, lat, LON_E7, ALT_MM, 80, 120, 150, 9000, 12,
                                           ALT_MM, 800, 1200, 300, 0, 0)


def gps2_raw(time_usec: int) -> mav.MAVLink_gps2_raw_message:
    return mav.MAVLink_gps2_raw_message(time_usec, 3, LAT_E7, LON_E7, ALT_MM, 80, 120, 150, 9000, 12, 0, 0, 0,
                                        ALT_MM, 800, 1200, 300, 0)


def smi_for(msgid: int):
    return lambda m: m.get_type() == "COMMAND_LONG" and m.command == SMI and int(m.param1) == msgid


# --------------------------------------------------------------------------- requests
def test_serve_asks_for_gps_raw_int_at_5_hz_and_system_time_at_1_hz_and_keeps_it() -> None:
    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        Autopilot(vehicle).heartbeat()
        gps = await vehicle.wait_for(smi_for(GPS_RAW_INT))
        st = await vehicle.wait_for(smi_for(SYSTEM_TIME))
        assert (gps[0].param2, st[0].param2) == (200_000, 1_000_000)
        assert {(m.get_srcSystem(), m.get_srcComponent(), m.target_system, m.target_component)
                for m in gps + st} == {(1, 200, 1, 1)}
        # the declination's parameters, each switch before its value; an ArduPilot's IMU low-pass and GPS lag
        params = await vehicle.wait_for(lambda m: m.get_type() == "PARAM_REQUEST_READ", count=8)
        assert [m.param_id for m in params] == ["COMPASS_AUTODEC", "COMPASS_DEC", "EKF2_DECL_TYPE", "EKF2_MAG_DECL",
                                                "INS_GYRO_FILTER", "INS_ACCEL_FILTER", "GPS1_DELAY_MS", "GPS_DELAY_MS"]
        # QGroundControl asks ArduPilot for EXTENDED_STATUS (GPS_RAW_INT's stream) at 2 Hz: ours follows it.
        gcs.remote = service.gcs[0].local_address
        n_before = len(vehicle.received)
        gcs.send(mav.MAVLink_request_data_stream_message(1, 1, EXTENDED_STATUS, 2, 1))
        await vehicle.wait_for(smi_for(GPS_RAW_INT), count=2)
        tail = [(m.get_type(), m.get_srcComponent()) for m in vehicle.received[n_before:]]
        assert tail[:2] == [("REQUEST_DATA_STREAM", 190), ("COMMAND_LONG", 200)]
        assert service.vehicles[1].gnss_planner.reasserts == 1
        await service.close()

    run(main())


def test_no_gnss_sends_no_receiver_request_and_runs_fused(recording) -> None:
    msgs = raw_imu_messages(300)

    async def main() -> None:
        service, vehicle, gcs = await start_service(imu="raw_imu", gnss=False)
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await vehicle.wait_for(smi_for(27))
        for k, m in enumerate(msgs):
            ap.send(m)
            if k % 50 == 49:
                ap.heartbeat()
                ap.send(gps_raw_int(m.time_usec - 200_000))  # a receiver that sends anyway
                await asyncio.sleep(0.002)
        await gcs.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.get_srcComponent() == 200,
                           count=len(msgs))
        # a second of the service's own timers (its HEARTBEAT is 1 Hz), so a late request would show
        await gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 200, count=2)
        await service.close()
        v = service.vehicles[1]
        assert v.params.mode == "fused" and v.gnss_planner is None
        requests = [m for m in vehicle.received if m.get_srcComponent() == 200]
        assert not [m for m in requests if m.get_type() == "COMMAND_LONG" and int(m.param1) in (GPS_RAW_INT,
                                                                                                    SYSTEM_TIME)]
        assert not [m for m in requests if m.get_type() == "REQUEST_DATA_STREAM"]
        assert all(g is None for est in recording.made for _, g in est.calls)  # nothing fed
        assert v.stats.fixes_received == 6 and v.stats.fixes_fed == 0
        assert len(gcs.of("GPS_RAW_INT", 1, 1)) == 6  # still forwarded
        assert v.gnss_counts() is None and "GNSS fixes 6 in" in service.status_line(0.0)

    run(main())


# --------------------------------------------------------------------------- fixes into the estimator
def test_each_fix_goes_to_the_estimator_with_the_next_imu_sample(recording) -> None:
    msgs = raw_imu_messages(300)
    reboot = raw_imu_messages(100, seed=3)  # after a flight-controller reboot: the same clock from the start
    t = [int(m.time_usec) for m in msgs]
    boot_ms = t[0] // 1000

    async def main() -> serve.Service:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await vehicle.wait_for(smi_for(27))
        ap.send(mav.MAVLink_system_time_message(UNIX_AT_BOOT_USEC + boot_ms * 1000, boot_ms))
        extra = {50: [gps_raw_int(t[50] - 200_000)],
                 51: [gps_raw_int(t[50] - 200_000)],  # the same fix again (a stream faster than the receiver)
                 100: [gps2_raw(UNIX_AT_BOOT_USEC + t[100] - 150_000)],  # the second receiver, in UNIX time
                 120: [gps_raw_int(t[120] - 200_000, fix_type=1)],  # no fix: not fed
                 200: [gps_raw_int(t[200] - 300_000), gps_raw_int(t[200] - 100_000, north_m=1.0)]}
        for k, m in enumerate(msgs):
            ap.send(m)
            for e in extra.get(k, []):
                ap.send(e)
            if k % 20 == 19:
                ap.heartbeat()
                await asyncio.sleep(0.001)
        await wait_until(lambda: 1 in service.vehicles and service.vehicles[1].stats.used == len(msgs))
        # A flight-controller reboot: its clock starts again; fixes keep flowing to the new estimator.
        for k, m in enumerate(reboot):
            ap.send(m)
            if k == 30:
                ap.send(gps_raw_int(int(m.time_usec) - 200_000))
        await wait_until(lambda: service.vehicles[1].stats.used == len(msgs) + len(reboot))
        await service.close()
        return service

    service = run(main())
    v = service.vehicles[1]
    assert v.params.mode == "aided" and v.stats.resets == 1
    first, second = recording.made
    fed = {k: g for k, (_, g) in enumerate(first.calls) if g is not None}
    assert sorted(fed) == [51, 101, 201]  # each with the sample after it arrived; no array for the others
    assert [c[0] for c in first.calls] == t
    # An ArduPilot that sends no INS_GYRO_FILTER or GPS1_DELAY_MS: its IMU is late by its default
    # 20 Hz low-pass less half the 100 Hz stream's interval (its samples are points), its fixes
    # older than their stamps by its u-blox driver's 120 ms; each fix is compared with the state
    # that saw its instant (bridge.logs.delays).
    lag = v.delays.fix_shift_usec
    assert lag == 11254 - 5_000 - 120_000 and "default" in v.delays.source and "u-blox" in v.delays.receiver_source
    assert "less half its 10 ms sample interval" in v.delays.source and v.sample_interval_s == pytest.approx(0.01)
    g = fed[51]
    assert len(g) == 1 and int(g.t_arrival_usec[0]) == t[50] and int(g.t_usec[0]) == t[50] - 200_000 + lag
    assert int(g.receiver[0]) == 0 and int(g.utc_usec[0]) == UNIX_AT_BOOT_USEC + t[50] - 200_000  # SYSTEM_TIME
    assert g.lat_deg[0] == pytest.approx(LAT_E7 / 1e7) and g.alt_m[0] == pytest.approx(584.0)
    g2 = fed[101]
    assert int(g2.receiver[0]) == 1 and int(g2.t_arrival_usec[0]) == t[100]
    assert int(g2.t_usec[0]) == t[100] - 150_000 + lag
    g3 = fed[201]
    assert len(g3) == 2 and g3.t_arrival_usec.tolist() == [t[200], t[200]]
    assert g3.t_usec.tolist() == [t[200] - 300_000 + lag, t[200] - 100_000 + lag]
    after = [(k, g) for k, (_, g) in enumerate(second.calls) if g is not None]
    assert [k for k, _ in after] == [31] and int(after[0][1].t_arrival_usec[0]) == int(reboot[30].time_usec)
    s = v.stats
    assert (s.fixes_received, s.fixes_repeated, s.fixes_no_fix, s.fixes_fed) == (7, 1, 1, 5)
    counts = v.gnss_counts()
    assert counts["during_alignment"] + counts["fixes_used"] + counts["fixes_stale"] + counts["fixes_rejected"] >= 4
    status = service.status_line(0.0)
    assert "mode aided" in status and "GNSS GPS_RAW_INT" in status and "fixes 7 in" in status
    assert re.search(r"declination 12\.\d\d° \(World Magnetic Model at the first fix\)", status), status


def test_per_message_conversion_is_the_scans() -> None:
    """One fix at a time (serve) gives the numbers of the gathered conversion (the per-frame log scan)."""
    gnss = gnss_messages.PerMessageGnss()
    msgs = [gps_raw_int(5_000_000), gps_raw_int(UNIX_AT_BOOT_USEC + 5_200_000), gps_raw_int(5_400_000, 2)]
    ones = [gnss.one(1, msgs[0], 0, 5_100_000)]
    gnss.fix(1, msgs[0], 0, 5_100_000)
    assert gnss.one(1, msgs[1], 0, 5_300_000) is None  # UNIX time and no SYSTEM_TIME yet: cannot be placed
    gnss.system_time(1, UNIX_AT_BOOT_USEC + 5_250_000, 5_250)
    for k, m in enumerate(msgs[1:], start=1):
        ones.append(gnss.one(1, m, 0, 5_300_000 + 100_000 * k))
        gnss.fix(1, m, 0, 5_300_000 + 100_000 * k)
    gathered, unplaced = gnss.result()
    assert unplaced == 0
    joined = GnssFixes.concatenate(ones)
    for name in GnssFixes.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(joined, name), getattr(gathered[1], name))
    assert joined.t_usec.tolist() == [5_000_000, 5_200_000, 5_400_000]
    assert joined.utc_usec.tolist() == [0, UNIX_AT_BOOT_USEC + 5_200_000, UNIX_AT_BOOT_USEC + 5_400_000]


# --------------------------------------------------------------------------- declination
@pytest.mark.parametrize("params, expected", [
    ({"COMPASS_AUTODEC": 0.0, "COMPASS_DEC": 0.2}, (math.degrees(0.2), "autopilot COMPASS_DEC")),
    ({"COMPASS_DEC": 0.2}, (math.degrees(0.2), "autopilot COMPASS_DEC")),  # no COMPASS_AUTODEC: it counts
    ({"COMPASS_AUTODEC": 1.0, "COMPASS_DEC": 0.0}, (None, WMM_AT_FIX)),  # ArduPilot's default: the model
    ({"EKF2_DECL_TYPE": 6.0, "EKF2_MAG_DECL": 3.3}, (3.3, "autopilot EKF2_MAG_DECL")),
    ({"EKF2_DECL_TYPE": 7.0, "EKF2_MAG_DECL": 3.3}, (None, WMM_AT_FIX)),  # PX4 looks it up itself
])
def test_declination_from_the_autopilot_in_replays_order(params: dict, expected: tuple) -> None:
    msgs = raw_imu_messages(200)
    place = (LAT_E7 / 1e7, LON_E7 / 1e7, ALT_MM / 1e3, UNIX_AT_BOOT_USEC + int(msgs[50].time_usec) - 200_000)
    wmm_deg = math.degrees(aided.declination_at(place, None))

    async def main() -> serve.Service:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        ap = Autopilot(vehicle)

        def answer(m: mav.MAVLink_message) -> None:  # PARAM_REQUEST_READ → PARAM_VALUE, as an autopilot does
            if m.get_type() == "PARAM_REQUEST_READ" and m.param_id in params:
                names = list(params)
                ap.send(mav.MAVLink_param_value_message(m.param_id.encode(), params[m.param_id], 9, len(names),
                                                        names.index(m.param_id)))

        vehicle.on_message(answer)
        ap.heartbeat()
        await vehicle.wait_for(lambda m: m.get_type() == "PARAM_REQUEST_READ", count=4)
        boot_ms = int(msgs[0].time_usec) // 1000
        ap.send(mav.MAVLink_system_time_message(UNIX_AT_BOOT_USEC + boot_ms * 1000, boot_ms))
        for k, m in enumerate(msgs):
            ap.send(m)
            if k == 50:
                ap.send(gps_raw_int(int(m.time_usec) - 200_000))
            if k % 20 == 19:
                ap.heartbeat()
                await asyncio.sleep(0.001)
        await wait_until(lambda: service.vehicles[1].stats.used == len(msgs))
        await service.close()
        return service

    v = run(main()).vehicles[1]
    deg, source = v.declination_now()
    assert source == expected[1]
    assert deg == pytest.approx(wmm_deg if expected[0] is None else expected[0], abs=1e-6)
    assert abs(wmm_deg) > 5.0  # the model and the parameters differ: the test can tell them apart


def test_declination_flag_wins_and_no_fix_means_zero_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    msgs = raw_imu_messages(200)

    async def one(**cfg) -> serve.Vehicle:
        service, vehicle, gcs = await start_service(imu="raw_imu", **cfg)
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await vehicle.wait_for(smi_for(27))
        for k, m in enumerate(msgs):
            ap.send(m)
            if k % 20 == 19:
                ap.heartbeat()
                await asyncio.sleep(0.001)
        await wait_until(lambda: service.vehicles[1].stats.used == len(msgs))
        await service.close()
        return service.vehicles[1]

    async def main() -> None:
        flagged = await one(declination_deg=-3.5)
        assert flagged.declination_now() == (-3.5, "--declination-deg")
        assert not [m for m in flagged.autopilot_params]  # nothing asked, nothing taken
        bare = await one(gnss=False)
        assert bare.declination_now() == (0.0, NO_DECLINATION)
        waiting = await one()
        assert waiting.declination_now() == (0.0, f"{WMM_AT_FIX}: none yet")

    caplog.set_level("WARNING", logger="bridge.live.serve")
    run(main())
    assert any("no declination known" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- the simulated vehicle
FLIGHT = ("--scenario", "flight", "--duration", "22", "--rate-hz", "100", "--seed", "3", "--circle-s", "6",
          "--compass-autodec")


def tilt_error_deg(q: np.ndarray, q_true: np.ndarray) -> float:
    """The angle between the estimated and the true down direction in the body frame (°)."""
    down = np.array([0.0, 0.0, 1.0])
    a, b = quat.rotate(quat.conjugate(q), down), quat.rotate(quat.conjugate(q_true), down)
    return math.degrees(math.acos(min(1.0, float(np.dot(a, b)))))


def test_sim_flight_through_serve_aided_tracks_the_truth_better_than_no_gnss() -> None:
    """Two simulated vehicles flying the same flight at once, one served with the receiver, one with
    --no-gnss: aided ran, used the fixes, has the World Magnetic Model's declination, and its tilt
    against the simulator's truth is far better (replay on this flight: 0.27° against 2.4°)."""
    vehicles = {"aided": live_sim(*FLIGHT, gnss=True), "fused": live_sim(*FLIGHT, gnss=True)}
    seen: dict[str, list] = {name: [] for name in vehicles}
    for name, v in vehicles.items():
        handle = v.handle

        def recorder(msg, handle=handle, name=name):
            seen[name].append(msg)
            return handle(msg)

        v.handle = recorder

    async def main() -> dict:
        out = {}
        tasks = []
        for name, v in vehicles.items():
            service, _, gcs = await start_service(gnss=name == "aided")
            port = service.fc.local_address[1]
            tasks.append(asyncio.create_task(sim_live.run_live(f"udpout:127.0.0.1:{port}", v)))
            out[name] = (service, gcs)
        for t in tasks:
            await asyncio.wait_for(t, 40)
        for name, (service, _) in out.items():
            n = len(vehicles[name].t_usec)
            await wait_until(lambda s=service, n=n: 1 in s.vehicles and s.vehicles[1].stats.used >= 0.9 * n)
            await service.close()
        return out

    served = run(main(), timeout=90)
    results = {}
    for name, (_, gcs) in served.items():
        ours = {m.time_boot_ms: np.array([m.q1, m.q2, m.q3, m.q4]) for m in gcs.of("ATTITUDE_QUATERNION", 1, 200)}
        truth = [(m.time_usec // 1000, np.asarray(m.attitude_quaternion)) for m in gcs.of("HIL_STATE_QUATERNION", 1, 1)]
        pairs = [(ours[t], q) for t, q in truth if t in ours and t >= 12_000]  # airborne, after the alignment
        assert len(pairs) >= 30, (name, len(pairs))
        tilt = np.array([tilt_error_deg(a, b) for a, b in pairs])
        total = np.degrees([float(quat.angle_between(a, b)) for a, b in pairs])
        results[name] = (float(np.sqrt(np.mean(tilt**2))), float(np.sqrt(np.mean(total**2))))
    aided_v, fused_v = served["aided"][0].vehicles[1], served["fused"][0].vehicles[1]
    # the request reached the vehicle (its receiver sends every fix by default, so ask it what it was told)
    asked = [m for m in seen["aided"] if m.get_type() == "COMMAND_LONG" and int(m.param1) == GPS_RAW_INT]
    assert asked and asked[0].param2 == 200_000 and vehicles["aided"].gnss_interval_us == pytest.approx(200_000)
    assert not [m for m in seen["fused"] if m.get_type() == "COMMAND_LONG" and int(m.param1) in (24, 2)]
    assert (aided_v.params.mode, fused_v.params.mode) == ("aided", "fused")
    counts = aided_v.gnss_counts()
    assert counts["fixes_used"] >= 40 and counts["fixes_rejected"] <= 2 and counts["gnss_restarts"] == 1
    wmm = simulation.earth_field_at().declination_deg
    for v in (aided_v, fused_v):  # COMPASS_AUTODEC 1: the model at the first fix, in both (replay's, too)
        deg, source = v.declination_now()
        assert source == WMM_AT_FIX and deg == pytest.approx(wmm, abs=0.02)
    (tilt_a, total_a), (tilt_f, _) = results["aided"], results["fused"]
    assert tilt_a < 0.8 and total_a < 2.0, results
    assert tilt_a < tilt_f / 2, results


# --------------------------------------------------------------------------- a played log, as replay
def test_a_played_tlog_with_a_receiver_runs_as_replay_decides(tmp_path) -> None:
    """A tlog as --fc: auto → aided because the log has a 3-D fix, the model's declination, and the
    same estimate as replay, sample for sample; the status line gives the receiver lag it
    learned, replay's."""
    log, csv, js = tmp_path / "flight.tlog", tmp_path / "flight.csv", tmp_path / "flight.json"
    assert cli.main(["sim", "-o", str(log), *FLIGHT]) == 0
    assert cli.main(["replay", str(log), "-o", str(csv), "--no-progress", "--summary-json", str(js)]) == 0
    rows = np.loadtxt(csv, delimiter=",", skiprows=1)

    async def main():
        server, peers = await tcp_server()
        gcs = TcpClient("127.0.0.1", server.sockets[0].getsockname()[1])
        config = serve.ServeConfig(fc=TlogFile(str(log)), gcs=(gcs,), speed=0.0, status_interval_s=0.0)
        service = await serve.serve(config)
        aq = await peers[0].wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.get_srcComponent() == 200,
                                     count=len(rows), timeout=60)
        server.close()
        return service, aq

    service, aq = run(main(), timeout=90)
    v = service.vehicles[1]
    assert v.params.mode == "aided" and v.declination_now()[1] == WMM_AT_FIX
    correction_ms = json.loads(js.read_text())["gnss"]["learned_noise"]["receiver_lag_correction_ms"]
    assert f"fixes 120 ms old (GPS1_DELAY_MS 120 ms; learned {120.0 + correction_ms:.0f} ms)" in v.delays_state()
    q = np.array([[m.q1, m.q2, m.q3, m.q4] for m in aq])
    t_ms = np.array([m.time_boot_ms for m in aq])
    assert np.array_equal(t_ms, rows[:, 0].astype(np.int64) // 1000)
    args = sim_args("-o", str(log), *FLIGHT)
    first_fix_ms = int(sim.gnss_for(args, sim.motion_for(args)).arrival_usec[0]) // 1000
    # SPEC §3: serve (sample by sample) and replay (batch) agree to 1e-6 in every component, in aided mode
    # too: both apply a fix after the first IMU sample that follows it (on the link, in the log).
    np.testing.assert_allclose(q, rows[:, 1:5], rtol=0, atol=1e-6)
    assert first_fix_ms < 2_000 < t_ms[-1]  # the receiver was on all along


def test_the_delays_follow_the_autopilots_parameters_and_the_flags() -> None:
    """An ArduPilot that answers INS_GYRO_FILTER 40 Hz and GPS1_DELAY_MS 80: its IMU is late by half
    the default's filter delay less half the stream's interval, its fixes 80 ms old; the flags win
    as given (and nothing is asked). The status line and the closing summary say so."""
    async def one(**cfg) -> tuple[serve.Vehicle, list, str]:
        service, vehicle, gcs = await start_service(imu="raw_imu", **cfg)
        ap = Autopilot(vehicle)

        def answer(m: mav.MAVLink_message) -> None:  # INS_ACCEL_FILTER unanswered: its default stays
            values = {"INS_GYRO_FILTER": 40.0, "GPS1_DELAY_MS": 80.0}
            if m.get_type() == "PARAM_REQUEST_READ" and m.param_id in values:
                ap.send(mav.MAVLink_param_value_message(m.param_id.encode(), values[m.param_id], 4, 2, 0))

        vehicle.on_message(answer)
        ap.heartbeat()
        await vehicle.wait_for(smi_for(27))
        for k, m in enumerate(raw_imu_messages(100)):
            ap.send(m)
            if k % 20 == 19:
                ap.heartbeat()
                await asyncio.sleep(0.001)
        await wait_until(lambda: 1 in service.vehicles and service.vehicles[1].stats.used == 100)
        await service.close()
        asked = [m.param_id for m in vehicle.received if m.get_type() == "PARAM_REQUEST_READ"]
        return service.vehicles[1], asked, service.status_line(0.0) + "\n" + service.summary()

    v, asked, said = run(one())
    assert {"INS_GYRO_FILTER", "INS_ACCEL_FILTER", "GPS1_DELAY_MS", "GPS_DELAY_MS"} <= set(asked)
    half = 0.005  # of the 100 Hz stream's interval: its samples are points
    assert v.delays.gyro_s == pytest.approx(latency.butterworth_delay_s(40.0) - half)
    assert v.delays.accel_s == pytest.approx(latency.butterworth_delay_s(20.0) - half)  # INS_ACCEL_FILTER: the default
    assert v.delays.receiver_s == pytest.approx(0.080)
    state = ("IMU 0.6 ms late (INS_GYRO_FILTER 40 Hz, less half its 10 ms sample interval, as point samples), "
             "fixes 80 ms old (GPS1_DELAY_MS 80 ms)")
    assert v.delays_state() == state and said.count(state) == 2
    v, asked, said = run(one(imu_delay_ms=5.0, gnss_delay_ms=0.0))
    assert not {"INS_GYRO_FILTER", "GPS1_DELAY_MS"} & set(asked)
    assert v.delays.gyro_s == pytest.approx(0.005) and v.delays.receiver_s == 0.0
    assert said.count("IMU 5.0 ms late (--imu-delay-ms)") == 2 and "fixes" not in v.delays_state()


def test_the_imu_delay_follows_the_streams_own_interval() -> None:
    """Asked for 100 Hz, an ArduPilot that sends its RAW_IMU at 50 Hz: the delay takes half of the
    stream's own 20 ms interval off the filter's (point samples), not half of the 10 ms asked for;
    neither a lost second of samples nor a flight-controller reboot (its clock starting again)
    counts as an interval."""
    async def main() -> serve.Vehicle:
        service, vehicle, gcs = await start_service(imu="raw_imu")
        ap = Autopilot(vehicle)
        ap.heartbeat()
        await vehicle.wait_for(smi_for(27))
        first = raw_imu_messages(150, rate_hz=50.0)
        msgs = first[:60] + first[110:] + raw_imu_messages(60, rate_hz=50.0, seed=2)  # a second lost; the reboot
        for k, m in enumerate(msgs):
            ap.send(m)
            if k % 20 == 19:
                ap.heartbeat()
                await asyncio.sleep(0.001)
        await wait_until(lambda: 1 in service.vehicles and service.vehicles[1].stats.used == len(msgs))
        await service.close()
        return service.vehicles[1]

    v = run(main())
    assert v.stats.resets == 1 and v.clock.stats.gaps == 1 and v.sample_interval_s == pytest.approx(0.02, rel=1e-6)
    assert v.delays.gyro_s == pytest.approx(latency.butterworth_delay_s(20.0) - 0.01)
    assert "less half its 20 ms sample interval" in v.delays.source


def test_a_declination_given_mid_flight_turns_the_output_by_what_the_estimator_has_not_learned() -> None:
    """An estimator that followed the model and learned a correction to it, then the autopilot's
    exact declination arrives: turned by the difference from the model's alone the output would
    count the learned correction twice; turned by the difference from what the estimator uses,
    model and correction, it has the heading the estimator would have with that declination."""
    from tests.estimator.test_aided import flight, inclination_heading_rms_deg, params, run

    f = flight(field_turn_deg=0.7)  # the field's declination 0.7° east of the model's
    est, res = run(f, params(f, declination_rad=0.0, declination_known=False))
    assert math.degrees(est.declination_correction_rad) > 0.3
    turn = serve.declination_turn(f.declination_rad, est)
    assert turn == pytest.approx(f.declination_rad - est.current_declination_rad - est.declination_correction_rad)
    turned = quat.multiply(quat.from_euler(0.0, 0.0, turn), res.q_nb)
    model_only = quat.multiply(quat.from_euler(0.0, 0.0, f.declination_rad - est.current_declination_rad), res.q_nb)
    error = lambda q: inclination_heading_rms_deg(f, q, 60.0)[1]  # noqa: E731  (the last 30 s)
    assert error(turned) < 0.5 * error(model_only)
