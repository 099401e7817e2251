"""``--imu`` selection (choose_stream) and the flagging of unusable samples (to_si)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from bridge.errors import InputError
from bridge.logs import imu_messages
from bridge.logs.imu_messages import BY_NAME, SOURCES, RawStream, choose_stream, to_si

TIE_ORDER = ("highres_imu", "raw_imu", "scaled_imu", "scaled_imu2", "scaled_imu3")
LEVEL_RAW = (0, 0, -1000, 1, -1, 0, 224, 80, -528)  # mG, mrad/s, mG
LEVEL_HIGHRES = (0.0, 0.0, -9.80665, 1e-3, -1e-3, 0.0, 0.224, 0.080, -0.528)  # SI
ZERO_MOTION = (0, 0, 0, 0, 0, 0, 224, 80, -528)  # ArduPilot SITL's SCALED_IMU3: only its compass


def stream(name: str, rate_hz: float, seconds: float = 2.0, sysid: int = 1,
           values: tuple[float, ...] | None = None) -> RawStream:
    source = BY_NAME[name]
    n = int(round(rate_hz * seconds))
    t = [int(round(k * 1e6 / rate_hz)) for k in range(n)]
    row = values if values is not None else (LEVEL_HIGHRES if source.floats else LEVEL_RAW)
    return RawStream(sysid, source, t, [row] * n, list(range(n)))


def streams_of(*items: RawStream) -> dict[tuple[int, str], RawStream]:
    return {(s.sysid, s.source.name): s for s in items}


def test_sources_cover_every_message_type_with_its_id_and_time_field() -> None:
    assert [s.name for s in SOURCES] == list(TIE_ORDER)
    assert {s.name: (s.msgid, s.time_field) for s in SOURCES} == {
        "highres_imu": (105, "time_usec"), "raw_imu": (27, "time_usec"), "scaled_imu": (26, "time_boot_ms"),
        "scaled_imu2": (116, "time_boot_ms"), "scaled_imu3": (129, "time_boot_ms")}
    # then the onboard-log sources (DataFlash IMU instances, PX4 sensor_combined)
    assert imu_messages.IMU_CHOICES == ("auto", *TIE_ORDER, *(s.name for s in imu_messages.ONBOARD_SOURCES))


def test_auto_picks_the_highest_rate() -> None:
    found = streams_of(stream("highres_imu", 50), stream("raw_imu", 200), stream("scaled_imu2", 100))
    assert choose_stream(found, "auto", 1).source.name == "raw_imu"
    found = streams_of(stream("highres_imu", 100), stream("raw_imu", 50), stream("scaled_imu3", 400))
    assert choose_stream(found, "auto", 1).source.name == "scaled_imu3"


def test_auto_ranks_by_rate_not_by_sample_count() -> None:
    """RAW_IMU at 200 Hz for the last 10 s of a log whose HIGHRES_IMU ran at 50 Hz for 60 s."""
    slow = stream("highres_imu", 50, seconds=60.0)
    fast = stream("raw_imu", 200, seconds=10.0)
    fast.t_usec = [t + 50_000_000 for t in fast.t_usec]
    assert len(slow.t_usec) > len(fast.t_usec)
    assert choose_stream(streams_of(slow, fast), "auto", 1).source.name == "raw_imu"


@pytest.mark.parametrize("present", [combo for k in range(2, 6) for combo in itertools.combinations(TIE_ORDER, k)])
def test_auto_breaks_rate_ties_in_the_documented_order(present: tuple[str, ...]) -> None:
    found = streams_of(*(stream(name, 100) for name in reversed(present)))
    assert choose_stream(found, "auto", 1).source.name == present[0]


def test_auto_never_picks_a_stream_without_gyro_and_accel_data() -> None:
    """ArduPilot SITL's SCALED_IMU3 has zero gyro and accel (SIM_IMU_COUNT 2), at the same rate."""
    found = streams_of(stream("scaled_imu3", 400, values=ZERO_MOTION), stream("scaled_imu2", 200))
    assert choose_stream(found, "auto", 1).source.name == "scaled_imu2"
    # even when it would win the tie order
    found = streams_of(stream("highres_imu", 200, values=(0.0,) * 6 + (0.2, 0.1, -0.5)), stream("raw_imu", 200))
    assert choose_stream(found, "auto", 1).source.name == "raw_imu"


