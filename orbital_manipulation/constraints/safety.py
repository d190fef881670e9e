"""Safety constraints of the paper's section IV (T-MRB 2022 section VIII): C_R, C_r, C_s, C_tr, C_m, C_ro.

C_j (joint limits) is not a row: it is written into the QP's box (MATH.md section 2,
``controller.joint_limit_box``).
"""

from __future__ import annotations

import numpy as np

from ..geometry import (moving_point_to_line_squared, point_to_line_squared, point_to_plane,
                        point_to_point_squared)
from .base import RESTRICTED, SAFE, VFI


class RCMConstraint(VFI):
    """C_R: the shaft passes through its insertion point (fixed-RCM mode).

    Squared distance from the registered insertion point to the shaft line (MATH.md sec. 3, 5).
    """

    zone, squared = SAFE, True

    def __init__(self, arm: int, arm_name: str, registration, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.registration, self.name = arm, registration, f"C_R.{arm_name}"

    def evaluate(self, state):
        s = state.arms[self.arm]
        return point_to_line_squared(self.registration.insertion_points[self.arm], s.t, s.J_t, s.l, s.J_l)


class RetinaConstraint(VFI):
    """C_r: the light-guide tip never touches the retina, |t_2|^2 <= (r - margin)^2 (safe zone)."""

    zone, squared, name = SAFE, True, "C_r"

    def __init__(self, radius, margin, gain, arm: int = 1):
        super().__init__(gain, (radius - margin) ** 2)
        self.arm = arm

    def evaluate(self, state):
        s = state.arms[self.arm]
        return point_to_point_squared(s.t, s.J_t, np.zeros(3))


class ShaftConstraint(VFI):
    """C_s: the shafts never collide: light-guide tip to needle shaft line, squared, both arms move."""

    zone, squared, name = RESTRICTED, True, "C_s"

    def __init__(self, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)

    def evaluate(self, state):
        a, b = state.arms  # a: needle (line), b: light-guide tip (point)
        return moving_point_to_line_squared(b.t, b.J_t, a.t, a.J_t, a.l, a.J_l)


class TrocarConstraint(VFI):
    """C_tr: the tip stays inside the eye, at least d_safe from its insertion point (fixed mode)."""

    zone, squared = RESTRICTED, True

    def __init__(self, arm: int, arm_name: str, registration, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.registration, self.name = arm, registration, f"C_tr.{arm_name}"

    def evaluate(self, state):
        s = state.arms[self.arm]
        return point_to_point_squared(s.t, s.J_t, self.registration.insertion_points[self.arm])


class PlanePointConstraint(VFI):
    """A point of an arm kept on the positive side of a fixed plane (restricted zone, signed distance)."""

    zone, squared = RESTRICTED, False

    def __init__(self, name, arm: int, point: str, normal, offset, safe_distance, gain):
        super().__init__(gain, safe_distance)
        self.name, self.arm, self.point = name, arm, point
        self.normal, self.offset = np.asarray(normal, float), float(offset)

    def evaluate(self, state):
        x, J = state.arms[self.arm].points[self.point]
        return point_to_plane(x, J, self.normal, self.offset)


def microscope_constraint(arm, arm_name, point, objective_height, safe_distance, gain):
    """C_m: an arm point stays ``safe_distance`` below the objective plane z = objective_height (rel. c)."""
    return PlanePointConstraint(f"C_m.{arm_name}.{point}", arm, point, [0.0, 0.0, -1.0], -objective_height,
                                safe_distance, gain)


def robots_constraint(arm, arm_name, point, normal, safe_distance, gain):
    """C_ro: an arm point stays on its own side of the vertical plane through c between the bases."""
    return PlanePointConstraint(f"C_ro.{arm_name}.{point}", arm, point, normal, 0.0, safe_distance, gain)
