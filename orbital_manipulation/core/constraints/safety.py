"""Safety constraints of the paper's section IV (T-MRB 2022 section VIII): C_R, C_r, C_s, C_tr, C_m, C_ro.

C_j (joint limits) is not a row: it is written into the QP's box (MATH.md section 2,
``controller.joint_limit_box``).
"""

from __future__ import annotations

import numpy as np

from orbital_manipulation.core.geometry import (dot, moving_point_to_line_squared_gradient, point_to_line_squared_gradient,
                        point_to_plane_gradient, point_to_point_squared_gradient, vec)
from orbital_manipulation.core.constraints.base import RESTRICTED, SAFE, VFI, Registered

ORIGIN = (0.0, 0.0, 0.0)


class RCMConstraint(VFI):
    """C_R: the shaft passes through its insertion point (fixed-RCM mode).

    Squared distance from the registered insertion point to the shaft line (MATH.md sec. 3, 5).
    """

    zone, squared = SAFE, True

    def __init__(self, arm: int, arm_name: str, registration, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.registration, self.name = arm, registration, f"C_R.{arm_name}"
        self._insertion = Registered()

    def gradient(self, state):
        s = state.arms[self.arm]
        p = self._insertion(self.registration.insertion_points[self.arm])
        D, g_t, g_l = point_to_line_squared_gradient(p, s.tv, s.lv)
        return D, {(self.arm, "t"): g_t, (self.arm, "l"): g_l}


class RetinaConstraint(VFI):
    """C_r: the light-guide tip never touches the retina, |t_2|^2 <= (r - margin)^2 (safe zone)."""

    zone, squared, name = SAFE, True, "C_r"

    def __init__(self, radius, margin, gain, arm: int = 1):
        super().__init__(gain, (radius - margin) ** 2)
        self.arm = arm

    def gradient(self, state):
        D, g_t = point_to_point_squared_gradient(state.arms[self.arm].tv, ORIGIN)
        return D, {(self.arm, "t"): g_t}

    def distance(self, state) -> float:
        t = state.arms[self.arm].tv
        return dot(t, t)


class ShaftConstraint(VFI):
    """C_s: the shafts never collide: light-guide tip to needle shaft line, squared, both arms move."""

    zone, squared, name = RESTRICTED, True, "C_s"

    def __init__(self, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)

    def gradient(self, state):
        a, b = state.arms  # a: needle (line), b: light-guide tip (point)
        D, g_b, g_a, g_la = moving_point_to_line_squared_gradient(b.tv, a.tv, a.lv)
        return D, {(1, "t"): g_b, (0, "t"): g_a, (0, "l"): g_la}


class TrocarConstraint(VFI):
    """C_tr: the tip stays inside the eye, at least d_safe from its insertion point (fixed mode)."""

    zone, squared = RESTRICTED, True

    def __init__(self, arm: int, arm_name: str, registration, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.registration, self.name = arm, registration, f"C_tr.{arm_name}"
        self._insertion = Registered()

    def gradient(self, state):
        p = self._insertion(self.registration.insertion_points[self.arm])
        D, g_t = point_to_point_squared_gradient(state.arms[self.arm].tv, p)
        return D, {(self.arm, "t"): g_t}


class PlanePointConstraint(VFI):
    """A point of an arm kept on the positive side of a fixed plane (restricted zone, signed distance).

    d = n' x - o, J = n' J_x: the gradient n is constant (the controller writes it once).
    """

    zone, squared, constant_gradient = RESTRICTED, False, True

    def __init__(self, name, arm: int, point: str, normal, offset, safe_distance, gain):
        super().__init__(gain, safe_distance)
        self.name, self.arm, self.point = name, arm, point
        self.normal, self.offset = np.asarray(normal, float), float(offset)
        self._normal = vec(self.normal)

    def gradient(self, state):
        x = state.arms[self.arm].point_positions[self.point]
        d, g = point_to_plane_gradient(x, self._normal, self.offset)
        return d, {(self.arm, self.point): g}

    def distance(self, state) -> float:
        x = state.arms[self.arm].point_positions[self.point]
        n = self._normal
        return n[0] * x[0] + n[1] * x[1] + n[2] * x[2] - self.offset


def microscope_constraint(arm, arm_name, point, objective_height, safe_distance, gain):
    """C_m: an arm point stays ``safe_distance`` below the objective plane z = objective_height (rel. c)."""
    return PlanePointConstraint(f"C_m.{arm_name}.{point}", arm, point, [0.0, 0.0, -1.0], -objective_height,
                                safe_distance, gain)


def robots_constraint(arm, arm_name, point, normal, safe_distance, gain):
    """C_ro: an arm point stays on its own side of the vertical plane through c between the bases."""
    return PlanePointConstraint(f"C_ro.{arm_name}.{point}", arm, point, normal, 0.0, safe_distance, gain)
