"""Latency of ``mavatt serve``: an IMU datagram arriving → our ATTITUDE_QUATERNION leaving.

Runs the real service (``python -m bridge serve`` in its own process) between a vehicle and a
ground station that this script plays over loopback UDP: the vehicle sends HEARTBEAT at 1 Hz
and HIGHRES_IMU at the given rate (2 s at rest, then a gentle rotation, so the estimator
runs its full per-sample path); the ground station receives everything serve forwards and
sends. The latency of a sample is the kernel's receive timestamp of our
ATTITUDE_QUATERNION for it at the ground station's socket (SO_TIMESTAMPNS) minus the time
just before the IMU datagram was sent, both CLOCK_REALTIME on this machine: it includes
both loopback hops and everything serve does (parse, route, forward, estimate, pack, send).
The first ``--warmup`` seconds are left out. CPU % is serve's user + system time over the
measured span (100 % = one core).

    python bench/serve_latency.py                    # 200 Hz and 1 kHz, 60 s each
    python bench/serve_latency.py --duration 10 --rates 1000
"""

from __future__ import annotations

import argparse
import math
import os
import re
import select
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

REPO = Path(__file__).resolve().parents[1]
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
ATTITUDE_QUATERNION = 31
# The vehicle and ground station played here stand for other machines: on a machine with two or
# more cores, serve gets one to itself and this script another, so neither preempts the other
# when a datagram wakes it (on one shared core the scheduler switches at every send).
CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
PIN = len(CPUS) >= 2
SERVE_CPU = CPUS[-1] if PIN else None


def start_serve(gcs_port: int, extra: list[str]) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "bridge", "serve", "--fc", "udpin:127.0.0.1:0", "--gcs",
           f"udpout:127.0.0.1:{gcs_port}", "--imu", "highres_imu", "--imu-rate", "1000", "--status-interval", "0",
           *extra]
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if PIN:
        os.sched_setaffinity(proc.pid, {SERVE_CPU})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        m = re.search(r"fc udpin:127\.0\.0\.1:0: listening on 127\.0\.0\.1:(\d+)", line)
        if m:
            return proc, int(m.group(1))
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError("serve did not start")


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def imu_message(k: int, rate_hz: float) -> mav.MAVLink_highres_imu_message:
    t_s = k / rate_hz
    moving = t_s > 2.0
    w = 0.3 * math.sin(2 * math.pi * 0.2 * t_s) if moving else 0.0
    return mav.MAVLink_highres_imu_message(
        1_000_000 + int(round(k * 1e6 / rate_hz)), 0.01, -0.02, -9.80665, w + 0.001, -0.5 * w, 0.2 * w,
        0.2322, 0.0527, -0.5289, 1013.0, 0.0, 0.0, 25.0, 0x1FF, 0)


def measure(rate_hz: float, duration_s: float, warmup_s: float, extra: list[str]) -> dict:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    gcs.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    gcs.bind(("127.0.0.1", 0))
    gcs.setblocking(False)
    proc, fc_port = start_serve(gcs.getsockname()[1], extra)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    sent_at: dict[int, int] = {}  # time_boot_ms -> send time, ns
    latency_ns: list[int] = []
    n = int(round((warmup_s + duration_s) * rate_hz))
    first_measured_ms = (1_000_000 + int(warmup_s * 1e6)) // 1000
    cpu0 = wall0 = None

    def send(msg) -> None:
        data = msg.pack(out)
        out.seq = (out.seq + 1) & 0xFF
        vehicle.sendto(data, ("127.0.0.1", fc_port))

    def drain() -> None:
        while True:
            try:
                data, anc, _, _ = gcs.recvmsg(2048, 64)
            except BlockingIOError:
                return
            t_rx = next((struct.unpack("qq", d[:16]) for lvl, typ, d in anc if typ == SO_TIMESTAMPNS), None)
            pos = 0  # a datagram may hold several MAVLink 2 frames (serve sends a burst at once)
            while pos + 12 <= len(data) and data[pos] == 0xFD:
                end = pos + 12 + data[pos + 1] + (13 if data[pos + 2] & 1 else 0)
                if data[pos + 7] == ATTITUDE_QUATERNION and data[pos + 6] == 200 and data[pos + 8] == 0:
                    t_ms = struct.unpack_from("<I", data, pos + 10)[0]
                    t_tx = sent_at.pop(t_ms, None)
                    if t_rx is not None and t_tx is not None and t_ms >= first_measured_ms:
                        latency_ns.append(t_rx[0] * 1_000_000_000 + t_rx[1] - t_tx)
                pos = end

    try:
        send(hb)
        time.sleep(0.5)
        start = time.perf_counter()
        period = 1.0 / rate_hz
        for k in range(n):
            due = start + k * period
            while True:
                left = due - time.perf_counter()
                if left <= 0:
                    break
                if left > 0.0002:
                    select.select([gcs], [], [], left - 0.0001)
                drain()
            if k % int(rate_hz) == 0:
                send(hb)
            msg = imu_message(k, rate_hz)
            if k == int(warmup_s * rate_hz):
                cpu0, wall0 = cpu_seconds(proc.pid), time.perf_counter()
            sent_at[msg.time_usec // 1000] = time.time_ns()
            send(msg)
        cpu1, wall1 = cpu_seconds(proc.pid), time.perf_counter()
        end = time.perf_counter() + 0.5
        while time.perf_counter() < end:
            select.select([gcs], [], [], 0.05)
            drain()
    finally:
        proc.terminate()
        proc.wait(10)
        gcs.close()
        vehicle.close()
    lat_us = np.asarray(latency_ns, dtype=float) / 1000.0
    expected = int(round(duration_s * rate_hz))
    return {"rate_hz": rate_hz, "samples": lat_us.size, "expected": expected,
            "p50_us": float(np.percentile(lat_us, 50)), "p99_us": float(np.percentile(lat_us, 99)),
            "max_us": float(lat_us.max()), "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds per rate (default: 60)")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds left out at the start (default: 3)")
    p.add_argument("--rates", type=float, nargs="+", default=[200.0, 1000.0], help="IMU rates, Hz")
    p.add_argument("--serve-args", default="", help="extra arguments for serve, e.g. \"--mode paper\"")
    p.add_argument("--no-pin", action="store_true", help="do not give serve and this script a core each")
    args = p.parse_args(argv)
    extra = args.serve_args.split()
    global PIN
    PIN = PIN and not args.no_pin
    if PIN:
        os.sched_setaffinity(0, {CPUS[0]})
    print(f"mavatt serve latency, IMU datagram in -> ATTITUDE_QUATERNION out, {args.duration:g} s per rate"
          f"{' (' + args.serve_args + ')' if extra else ''}; "
          + (f"serve on CPU {SERVE_CPU}, vehicle and ground station on CPU {CPUS[0]}" if PIN else "not pinned"))
    print(f"{'rate':>8} {'samples':>9} {'p50 µs':>8} {'p99 µs':>8} {'max µs':>9} {'CPU %':>6}")
    for rate in args.rates:
        r = measure(rate, args.duration, args.warmup, extra)
        print(f"{r['rate_hz']:>6g} Hz {r['samples']:>5}/{r['expected']:<5} {r['p50_us']:>6.0f} {r['p99_us']:>8.0f} "
              f"{r['max_us']:>9.0f} {r['cpu_pct']:>6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
