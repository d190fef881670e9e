"""Light-guide automation (paper section IV, T-MRB 2022 section IX): C_t and C_i.

v = t_1 - t_2 points from the light-guide tip to the needle tip; l_2 is the light-guide axis.
"""

from __future__ import annotations

import math

from orbital_manipulation.core.geometry import dot, points_squared_gradient, scale, sub
from orbital_manipulation.core.constraints.base import RESTRICTED, SAFE, VFI


class TipDistanceConstraint(VFI):
    """C_t: the needle tip is illuminated sufficiently, |t_1 - t_2|^2 <= d_t^2 (safe zone)."""

    zone, squared, name = SAFE, True, "C_t"

    def __init__(self, safe_distance, gain):
        super().__init__(gain, safe_distance ** 2)

    def gradient(self, state):
        a, b = state.arms
        D, g_1, g_2 = points_squared_gradient(a.tv, b.tv)
        return D, {(0, "t"): g_1, (1, "t"): g_2}

    def distance(self, state) -> float:
        v = sub(state.arms[0].tv, state.arms[1].tv)
        return dot(v, v)


class IlluminationConstraint(VFI):
    """C_i: the needle tip inside the light cone of half-angle gamma (restricted zone).

    d = (l_2.v)^2 - cos^2(gamma) |v|^2 >= 0; with a = (l_2.v) l_2 - cos^2(gamma) v,
    J = [2 a' J_t1, 2 (l_2.v) v' J_l2 - 2 a' J_t2].
    ``margin`` is in radians: gamma minus the angle between v and l_2.
    """

    zone, name, unit = RESTRICTED, "C_i", "rad"

    def __init__(self, half_angle, gain):
        super().__init__(gain, 0.0)
        self.half_angle = float(half_angle)
        self.cos2 = math.cos(half_angle) ** 2
        self._last_angle = 0.0

    def gradient(self, state):
        a, b = state.arms
        v = sub(a.tv, b.tv)
        l2 = b.lv
        lv, vv = dot(l2, v), dot(v, v)
        av = sub(scale(lv, l2), scale(self.cos2, v))
        norm = math.sqrt(vv)
        self._last_angle = math.acos(max(-1.0, min(1.0, lv / norm))) if norm > 0 else 0.0
        return lv * lv - self.cos2 * vv, {(0, "t"): scale(2.0, av), (1, "t"): scale(-2.0, av),
                                          (1, "l"): scale(2.0 * lv, v)}

    def margin(self, d):
        return self.half_angle - self._last_angle


class ForwardConeConstraint(VFI):
    """C_i (forward cone): l_2 . v >= 0, so the squared cone C_i cannot be met behind the light guide.

    J = [l_2' J_t1, v' J_l2 - l_2' J_t2].
    """

    zone, name = RESTRICTED, "C_i.forward"

    def __init__(self, gain):
        super().__init__(gain, 0.0)

    def gradient(self, state):
        a, b = state.arms
        v = sub(a.tv, b.tv)
        l2 = b.lv
        return dot(l2, v), {(0, "t"): l2, (1, "t"): scale(-1.0, l2), (1, "l"): v}

    def distance(self, state) -> float:
        return dot(state.arms[1].lv, sub(state.arms[0].tv, state.arms[1].tv))
