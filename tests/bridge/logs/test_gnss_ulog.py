"""GNSS receiver fixes from PX4 ULogs (sensor_gps / vehicle_gps_position → estimator.gnss.GnssFixes):
both generations of field names, units, times, the topic chosen, on topic data built by hand; and
the shared PX4 logs (a real CubeOrange flight with GNSS, PX4 SITL, a 2016 log without GPS)."""

from __future__ import annotations

import numpy as np
import pytest
from pyulog import ULog

from bridge.logs import logscan, ulog
from estimator import geomag
from estimator.gnss import GnssFixes

CUBE = "px4/px4_cubeorange_takeoff_hover.ulg"
SITL = "px4/px4_sitl_events.ulg"
FLIGHT_2016 = "px4/px4_auav_x21_flight.ulg"


def new_names(n: int, t0: int = 1_000_000) -> dict[str, np.ndarray]:
    """sensor_gps as PX4 v1.14+ logs it."""
    k = np.arange(n)
    return {
        "timestamp": (t0 + 200_000 * k).astype(np.uint64),
        "timestamp_sample": (t0 + 200_000 * k - 120_000).astype(np.uint64),
        "latitude_deg": 33.6416535 + 1e-6 * k, "longitude_deg": -117.825499 - 1e-6 * k,
        "altitude_msl_m": 47.81 + 0.1 * k, "altitude_ellipsoid_m": 10.0 + k,
        "vel_n_m_s": np.full(n, 1.5, np.float32), "vel_e_m_s": np.full(n, -0.5, np.float32),
        "vel_d_m_s": np.full(n, 0.25, np.float32), "vel_ned_valid": np.ones(n, np.int8),
        "eph": np.full(n, 1.25, np.float32), "epv": np.full(n, 2.5, np.float32),
        "s_variance_m_s": np.full(n, 0.0625, np.float32), "hdop": np.full(n, 0.5, np.float32),
        "fix_type": np.full(n, 4, np.uint8), "time_utc_usec": (1_708_804_260_600_000 + 200_000 * k).astype(np.uint64),
    }


def old_names(n: int) -> dict[str, np.ndarray]:
    """vehicle_gps_position as PX4 logged it before v1.14 (integer position, no timestamp_sample)."""
    d = new_names(n)
    lat, lon, alt = d.pop("latitude_deg"), d.pop("longitude_deg"), d.pop("altitude_msl_m")
    del d["timestamp_sample"], d["altitude_ellipsoid_m"]
    d.update(lat=np.round(lat * 1e7).astype(np.int32), lon=np.round(lon * 1e7).astype(np.int32),
             alt=np.round(alt * 1e3).astype(np.int32))
    return d


def test_new_field_names_units_and_times() -> None:
    d = new_names(5)
    f = ulog.gnss_fixes({("sensor_gps", 0): d})
    np.testing.assert_array_equal(f.t_arrival_usec, d["timestamp"].astype(np.int64))
    np.testing.assert_array_equal(f.t_usec, d["timestamp_sample"].astype(np.int64))  # the sample time
    np.testing.assert_array_equal(f.lat_deg, d["latitude_deg"])
    np.testing.assert_array_equal(f.lon_deg, d["longitude_deg"])
    np.testing.assert_array_equal(f.alt_m, d["altitude_msl_m"])  # MSL, not the ellipsoid
    np.testing.assert_array_equal(f.vel_ned_m_s, [[1.5, -0.5, 0.25]] * 5)
    np.testing.assert_array_equal(f.h_acc_m, 1.25)  # eph, epv: metres in PX4 (not DOP)
    np.testing.assert_array_equal(f.v_acc_m, 2.5)
    np.testing.assert_array_equal(f.speed_acc_m_s, 0.0625)  # s_variance_m_s is an accuracy in m/s
    np.testing.assert_array_equal(f.fix_type, 4)
    np.testing.assert_array_equal(f.receiver, 0)
    np.testing.assert_array_equal(f.utc_usec, d["time_utc_usec"].astype(np.int64))
    assert f.t_usec.dtype == f.utc_usec.dtype == np.int64 and f.usable().all()


