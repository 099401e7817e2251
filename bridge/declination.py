"""Where the magnetic declination and the estimator mode come from (SPEC §2.7, §5), for
``replay`` and ``serve`` alike.

The declination (east positive) in this order:

1. ``--declination-deg``;
2. the calibration file's ``[mag] declination_deg``;
3. the autopilot's own declination where its automatic declination is off: ArduPilot's
   COMPASS_DEC (radians) when COMPASS_AUTODEC is 0 or absent — with its default
   COMPASS_AUTODEC = 1 ArduPilot logs COMPASS_DEC = 0 and never the value it learned —, PX4's
   EKF2_MAG_DECL (degrees) unless bit 0 of EKF2_DECL_TYPE asks for the lookup
   (:func:`given_declination` up to here);
4. the World Magnetic Model at the first good fix (:data:`WMM_AT_FIX`: aided mode looks it
   up itself at the fix, ``EstimatorParams(declination_known=False)``; the other modes take
   it from :func:`first_place`);
5. else 0 (:data:`NO_DECLINATION`), with a warning.

``--mode auto`` is ``aided`` when the input has a 3-D fix, else ``fused``; ``--no-gnss``
turns ``auto`` and ``aided`` into ``fused`` (:func:`resolve_mode`).
"""

from __future__ import annotations

import math

import numpy as np

from calib.model import Calibration
from estimator.gnss import GnssFixes

__all__ = ["DECLINATION_PARAMS", "NO_DECLINATION", "WMM_AT_FIX", "first_place", "given_declination",
           "resolve_mode"]

NO_DECLINATION = "none (0)"
WMM_AT_FIX = "World Magnetic Model at the first fix"
# The parameters the precedence reads, each switch before the value it governs (the order to
# ask a live autopilot for them, so that the value is judged with its switch already known).
DECLINATION_PARAMS = ("COMPASS_AUTODEC", "COMPASS_DEC", "EKF2_DECL_TYPE", "EKF2_MAG_DECL")


def given_declination(args_deg: float | None, cal: Calibration | None, params: dict[tuple[int, str], float],
                      sysid: int, origin: str = "log") -> tuple[float, str] | None:
    """The declination (deg) and where it comes from, in the module's order up to the autopilot's
    parameter (steps 1–3); None when none of those gives it (the model at the first fix comes next).

    ``params``: (system id, parameter name) → value as the autopilot reports it (a log's
    PARAM_VALUE records, or a live link's); ``origin`` names where they came from in the source
    ("log COMPASS_DEC", "autopilot COMPASS_DEC")."""
    if args_deg is not None:
        return args_deg, "--declination-deg"
    if cal is not None and cal.declination_deg is not None:
        return cal.declination_deg, "calibration file"
    compass_dec = params.get((sysid, "COMPASS_DEC"))
    autodec = params.get((sysid, "COMPASS_AUTODEC"))
    if compass_dec is not None and math.isfinite(compass_dec) and (autodec is None or autodec == 0):
        return math.degrees(compass_dec), f"{origin} COMPASS_DEC"
    ekf2_decl = params.get((sysid, "EKF2_MAG_DECL"))
    decl_type = params.get((sysid, "EKF2_DECL_TYPE"))
    if ekf2_decl is not None and math.isfinite(ekf2_decl) and (decl_type is None or not int(decl_type) & 1):
        return ekf2_decl, f"{origin} EKF2_MAG_DECL"
    return None


def first_place(fixes: GnssFixes | None) -> tuple[float, float, float, int] | None:
    """(lat°, lon°, alt m, UTC µs) of the first usable fix, the first with a date if any has one
    (the World Magnetic Model needs it), or None."""
    if fixes is None:
        return None
    usable = fixes.usable()
    dated = np.flatnonzero(usable & (fixes.utc_usec > 0))
    usable = dated if dated.size else np.flatnonzero(usable)
    if not usable.size:
        return None
    i = int(usable[0])
    return float(fixes.lat_deg[i]), float(fixes.lon_deg[i]), float(fixes.alt_m[i]), int(fixes.utc_usec[i])


def resolve_mode(requested: str, no_gnss: bool, has_fix: bool) -> str:
    """The estimator mode for ``--mode requested``: ``auto`` is aided when the input has a 3-D fix
    (``has_fix``; a live link counts as having one), else fused; ``--no-gnss`` turns auto and
    aided into fused; the other modes stay."""
    if requested in ("auto", "aided"):
        return "fused" if no_gnss or (requested == "auto" and not has_fix) else "aided"
    return requested
