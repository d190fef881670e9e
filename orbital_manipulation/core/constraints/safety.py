"""Safety constraints of the paper's section IV (T-MRB 2022 section VIII): C_R, C_r, C_s, C_tr, C_m, C_ro.

C_j (joint limits) is not a row: it is written into the QP's box (docs/reference/math.md section 2,
``controller.joint_limit_box``).
"""

from __future__ import annotations

import numpy as np

from orbital_manipulation.core.compiled import kernel
from orbital_manipulation.core.constraints.base import (
    FIRST_CONSTANT,
    RESTRICTED,
    SAFE,
    VFI,
    plain_margin,
    squared_margin,
)
from orbital_manipulation.core.geometry import (
    moving_point_to_line_squared,
    point_to_line_squared,
    point_to_plane,
    point_to_point_squared,
)


@kernel
def rcm_distance(x, ip, fp, coef):
    """C_R: squared distance from the insertion point (fp) to the shaft line (t_i, l_i); ip = (t_i, l_i)."""
    D = point_to_line_squared(fp[FIRST_CONSTANT:FIRST_CONSTANT + 3], x, ip[0], ip[1], coef, 1.0)
    return D, squared_margin(D, fp)


class RCMConstraint(VFI):
    """C_R: the shaft passes through its insertion point (fixed-RCM mode).

    Squared distance from the registered insertion point to the shaft line (docs/reference/math.md sec. 3, 5;
    kernel ``rcm_distance``).
    """

    zone, squared = SAFE, True
    kernel = staticmethod(rcm_distance)

    def __init__(self, arm: int, arm_name: str, registration, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.registration, self.name = arm, registration, f"C_R.{arm_name}"

    def slots(self, slots):
        return slots[(self.arm, "t")][0], slots[(self.arm, "l")][0]

    def constants(self):
        return tuple(map(float, self.registration.insertion_points[self.arm]))


@kernel
def point_to_fixed_point(x, ip, fp, coef):
    """|x - p|^2 from an arm's point x (ip[0]) to a fixed point p (fp); C_r (p = c), C_tr."""
    D = point_to_point_squared(x, ip[0], fp[FIRST_CONSTANT:FIRST_CONSTANT + 3], coef, 1.0)
    return D, squared_margin(D, fp)


class RetinaConstraint(VFI):
    """C_r (light guide) or C_w (needle): the tip never touches the retina, |t_i|^2 <= (r - margin)^2
    (safe zone; kernel ``point_to_fixed_point`` with the eye centre). ``name`` defaults to C_r."""

    zone, squared = SAFE, True
    kernel = staticmethod(point_to_fixed_point)

    def __init__(self, radius, margin, gain, arm: int = 1, name: str = "C_r"):
        super().__init__(gain, (radius - margin) ** 2)
        self.arm, self.name = arm, name

    def slots(self, slots):
        return (slots[(self.arm, "t")][0],)

    def constants(self):
        return (0.0, 0.0, 0.0)


@kernel
def shaft_distance(x, ip, fp, coef):
    """C_s: light-guide tip (ip[0]) to the needle shaft line (t_1 ip[1], l_1 ip[2]), squared, both arms."""
    D = moving_point_to_line_squared(x, ip[0], ip[1], ip[2], coef, 1.0)
    return D, squared_margin(D, fp)


class ShaftConstraint(VFI):
    """C_s: the shafts never collide: light-guide tip to needle shaft line, squared, both arms move."""

    zone, squared, name = RESTRICTED, True, "C_s"
    kernel = staticmethod(shaft_distance)

    def __init__(self, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)

    def slots(self, slots):  # needle (line), light-guide tip (point)
        return slots[(1, "t")][0], slots[(0, "t")][0], slots[(0, "l")][0]


class TrocarConstraint(VFI):
    """C_tr: the tip stays inside the eye, at least d_safe from its insertion point (fixed mode;
    kernel ``point_to_fixed_point``)."""

    zone, squared = RESTRICTED, True
    kernel = staticmethod(point_to_fixed_point)

    def __init__(self, arm: int, arm_name: str, registration, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)
        self.arm, self.registration, self.name = arm, registration, f"C_tr.{arm_name}"

    def slots(self, slots):
        return (slots[(self.arm, "t")][0],)

    def constants(self):
        return tuple(map(float, self.registration.insertion_points[self.arm]))


@kernel
def point_plane_distance(x, ip, fp, coef):
    """d = n' x - o for an arm point x (ip[0]); fp: n, o."""
    d = point_to_plane(x, ip[0], fp[FIRST_CONSTANT:FIRST_CONSTANT + 3], fp[FIRST_CONSTANT + 3], coef, 1.0)
    return d, plain_margin(d, fp)


class PlanePointConstraint(VFI):
    """A point of an arm kept on the positive side of a fixed plane (restricted zone, signed distance).

    d = n' x - o, J = n' J_x (kernel ``point_plane_distance``).
    """

    zone, squared = RESTRICTED, False
    kernel = staticmethod(point_plane_distance)

    def __init__(self, name, arm: int, point: str, normal, offset, safe_distance, gain):
        super().__init__(gain, safe_distance)
        self.name, self.arm, self.point = name, arm, point
        self.normal, self.offset = np.asarray(normal, float), float(offset)

    def slots(self, slots):
        return (slots[(self.arm, self.point)][0],)

    def constants(self):
        return (*map(float, self.normal), self.offset)


def microscope_constraint(arm, arm_name, point, objective_height, safe_distance, gain):
    """C_m: an arm point stays ``safe_distance`` below the objective plane z = objective_height (rel. c)."""
    return PlanePointConstraint(f"C_m.{arm_name}.{point}", arm, point, [0.0, 0.0, -1.0], -objective_height,
                                safe_distance, gain)


def robots_constraint(arm, arm_name, point, normal, safe_distance, gain):
    """C_ro: an arm point stays on its own side of the vertical plane through c between the bases."""
    return PlanePointConstraint(f"C_ro.{arm_name}.{point}", arm, point, normal, 0.0, safe_distance, gain)
