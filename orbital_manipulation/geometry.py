"""Distance primitives of the vector-field inequalities and their Jacobians (MATH.md section 3).

Every function returns ``(distance, jacobian_row)``. Jacobians are row vectors over the
joints of whatever ``J_x`` / ``J_l`` are given; for two-arm primitives the caller passes
full-width (zero-padded) Jacobians, so blocks land in each arm's columns.
Point-point and point-line distances are squared (differentiable at zero);
point-plane distances are signed and plain.
"""

from __future__ import annotations

import numpy as np


def skew(a: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def point_to_point_squared(x: np.ndarray, J_x: np.ndarray, p: np.ndarray):
    """D = |x - p|^2 to a fixed point p; J = 2 (x - p)' J_x."""
    u = x - p
    return float(u @ u), 2.0 * u @ J_x


def points_squared(x_a, J_a, x_b, J_b):
    """D = |x_a - x_b|^2 between two moving points; J = 2 (x_a - x_b)' (J_a - J_b).

    With zero-padded full-width Jacobians this is ``2 (x_a - x_b)' [J_xa, -J_xb]``.
    """
    u = x_a - x_b
    return float(u @ u), 2.0 * u @ (J_a - J_b)


def point_to_line_squared(p, x, J_x, l, J_l):
    """Squared distance from a fixed point p to the moving line (x, l), MATH.md section 3.

    u = p - x, m = u x l, D = |m|^2, J = 2 m' (skew(l) J_x + skew(u) J_l).
    """
    u = p - x
    m = np.cross(u, l)
    return float(m @ m), 2.0 * m @ (skew(l) @ J_x + skew(u) @ J_l)


def moving_point_to_line_squared(x_b, J_b, x_a, J_a, l_a, J_la):
    """Squared distance from moving point x_b (other arm) to moving line (x_a, l_a) (C_s).

    u = x_b - x_a, m = u x l_a, D = |m|^2,
    J = 2 m' [skew(l_a) J_xa + skew(u) J_la, -skew(l_a) J_xb]  (full-width Jacobians).
    """
    u = x_b - x_a
    m = np.cross(u, l_a)
    return float(m @ m), 2.0 * m @ (skew(l_a) @ (J_a - J_b) + skew(u) @ J_la)


def point_to_plane(x, J_x, normal, offset):
    """Signed distance d = n' x - o from point x to the plane {y : n' y = o}; J = n' J_x."""
    return float(normal @ x - offset), normal @ J_x
