"""GNSS receiver messages → :class:`~estimator.gnss.GnssFixes` (SPEC §2.7), as arrays.

MAVLink (common.xml): GPS_RAW_INT (the first receiver) and GPS2_RAW (the second) are the
receiver's own solution — never GLOBAL_POSITION_INT or LOCAL_POSITION_NED, the autopilot's
fused navigation output. Units on the wire: ``lat``/``lon`` degE7, ``alt`` mm MSL, ``vel``
(ground speed) cm/s and ``cog`` (course over ground) cdeg, each UINT16_MAX when unknown;
``h_acc``/``v_acc`` mm and ``vel_acc`` mm/s (MAVLink 2 extension fields: a MAVLink 1 frame
has none, they decode as 0 = unknown). ``eph``/``epv`` are HDOP/VDOP ×100, not metres, and
are not used. There is no vertical velocity: ``vel_ned_m_s[:, 2]`` is NaN.

Time. ``time_usec`` is "UNIX epoch or time since boot", told apart by magnitude (MAVLink's
rule): from :data:`UNIX_USEC_MIN` on (2001-09-09; a boot clock takes 31 years to get there)
it is UNIX time, and maps to the boot clock through the latest SYSTEM_TIME of the system
before it (``time_unix_usec`` ↔ ``time_boot_ms``); a UNIX fix with no SYSTEM_TIME yet, or
one whose ``time_unix_usec`` is 0 (the autopilot does not know the time yet), cannot be
placed: it is dropped and counted. ArduPilot sends boot time (its last fix time), PX4 the
receiver's UTC. ``utc_usec`` is the UNIX time when the message has it, else the boot time
mapped through the latest SYSTEM_TIME with a nonzero ``time_unix_usec``, else 0. A SYSTEM_TIME
sent later on the boot clock than a fix arrived (by more than :data:`SAME_BOOT_SLACK_USEC`;
an arrival of 0, before any IMU message, is not judged) is from before a reboot — the boot
clock started again since — and maps nothing for that fix: until the new boot's first
SYSTEM_TIME, its UNIX fixes are dropped and counted, its boot-time fixes have no UTC.

The readers gather the fields of each record and the SYSTEM_TIME in force before it, then
call :func:`fixes` once over the arrays: the per-frame reference scan and the bulk chunk scan
compute the same numbers with the same operations, bit for bit. :class:`PerMessageGnss` does
the per-message bookkeeping (the per-frame scan, and ``serve``, which converts each fix as it
arrives).

Also here: :func:`gps_week_to_utc_usec` (GPS week and time of week → UTC), for DataFlash.
"""

from __future__ import annotations

import calendar

import numpy as np
from numpy.typing import NDArray

from estimator.gnss import GnssFixes

GPS_RAW_INT, GPS2_RAW, SYSTEM_TIME = 24, 124, 2
GNSS_MSGIDS = frozenset({GPS_RAW_INT, GPS2_RAW, SYSTEM_TIME})
RECEIVER = {GPS_RAW_INT: 0, GPS2_RAW: 1}
UNIX_USEC_MIN = 10**15
# A SYSTEM_TIME may be sent after the last IMU message a fix's arrival is dated by (a slow or
# paused IMU stream); one sent much later on the boot clock than that is from an earlier boot,
# which will have run for minutes rather than seconds.
SAME_BOOT_SLACK_USEC = 10_000_000
UNKNOWN_U16 = 0xFFFF

# The fields read (GPS_RAW_INT and GPS2_RAW name them alike), with their wire types.
COLUMNS: dict[str, type] = {"time_usec": np.uint64, "fix_type": np.uint8, "lat": np.int32, "lon": np.int32,
                            "alt": np.int32, "vel": np.uint16, "cog": np.uint16, "h_acc": np.uint32,
                            "v_acc": np.uint32, "vel_acc": np.uint32}


def columns_of(arr: np.ndarray) -> dict[str, np.ndarray]:
    """The :data:`COLUMNS` of decoded GPS_RAW_INT/GPS2_RAW payloads (a structured array), in their
    wire types."""
    return {name: np.asarray(arr[name], dtype=kind) for name, kind in COLUMNS.items()}


def columns_from_rows(rows: list[tuple]) -> dict[str, np.ndarray]:
    """The :data:`COLUMNS` of per-message rows (one tuple of the fields in :data:`COLUMNS`' order
    each), in their wire types."""
    values = list(zip(*rows, strict=True)) if rows else [()] * len(COLUMNS)
    return {name: np.asarray(v, dtype=kind) for (name, kind), v in zip(COLUMNS.items(), values, strict=True)}


