"""How late is the receiver's velocity? An ArduPilot SITL onboard log against the simulator's truth.

A fix's velocity is the vehicle's some time before the autopilot stamps it (DataFlash GPA
``SMS``); the aided filter takes it that much earlier (``--gnss-delay-ms``, else the log's
GPSn_DELAY_MS, else the u-blox driver's 120 ms; docs/replay.md). An error in that delay makes
the velocity wrong by the delay error times the acceleration — in a multicopter, an error that
moves with the tilt, which is why the tilt follows it once the receiver is trusted.

For a SITL log (its SIM2 message carries the true NED velocity), this prints the RMS of the
fixes' horizontal velocity (GPS ``Spd``, ``GCrs``) against the truth at ``SMS`` less each of a
set of delays, and the delay that zeroes the error's regression on the true acceleration (the
error is δ·a for a delay off by δ); beside it the simulator's own SIM_GPS1_LAG_MS and the log's
GPS1_DELAY_MS.

Usage:  python bench/receiver_lag.py [LOG.bin]   (default: ../shared/data/sitl/sitl_copter_flight.bin)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil

DEFAULT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "sitl" / "sitl_copter_flight.bin"
DELAYS_MS = (0, 40, 60, 80, 100, 120, 150, 200)


def read(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Truth (time µs, v_N, v_E), fixes (SMS µs, v_N, v_E) with a 3-D fix, and the delay parameters."""
    log = mavutil.mavlink_connection(str(path))
    truth, fixes, params, gps = [], [], {}, None
    while (msg := log.recv_match(type=["SIM2", "GPS", "GPA", "PARM"])) is not None:
        kind = msg.get_type()
        if kind == "SIM2":
            truth.append((msg.TimeUS, msg.VN, msg.VE))
        elif kind == "GPS" and msg.I == 0:
            gps = msg
        elif kind == "GPA" and msg.I == 0 and gps is not None and gps.Status >= 3:
            course = np.radians(gps.GCrs)
            fixes.append((msg.SMS * 1e3, gps.Spd * np.cos(course), gps.Spd * np.sin(course)))
        elif kind == "PARM" and msg.Name in ("SIM_GPS1_LAG_MS", "GPS1_DELAY_MS", "GPS_DELAY_MS"):
            params[msg.Name] = msg.Value
    return np.array(truth, float), np.array(fixes, float), params


def main() -> int:
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT
    if not path.exists():
        print(f"{path}: not found")
        return 2
    truth, fixes, params = read(path)
    if not len(truth) or not len(fixes):
        print(f"{path}: needs SIM2 (a SITL log) and GPS/GPA with a 3-D fix")
        return 2
    t = truth[:, 0]
    accel = [np.gradient(truth[:, i], t * 1e-6) for i in (1, 2)]

    def at(delay_ms: float) -> tuple[np.ndarray, np.ndarray]:
        """The velocity error (2K,) and the true acceleration (2K,) with the fixes taken that much earlier."""
        when = fixes[:, 0] - delay_ms * 1e3
        err = np.concatenate([fixes[:, 1 + i] - np.interp(when, t, truth[:, 1 + i]) for i in range(2)])
        return err, np.concatenate([np.interp(when, t, a) for a in accel])

    print(f"{path.name}: {len(fixes)} fixes; " + ", ".join(f"{k} {v:g}" for k, v in sorted(params.items())) + "\n")
    print("| delay taken off SMS (ms) | horizontal velocity error RMS (m/s) |\n|---|---|")
    for d in DELAYS_MS:
        print(f"| {d} | {np.sqrt(np.mean(at(d)[0] ** 2)):.4f} |")
    err, acc = at(100.0)
    best = 100.0 - 1e3 * float(np.dot(acc, err) / np.dot(acc, acc))  # err ≈ (d − best)·a
    rms = np.sqrt(np.mean(at(best)[0] ** 2))
    print(f"\nThe error is zero-mean against the acceleration at {best:.0f} ms (RMS then {rms:.4f} m/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
