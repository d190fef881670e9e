"""Light-guide automation (paper section IV, T-MRB 2022 section IX): C_t and C_i.

v = t_1 - t_2 points from the light-guide tip to the needle tip; l_2 is the light-guide axis.
"""

from __future__ import annotations

import math

from orbital_manipulation.core.compiled import kernel
from orbital_manipulation.core.constraints.base import (
    FIRST_CONSTANT,
    RESTRICTED,
    SAFE,
    VFI,
    plain_margin,
    squared_margin,
)
from orbital_manipulation.core.geometry import points_squared

_COS2, _HALF_ANGLE = FIRST_CONSTANT, FIRST_CONSTANT + 1


def _tips(slots):
    return slots[(0, "t")][0], slots[(1, "t")][0], slots[(1, "l")][0]


@kernel
def tip_distance(x, ip, fp, coef):
    """C_t: D = |t_1 - t_2|^2, J = 2 v' [J_t1, -J_t2]; ip = (t_1, t_2)."""
    D = points_squared(x, ip[0], ip[1], coef, 1.0)
    return D, squared_margin(D, fp)


class TipDistanceConstraint(VFI):
    """C_t: the needle tip is illuminated sufficiently, |t_1 - t_2|^2 <= d_t^2 (safe zone)."""

    zone, squared, name = SAFE, True, "C_t"
    kernel = staticmethod(tip_distance)

    def __init__(self, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)

    def slots(self, slots):
        return _tips(slots)[:2]


@kernel
def illumination(x, ip, fp, coef):
    """C_i: d = (l_2.v)^2 - cos^2(gamma) |v|^2 with v = t_1 - t_2; with
    a = (l_2.v) l_2 - cos^2(gamma) v: J = [2 a' J_t1, 2 (l_2.v) v' J_l2 - 2 a' J_t2].
    Margin in radians: gamma minus the angle between v and l_2. ip = (t_1, t_2, l_2)."""
    i1, i2, il = ip[0], ip[1], ip[2]
    cos2 = fp[_COS2]
    v0, v1, v2 = x[i1] - x[i2], x[i1 + 1] - x[i2 + 1], x[i1 + 2] - x[i2 + 2]
    l0, l1, l2 = x[il], x[il + 1], x[il + 2]
    lv = l0 * v0 + l1 * v1 + l2 * v2
    vv = v0 * v0 + v1 * v1 + v2 * v2
    a0, a1, a2 = lv * l0 - cos2 * v0, lv * l1 - cos2 * v1, lv * l2 - cos2 * v2
    coef[i1] += 2.0 * a0
    coef[i1 + 1] += 2.0 * a1
    coef[i1 + 2] += 2.0 * a2
    coef[i2] -= 2.0 * a0
    coef[i2 + 1] -= 2.0 * a1
    coef[i2 + 2] -= 2.0 * a2
    coef[il] += 2.0 * lv * v0
    coef[il + 1] += 2.0 * lv * v1
    coef[il + 2] += 2.0 * lv * v2
    norm = math.sqrt(vv)
    angle = math.acos(max(-1.0, min(1.0, lv / norm))) if norm > 0.0 else 0.0
    return lv * lv - cos2 * vv, fp[_HALF_ANGLE] - angle


class IlluminationConstraint(VFI):
    """C_i: the needle tip inside the light cone of half-angle gamma (restricted zone).

    d = (l_2.v)^2 - cos^2(gamma) |v|^2 >= 0; with a = (l_2.v) l_2 - cos^2(gamma) v,
    J = [2 a' J_t1, 2 (l_2.v) v' J_l2 - 2 a' J_t2]. The margin is in radians: gamma minus the
    angle between v and l_2 (kernel ``illumination``).
    """

    zone, name, unit = RESTRICTED, "C_i", "rad"
    kernel = staticmethod(illumination)

    def __init__(self, half_angle, gain):
        super().__init__(gain, 0.0)
        self.half_angle = float(half_angle)
        self.cos2 = math.cos(half_angle) ** 2

    def slots(self, slots):
        return _tips(slots)

    def constants(self):
        return (self.cos2, self.half_angle)


@kernel
def forward_cone(x, ip, fp, coef):
    """C_i (forward cone): d = l_2 . v, J = [l_2' J_t1, v' J_l2 - l_2' J_t2]; ip = (t_1, t_2, l_2)."""
    i1, i2, il = ip[0], ip[1], ip[2]
    d = 0.0
    for j in range(3):
        v = x[i1 + j] - x[i2 + j]
        coef[i1 + j] += x[il + j]
        coef[i2 + j] -= x[il + j]
        coef[il + j] += v
        d += x[il + j] * v
    return d, plain_margin(d, fp)


class ForwardConeConstraint(VFI):
    """C_i (forward cone): l_2 . v >= 0, so the squared cone C_i cannot be met behind the light guide.

    J = [l_2' J_t1, v' J_l2 - l_2' J_t2].
    """

    zone, name = RESTRICTED, "C_i.forward"
    kernel = staticmethod(forward_cone)

    def __init__(self, gain):
        super().__init__(gain, 0.0)

    def slots(self, slots):
        return _tips(slots)