def fixes(cols: dict[str, np.ndarray], receiver: NDArray[np.int64], arrival_usec: NDArray[np.int64],
          st_unix: NDArray[np.uint64], st_boot_ms: NDArray[np.uint32], st_seen: NDArray[np.bool_],
          nz_unix: NDArray[np.uint64], nz_boot_ms: NDArray[np.uint32], nz_seen: NDArray[np.bool_]
          ) -> tuple[GnssFixes, int]:
    """N GPS_RAW_INT/GPS2_RAW records (in arrival order) → (fixes, how many could not be placed).

    cols: :data:`COLUMNS` (N,) each. receiver (N,): 0 or 1. arrival_usec (N,): boot time of the
    latest IMU message of the system before each record. st_*: the latest SYSTEM_TIME before each
    record (``st_seen`` False: none yet); nz_*: the latest with a nonzero ``time_unix_usec``.
    """
    arrival = np.asarray(arrival_usec, np.int64)
    unknown = arrival == 0  # before any IMU message: nothing to judge a SYSTEM_TIME's boot by
    latest = arrival + SAME_BOOT_SLACK_USEC  # a SYSTEM_TIME of this boot was sent no later
    st_seen = st_seen & (unknown | (st_boot_ms.astype(np.int64) * 1000 <= latest))
    nz_seen = nz_seen & (unknown | (nz_boot_ms.astype(np.int64) * 1000 <= latest))
    time_usec = cols["time_usec"]
    t = time_usec.astype(np.int64)  # a UNIX time past 2²⁶³ wraps: garbage passes through as data
    is_unix = time_usec >= np.uint64(UNIX_USEC_MIN)
    unix_minus_boot = st_unix.astype(np.int64) - st_boot_ms.astype(np.int64) * 1000
    placed = ~is_unix | (st_seen & (st_unix != 0))
    t_usec = np.where(is_unix, t - unix_minus_boot, t)
    utc_minus_boot = nz_unix.astype(np.int64) - nz_boot_ms.astype(np.int64) * 1000
    utc_usec = np.where(is_unix, t, np.where(nz_seen, t + utc_minus_boot, 0))

    vel, cog = cols["vel"], cols["cog"]
    moving = (vel != UNKNOWN_U16) & (cog != UNKNOWN_U16)
    speed_m_s = vel.astype(np.float64) / 100.0
    course_rad = np.radians(cog.astype(np.float64) / 100.0)
    vel_ned = np.full((time_usec.size, 3), np.nan)
    vel_ned[:, 0] = np.where(moving, speed_m_s * np.cos(course_rad), np.nan)
    vel_ned[:, 1] = np.where(moving, speed_m_s * np.sin(course_rad), np.nan)

    out = GnssFixes(
        t_usec=t_usec, t_arrival_usec=np.asarray(arrival_usec, np.int64),
        fix_type=cols["fix_type"].astype(np.int64),
        lat_deg=cols["lat"].astype(np.float64) / 1e7, lon_deg=cols["lon"].astype(np.float64) / 1e7,
        alt_m=cols["alt"].astype(np.float64) / 1e3, vel_ned_m_s=vel_ned,
        h_acc_m=_nonzero(cols["h_acc"], 1e3), v_acc_m=_nonzero(cols["v_acc"], 1e3),
        speed_acc_m_s=_nonzero(cols["vel_acc"], 1e3),
        receiver=np.asarray(receiver, np.int64), utc_usec=utc_usec)
    dropped = int(np.count_nonzero(~placed))
    return (out.take(placed) if dropped else out), dropped