def test_old_field_names() -> None:
    d = old_names(5)
    f = ulog.gnss_fixes({("vehicle_gps_position", 0): d})
    np.testing.assert_array_equal(f.lat_deg, d["lat"] / 1e7)
    np.testing.assert_array_equal(f.lon_deg, d["lon"] / 1e7)
    np.testing.assert_array_equal(f.alt_m, d["alt"] / 1e3)
    assert f.lat_deg[0] == 33.6416535 and f.alt_m[0] == 47.81
    np.testing.assert_array_equal(f.t_usec, f.t_arrival_usec)  # no timestamp_sample: the publish time
    delayed = ulog.gnss_fixes({("vehicle_gps_position", 0): d}, receiver_delay_ms=110.0)  # EKF2_GPS_DELAY
    np.testing.assert_array_equal(delayed.t_usec, f.t_arrival_usec - 110_000)
    for absurd in (float("nan"), -5.0, 1e9):  # a corrupted parameter is no delay
        np.testing.assert_array_equal(ulog.gnss_fixes({("vehicle_gps_position", 0): d}, absurd).t_usec, f.t_usec)


def test_unknowns_zeros_and_invalid_velocity() -> None:
    d = new_names(4)
    d["timestamp_sample"][1] = 0  # PX4 logs 0 when its driver does not set it
    d["vel_ned_valid"][2] = 0
    d["eph"][3] = d["epv"][3] = d["s_variance_m_s"][3] = 0.0
    d["time_utc_usec"][0] = 0
    d["latitude_deg"][0] = d["longitude_deg"][0] = 0.0  # before the fix: passed through, not usable
    d["fix_type"][0] = 0
    f = ulog.gnss_fixes({("sensor_gps", 0): d})
    assert f.t_usec[1] == f.t_arrival_usec[1] and f.t_usec[2] == d["timestamp_sample"][2]
    assert np.isnan(f.vel_ned_m_s[2]).all() and not np.isnan(f.vel_ned_m_s[[0, 1, 3]]).any()
    assert np.isnan([f.h_acc_m[3], f.v_acc_m[3], f.speed_acc_m_s[3]]).all()
    assert f.utc_usec[0] == 0 and f.lat_deg[0] == 0.0 and not f.usable()[0] and f.usable()[1:].all()


def test_topic_with_more_messages_instance_zero() -> None:
    few, many = new_names(3), new_names(15)
    many["latitude_deg"] += 1.0
    assert len(ulog.gnss_fixes({("sensor_gps", 0): few, ("vehicle_gps_position", 0): many})) == 15
    assert len(ulog.gnss_fixes({("sensor_gps", 0): many, ("vehicle_gps_position", 0): few})) == 15
    tie = ulog.gnss_fixes({("sensor_gps", 0): few, ("vehicle_gps_position", 0): new_names(3, t0=7)})
    assert tie.t_arrival_usec[0] == few["timestamp"][0]  # sensor_gps on a tie
    assert ulog.gnss_fixes({("sensor_gps", 1): many}) is None  # only instance 0
    assert ulog.gnss_fixes({}) is None
    missing = {k: v for k, v in new_names(2).items() if k not in ("latitude_deg", "vel_d_m_s", "fix_type")}
    f = ulog.gnss_fixes({("sensor_gps", 0): missing})
    assert np.isnan(f.lat_deg).all() and np.isnan(f.vel_ned_m_s[:, 2]).all() and (f.fix_type == 0).all()


# --------------------------------------------------------------------------- the shared PX4 logs
def shared(shared_data, name):
    p = shared_data / name
    if not p.is_file():
        pytest.skip(f"{p} not found")
    return p


