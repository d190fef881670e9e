"""A mode's constraint stack (docs/reference/math.md section 5) and the geometry it is registered with."""

from __future__ import annotations

import math

import numpy as np

from orbital_manipulation.core.constraints import (
    ForwardConeConstraint,
    IlluminationConstraint,
    OrbitalDistance,
    OrbitalTrocarConstraint,
    RCMConstraint,
    Registration,
    RetinaConstraint,
    RotationLimit,
    ShaftConstraint,
    TipDistanceConstraint,
    TrocarConstraint,
    microscope_constraint,
    robots_constraint,
)
from orbital_manipulation.core.spec import ConfigError


def build_stack(cell, mode: str, params: dict, registration: Registration):
    """The paper's constraint stack of a mode (docs/reference/math.md section 5, last paragraph)."""
    c = params["constraints"]
    names = cell.names
    stack = []
    if mode == "fixed":
        for i in range(2):
            stack.append(RCMConstraint(i, names[i], registration, **c["rcm"]))
        for i in range(2):
            stack.append(TrocarConstraint(i, names[i], registration, **c["trocar"]))
    else:
        stack.append(OrbitalDistance("lower", registration, **c["orbital"]))
        stack.append(OrbitalDistance("upper", registration, **c["orbital"]))
        for i in range(2):
            stack.append(OrbitalTrocarConstraint(i, names[i], **c["orbital_trocar"]))
        for plane in ("C_rot1", "C_rot2"):
            for i in range(2):
                stack.append(RotationLimit(plane, i, names[i], registration, c["rotation"]["gain"]))
    stack.append(RetinaConstraint(cell.radius, c["retina"]["margin"], c["retina"]["gain"]))
    if c["eye_wall"]["enabled"]:      # false: exactly the paper's stacks
        stack.append(eye_wall_constraint(cell.radius, c["eye_wall"]["margin"], c["eye_wall"]["gain"]))
    stack.append(ShaftConstraint(**c["shaft"]))
    for i, arm in enumerate(cell.arms):
        for p in cell.configs[names[i]]["microscope_points"] if cell.configs else ():
            stack.append(microscope_constraint(i, names[i], p, cell.objective_height, **c["microscope"]))
    for i, arm in enumerate(cell.arms):
        normal = robots_plane_normal(cell, i)
        for p in cell.configs[names[i]]["robot_points"] if cell.configs else ():
            stack.append(robots_constraint(i, names[i], p, normal, **c["robots"]))
    stack.append(TipDistanceConstraint(**c["tip"]))
    stack.append(IlluminationConstraint(math.radians(c["illumination"]["half_angle_deg"]),
                                        c["illumination"]["gain"]))
    stack.append(ForwardConeConstraint(c["illumination"]["gain"]))
    return stack


def eye_wall_constraint(radius, margin, gain) -> RetinaConstraint:
    """C_w (extension of the paper's stacks, docs/reference/math.md sec. 5, docs/reference/reach.md): the
    needle tip stays in the eye, |t_1|^2 <= (r - m_w)^2 (safe zone): the form of C_r on the needle arm. m_w = 0 by
    default (fundus targets lie on the retina: the needle must be able to touch it)."""
    if not margin < radius:
        raise ConfigError("controller.constraints.eye_wall.margin",
                          f"must be smaller than the eye radius {radius}, got {margin}")
    wall = RetinaConstraint(radius, margin, gain, arm=0)
    wall.name = "C_w"
    return wall


def robots_plane_normal(cell, arm: int) -> np.ndarray:
    """C_ro plane: vertical, through c, perpendicular to the line joining the bases; normal towards ``arm``."""
    bases = [np.asarray(cell.configs[k]["base_xyz"], float) for k in cell.names]
    u = bases[arm] - bases[1 - arm]
    u[2] = 0.0
    return u / np.linalg.norm(u)


def rotation_planes(rcms, radius, height_fraction):
    """pi_rot1: vertical plane through c containing the initial chord, normal to the RCMs' side;
    pi_rot2: horizontal plane ``height_fraction * r`` above c, normal up (docs/reference/math.md section 4).
    ValueError when pi_rot1 is undefined (the controller reports it as a StartupError of C_rot1)."""
    p1, p2 = rcms
    chord = p1 - p2
    n1 = np.cross(chord, [0.0, 0.0, 1.0])
    norm = np.linalg.norm(n1)
    if norm < 1e-12:
        raise ValueError("the initial chord between the RCMs is vertical: pi_rot1 is undefined")
    n1 /= norm
    if n1 @ (p1 + p2) < 0:
        n1 = -n1
    return {"C_rot1": (n1, 0.0), "C_rot2": (np.array([0.0, 0.0, 1.0]), height_fraction * radius)}