class PerMessageGnss:
    """GPS_RAW_INT/GPS2_RAW/SYSTEM_TIME handled one decoded message at a time (a per-frame log scan,
    a live link), with the numbers of the bulk scan: each fix's fields with the SYSTEM_TIME in force
    when it came go through :func:`fixes`, the same operations on the same arrays.

    Per system id it keeps the latest SYSTEM_TIME and the latest with a nonzero ``time_unix_usec``
    (:meth:`system_time`). A fix is either gathered (:meth:`fix`, converted together by
    :meth:`result` at the end of a scan) or converted at once (:meth:`one`, for a live link).
    ``msg`` is a decoded pymavlink GPS_RAW_INT or GPS2_RAW (any object with the :data:`COLUMNS`
    attributes).
    """

    def __init__(self) -> None:
        self.latest: dict[int, tuple[int, int]] = {}  # sysid → the latest SYSTEM_TIME (unix µs, boot ms)
        self.latest_known: dict[int, tuple[int, int]] = {}  # … with a nonzero time_unix_usec
        self.rows: dict[int, list[tuple]] = {}  # sysid → (fields..., receiver, arrival, SYSTEM_TIMEs)

    def system_time(self, sysid: int, unix_usec: int, boot_ms: int) -> None:
        self.latest[sysid] = (unix_usec, boot_ms)
        if unix_usec != 0:
            self.latest_known[sysid] = (unix_usec, boot_ms)

    def _row(self, sysid: int, msg, receiver: int, arrival_usec: int) -> tuple:
        st, nz = self.latest.get(sysid), self.latest_known.get(sysid)
        fields = tuple(int(getattr(msg, name)) for name in COLUMNS)
        return (*fields, receiver, arrival_usec, *(st or (0, 0)), st is not None, *(nz or (0, 0)), nz is not None)

    def fix(self, sysid: int, msg, receiver: int, arrival_usec: int) -> None:
        """Gather one fix of system ``sysid`` (``receiver`` 0 or 1) that arrived at boot time
        ``arrival_usec`` (µs) for :meth:`result`."""
        self.rows.setdefault(sysid, []).append(self._row(sysid, msg, receiver, arrival_usec))

    def one(self, sysid: int, msg, receiver: int, arrival_usec: int) -> GnssFixes | None:
        """One fix as a one-fix :class:`GnssFixes` now (as :meth:`fix` then :meth:`result` would
        give it), or None when it cannot be placed on the boot clock (a UNIX time with no
        SYSTEM_TIME yet, or one with ``time_unix_usec`` 0)."""
        out, dropped = _convert([self._row(sysid, msg, receiver, arrival_usec)])
        return None if dropped else out

    def result(self) -> tuple[dict[int, GnssFixes], int]:
        """The gathered fixes per system id, and how many could not be placed."""
        out, unplaced = {}, 0
        for sysid, rows in self.rows.items():
            out[sysid], dropped = _convert(rows)
            unplaced += dropped
        return out, unplaced


def _convert(rows: list[tuple]) -> tuple[GnssFixes, int]:
    """Rows of :meth:`PerMessageGnss._row` → :func:`fixes`."""
    n = len(COLUMNS)
    cols = columns_from_rows([r[:n] for r in rows])
    rest = list(zip(*[r[n:] for r in rows], strict=True))
    kinds = (np.int64, np.int64, np.uint64, np.uint32, bool, np.uint64, np.uint32, bool)
    receiver, arrival, st_unix, st_boot, st_seen, nz_unix, nz_boot, nz_seen = (
        np.asarray(v, dtype=k) for v, k in zip(rest, kinds, strict=True))
    return fixes(cols, receiver, arrival, st_unix, st_boot, st_seen, nz_unix, nz_boot, nz_seen)


def _nonzero(raw: np.ndarray, per_unit: float) -> NDArray[np.float64]:
    """``raw / per_unit`` (divided: the nearest float to the exact value), NaN where ``raw`` is 0
    (an accuracy reported as 0 is unknown)."""
    return np.where(raw != 0, raw.astype(np.float64) / per_unit, np.nan)


# GPS time (since 1980-01-06 00:00 UTC, no leap seconds) runs ahead of UTC by the leap seconds
# since then (IERS; none announced since 2017-01-01): the UTC dates from which GPS − UTC is 1, 2, … s.
GPS_EPOCH_UNIX_S = 315_964_800
_LEAP_DATES = ((1981, 7), (1982, 7), (1983, 7), (1985, 7), (1988, 1), (1990, 1), (1991, 1), (1992, 7), (1993, 7),
               (1994, 7), (1996, 1), (1997, 7), (1999, 1), (2006, 1), (2009, 1), (2012, 7), (2015, 7), (2017, 1))
# (GPS time of each step as UNIX µs, GPS − UTC from then on in s)
_LEAP_STEPS = tuple((int(calendar.timegm((y, m, 1, 0, 0, 0))) * 1_000_000 + k * 1_000_000, k)
                    for k, (y, m) in enumerate(_LEAP_DATES, start=1))


def gps_week_to_utc_usec(week: NDArray, ms_of_week: NDArray) -> NDArray[np.int64]:
    """UTC (µs since the UNIX epoch) of GPS week ``week`` and time of week ``ms_of_week`` (ms);
    0 where the week is 0 (the receiver does not know the time yet). (N,) int64."""
    week = np.asarray(week).astype(np.int64)
    gps_as_unix_us = (GPS_EPOCH_UNIX_S + week * 604_800) * 1_000_000 + np.asarray(ms_of_week).astype(np.int64) * 1000
    leap_s = np.zeros(week.shape, np.int64)
    for step_us, leap in _LEAP_STEPS:  # a few vectorized steps, not a loop over the fixes
        leap_s = np.where(gps_as_unix_us >= step_us, leap, leap_s)
    return np.where(week != 0, gps_as_unix_us - leap_s * 1_000_000, 0)
