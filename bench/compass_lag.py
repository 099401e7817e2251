"""How old is the compass's field? An ArduPilot SITL onboard log against the simulator's truth.

A field read τ before its stamp is the body's field at the attitude the vehicle had τ earlier;
the aided filter learns that age from its heading innovations (``compass_lag_ms`` in the
replay's summary; docs/method.md, item 7). This measures it directly: at each stamp of the
first compass's MAG message, the field the simulator's true attitude (SIM's quaternion, taken
τ before the stamp, interpolated) would give, m_b = R_bnᵀ·m_n + b, with the earth field m_n and a
body offset b fitted by least squares for each τ of a grid; the RMS of what is left, and the τ
where it is least (a parabola through the grid's three best). Beside it the simulator's own
SIM_MAG_DELAY and the age the filter learned from the same log (the filter's is against the first
IMU sample that carries the field, up to one IMU interval after the MAG stamp: 2.5 ms at 400 Hz).

Usage:  python bench/compass_lag.py [LOG.bin]   (default: ../shared/data/sitl/sitl_copter_flight.bin)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridge.replay import command as replay  # noqa: E402
from bridge.replay import pipeline  # noqa: E402
from estimator import quaternion as quat  # noqa: E402

DEFAULT = ROOT / ".." / "shared" / "data" / "sitl" / "sitl_copter_flight.bin"
AGES_MS = np.arange(-40, 241, 20)


def read(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, float]]:
    """The truth (time µs, q_nb (K, 4)), the first compass's fields (time µs, milligauss (M, 3)),
    and the simulator's compass parameters."""
    log = mavutil.mavlink_connection(str(path))
    truth, fields, params = [], [], {}
    while (msg := log.recv_match(type=["SIM", "MAG", "PARM"])) is not None:
        kind = msg.get_type()
        if kind == "SIM":
            truth.append((msg.TimeUS, msg.Q1, msg.Q2, msg.Q3, msg.Q4))
        elif kind == "MAG" and msg.I == 0:
            fields.append((msg.TimeUS, msg.MagX, msg.MagY, msg.MagZ))
        elif kind == "PARM" and msg.Name in ("SIM_MAG_DELAY", "COMPASS_DEC"):
            params[msg.Name] = msg.Value
    truth_a, fields_a = np.array(truth, float), np.array(fields, float)
    return truth_a[:, 0], quat.normalize(truth_a[:, 1:]), fields_a[:, 0], fields_a[:, 1:], params


def attitude_at(t_truth: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The true attitude at ``t`` (µs, within the truth's span): the quaternion between its two
    neighbours, rotated the fraction of the way (a constant rate between them)."""
    k = np.clip(np.searchsorted(t_truth, t) - 1, 0, len(t_truth) - 2)
    frac = ((t - t_truth[k]) / (t_truth[k + 1] - t_truth[k]))[:, None]
    step = quat.log(quat.multiply(quat.conjugate(q[k]), q[k + 1]))  # body-frame rotation vector
    return quat.multiply(q[k], quat.exp(frac * step))


def residual_rms(t_truth, q, t_mag, mag, age_ms: float) -> float:
    """The fields' RMS misfit (mG) against the truth ``age_ms`` before each stamp, with the earth
    field (NED) and the body offset that fit best."""
    when = t_mag - age_ms * 1e3
    ok = (when >= t_truth[0]) & (when <= t_truth[-1])
    r_bn = np.swapaxes(quat.to_dcm(attitude_at(t_truth, q, when[ok])), 1, 2)  # NED → body, (M, 3, 3)
    design = np.concatenate([r_bn, np.broadcast_to(np.eye(3), r_bn.shape)], axis=2).reshape(-1, 6)
    target = mag[ok].reshape(-1)
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    return float(np.sqrt(np.mean((design @ coef - target) ** 2)))


def best_age_ms(t_truth, q, t_mag, mag) -> tuple[np.ndarray, float]:
    """The misfit RMS (mG) at each age of ``AGES_MS``, and the age (ms) where it is least: the
    vertex of a parabola through the grid's three best."""
    rms = np.array([residual_rms(t_truth, q, t_mag, mag, a) for a in AGES_MS])
    k = int(np.clip(np.argmin(rms), 1, len(rms) - 2))
    c2, c1, _ = np.polyfit(AGES_MS[k - 1:k + 2], rms[k - 1:k + 2], 2)
    return rms, float(-c1 / (2 * c2)) if c2 > 0 else float(AGES_MS[k])


def learned_age_ms(path: Path) -> float | None:
    """The compass age the aided filter learns from the log as a user's replay does."""
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    summary = pipeline.replay_file(str(path), parser.parse_args([str(path), "--mode", "aided", "--no-progress"]),
                                   None).summary
    return ((summary.get("gnss") or {}).get("learned_noise") or {}).get("compass_lag_ms")


def main() -> int:
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT
    if not path.exists():
        print(f"{path}: not found")
        return 2
    t_truth, q, t_mag, mag, params = read(path)
    if len(t_truth) < 2 or not len(t_mag):
        print(f"{path}: needs SIM (a SITL log) and MAG")
        return 2
    print(f"{path.name}: {len(t_mag)} fields, {len(t_truth)} true attitudes; "
          + ", ".join(f"{k} {v:g}" for k, v in sorted(params.items())) + "\n")
    print("| age taken off the stamp (ms) | field misfit RMS (mG) |\n|---|---|")
    rms, best = best_age_ms(t_truth, q, t_mag, mag)
    for a, r in zip(AGES_MS, rms, strict=True):
        print(f"| {a:g} | {r:.2f} |")
    learned = learned_age_ms(path)
    print(f"\nThe truth fits the fields best {best:.0f} ms before their stamps; the aided filter learns "
          f"{'—' if learned is None else f'{learned:.0f}'} ms from the same log (replay's compass_lag_ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
