"""Sit between a flight controller and ground stations: route all traffic, add our attitude.

Reads the vehicle (--fc: serial, UDP, TCP, or a .tlog played at its recorded speed),
forwards every frame to every ground station (--gcs, may repeat) and every ground-station
frame to the vehicle (unless --no-uplink), bytes unchanged so MAVLink 2 signatures survive.
For each IMU sample it sends ATTITUDE_QUATERNION and ATTITUDE from the vehicle's system id
and component --compid (default 200, MAV_COMP_ID_IMU), with its own HEARTBEAT at 1 Hz;
the estimate is the same as `mavatt replay` computes from a log of the session.

It asks the vehicle for the IMU at --imu-rate and, unless --no-gnss, for the receiver's
GPS_RAW_INT at 5 Hz with SYSTEM_TIME at 1 Hz (SET_MESSAGE_INTERVAL, falling back to
REQUEST_DATA_STREAM), asks again while a rate stays low, and restores it after a ground
station's stream request would lower it. --mode auto (the default) and aided run the
GNSS-aided filter on a live link (fused until the first usable fix); --no-gnss makes them
fused. A .tlog as --fc decides as replay does (aided when the log has a 3-D fix). The
declination: --declination-deg, else the calibration file's, else the autopilot's own where
its automatic declination is off (COMPASS_DEC with COMPASS_AUTODEC 0, EKF2_MAG_DECL without
the lookup), else the World Magnetic Model at the first fix, else 0 (with a warning); the
status line says which. When the vehicle's HEARTBEAT is missing for 3 s
it sends nothing under its system id until the HEARTBEAT returns. A status line goes to
stderr every few seconds. Ctrl-C or SIGTERM stop it and close the recordings.

Connection strings are pymavlink's: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT,
tcpin:HOST:PORT, DEVICE[,BAUD], FILE.tlog.

Examples:
  mavatt serve --fc /dev/ttyACM0,115200                  # QGroundControl on this machine
  mavatt serve --fc udpin:0.0.0.0:14550 --gcs udpout:127.0.0.1:14551 --gcs tcpin:0.0.0.0:5761
  mavatt serve --fc tcp:127.0.0.1:5760 --replace-attitude --record flight.mcap --tlog flight.tlog
  mavatt serve --fc logs/sim_flight.tlog --speed 4
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import logging
import math
import os
import signal
import struct
import time
from array import array
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge import calibfile, declination
from bridge.declination import NO_DECLINATION, WMM_AT_FIX
from bridge.errors import ConfigError, InputError, MavattError
from bridge.live import router, spinloop, stream_rates, warmup
from bridge.live.transports import (
    Endpoint,
    Link,
    TcpServer,
    TlogFile,
    TlogPlayerLink,
    UdpIn,
    open_link,
    parse_connection,
)
from bridge.logs import attitude_message, gnss_messages, imu_messages, units
from bridge.logs.codec import Frame, MavlinkCodec
from bridge.logs.contents import AUTOPILOT_ARDUPILOT
from bridge.logs.delays import (
    DELAY_PARAMS,
    IMU_FILTER_PARAMS,
    NO_DELAY,
    RECEIVER_DELAY_PARAMS,
    SensorDelays,
    sensor_delays,
)
from bridge.logs.mcap_writer import McapRecorder
from bridge.logs.timeline import SampleClock, Verdict
from bridge.logs.tlog import TlogReader, TlogWriter
from calib.model import Calibration
from estimator import aided, latency
from estimator import quaternion as quat
from estimator.attitude import MODES, AttitudeEstimator, Estimate, EstimatorParams
from estimator.gnss import GnssFixes

logger = logging.getLogger(__name__)


DEFAULT_GCS = "udpout:127.0.0.1:14550"
DEFAULT_MODE = "auto"  # aided, unless --no-gnss (a played tlog: aided when it has a 3-D fix), as replay
SERVE_MODES = ("auto", *MODES)
MAX_HELD_FIXES = 64  # fixes waiting for the next IMU sample (the IMU stream not chosen yet, or stopped)
_GNSS_MSGIDS = gnss_messages.GNSS_MSGIDS  # GPS_RAW_INT, GPS2_RAW, SYSTEM_TIME
HEARTBEAT_PERIOD_S = 1.0
TICK_S = 0.05
MAV_TYPE_IMU = getattr(mav, "MAV_TYPE_IMU", 40)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fc", required=True, metavar="CONN",
                   help="the vehicle: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
                        "DEVICE[,BAUD] or FILE.tlog")
    p.add_argument("--gcs", action="append", default=[], metavar="CONN",
                   help=f"a ground station (may repeat; default {DEFAULT_GCS}, QGroundControl's port)")
    p.add_argument("--calib", metavar="FILE", help="calibration file (TOML) from `mavatt calib`")
    p.add_argument("--mode", choices=SERVE_MODES, default=DEFAULT_MODE,
                   help="auto (default): aided, unless --no-gnss (a .tlog as --fc: aided when it has a 3-D "
                        "fix, as replay); aided: GNSS-aided filter on the receiver's GPS_RAW_INT/GPS2_RAW, fused "
                        "until the first usable fix; fused: corrected by accelerometer and magnetometer; paper, "
                        "paper-literal: the paper's method (see replay)")
    p.add_argument("--no-gnss", action="store_true",
                   help="do not ask the vehicle for GPS_RAW_INT and do not aid with it: --mode auto and aided run "
                        "fused")
    p.add_argument("--literal-tuning", choices=("static", "dynamic"), default="dynamic",
                   help="the paper's tuning for --mode paper-literal (default: dynamic)")
    p.add_argument("--imu", choices=("auto", *imu_messages.BY_NAME), default="auto",
                   help="IMU message (default auto: ask for HIGHRES_IMU, fall back to RAW_IMU after 2 s)")
    p.add_argument("--imu-rate", type=float, default=100.0, metavar="HZ",
                   help="IMU rate to request from the vehicle (default: 100)")
    p.add_argument("--compid", type=int, default=attitude_message.MAV_COMP_ID_IMU, metavar="ID",
                   help="our component id (default: 200, MAV_COMP_ID_IMU)")
    p.add_argument("--replace-attitude", action="store_true",
                   help="drop the autopilot's ATTITUDE/ATTITUDE_QUATERNION towards the ground stations and "
                        "send ours in their place under the autopilot's component id (QGroundControl's "
                        "horizon then shows ours)")
    p.add_argument("--no-mag", action="store_true", help="ignore the magnetometer (no absolute heading)")
    p.add_argument("--declination-deg", type=float, metavar="D",
                   help="magnetic declination, east positive (default: the calibration file's, else the "
                        "autopilot's own where its automatic declination is off (ArduPilot COMPASS_DEC with "
                        "COMPASS_AUTODEC 0, PX4 EKF2_MAG_DECL without the lookup), else the World Magnetic Model "
                        "at the first GNSS fix, else 0)")
    p.add_argument("--imu-delay-ms", type=float, metavar="MS",
                   help="how late the vehicle's gyro and accelerometer are, from its low-pass before it sends them "
                        "(default: from ArduPilot's INS_GYRO_FILTER and INS_ACCEL_FILTER when the vehicle sends "
                        "them, else ArduPilot's defaults for an ArduPilot, each less half the stream's sample "
                        "interval; else 0; 0 turns it off; see replay)")
    p.add_argument("--gnss-delay-ms", type=float, metavar="MS",
                   help="how much older a receiver fix is than its stamp (default: an ArduPilot's GPS1_DELAY_MS "
                        "when set, else its u-blox driver's 120 ms; else 0; see replay)")
    p.add_argument("--record", metavar="FILE.mcap", help="record the session as MCAP (SPEC channels)")
    p.add_argument("--tlog", metavar="FILE.tlog",
                   help="record the session as a tlog: the vehicle's frames, the uplink, and ours")
    p.add_argument("--no-uplink", action="store_true",
                   help="do not forward ground-station traffic to the vehicle")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="a .tlog as --fc: play at X times its recorded speed (0: as fast as possible)")
    p.add_argument("--out-rate", type=float, default=None, metavar="HZ",
                   help="send our attitude at most this often (default: for every IMU sample)")
    p.add_argument("--status-interval", type=float, default=5.0, metavar="S",
                   help="seconds between status lines on stderr (default: 5; 0: none)")
    p.add_argument("--spin-ms", type=float, default=0.0, metavar="MS",
                   help="low latency: keep polling the sockets for MS ms after the last datagram before "
                        "sleeping, so the core never idles between IMU samples (costs a core at IMU rates "
                        "above 1000/MS Hz; helps most on virtual machines, whose idle cores wake slowly; "
                        "default 0: sleep at once)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class ServeConfig:
    """Everything ``serve`` needs, validated."""

    fc: Endpoint
    gcs: tuple[Endpoint, ...]
    calibration: Calibration | None = None
    mode: str = DEFAULT_MODE  # auto, or one of estimator.attitude.MODES
    gnss: bool = True  # False: --no-gnss
    literal_tuning: str = "dynamic"
    imu: str = "auto"
    imu_rate_hz: float = 100.0
    compid: int = attitude_message.MAV_COMP_ID_IMU
    replace_attitude: bool = False
    use_mag: bool = True
    declination_deg: float | None = None
    imu_delay_ms: float | None = None
    gnss_delay_ms: float | None = None
    record: str | None = None
    tlog: str | None = None
    uplink: bool = True
    speed: float = 1.0
    out_rate_hz: float | None = None
    status_interval_s: float = 5.0
    spin_s: float = 0.0
    stale_s: float = router.STALE_S
    backoff_initial_s: float = 0.25
    backoff_max_s: float = 5.0
    select_wait_s: float = 2.0
    max_write_buffer: int = 256 * 1024  # per link: bytes queued for a peer that does not read, then drops

    def __post_init__(self) -> None:
        if self.mode not in SERVE_MODES:
            raise ConfigError(f"mode must be one of {', '.join(SERVE_MODES)}, not {self.mode!r}")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ServeConfig:
        fc = parse_connection(args.fc)
        gcs = tuple(parse_connection(c) for c in (args.gcs or [DEFAULT_GCS]))
        for g in gcs:
            if isinstance(g, TlogFile):
                raise ConfigError(f"--gcs {g}: a ground station cannot be a file (use --tlog to record)")
        if not 1 <= args.compid <= 255:
            raise ConfigError(f"--compid must be in 1..255, got {args.compid}")
        if args.compid == 1:
            raise ConfigError("--compid 1 is the autopilot's component: ours would break its sequence numbers "
                              "(use --replace-attitude to show ours in the autopilot's place)")
        if not (math.isfinite(args.imu_rate) and 0 < args.imu_rate <= 10_000):
            raise ConfigError(f"--imu-rate must be in (0, 10000] Hz, got {args.imu_rate:g}")
        if args.out_rate is not None and not (math.isfinite(args.out_rate) and args.out_rate > 0):
            raise ConfigError(f"--out-rate must be > 0 Hz, got {args.out_rate:g}")
        if not (math.isfinite(args.speed) and args.speed >= 0):
            raise ConfigError(f"--speed must be >= 0, got {args.speed:g}")
        if args.status_interval < 0:
            raise ConfigError("--status-interval must be >= 0")
        if not (math.isfinite(args.spin_ms) and 0 <= args.spin_ms <= 1000):
            raise ConfigError(f"--spin-ms must be in [0, 1000], got {args.spin_ms:g}")
        if args.record and not args.record.lower().endswith(".mcap"):
            raise ConfigError(f"--record {args.record}: the file must end in .mcap")
        if args.tlog and not args.tlog.lower().endswith(".tlog"):
            raise ConfigError(f"--tlog {args.tlog}: the file must end in .tlog")
        if args.declination_deg is not None and not math.isfinite(args.declination_deg):
            raise ConfigError("--declination-deg must be a finite number")
        sensor_delays(args.imu_delay_ms, args.gnss_delay_ms, {}, {}, 0)  # refuses a delay out of range
        return cls(
            fc=fc, gcs=gcs, calibration=calibfile.load(args.calib) if args.calib else None, mode=args.mode,
            gnss=not args.no_gnss, literal_tuning=args.literal_tuning, imu=args.imu, imu_rate_hz=args.imu_rate,
            compid=args.compid,
            replace_attitude=args.replace_attitude, use_mag=not args.no_mag, declination_deg=args.declination_deg,
            imu_delay_ms=args.imu_delay_ms, gnss_delay_ms=args.gnss_delay_ms, record=args.record, tlog=args.tlog,
            uplink=not args.no_uplink, speed=args.speed,
            out_rate_hz=args.out_rate, status_interval_s=args.status_interval, spin_s=args.spin_ms / 1000.0)


# Time and the nine acc/gyro/mag fields lead each IMU message's payload, in this order.
_IMU_HEAD = {27: struct.Struct("<Q9h"), 105: struct.Struct("<Q9f"), 26: struct.Struct("<I9h"),
             116: struct.Struct("<I9h"), 129: struct.Struct("<I9h")}


@dataclass(frozen=True)
class TlogLook:
    """What a played tlog tells about one system before it plays (see :func:`tlog_lookahead`)."""

    imu: str  # the IMU message replay chooses
    has_mag: bool  # its magnetometer carries data somewhere (replay's use_mag)
    params: dict[tuple[int, str], float]  # the log's PARAM_VALUEs of the system (the last of each)
    place: tuple[float, float, float, int] | None  # the first usable fix, as replay's first_place
    interval_s: float  # the IMU stream's median step, s (replay's sample interval; 0: unknown)


def tlog_lookahead(path: str, imu: str) -> dict[int, TlogLook]:
    """For a .tlog as --fc: per system id, what replay decides from the log before it runs —
    the IMU message (:func:`bridge.logs.imu_messages.choose_stream` on the whole log, as replay calls
    it), whether its magnetometer carries data anywhere, the parameters (for the declination's
    precedence) and the first usable receiver fix (for ``--mode auto`` and the World Magnetic
    Model's declination).

    A live link cannot see ahead; a file can. Reads only the head of each IMU payload
    (time, nine fields) and keeps the first and last 2000 samples' fields, which is all that
    the choice looks at; decodes receiver messages only until a dated usable fix is found.
    """
    streams: dict[tuple[int, str], imu_messages.RawStream] = {}
    tails: dict[tuple[int, str], deque] = {}
    mags: dict[tuple[int, str], bool] = {}
    params: dict[tuple[int, str], float] = {}
    places: dict[int, tuple[float, float, float, int]] = {}  # sysid → first usable fix (dated when one is)
    gnss = gnss_messages.PerMessageGnss()
    codec = MavlinkCodec()
    for record in TlogReader(path, chunk_size=1 << 16):
        f = record.frame
        if f.msgid == router.PARAM_VALUE:
            msg = codec.decode(f)
            if msg is not None:
                name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
                params[(f.sysid, name.rstrip("\x00"))] = float(msg.param_value)
            continue
        if f.msgid in gnss_messages.GNSS_MSGIDS:
            place = places.get(f.sysid)
            if place is not None and place[3] > 0:
                continue  # a dated fix is what replay's first_place prefers: nothing better to find
            msg = codec.decode(f)
            if msg is None:
                continue
            if f.msgid == gnss_messages.SYSTEM_TIME:
                gnss.system_time(f.sysid, int(msg.time_unix_usec), int(msg.time_boot_ms))
                continue
            one = gnss.one(f.sysid, msg, gnss_messages.RECEIVER[f.msgid], 0)
            found = declination.first_place(one) if one is not None else None
            if found is not None and (place is None or found[3] > 0):  # the first; the first dated beats it
                places[f.sysid] = found
            continue
        head = _IMU_HEAD.get(f.msgid)
        if head is None or f.msgid not in imu_messages.BY_MSGID:
            continue
        start = 10 if f.version == 2 else 6
        payload = f.buf[start:start + f.buf[1]]
        if len(payload) < head.size:
            payload += bytes(head.size - len(payload))  # MAVLink 2 trims trailing zeros
        row = head.unpack_from(payload)
        src = imu_messages.BY_MSGID[f.msgid]
        key = (f.sysid, src.name)
        stream = streams.get(key)
        if stream is None:
            stream = streams[key] = imu_messages.RawStream(f.sysid, src, array("q"), [], [])
            tails[key] = deque(maxlen=2000)
            mags[key] = False
        stream.t_usec.append(row[0] if src.time_field == "time_usec" else row[0] * 1000)
        values = row[1:]
        (stream.values if len(stream.values) < 2000 else tails[key]).append(values)
        if not mags[key] and any(v != 0 and math.isfinite(v) for v in values[6:]):
            mags[key] = True
    for key, tail in tails.items():
        streams[key].values.extend(tail)
    out: dict[int, TlogLook] = {}
    for sysid in sorted({k[0] for k in streams}):
        try:
            chosen = imu_messages.choose_stream(streams, imu, sysid)
        except InputError as exc:
            logger.warning("%s: %s", path, exc)
            continue
        steps = np.diff(np.asarray(chosen.t_usec, dtype=np.int64))
        steps = steps[steps > 0]
        out[sysid] = TlogLook(chosen.source.name, mags[(sysid, chosen.source.name)],
                              {k: v for k, v in params.items() if k[0] == sysid}, places.get(sysid),
                              float(np.median(steps)) * 1e-6 if steps.size else 0.0)
    return out


# --------------------------------------------------------------------------- per vehicle
def declination_turn(wanted_rad: float, est: AttitudeEstimator) -> float:
    """How far (rad, about down) to turn the estimator's attitude so that its heading is the
    field's with the declination ``wanted_rad``: the estimator's heading is the field's with its
    own declination and the correction it has learned to it (``declination_correction_rad``), and
    the wanted one, given, is exact."""
    return wanted_rad - (est.current_declination_rad + est.declination_correction_rad)


@dataclass
class VehicleStats:
    samples: int = 0  # IMU messages of the chosen type
    used: int = 0  # accepted by the estimator
    saturated: int = 0
    non_finite: int = 0
    duplicates: int = 0
    reordered: int = 0
    resets: int = 0
    emitted: int = 0  # ATTITUDE_QUATERNION sent
    suppressed: int = 0  # estimates not sent: vehicle not live
    replaced: int = 0
    fixes_received: int = 0  # GPS_RAW_INT / GPS2_RAW from the vehicle
    fixes_repeated: int = 0  # the receiver's latest fix sent again (same time): not fed twice
    fixes_unplaced: int = 0  # in UNIX time with no SYSTEM_TIME to put it on the boot clock
    fixes_no_fix: int = 0  # not a usable 3-D fix: not fed
    fixes_fed: int = 0  # passed to the estimator (aided mode)
    fixes_dropped: int = 0  # held across a flight-controller reset, or more than MAX_HELD_FIXES held


_COUNT_FIELDS = tuple(f.name for f in dataclasses.fields(aided.AidedCounts))


@dataclass
class Vehicle:
    """One vehicle (system id): its IMU stream, receiver fixes, estimator, declination and counters.

    Declination (:mod:`bridge.declination`): ``given`` is what --declination-deg, the calibration
    file or the autopilot's parameters say (None: none of them); else the World Magnetic Model at
    the first fix — looked up by the aided estimator itself when it was built without a given
    declination, else by us at the first usable dated fix (``wmm_deg``) —, else 0. A declination
    learned after the estimator was built turns our output about down (``q_out``).
    """

    sysid: int
    planner: stream_rates.ImuStreamPlanner
    params: EstimatorParams
    config: ServeConfig
    gnss_planner: stream_rates.GnssStreamPlanner | None = None
    acks: stream_rates.AckMatcher = field(default_factory=stream_rates.AckMatcher)
    clock: SampleClock = field(default_factory=SampleClock)
    estimator: AttitudeEstimator | None = None
    last: Estimate | None = None
    stats: VehicleStats = field(default_factory=VehicleStats)
    given: tuple[float, str] | None = None  # (deg, source) from the flag, the calibration or the parameters
    from_log: bool = False  # a played tlog: parameters and place decided from the whole log before it plays
    # the declination and IMU low-pass parameters seen
    autopilot_params: dict[tuple[int, str], float] = field(default_factory=dict)
    place: tuple[float, float, float, int] | None = None  # first usable dated fix (lat°, lon°, alt m, UTC µs)
    wmm_deg: float | None = None  # the World Magnetic Model's declination there
    mag_factor: float | None = None  # HIGHRES_IMU magnetometer scale, decided once
    alignment_said: bool = False
    last_emit_t: int | None = None
    last_input: tuple = ()  # (t_usec, gyro, accel, mag) of the last accepted sample, SI as fed to the estimator
    scale: units.RawScale = units.ARDUPILOT_SCALE  # RAW_IMU counts → SI, as replay's
    imu_t_usec: int = 0  # the latest accepted IMU sample's time: the arrival time of a fix that comes now
    _held: list[GnssFixes] = field(default_factory=list)  # fixes for the next IMU sample
    _last_fix_time: dict[int, int] = field(default_factory=dict)  # receiver → time_usec of its latest fix
    _follows_wmm: bool = False  # the estimator takes the declination from the model at the first fix itself
    _wanted_declination: float | None = None  # rad, what the output's declination should be (None: the estimator's)
    _gnss_done: dict[str, int] = field(default_factory=dict)  # the counts of the estimators before a reset
    _no_declination_said: bool = False
    autopilot: tuple[int, int] | None = None  # (MAV_AUTOPILOT, MAV_TYPE) from its HEARTBEAT, once seen
    delays: SensorDelays = NO_DELAY  # how late its IMU samples and fixes are (bridge.logs.delays)
    sample_interval_s: float = 0.0  # the IMU stream's interval: a played log's or the rate asked for, then its own
    _delays_interval_s: float = 0.0  # the interval the delays were last worked out with

    # ------------------------------------------------------------------ declination
    def declination_now(self) -> tuple[float, str]:
        """(deg, source) of the declination in our output now."""
        if self.given is not None:
            return self.given
        if self._follows_wmm or (self.estimator is None and self.params.mode == "aided"):
            if self.place is None:
                return 0.0, f"{WMM_AT_FIX}: none yet"
            est = self.estimator
            return (math.degrees(est.current_declination_rad) if est is not None else self.wmm_deg or 0.0), WMM_AT_FIX
        if self.wmm_deg is not None:
            return self.wmm_deg, WMM_AT_FIX
        return 0.0, NO_DECLINATION

    def set_param(self, name: str, value: float) -> None:
        """A declination or IMU low-pass parameter from the autopilot (PARAM_VALUE): the precedence again."""
        self.autopilot_params[(self.sysid, name)] = value
        self.refresh_delays()
        cfg = self.config
        given = declination.given_declination(cfg.declination_deg, cfg.calibration, self.autopilot_params,
                                              self.sysid, "autopilot")
        if given != self.given:
            self.given = given
            deg, source = self.declination_now()
            logger.info("system %d: declination %.3f° (%s)", self.sysid, deg, source)
            self._refresh_yaw_fix()

    def set_autopilot(self, autopilot: tuple[int, int]) -> None:
        """Its flight controller's HEARTBEAT (autopilot, vehicle type): the IMU delay's defaults."""
        self.autopilot = autopilot
        self.refresh_delays()

    def refresh_delays(self) -> None:
        autopilots = {self.sysid: self.autopilot} if self.autopilot is not None else {}
        cfg = self.config
        delays = sensor_delays(cfg.imu_delay_ms, cfg.gnss_delay_ms, self.autopilot_params, autopilots, self.sysid,
                               self.sample_interval_s)
        self._delays_interval_s = self.sample_interval_s
        if delays != self.delays:
            self.delays = delays
            if self.estimator is not None:
                self.estimator.set_imu_delay(delays.gyro_s)
            logger.info("system %d: IMU %.1f ms late (%s): our attitude carried %s over it; receiver fixes "
                        "%.0f ms older than their stamps (%s)", self.sysid, delays.gyro_s * 1e3, delays.source,
                        "forward" if delays.gyro_s >= 0.0 else "back", delays.receiver_s * 1e3,
                        delays.receiver_source)

    def _learn_place(self, fixes: GnssFixes) -> None:
        """The first usable dated fix: the World Magnetic Model's declination there."""
        if self.place is not None or not (fixes.usable()[0] and fixes.utc_usec[0] > 0):
            return
        self.place = (float(fixes.lat_deg[0]), float(fixes.lon_deg[0]), float(fixes.alt_m[0]),
                      int(fixes.utc_usec[0]))
        dec = aided.declination_at(self.place, None)
        self.wmm_deg = math.degrees(dec) if dec is not None else None
        if self.given is None and self.wmm_deg is not None:
            logger.info("system %d: declination %.3f° from the World Magnetic Model at the first fix (%.6f°, "
                        "%.6f°)", self.sysid, self.wmm_deg, self.place[0], self.place[1])
            self._refresh_yaw_fix()

    def _wanted_declination_rad(self) -> float | None:
        """The declination our output should have, None when it is the estimator's own (the model at the fix)."""
        if self.given is not None:
            return math.radians(self.given[0])
        if self._follows_wmm:
            return None
        return math.radians(self.wmm_deg) if self.wmm_deg is not None else 0.0

    def _refresh_yaw_fix(self) -> None:
        self._wanted_declination = None if self.estimator is None else self._wanted_declination_rad()

    def q_out(self, est: Estimate) -> np.ndarray:
        """The estimate's q_nb carried forward over the IMU's delay, with a declination learned after
        the alignment applied (rotation about down)."""
        q_nb = est.q_nb
        if self.delays.gyro_s:
            q_nb = latency.advance(q_nb, est.rate_rad_s, self.delays.gyro_s)
        turn = 0.0 if self._wanted_declination is None else declination_turn(self._wanted_declination, self.estimator)
        return q_nb if turn == 0.0 else quat.multiply(quat.from_euler(0.0, 0.0, turn), q_nb)

    # ------------------------------------------------------------------ receiver fixes
    def take_fix(self, msg, receiver: int, gnss: gnss_messages.PerMessageGnss) -> None:
        """A GPS_RAW_INT (``receiver`` 0) or GPS2_RAW (1) from the vehicle: a one-fix :class:`GnssFixes`
        arriving at the latest IMU sample's time, held for the next sample (aided mode); the first
        usable dated one places the vehicle for the World Magnetic Model."""
        st = self.stats
        st.fixes_received += 1
        aided_mode = self.params.mode == "aided"
        if not aided_mode and self.place is not None:
            return  # the other modes need only the first place
        t = int(msg.time_usec)
        if self._last_fix_time.get(receiver) == t:
            st.fixes_repeated += 1  # a stream faster than the receiver repeats its latest fix
            return
        self._last_fix_time[receiver] = t
        one = gnss.one(self.sysid, msg, receiver, self.imu_t_usec)
        if one is None:
            st.fixes_unplaced += 1
            return
        self._learn_place(one)
        if not aided_mode:
            return
        if not one.usable()[0]:
            # Not fed: the aided estimator queues every fix until the first usable one, and a receiver
            # without a lock sends them for as long as it has none.
            st.fixes_no_fix += 1
            return
        held = self._held
        if len(held) >= MAX_HELD_FIXES:
            del held[0]
            st.fixes_dropped += 1
        held.append(one)

    def gnss_counts(self) -> dict[str, int] | None:
        """What aided mode did with the fixes, over every estimator of the session (None in other modes)."""
        if self.params.mode != "aided":
            return None
        out = dict.fromkeys(_COUNT_FIELDS, 0)
        out["during_alignment"] = 0
        for k, n in self._gnss_done.items():
            out[k] += n
        est = self.estimator
        if est is not None:
            counts = est.gnss_counts
            for k in _COUNT_FIELDS:
                out[k] += getattr(counts, k)
            out["during_alignment"] += est.gnss_fixes_during_alignment
        return out

    # ------------------------------------------------------------------ IMU samples
    def process(self, msg, now: float) -> Estimate | None:
        """One IMU message of the chosen type → the estimate for it (None if rejected)."""
        src = self.planner.source
        st = self.stats
        st.samples += 1
        cal = self.config.calibration
        s = imu_messages.live_sample(msg, src, self.scale)
        if not s.finite:
            st.non_finite += 1
            return None
        if s.saturated:
            st.saturated += 1
            return None
        verdict = self.clock.accept(s.t_usec)
        if verdict == Verdict.DUPLICATE:
            st.duplicates += 1
            return None
        if verdict == Verdict.REORDERED:
            st.reordered += 1
            return None
        held = self._held
        if verdict == Verdict.RESET or self.estimator is None:
            if verdict == Verdict.RESET:
                st.resets += 1
                logger.warning("system %d: IMU time jumped back (flight controller reboot?): estimator restarted",
                               self.sysid)
                # Fixes that came between the last sample before the reboot and this one are stamped on the
                # old clock: dropped. The receiver's next fixes go to the new estimator.
                st.fixes_dropped += len(held)
                held = self._held = []
                self._last_fix_time.clear()
            self._new_estimator()
            self.last_emit_t = None
        self._track_interval()
        self.imu_t_usec = s.t_usec
        gnss = None
        if held:  # only when a fix came since the last sample: nothing is built for the others
            gnss = (held[0] if len(held) == 1 else GnssFixes.concatenate(held)).lagged(self.delays.fix_shift_usec)
            self._held = []
            st.fixes_fed += len(gnss)
        mag = s.mag_gauss
        if src.floats:
            if self.mag_factor is None and np.any(mag != 0.0):
                self.mag_factor = units.highres_mag_scale(float(np.linalg.norm(mag)))
                if self.mag_factor != 1.0:
                    logger.warning("system %d: HIGHRES_IMU magnetometer reads ~10⁶ too large (ArduPilot before "
                                   "2026 sends µG): rescaled by 1e-6", self.sysid)
            if self.mag_factor is not None and self.mag_factor != 1.0:
                mag = mag * self.mag_factor
        accel = s.accel_m_s2
        if cal is not None:
            accel = accel - np.asarray(cal.accel_bias_m_s2)
            if np.any(mag != 0.0):
                mag = mag - np.asarray(cal.mag_offset_gauss)
        est = self.estimator.update(s.t_usec, s.gyro_rad_s, accel, mag if self.params.use_mag else None, gnss)
        if gnss is not None and self._follows_wmm and self.given is not None:
            self._refresh_yaw_fix()  # the estimator may have taken the model's declination at this fix
        self.last_input = (s.t_usec, s.gyro_rad_s, accel, mag)
        st.used += 1
        self.last = est
        if est.aligned and not self.alignment_said:
            self._say_alignment()
        return est

    def _track_interval(self) -> None:
        """The stream's sample interval (the IMU delay takes half of it off ArduPilot's point
        samples, :mod:`bridge.logs.delays`): the sample clock's median of its recent steps (gaps,
        duplicates, reordered samples and reboots left out), once it has a few; the delays worked
        out again when it has moved by a tenth since they were."""
        typical = self.clock.typical_interval_usec()
        if typical is None:
            return
        self.sample_interval_s = typical * 1e-6
        used = self._delays_interval_s
        if used == 0.0 or abs(self.sample_interval_s - used) > 0.1 * used:
            self.refresh_delays()

    def _new_estimator(self) -> None:
        old = self.estimator
        if old is not None and old.gnss_counts is not None:
            counts = old.gnss_counts
            for k in _COUNT_FIELDS:
                self._gnss_done[k] = self._gnss_done.get(k, 0) + getattr(counts, k)
            self._gnss_done["during_alignment"] = (self._gnss_done.get("during_alignment", 0)
                                                   + old.gnss_fixes_during_alignment)
        p = self.params
        if self.given is not None:
            dec, known = math.radians(self.given[0]), True
        elif p.mode == "aided":  # the estimator takes the model's declination at the first fix, as replay's
            dec, known = 0.0, False
        else:
            dec, known = math.radians(self.wmm_deg) if self.wmm_deg is not None else 0.0, True
        self._follows_wmm = not known
        params = dataclasses.replace(p, declination_rad=dec, declination_known=known)
        model = self.config.calibration.gyro if self.config.calibration is not None else None
        self.estimator = AttitudeEstimator(params, model)
        self.estimator.set_imu_delay(self.delays.gyro_s)
        self._refresh_yaw_fix()
        self.alignment_said = False

    def _say_alignment(self) -> None:
        self.alignment_said = True
        s = self.estimator.summary
        al = s.alignment
        how = "ended by motion" if s.ended_by_motion else "full window at rest"
        deg, source = self.declination_now()
        logger.info("system %d: aligned over %d samples (%s): roll %.2f° pitch %.2f° yaw %.2f°%s; mode %s; "
                    "declination %.3f° (%s)", self.sysid, s.samples, how, math.degrees(al.roll_rad),
                    math.degrees(al.pitch_rad), math.degrees(al.yaw_rad),
                    "" if al.has_heading else " (no heading: no magnetometer data)", self.params.mode, deg, source)
        if source == NO_DECLINATION and self.params.use_mag and not self._no_declination_said:
            self._no_declination_said = True
            logger.warning("system %d: no declination known (no --declination-deg, calibration or autopilot "
                           "parameter, and no GNSS fix yet): heading is magnetic until a fix comes; the vehicle's "
                           "own yaw is true heading", self.sysid)

    def alignment_state(self) -> str:
        if self.estimator is None:
            return "no samples"
        if self.estimator.aligned:
            return "aligned"
        return "aligning"

    def delays_state(self) -> str:
        """For the status line: how late the IMU and the receiver's fixes are taken to be, and why;
        once aided mode has started, the receiver's lag it has learned since."""
        d = self.delays
        learned = self.estimator.gnss_learned_noise if self.estimator is not None else None
        if not (d.gyro_s or d.receiver_s or learned is not None):
            return "no sensor delay"
        parts = [f"IMU {d.gyro_s * 1e3:.1f} ms late ({d.source})"] if d.gyro_s else []
        if learned is not None:
            lag_ms = (d.receiver_s + learned.receiver_lag_correction_s) * 1e3
            parts.append(f"fixes {d.receiver_s * 1e3:.0f} ms old ({d.receiver_source}; learned {lag_ms:.0f} ms)"
                         if d.receiver_s else f"fixes {lag_ms:.0f} ms old (learned)")
        elif d.receiver_s:
            parts.append(f"fixes {d.receiver_s * 1e3:.0f} ms old ({d.receiver_source})")
        return ", ".join(parts)

    def gnss_state(self) -> str:
        """For the status line: the receiver stream, the fixes and what the estimator made of them."""
        st = self.stats
        parts = []
        if self.gnss_planner is not None and self.gnss_planner.started:
            parts.append(self.gnss_planner.describe())
        text = f"fixes {st.fixes_received} in"
        counts = self.gnss_counts()
        if counts is not None:
            text += (f", {counts['fixes_used']} used, {counts['fixes_rejected']} rejected, {counts['fixes_stale']} "
                     f"late, {counts['during_alignment']} in the alignment, {st.fixes_no_fix} without 3-D fix")
        if st.fixes_repeated or st.fixes_unplaced or st.fixes_dropped:
            text += (f" ({st.fixes_repeated} repeated, {st.fixes_unplaced} without SYSTEM_TIME, "
                     f"{st.fixes_dropped} dropped)")
        parts.append(text)
        return "GNSS " + "; ".join(parts)


# --------------------------------------------------------------------------- the service
class Service:
    """The bridge: links, routing, estimation, recordings. ``await start()``, then ``await wait()``."""

    def __init__(self, config: ServeConfig) -> None:
        self.config = config
        self.codec = MavlinkCodec()
        self.router = router.Router(compid=config.compid, replace_attitude=config.replace_attitude,
                                    uplink=config.uplink, inspect_vehicle_attitude=config.record is not None,
                                    stale_s=config.stale_s)
        self.vehicles: dict[int, Vehicle] = {}
        self.fc: Link | None = None
        self.gcs: list[Link] = []
        self.mcap: McapRecorder | None = None
        self.tlog: TlogWriter | None = None
        self.stop_event = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._look: dict[int, TlogLook] = {}  # a played tlog: what replay decides from it, per system
        self.gnss = gnss_messages.PerMessageGnss()  # SYSTEM_TIME per system: the boot ↔ UNIX clock
        self._fc_writable = True
        self._signed_said = False
        self._status_prev: tuple[float, dict] | None = None
        self.out_frames = 0
        self.out_dropped = 0
        self.up_frames = 0
        self._period_us = None if config.out_rate_hz is None else 1e6 / config.out_rate_hz
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        cfg = self.config
        kw = {"backoff_initial_s": cfg.backoff_initial_s, "backoff_max_s": cfg.backoff_max_s,
              "max_write_buffer": cfg.max_write_buffer}
        if isinstance(cfg.fc, TlogFile):
            if not os.path.isfile(cfg.fc.path):
                raise ConfigError(f"--fc {cfg.fc.path}: no such file")
            self._look = tlog_lookahead(cfg.fc.path, cfg.imu)
            self._fc_writable = False
        self.warm_up()
        try:
            if cfg.record:
                self.mcap = McapRecorder(cfg.record)
            if cfg.tlog:
                self.tlog = TlogWriter(cfg.tlog)
            for k, endpoint in enumerate(cfg.gcs):
                link = open_link(endpoint, f"gcs{k + 1}" if len(cfg.gcs) > 1 else "gcs", self._on_gcs_frames, **kw)
                self.gcs.append(link)
                await link.start()
            self.fc = open_link(cfg.fc, "fc", self._on_fc_frames, speed=cfg.speed, **kw)
            if isinstance(self.fc, TlogPlayerLink):
                # A log plays once: give ground stations we connect to a moment before it starts.
                waits = [g.connected_event.wait() for g in self.gcs if hasattr(g, "connected_event")
                         and not isinstance(g.endpoint, TcpServer)]
                if waits:
                    tasks = [asyncio.ensure_future(w) for w in waits]
                    await asyncio.wait(tasks, timeout=2.0)
                    for t in tasks:
                        t.cancel()
            await self.fc.start()
        except BaseException:
            await self.close()
            raise
        for link in [self.fc, *self.gcs]:
            if isinstance(link.endpoint, (UdpIn, TcpServer)) and link.local_address is not None:
                logger.info("%s: listening on %s:%d", link.label, *link.local_address)
        logger.info("serving %s -> %s%s%s", self.fc.label, ", ".join(g.label for g in self.gcs),
                    "" if cfg.uplink else " (no uplink)", ", replacing the autopilot's attitude"
                    if cfg.replace_attitude else "")
        self._tasks.append(asyncio.create_task(self._ticker(), name="serve-tick"))
        # Everything allocated so far (modules, dialect tables) lives as long as the process: keep the
        # collector's full passes off it, so a pass costs microseconds instead of ~50 ms at 1 kHz.
        gc.freeze()

    def warm_up(self) -> None:
        """Before any link opens, compile (a machine's first run) or load the estimator's kernels
        for every mode a vehicle may get, ATTITUDE's Euler angles, and the World Magnetic Model's
        coefficients (~10 ms at the first lookup): the first samples and the first fix of a link
        then wait for none of it."""
        cfg = self.config
        model = cfg.calibration.gyro if cfg.calibration is not None else None
        with_fix = [look.place is not None for look in self._look.values()] or [True]  # live: a fix may come
        for mode in sorted({declination.resolve_mode(cfg.mode, not cfg.gnss, fix) for fix in with_fix}):
            warmup.warm_up(EstimatorParams(mode=mode, literal_tuning=cfg.literal_tuning, use_mag=cfg.use_mag), model)
        quat.to_euler_scalar(1.0, 0.0, 0.0, 0.0)
        aided.declination_at((0.0, 0.0, 0.0, warmup.DATE_UTC_USEC), None)

    async def wait(self) -> None:
        """Until stopped (signal, :meth:`stop`) or a played tlog ends."""
        waits = [asyncio.ensure_future(self.stop_event.wait())]
        if isinstance(self.fc, TlogPlayerLink):
            waits.append(asyncio.ensure_future(self.fc.finished.wait()))
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()

    def stop(self) -> None:
        self.stop_event.set()

    async def close(self) -> None:
        """Close links and recordings (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        links = ([self.fc] if self.fc is not None else []) + self.gcs
        for link in links:
            await link.close()
        errors = []
        for rec in (self.mcap, self.tlog):
            if rec is not None:
                try:
                    rec.close()
                except MavattError as exc:
                    errors.append(exc)
        if errors:
            raise errors[0]

    # ------------------------------------------------------------------ helpers
    def _now(self) -> float:
        return self.fc.clock() if self.fc is not None else time.monotonic()

    def _record(self, data: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(time.time_ns() // 1000, data)

    def _to_gcs(self, data: bytes, frames: int = 1) -> None:
        """Send to every ground station now (``data`` holds ``frames`` whole frames)."""
        for link in self.gcs:
            if link.send(data):
                self.out_frames += frames
            else:
                self.out_dropped += frames

    def _send_ours(self, data: bytes) -> None:
        self._to_gcs(data)
        self._record(data)

    def _vehicle(self, sysid: int) -> Vehicle:
        v = self.vehicles.get(sysid)
        if v is None:
            cfg = self.config
            imu, use_mag = cfg.imu, cfg.use_mag
            look = self._look.get(sysid)
            if look is not None:  # a played tlog: decided from the whole log, as replay does
                imu = look.imu
                use_mag = use_mag and look.has_mag
            # A live link may get a fix at any time: auto is aided there (fused until the first usable fix).
            mode = declination.resolve_mode(cfg.mode, not cfg.gnss, look.place is not None if look else True)
            label = f"system {sysid}"
            planner = stream_rates.ImuStreamPlanner(imu, cfg.imu_rate_hz, label=label, select_wait_s=cfg.select_wait_s)
            planner.sending = self._fc_writable
            gnss_planner = None
            if cfg.gnss:
                gnss_planner = stream_rates.GnssStreamPlanner(label=label)
                gnss_planner.sending = self._fc_writable
            params = EstimatorParams(mode=mode, literal_tuning=cfg.literal_tuning, use_mag=use_mag)
            if cfg.calibration is not None:
                params = cfg.calibration.tuned(params)
            v = Vehicle(sysid, planner, params, cfg, gnss_planner=gnss_planner, scale=units.raw_scale(cfg.calibration),
                        from_log=look is not None,
                        sample_interval_s=look.interval_s if look is not None else 1.0 / cfg.imu_rate_hz)
            if look is not None:
                v.given = declination.given_declination(cfg.declination_deg, cfg.calibration, look.params, sysid)
                v.autopilot_params.update(look.params)
                v.refresh_delays()
                if look.place is not None and mode != "aided":  # replay's: the model at the log's first fix
                    dec = aided.declination_at(look.place, None)
                    v.wmm_deg = math.degrees(dec) if dec is not None else None
            else:
                v.given = declination.given_declination(cfg.declination_deg, cfg.calibration, {}, sysid)
            self.vehicles[sysid] = v
        return v

    def _send_requests(self, v: Vehicle, requests: list) -> None:
        if not requests or not self._fc_writable or not self.router.live(v.sysid):
            return
        v.acks.sent(requests, self._now())
        target_comp = self.router.vehicle(v.sysid).autopilot_compid or 1
        for req in requests:
            if isinstance(req, stream_rates.SetMessageInterval):
                msg = mav.MAVLink_command_long_message(v.sysid, target_comp, stream_rates.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                       0, float(req.msgid), float(req.interval_us), 0, 0, 0, 0, 0)
            else:
                msg = mav.MAVLink_request_data_stream_message(v.sysid, target_comp, req.stream_id, req.rate_hz,
                                                              1 if req.start else 0)
            self._send_up(msg, v.sysid)

    def _send_up(self, msg, sysid: int) -> None:
        data = self.codec.pack(msg, sysid=sysid, compid=self.config.compid)
        self.fc.send(data)
        self._record(data)

    # ------------------------------------------------------------------ vehicle side
    def _on_fc_frames(self, link: Link, peer: object, frames: list[Frame]) -> None:
        now = link.clock()
        rt = self.router
        tlog = self.tlog
        for frame in frames:
            route = rt.from_vehicle(frame, now)
            action = route.action
            if action is router.Action.FORWARD:
                self._to_gcs(frame.buf)
            if tlog is not None:
                self._record(frame.buf)
            if route.inspect:
                self._inspect_vehicle(frame, now)
            elif frame.msgid in _GNSS_MSGIDS:
                self._on_gnss(frame, now)
            if action is router.Action.REPLACE:
                self._replace(frame)
            if frame.signed and not self._signed_said:
                self._signed_said = True
                logger.warning("the vehicle link is signed: its frames are forwarded unchanged, but mavatt's own "
                               "messages are unsigned (a ground station that requires signing drops them)")
        if rt.has_changes:
            self._liveness(now)

    def _inspect_vehicle(self, frame: Frame, now: float) -> None:
        msgid = frame.msgid
        if msgid in imu_messages.BY_MSGID:
            v = self.vehicles.get(frame.sysid)
            if v is not None and not v.planner.choosing and msgid != v.planner.source.msgid:
                return  # another IMU message of a vehicle whose choice is made: nothing to do
        msg = self.codec.decode(frame)
        if msg is None:
            return
        src = imu_messages.BY_MSGID.get(msgid)
        if src is not None:
            v = self._vehicle(frame.sysid)
            planner = v.planner
            chosen = planner.source
            has_data = (chosen is not None and msgid == chosen.msgid) or any(imu_messages.sample_row(msg, src)[1][:6])
            self._send_requests(v, planner.on_imu(msgid, has_data, now))
            if planner.source is not None and msgid == planner.source.msgid:
                est = v.process(msg, now)
                if est is not None:
                    self._emit(v, est)
                    if self.mcap is not None:
                        self._record_sample(v, est)
            return
        if msgid == router.COMMAND_ACK:
            v = self.vehicles.get(frame.sysid)
            if v is not None and msg.target_component == self.config.compid:
                if msg.command == stream_rates.MAV_CMD_SET_MESSAGE_INTERVAL:
                    # An ACK names no message: ours are answered in order (stream_rates.AckMatcher).
                    owner = v.acks.answered(msg.result, now)
                    gp = v.gnss_planner
                    if owner is not None and gp is not None and owner in gp.msgids:
                        self._send_requests(v, gp.on_ack(owner, msg.result, now))
                        return
                self._send_requests(v, v.planner.on_ack(msg.command, msg.result, now))
            return
        if msgid == router.PARAM_VALUE:
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            if name in (*declination.DECLINATION_PARAMS, *DELAY_PARAMS) and math.isfinite(msg.param_value):
                v = self._vehicle(frame.sysid)
                if not v.from_log:  # a played tlog's parameters were read before it played, as replay reads them
                    v.set_param(name, float(msg.param_value))
            return
        if msgid in router.ATTITUDE_MSGIDS and self.mcap is not None:
            if msgid == router.ATTITUDE:
                q = quat.from_euler(msg.roll, msg.pitch, msg.yaw)
            else:
                q = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            self.mcap.vehicle_attitude(frame.sysid, int(msg.time_boot_ms) * 1000, q)

    def _on_gnss(self, frame: Frame, now: float) -> None:
        """GPS_RAW_INT, GPS2_RAW or SYSTEM_TIME from the vehicle (forwarded already)."""
        msg = self.codec.decode(frame)
        if msg is None:
            return
        msgid = frame.msgid
        v = self._vehicle(frame.sysid)
        if v.gnss_planner is not None:
            v.gnss_planner.on_message(msgid, now)
        if msgid == gnss_messages.SYSTEM_TIME:
            self.gnss.system_time(frame.sysid, int(msg.time_unix_usec), int(msg.time_boot_ms))
        else:
            v.take_fix(msg, gnss_messages.RECEIVER[msgid], self.gnss)

    def _emit(self, v: Vehicle, est: Estimate) -> None:
        """Our ATTITUDE_QUATERNION and ATTITUDE for one estimate (if the vehicle is live)."""
        sysid = v.sysid
        rt = self.router
        if not rt.live(sysid):
            v.stats.suppressed += 1
            return
        if not rt.vehicles[sysid].estimate_ready:
            rt.set_estimate_ready(sysid)
        t = est.t_usec
        if self._period_us is not None:
            if v.last_emit_t is not None and t - v.last_emit_t < self._period_us * 0.999:
                return
            v.last_emit_t = t
        q = v.q_out(est)
        rate = est.rate_rad_s
        compid = self.config.compid
        pack = self.codec.pack
        aq = pack(attitude_message.attitude_quaternion(t, q, rate), sysid=sysid, compid=compid)
        roll, pitch, yaw = quat.to_euler_scalar(float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        att = pack(mav.MAVLink_attitude_message((t // 1000) & 0xFFFFFFFF, float(roll), float(pitch), float(yaw),
                                                float(rate[0]), float(rate[1]), float(rate[2])),
                   sysid=sysid, compid=compid)
        # Both in one datagram: one send instead of two (ArduPilot, too, packs several frames into
        # one UDP datagram); each frame whole, and one tlog record each.
        self._to_gcs(aq + att, 2)
        if self.tlog is not None:
            self._record(aq)
            self._record(att)
        v.stats.emitted += 1

    def _record_sample(self, v: Vehicle, est: Estimate) -> None:
        """The .mcap channels of one accepted sample (every sample, as replay's rows, sent or not)."""
        rec = self.mcap
        t, gyro, accel, mag = v.last_input
        q = v.q_out(est)
        rec.imu(v.sysid, t, v.planner.source.name, gyro, accel, mag)
        rec.attitude(v.sysid, t, q)
        rec.attitude_euler(v.sysid, t, *(math.degrees(a) for a in quat.to_euler_scalar(*(float(c) for c in q))))
        rec.attitude_enu(v.sysid, t, q)
        rec.diagnostics(v.sysid, t, est.aligned, est.bias_rad_s, est.innovation_rad_s, est.rate_rad_s)

    def _replace(self, frame: Frame) -> None:
        """Ours in the sequence slot of the autopilot's ATTITUDE / ATTITUDE_QUATERNION (see bridge.live.router)."""
        v = self.vehicles.get(frame.sysid)
        est = v.last if v is not None else None
        if est is None:
            self._to_gcs(frame.buf)
            return
        q = v.q_out(est)
        rate = est.rate_rad_s
        t = est.t_usec
        if frame.msgid == router.ATTITUDE_QUATERNION:
            msg = attitude_message.attitude_quaternion(t, q, rate)
        else:
            roll, pitch, yaw = quat.to_euler_scalar(float(q[0]), float(q[1]), float(q[2]), float(q[3]))
            msg = mav.MAVLink_attitude_message((t // 1000) & 0xFFFFFFFF, float(roll), float(pitch), float(yaw),
                                               float(rate[0]), float(rate[1]), float(rate[2]))
        self._send_ours(self.codec.pack(msg, sysid=frame.sysid, compid=frame.compid, seq=frame.seq))
        v.stats.replaced += 1

    def _liveness(self, now: float) -> None:
        for change in self.router.take_changes():
            v = self._vehicle(change.sysid)
            if change.live:
                if v.planner.started:
                    logger.warning("system %d: HEARTBEAT back after %.1f s: resuming", change.sysid, change.silent_s)
                else:
                    logger.info("system %d: vehicle seen (autopilot component %d)", change.sysid,
                                self.router.vehicle(change.sysid).autopilot_compid)
                    self._send_requests(v, v.planner.start(now))
                    if v.gnss_planner is not None:
                        self._send_requests(v, v.gnss_planner.start(now))
                    ve = self.router.vehicle(change.sysid)
                    if ve.autopilot is not None and v.autopilot is None:  # the IMU delay's defaults
                        v.set_autopilot(ve.autopilot)
                    # The switches before the values they govern: each value is judged with its switch known.
                    names = list(declination.DECLINATION_PARAMS) if v.given is None else []
                    if ve.autopilot and ve.autopilot[0] == AUTOPILOT_ARDUPILOT:  # the IMU's and the receiver's delays
                        if self.config.imu_delay_ms is None:
                            names += IMU_FILTER_PARAMS
                        if self.config.gnss_delay_ms is None:
                            names += RECEIVER_DELAY_PARAMS
                    for name in names if self._fc_writable else ():
                        self._send_up(mav.MAVLink_param_request_read_message(
                            change.sysid, ve.autopilot_compid or 1, name.encode(), -1), change.sysid)
            else:
                logger.warning("system %d: no HEARTBEAT for %.1f s: silent under its system id until it returns",
                               change.sysid, change.silent_s)

    # ------------------------------------------------------------------ ground-station side
    def _on_gcs_frames(self, link: Link, peer: object, frames: list[Frame]) -> None:
        rt = self.router
        fc = self.fc
        for frame in frames:
            route = rt.from_gcs(frame)
            action = route.action
            if action is router.Action.FORWARD:
                if fc is not None:
                    fc.send(frame.buf)
                self.up_frames += 1
                self._record(frame.buf)
                if route.inspect:
                    self._inspect_gcs(frame)
            elif action is router.Action.ANSWER:
                self._answer(link, frame)

    def _inspect_gcs(self, frame: Frame) -> None:
        msg = self.codec.decode(frame)
        if msg is None:
            return
        now = self._now()
        for v in self.vehicles.values():
            self._send_requests(v, v.planner.gcs_request(msg, v.sysid, now))
            if v.gnss_planner is not None:
                self._send_requests(v, v.gnss_planner.gcs_request(msg, v.sysid, now))

    def _answer(self, link: Link, frame: Frame) -> None:
        """A command addressed to our component: we carry out none, so MAV_RESULT_UNSUPPORTED."""
        msg = self.codec.decode(frame)
        if msg is None or not self.router.live(msg.target_system):
            return
        ack = mav.MAVLink_command_ack_message(msg.command, mav.MAV_RESULT_UNSUPPORTED, 0, 0, frame.sysid, frame.compid)
        data = self.codec.pack(ack, sysid=msg.target_system, compid=self.config.compid)
        link.send(data)
        self._record(data)

    # ------------------------------------------------------------------ periodic work
    async def _ticker(self) -> None:
        loop = asyncio.get_running_loop()
        next_hb = loop.time()
        interval = self.config.status_interval_s
        next_status = loop.time() + interval if interval > 0 else math.inf
        connects = self.fc.stats.connects
        while True:
            await asyncio.sleep(TICK_S)
            now = self._now()
            self.router.tick(now)
            self._liveness(now)
            if self.fc.stats.connects != connects:
                if connects:
                    for v in self.vehicles.values():
                        self._send_requests(v, v.planner.link_restarted(now))
                        if v.gnss_planner is not None:
                            self._send_requests(v, v.gnss_planner.link_restarted(now))
                connects = self.fc.stats.connects
            for v in self.vehicles.values():
                self._send_requests(v, v.planner.tick(now))
                if v.gnss_planner is not None:
                    self._send_requests(v, v.gnss_planner.tick(now))
            wall = loop.time()
            if wall >= next_hb:
                next_hb = max(next_hb + HEARTBEAT_PERIOD_S, wall - HEARTBEAT_PERIOD_S)
                self._heartbeats()
            if wall >= next_status:
                next_status += interval
                logger.info("%s", self.status_line(wall))

    def _heartbeats(self) -> None:
        for sysid in self.vehicles:
            if self.router.live(sysid):
                hb = mav.MAVLink_heartbeat_message(MAV_TYPE_IMU, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   mav.MAV_STATE_ACTIVE, 3)
                self._send_ours(self.codec.pack(hb, sysid=sysid, compid=self.config.compid))

    def counters(self) -> dict:
        fc = self.fc.stats if self.fc is not None else None
        return {
            "fc_rx_frames": fc.rx_frames if fc else 0,
            "fc_bytes_skipped": fc.bytes_skipped if fc else 0,
            "fc_tx_dropped": fc.tx_dropped if fc else 0,
            "gcs_rx_frames": sum(g.stats.rx_frames for g in self.gcs),
            "gcs_bytes_skipped": sum(g.stats.bytes_skipped for g in self.gcs),
            "out_frames": self.out_frames,
            "out_dropped": self.out_dropped,
            "up_frames": self.up_frames,
            "emitted": sum(v.stats.emitted for v in self.vehicles.values()),
        }

    def status_line(self, wall: float) -> str:
        """One line: rates in and out, drops, link states, per vehicle IMU rate and alignment."""
        c = self.counters()
        prev = self._status_prev
        self._status_prev = (wall, c)
        dt = wall - prev[0] if prev is not None else 0.0

        def rate(key: str) -> str:
            if prev is None or dt <= 0:
                return "-"
            return f"{(c[key] - prev[1][key]) / dt:.0f}"

        fc = self.fc
        parts = [f"fc {fc.state} in {rate('fc_rx_frames')} fr/s",
                 f"gcs {'/'.join(g.state for g in self.gcs)} out {rate('out_frames')} fr/s up {rate('up_frames')} fr/s",
                 f"drops {c['out_dropped']} out, {c['fc_tx_dropped']} up; skipped {c['fc_bytes_skipped']} B fc, "
                 f"{c['gcs_bytes_skipped']} B gcs"]
        for sysid, v in self.vehicles.items():
            live = "live" if self.router.live(sysid) else "SILENT (no heartbeat)"
            deg, source = v.declination_now()
            parts.append(f"sys {sysid} {live} {v.planner.describe()} {v.alignment_state()} "
                         f"sent {v.stats.emitted}; mode {v.params.mode}; {v.gnss_state()}; "
                         f"declination {deg:.2f}° ({source}); {v.delays_state()}")
        return "status: " + "; ".join(parts)

    def summary(self) -> str:
        lines = []
        for sysid, v in self.vehicles.items():
            s = v.stats
            deg, source = v.declination_now()
            requested = " (auto)" if self.config.mode == "auto" else ""
            lines.append(f"system {sysid}: {s.used} of {s.samples} samples used ({s.saturated} saturated, "
                         f"{s.non_finite} non-finite, {s.duplicates} duplicates, {s.reordered} reordered, "
                         f"{s.resets} resets), {s.emitted} attitudes sent, {s.replaced} replaced, "
                         f"{s.suppressed} held back while silent; mode {v.params.mode}{requested}; "
                         f"declination {deg:.3f}° ({source})")
            lines.append(f"system {sysid}: {v.gnss_state()}; {v.delays_state()}")
        c = self.counters()
        lines.append(f"frames: {c['fc_rx_frames']} from the vehicle, {c['gcs_rx_frames']} from ground stations; "
                     f"{c['out_frames']} sent to ground stations ({c['out_dropped']} dropped), {c['up_frames']} up")
        return "\n".join(lines)


async def serve(config: ServeConfig) -> Service:
    """Run the service until a signal, or until a played tlog ends; returns it (closed)."""
    service = Service(config)
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, service.stop)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass  # not the main thread, or a platform without signal handlers: Ctrl-C raises instead
    try:
        await service.start()
        await service.wait()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        await service.close()
    return service


def run(args: argparse.Namespace) -> int:
    """``mavatt serve``: run until Ctrl-C / SIGTERM (or the end of a played tlog)."""
    config = ServeConfig.from_args(args)
    service = spinloop.run(serve(config), config.spin_s)
    for line in service.summary().splitlines():
        logger.info("%s", line)
    return 0
