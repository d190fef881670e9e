"""Orbital manipulation geometry: RCM on the eye sphere, D_OM, and the kinematic eye model.

All positions are relative to the eye centre c (MATH.md sections 4 and 7). Jacobians are
full width (3 x n or 1 x n), so two-arm quantities add without index bookkeeping.
The paper's d(h1)/dt, its eq. 17 and the sign in its eq. 19 are misprinted; the forms here
are the corrected ones, proven against finite differences in test/test_eye.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def tip_to_rcm_distance(t: np.ndarray, l: np.ndarray, radius: float):
    """d_i = g + h1 with g = t.l, h1 = sqrt(g^2 - |t|^2 + r^2) (paper eq. 11).

    Returns ``(d, g, h1)``. h1 > 0 while the tip is inside the eye.
    """
    g = float(t @ l)
    h1_sq = g * g - float(t @ t) + radius * radius
    if h1_sq <= 0.0:
        raise ValueError("shaft line misses the eye sphere (tip outside the eye)")
    h1 = np.sqrt(h1_sq)
    return g + h1, g, h1


def tip_to_rcm_distance_jacobian(t, l, J_t, J_l, g, h1):
    """J_d = J_g + J_h1 with J_g = l'J_t + t'J_l (eq. 16) and J_h1 = (g J_g - t'J_t)/h1 (corrected)."""
    J_g = l @ J_t + t @ J_l
    J_h1 = (g * J_g - t @ J_t) / h1
    return J_g + J_h1


def tip_to_rcm_distance_gradient(t, l, radius: float):
    """d_i (paper eq. 11) and its gradient on plain 3-vectors: J_d = a_t' J_t + a_l' J_l.

    From J_g = l'J_t + t'J_l (eq. 16) and J_h1 = (g J_g - t'J_t)/h1 (corrected eq. 17):
    a_t = (1 + g/h1) l - t/h1,  a_l = (1 + g/h1) t.  Returns ``(d, a_t, a_l)``.
    """
    g = t[0] * l[0] + t[1] * l[1] + t[2] * l[2]
    h1_sq = g * g - (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]) + radius * radius
    if h1_sq <= 0.0:
        raise ValueError("shaft line misses the eye sphere (tip outside the eye)")
    h1 = math.sqrt(h1_sq)
    k = 1.0 + g / h1
    a_t = (k * l[0] - t[0] / h1, k * l[1] - t[1] / h1, k * l[2] - t[2] / h1)
    return g + h1, a_t, (k * t[0], k * t[1], k * t[2])


def rcm_point(t, l, d):
    """p_i = t_i - d_i l_i: where the shaft crosses the eye sphere (paper eq. 10), |p_i| = r."""
    return t - d * l


def rcm_point_jacobian(l, d, J_t, J_l, J_d):
    """J_p = J_t - l J_d - d J_l (paper eq. 19 with its sign corrected); p' J_p = 0."""
    return J_t - np.outer(l, J_d) - d * J_l


def orbital_distance(p1, p2) -> float:
    """D_OM = |p_1 - p_2|^2, the squared chord between the RCMs (paper eq. 6)."""
    u = p1 - p2
    return float(u @ u)


def orbital_distance_jacobian(p1, p2, J_p1, J_p2):
    """J_OM = 2 (p_1 - p_2)' [J_p1, -J_p2] (paper eq. 20; full-width J_p)."""
    return 2.0 * (p1 - p2) @ (J_p1 - J_p2)


@dataclass
class InstrumentState:
    """One instrument at one step: tip, shaft, RCM and their Jacobians, relative to c."""

    t: np.ndarray
    l: np.ndarray
    J_t: np.ndarray
    J_l: np.ndarray
    d: float
    p: np.ndarray
    J_d: np.ndarray
    J_p: np.ndarray
    points: dict  # name -> (x relative to c, full-width J_x)

    # plain-float views of the geometry (what the constraints' gradients work on)
    @property
    def tv(self) -> tuple:
        return tuple(np.asarray(self.t, float).tolist())

    @property
    def lv(self) -> tuple:
        return tuple(np.asarray(self.l, float).tolist())

    @property
    def pv(self) -> tuple:
        return tuple(np.asarray(self.p, float).tolist())

    @property
    def point_positions(self) -> dict:
        return {name: tuple(np.asarray(x, float).tolist()) for name, (x, _) in self.points.items()}


def instrument_state(t, l, J_t, J_l, radius, points=None) -> InstrumentState:
    """Evaluate the RCM geometry of one instrument (everything of MATH.md section 4)."""
    d, g, h1 = tip_to_rcm_distance(t, l, radius)
    J_d = tip_to_rcm_distance_jacobian(t, l, J_t, J_l, g, h1)
    p = rcm_point(t, l, d)
    J_p = rcm_point_jacobian(l, d, J_t, J_l, J_d)
    return InstrumentState(t=t, l=l, J_t=J_t, J_l=J_l, d=d, p=p, J_d=J_d, J_p=J_p, points=points or {})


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
        d = np.array([math.sin(half_angle) * math.cos(phi), math.sin(half_angle) * math.sin(phi), -math.cos(half_angle)])
        m = apex - center
        b = m @ d
        disc = b * b - (m @ m - radius * radius)
        s = -b + math.sqrt(max(disc, 0.0))
        out.append(apex + s * d)
    return out
