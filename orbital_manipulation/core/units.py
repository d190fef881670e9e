"""One display unit per quantity: every printed line, file and plot names it.

Margins are computed in SI (``>= 0`` holds): metres for distances (``D_OM.*``: metres of the
RCM distance |p_1 - p_2|, the square root of D_OM), radians for the illumination cone ``C_i``
and the joint limits ``C_j.*``, rad/s for the joint-velocity limits ``velocity.*``. They are
shown as

    distance margins   mm          (every constraint not listed below)
    angle margins      mrad        (C_i, C_j.*)
    velocity margins   mrad/s      (velocity.*)

D_OM itself (|p_1 - p_2|^2, docs/reference/math.md section 4) and its band D_OM,init +- D_safe are shown in
mm^2; eye rotation angle and tilt in degrees; times in s, periods in ms, solve times in us.
"""

from __future__ import annotations

import math

#: margins within this of zero are round-off of the discrete-time integration (safety_check.TOLERANCE)
ROUND_OFF = 1e-6


def margin_unit(name: str) -> tuple[float, str]:
    """(factor SI -> display, display unit) of the margin of constraint ``name``."""
    if name.startswith("velocity."):
        return 1e3, "mrad/s"
    if name == "C_i" or name.startswith(("C_i.", "C_j.")) and name != "C_i.forward":
        return 1e3, "mrad"
    return 1e3, "mm"


def si_unit(name: str) -> str:
    """The SI unit of the margin of constraint ``name`` (m, rad or rad/s)."""
    return {"mrad/s": "rad/s", "mrad": "rad", "mm": "m"}[margin_unit(name)[1]]


def format_margin(name: str, value: float, digits: int = 4) -> str:
    """``"0.1440 mm"``; a margin within round-off below zero is not shown as ``-0.0000`` (which
    reads like a crossing) but as ``"0 (-1.2e-07 rad/s: round-off)"``; a real crossing as
    ``"-0.5000 mm CROSSED"``."""
    factor, unit = margin_unit(name)
    if value is None or not math.isfinite(value):
        return f"{value} {unit}"
    if -ROUND_OFF <= value < 0.0:
        return f"0 {unit} ({value:.2g} {si_unit(name)}: round-off)"
    text = f"{factor * value:.{digits}f} {unit}"
    return text + " CROSSED" if value < -ROUND_OFF else text
