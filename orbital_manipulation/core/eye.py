"""Orbital manipulation geometry: RCM on the eye sphere, D_OM, and the kinematic eye model.

All positions are relative to the eye centre c (docs/reference/math.md sections 4 and 7). The RCM geometry
(d_i, its gradient, p_i and J_p) is a compiled kernel used by ``Cell.state`` for every step.
The paper's d(h1)/dt, its eq. 17 and the sign in its eq. 19 are misprinted; the forms here
are the corrected ones, proven against finite differences in test/core/test_eye.py.
"""

from __future__ import annotations

import math

import numpy as np

from orbital_manipulation.core.compiled import kernel


@kernel
def tip_to_rcm_distance_gradient(t0, t1, t2, l0, l1, l2, radius):
    """d_i = g + h1 with g = t.l, h1 = sqrt(g^2 - |t|^2 + r^2) (paper eq. 11), and its gradient
    J_d = a_t' J_t + a_l' J_l.

    From J_g = l'J_t + t'J_l (eq. 16) and J_h1 = (g J_g - t'J_t)/h1 (corrected eq. 17):
    a_t = (1 + g/h1) l - t/h1,  a_l = (1 + g/h1) t.
    Returns ``(h1_sq, d, a_t0, a_t1, a_t2, k)`` with a_l = k t; ``h1_sq <= 0`` means the shaft
    line misses the sphere (the tip is outside the eye) and the rest is undefined.
    The RCM point is p = t - d l (eq. 10) and J_p = J_t - l J_d - d J_l (eq. 19 with its sign
    corrected); ``cell.fill_arm_geometry`` writes both.
    """
    g = t0 * l0 + t1 * l1 + t2 * l2
    h1_sq = g * g - (t0 * t0 + t1 * t1 + t2 * t2) + radius * radius
    if h1_sq <= 0.0:
        return h1_sq, 0.0, 0.0, 0.0, 0.0, 0.0
    h1 = math.sqrt(h1_sq)
    k = 1.0 + g / h1
    return h1_sq, g + h1, k * l0 - t0 / h1, k * l1 - t1 / h1, k * l2 - t2 / h1, k


def tip_to_rcm_distance(t, l, radius: float) -> float:
    """d_i (paper eq. 11) of a tip t (relative to c) on the shaft l; ValueError outside the eye."""
    h1_sq, d, _, _, _, _ = tip_to_rcm_distance_gradient(*map(float, t), *map(float, l), float(radius))
    if h1_sq <= 0.0:
        raise ValueError("shaft line misses the eye sphere (tip outside the eye)")
    return d


def rcm_point(t, l, radius: float) -> np.ndarray | None:
    """The insertion point p = t - d l (paper eq. 10) of a tip t (relative to c) on the unit shaft
    direction l (towards the tip; a tool pose's z axis), d = ``tip_to_rcm_distance``: where the shaft,
    followed back from the tip, crosses the eye sphere. None when the shaft line misses the sphere."""
    t, l = np.asarray(t, float), np.asarray(l, float)
    try:
        d = tip_to_rcm_distance(t, l, radius)
    except ValueError:
        return None
    return t - float(d) * l


def orbital_distance(p1, p2) -> float:
    """D_OM = |p_1 - p_2|^2, the squared chord between the RCMs (paper eq. 6; at registration,
    D_OM,init; the constraint is ``constraints.OrbitalDistance``)."""
    u = np.asarray(p1, float) - np.asarray(p2, float)
    return float(u @ u)


# ---------------------------------------------------------------- eye model (section 7)
def eye_rotation(initial_rcms, current_rcms) -> np.ndarray:
    """Rotation R_e about c mapping the initial RCM directions onto the current ones.

    Kabsch/Wahba on unit vectors: SVD of sum u_i u0_i', determinant fixed to +1. Exact when
    the chord between the RCMs is preserved (rigid eye), least squares otherwise.
    """
    B = np.zeros((3, 3))
    for p0, p in zip(initial_rcms, current_rcms):
        B += np.outer(p / np.linalg.norm(p), p0 / np.linalg.norm(p0))
    U, _, Vt = np.linalg.svd(B)
    S = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ S @ Vt


def rotation_angle(R) -> float:
    """Angle (rad) of a rotation matrix."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def tilt_angle(R) -> float:
    """Angle (rad) between R(-e_z) and -e_z: how far the fundus turned away from the microscope."""
    down = np.array([0.0, 0.0, -1.0])
    return float(np.arccos(np.clip((R @ down) @ down, -1.0, 1.0)))


class EyeModel:
    """Kinematic eye: rotates about its fixed centre so that its insertion points follow the RCMs.

    ``update`` takes the current RCM points (relative to c). In fixed-RCM mode the eye stays
    still (R_e = I): RCMs drifting inside the C_R tube would otherwise show a false rotation.
    """

    def __init__(self, center, radius, initial_rcms):
        self.center = np.asarray(center, float)
        self.radius = float(radius)
        self.initial_rcms = [np.asarray(p, float) for p in initial_rcms]
        self.R = np.eye(3)

    def update(self, rcms, orbital: bool) -> np.ndarray:
        self.R = eye_rotation(self.initial_rcms, rcms) if orbital else self.R
        return self.R

    def to_world(self, x_eye) -> np.ndarray:
        """Eye-fixed point (relative to c, in the eye frame at start) -> world."""
        return self.center + self.R @ np.asarray(x_eye, float)

    def to_eye(self, x_world) -> np.ndarray:
        return self.R.T @ (np.asarray(x_world, float) - self.center)

    @property
    def angle(self) -> float:
        return rotation_angle(self.R)

    @property
    def tilt(self) -> float:
        return tilt_angle(self.R)


def view_region(center, radius, R, half_angle, n=48) -> list[np.ndarray]:
    """Where the microscope's view cone (apex at the pupil centre, axis -z world, ``half_angle``)
    meets the eye sphere: the far intersection of each cone ray."""
    apex = center + R @ np.array([0.0, 0.0, radius])
    out = []
    for phi in np.linspace(0.0, 2.0 * math.pi, n + 1):
        sa = math.sin(half_angle)
        d = np.array([sa * math.cos(phi), sa * math.sin(phi), -math.cos(half_angle)])
        m = apex - center
        b = m @ d
        disc = b * b - (m @ m - radius * radius)
        s = -b + math.sqrt(max(disc, 0.0))
        out.append(apex + s * d)
    return out
