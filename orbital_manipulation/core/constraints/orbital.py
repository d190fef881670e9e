"""Orbital manipulation constraints (paper section V): the D_OM band, C_rot1/C_rot2, C'_tr."""

from __future__ import annotations

from orbital_manipulation.core.compiled import kernel
from orbital_manipulation.core.constraints.base import (
    FIRST_CONSTANT,
    RESTRICTED,
    SAFE,
    VFI,
    plain_margin,
    squared_margin,
)
from orbital_manipulation.core.geometry import point_to_plane, points_squared


@kernel
def orbital_distance(x, ip, fp, coef):
    """D_OM = |p_1 - p_2|^2, J_OM = 2 (p_1 - p_2)' [J_p1, -J_p2] (paper eq. 6, 20); ip = (p_1, p_2)."""
    D = points_squared(x, ip[0], ip[1], coef, 1.0)
    return D, squared_margin(D, fp)


class OrbitalDistance(VFI):
    """One side of the D_OM band (paper eq. 7, 8): D_OM,init - D_safe <= D_OM <= D_OM,init + D_safe.

    ``side='lower'``: -J_OM qdot <= eta_OM (D_OM - (D_OM,init - D_safe))   (restricted zone)
    ``side='upper'``:  J_OM qdot <= eta_OM ((D_OM,init + D_safe) - D_OM)   (safe zone)
    with D_OM = |p_1 - p_2|^2 and J_OM = 2 (p_1 - p_2)' [J_p1, -J_p2] (eq. 20, kernel
    ``orbital_distance``). The safe value follows the registration (D_OM,init).
    """

    squared = True
    kernel = staticmethod(orbital_distance)

    def __init__(self, side: str, registration, safe_squared_distance, gain):
        super().__init__(gain, 0.0)
        self.side, self.registration, self.band = side, registration, float(safe_squared_distance)
        self.zone = RESTRICTED if side == "lower" else SAFE
        self.name = f"D_OM.{side}"

    @property
    def safe_value(self) -> float:
        init = self.registration.orbital_distance_init
        return init - self.band if self.side == "lower" else init + self.band

    def slots(self, slots):
        return slots[(0, "p")][0], slots[(1, "p")][0]


@kernel
def rotation_limit(x, ip, fp, coef):
    """C_rot: d = n' p_i - o, J = n' J_p_i (paper eq. 21); ip = (p_i,), fp: n, o."""
    d = point_to_plane(x, ip[0], fp[FIRST_CONSTANT:FIRST_CONSTANT + 3], fp[FIRST_CONSTANT + 3], coef, 1.0)
    return d, plain_margin(d, fp)


class RotationLimit(VFI):
    """C_rot1 / C_rot2 (paper eq. 21): an RCM stays on the positive side of a registered plane.

    d = n' p_i - o, J = n' J_p_i (kernel ``rotation_limit``).
    """

    zone, squared = RESTRICTED, False
    kernel = staticmethod(rotation_limit)

    def __init__(self, plane: str, arm: int, arm_name: str, registration, gain):
        super().__init__(gain, 0.0)
        self.plane, self.arm, self.registration = plane, arm, registration
        self.name = f"{plane}.{arm_name}"

    def slots(self, slots):
        return (slots[(self.arm, "p")][0],)

    def constants(self):
        normal, offset = self.registration.planes[self.plane]
        return (*map(float, normal), float(offset))


@kernel
def tip_depth(x, ip, fp, coef):
    """C'_tr: D = d_i^2, J = 2 d_i J_d_i; ip = (d_i,)."""
    d = x[ip[0]]
    coef[ip[0]] += 2.0 * d
    return d * d, squared_margin(d * d, fp)


class OrbitalTrocarConstraint(VFI):
    """C'_tr: in orbital mode the tip stays deep enough behind its moving RCM, d_i^2 >= d_tr^2.

    J = 2 d_i J_d_i (restricted zone, kernel ``tip_depth``).
    """

    zone, squared = RESTRICTED, True
    kernel = staticmethod(tip_depth)

    def __init__(self, arm: int, arm_name: str, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.name = arm, f"C'_tr.{arm_name}"

    def slots(self, slots):
        return (slots[(self.arm, "d")][0],)