def test_cubeorange_flight_fixes(shared_data) -> None:
    path = shared(shared_data, CUBE)
    log = logscan.scan_any(path)
    f = log.gnss[1]
    assert len(f) == 165  # vehicle_gps_position at 5 Hz (sensor_gps is logged at 1 Hz: 33)
    duration_s = (f.t_usec[-1] - f.t_usec[0]) / 1e6
    assert len(f) == pytest.approx(5 * duration_s + 1, abs=2)
    assert (f.fix_type == 4).all() and f.usable().all()
    assert abs(f.lat_deg[0] - 33.64165) < 1e-4 and abs(f.lon_deg[0] + 117.8255) < 1e-4  # Irvine, California
    assert 40 < f.alt_m.min() and f.alt_m.max() < 70  # ~48 m MSL, a 10 m hop
    # timestamp_sample logged as 0: the publish time less the receiver delay the autopilot assumes
    assert log.params[(1, "EKF2_GPS_DELAY")] == 110.0
    np.testing.assert_array_equal(f.t_usec, f.t_arrival_usec - 110_000)
    assert 0.5 < np.nanmin(f.h_acc_m) and np.nanmax(f.h_acc_m) < 2.0 and (f.v_acc_m > f.h_acc_m).all()
    assert np.nanmax(f.speed_acc_m_s) < 0.5
    assert np.nanmin(f.vel_ned_m_s[:, 2]) < -1.0  # the climb: down negative
    year = geomag.decimal_year_from_unix(f.utc_usec[0] / 1e6)
    assert year == pytest.approx(2024.15, abs=0.01)  # 2024-02-24
    imu_t = np.asarray(log.streams[(1, "sensor_combined")].t_usec)
    assert abs(f.t_usec[0] - imu_t[0]) < 1e6 and abs(f.t_usec[-1] - imu_t[-1]) < 1e6  # one boot clock


def test_vehicle_gps_position_holds_every_sensor_gps_sample(shared_data) -> None:
    """Why the denser topic is taken: in PX4 v1.15 vehicle_gps_position is the selected
    receiver's sensor_gps, and the default logger profile writes it five times as often."""
    path = shared(shared_data, CUBE)
    u = ULog(str(path), ["sensor_gps", "vehicle_gps_position"])
    s, v = u.get_dataset("sensor_gps").data, u.get_dataset("vehicle_gps_position").data
    k = np.searchsorted(v["timestamp"], s["timestamp"])
    assert (v["timestamp"][k] == s["timestamp"]).all()
    for name in ("latitude_deg", "longitude_deg", "altitude_msl_m", "vel_n_m_s", "eph", "fix_type", "time_utc_usec"):
        np.testing.assert_array_equal(v[name][k], s[name], err_msg=name)


def test_px4_sitl_fixes(shared_data) -> None:
    f = logscan.scan_any(shared(shared_data, SITL)).gnss[1]
    assert len(f) == 583
    assert f.fix_type[0] == 0 and not f.usable()[0]  # no fix at first
    usable = f.usable()
    assert usable.sum() == 423
    k = int(np.argmax(usable))
    assert abs(f.lat_deg[k] - 47.39774) < 1e-4 and abs(f.lon_deg[k] - 8.54559) < 1e-4  # PX4 SITL's Zurich home
    assert (f.utc_usec == f.t_arrival_usec).all()  # SITL's boot clock is the wall clock


def test_2016_log_has_no_gps(shared_data) -> None:
    log = logscan.scan_any(shared(shared_data, FLIGHT_2016))
    assert log.gnss == {}


def test_streamed_ulog_carries_the_fixes(shared_data) -> None:
    path = shared(shared_data, CUBE)
    streamed = logscan.StreamedLog(path)
    (chunk,) = list(streamed.chunks())
    whole = logscan.scan_any(path).gnss[1]
    for name in GnssFixes.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(chunk.gnss[1], name), getattr(whole, name), err_msg=name)
