"""Orbital manipulation constraints (paper section V): the D_OM band, C_rot1/C_rot2, C'_tr."""

from __future__ import annotations

from orbital_manipulation.core.geometry import dot, scale, sub
from orbital_manipulation.core.constraints.base import RESTRICTED, SAFE, VFI, Registered


class OrbitalDistance(VFI):
    """One side of the D_OM band (paper eq. 7, 8): D_OM,init - D_safe <= D_OM <= D_OM,init + D_safe.

    ``side='lower'``: -J_OM qdot <= eta_OM (D_OM - (D_OM,init - D_safe))   (restricted zone)
    ``side='upper'``:  J_OM qdot <= eta_OM ((D_OM,init + D_safe) - D_OM)   (safe zone)
    with D_OM = |p_1 - p_2|^2 and J_OM = 2 (p_1 - p_2)' [J_p1, -J_p2] (eq. 20): the gradient
    is 2 (p_1 - p_2) on p_1 and its negative on p_2.
    """

    squared = True

    def __init__(self, side: str, registration, safe_squared_distance, gain):
        super().__init__(gain, 0.0)
        self.side, self.registration, self.band = side, registration, float(safe_squared_distance)
        self.zone = RESTRICTED if side == "lower" else SAFE
        self.name = f"D_OM.{side}"

    def gradient(self, state):
        init = self.registration.orbital_distance_init
        self.safe_value = init - self.band if self.side == "lower" else init + self.band
        a, b = state.arms
        u = sub(a.pv, b.pv)
        return dot(u, u), {(0, "p"): scale(2.0, u), (1, "p"): scale(-2.0, u)}

    def distance(self, state) -> float:
        init = self.registration.orbital_distance_init
        self.safe_value = init - self.band if self.side == "lower" else init + self.band
        u = sub(state.arms[0].pv, state.arms[1].pv)
        return dot(u, u)


class RotationLimit(VFI):
    """C_rot1 / C_rot2 (paper eq. 21): an RCM stays on the positive side of a registered plane.

    d = n' p_i - o, J = n' J_p_i.
    """

    zone, squared = RESTRICTED, False

    def __init__(self, plane: str, arm: int, arm_name: str, registration, gain):
        super().__init__(gain, 0.0)
        self.plane, self.arm, self.registration = plane, arm, registration
        self.name = f"{plane}.{arm_name}"
        self._normal = Registered()

    def gradient(self, state):
        normal, offset = self.registration.planes[self.plane]
        n = self._normal(normal)
        return dot(n, state.arms[self.arm].pv) - offset, {(self.arm, "p"): n}

    def distance(self, state) -> float:
        normal, offset = self.registration.planes[self.plane]
        return dot(self._normal(normal), state.arms[self.arm].pv) - offset


class OrbitalTrocarConstraint(VFI):
    """C'_tr: in orbital mode the tip stays deep enough behind its moving RCM, d_i^2 >= d_tr^2.

    J = 2 d_i J_d_i (restricted zone).
    """

    zone, squared = RESTRICTED, True

    def __init__(self, arm: int, arm_name: str, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.name = arm, f"C'_tr.{arm_name}"

    def gradient(self, state):
        d = state.arms[self.arm].d
        return d * d, {(self.arm, "d"): 2.0 * d}

    def distance(self, state) -> float:
        d = state.arms[self.arm].d
        return d * d