def test_only_streams_without_motion_data_is_an_input_error() -> None:
    found = streams_of(stream("scaled_imu3", 200, values=ZERO_MOTION))
    with pytest.raises(InputError, match="system 1 sends IMU messages without gyro/accelerometer data"):
        choose_stream(found, "auto", 1)


def test_asking_for_a_stream_without_motion_data_is_a_clear_error() -> None:
    found = streams_of(stream("scaled_imu3", 200, values=ZERO_MOTION), stream("raw_imu", 200))
    with pytest.raises(InputError) as exc:
        choose_stream(found, "scaled_imu3", 1)
    assert str(exc.value) == "SCALED_IMU3 of system 1 carries no gyro/accelerometer data"


def test_explicit_choice_wins_over_auto() -> None:
    found = streams_of(stream("highres_imu", 200), stream("raw_imu", 200), stream("scaled_imu2", 50))
    assert choose_stream(found, "scaled_imu2", 1).source.name == "scaled_imu2"
    assert choose_stream(found, "raw_imu", 1).source.name == "raw_imu"


def test_asking_for_an_absent_type_names_the_types_found() -> None:
    found = streams_of(stream("scaled_imu2", 200), stream("raw_imu", 200), stream("highres_imu", 200, sysid=2))
    with pytest.raises(InputError) as exc:
        choose_stream(found, "highres_imu", 1)
    message = str(exc.value)
    assert message == "no HIGHRES_IMU from system 1 (IMU messages found: RAW_IMU, SCALED_IMU2)"
    assert "\n" not in message


def test_streams_of_other_systems_are_ignored() -> None:
    found = streams_of(stream("highres_imu", 400, sysid=2), stream("raw_imu", 100, sysid=1))
    assert choose_stream(found, "auto", 1).source.name == "raw_imu"
    assert choose_stream(found, "auto", 2).source.name == "highres_imu"
    with pytest.raises(InputError, match=r"IMU messages found: none"):
        choose_stream(found, "raw_imu", 3)


def test_non_finite_highres_samples_are_flagged_invalid_and_counted() -> None:
    s = stream("highres_imu", 100, seconds=0.1)
    s.values[2] = (0.0, 0.0, -9.8, math.nan, 0.0, 0.0, 0.2, 0.1, -0.5)
    s.values[5] = (0.0, math.inf, -9.8, 0.0, 0.0, 0.0, 0.2, 0.1, -0.5)
    s.values[7] = (0.0, 0.0, -math.inf, 0.0, 0.0, -math.nan, 0.2, 0.1, -0.5)
    s.values[8] = (0.0, 0.0, -9.8, 0.0, 0.0, 0.0, math.nan, 0.1, -0.5)  # only the compass: usable
    samples = to_si(s)
    assert np.flatnonzero(~samples.valid).tolist() == [2, 5, 7]
    assert samples.non_finite == 3 and samples.saturated == 0
    assert np.all(np.isfinite(samples.mag_gauss))
    assert samples.mag_gauss[8].tolist() == [0.0, 0.1, -0.5]  # a non-finite mag component reads as 0


def test_saturated_int16_samples_are_flagged_invalid_and_counted() -> None:
    s = stream("raw_imu", 100, seconds=0.1)
    s.values[1] = (0, 0, -1000, 32767, 0, 0, 224, 80, -528)
    s.values[4] = (0, 0, -32768, 0, 0, 0, 224, 80, -528)
    s.values[6] = (32767, -32768, -1000, 0, -32768, 32767, 224, 80, -528)  # one sample, many limits
    s.values[9] = (0, 0, -1000, 32766, -32767, 0, 224, 80, -528)  # one count inside the range: fine
    samples = to_si(s)
    assert np.flatnonzero(~samples.valid).tolist() == [1, 4, 6]
    assert samples.saturated == 3 and samples.non_finite == 0


def test_magnetometer_zeros_mean_no_compass() -> None:
    samples = to_si(stream("raw_imu", 100, seconds=0.1, values=(0, 0, -1000, 1, 0, 0, 0, 0, 0)))
    assert not samples.has_mag and samples.valid.all()
    samples = to_si(stream("raw_imu", 100, seconds=0.1))
    assert samples.has_mag
