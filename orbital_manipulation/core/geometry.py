"""Distance primitives of the vector-field inequalities and their Jacobians (MATH.md section 3).

Each primitive comes in two forms with one implementation:

* ``*_gradient(...)`` works on plain 3-vectors (tuples of floats) and returns the distance with
  its gradient with respect to each moving quantity (point x, direction l). This is what the
  controller evaluates every step: 3-vector arithmetic in plain floats is several times faster
  from Python than numpy calls on 3-vectors.
* the Jacobian form (``point_to_line_squared`` ...) returns ``(distance, jacobian_row)``: by the
  chain rule ``J = sum_X (dD/dX)' J_X`` over the moving quantities X. For two-arm primitives
  the caller passes full-width (zero-padded) Jacobians, so blocks land in each arm's columns.

Point-point and point-line distances are squared (differentiable at zero); point-plane
distances are signed and plain.
"""

from __future__ import annotations

import numpy as np


# ---------------------------------------------------------------- plain-float 3-vectors
def dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def sub(a, b) -> tuple:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(s, a) -> tuple:
    return (s * a[0], s * a[1], s * a[2])


def vec(a) -> tuple:
    """A 3-vector (array, list or tuple) as a tuple of floats."""
    return tuple(a.tolist()) if isinstance(a, np.ndarray) else tuple(float(v) for v in a)


def skew(a: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


# ---------------------------------------------------------------- gradients (plain floats)
def point_to_point_squared_gradient(x, p):
    """D = |x - p|^2 to a fixed point p; dD/dx = 2 (x - p)."""
    u = sub(x, p)
    return dot(u, u), scale(2.0, u)


def points_squared_gradient(x_a, x_b):
    """D = |x_a - x_b|^2 between two moving points; dD/dx_a = 2 (x_a - x_b) = -dD/dx_b."""
    u = sub(x_a, x_b)
    g = scale(2.0, u)
    return dot(u, u), g, scale(-1.0, g)


def point_to_line_squared_gradient(p, x, l):
    """Fixed point p to the moving line (x, l): u = p - x, m = u x l, D = |m|^2;
    dD/dx = 2 m x l, dD/dl = 2 m x u  (i.e. J = 2 m' (skew(l) J_x + skew(u) J_l))."""
    u = sub(p, x)
    m = cross(u, l)
    return dot(m, m), scale(2.0, cross(m, l)), scale(2.0, cross(m, u))


def moving_point_to_line_squared_gradient(x_b, x_a, l_a):
    """Moving point x_b (other arm) to the moving line (x_a, l_a) (C_s): u = x_b - x_a,
    m = u x l_a, D = |m|^2; dD/dx_a = 2 m x l_a = -dD/dx_b, dD/dl_a = 2 m x u."""
    u = sub(x_b, x_a)
    m = cross(u, l_a)
    g_a = scale(2.0, cross(m, l_a))
    return dot(m, m), scale(-1.0, g_a), g_a, scale(2.0, cross(m, u))


def point_to_plane_gradient(x, normal, offset):
    """Signed distance d = n' x - o to the plane {y : n' y = o}; dd/dx = n."""
    return dot(normal, x) - offset, normal


# ---------------------------------------------------------------- Jacobian forms
def point_to_point_squared(x: np.ndarray, J_x: np.ndarray, p: np.ndarray):
    """D = |x - p|^2 to a fixed point p; J = 2 (x - p)' J_x."""
    D, g = point_to_point_squared_gradient(vec(x), vec(p))
    return D, np.asarray(g) @ J_x


def points_squared(x_a, J_a, x_b, J_b):
    """D = |x_a - x_b|^2 between two moving points; J = 2 (x_a - x_b)' (J_a - J_b).

    With zero-padded full-width Jacobians this is ``2 (x_a - x_b)' [J_xa, -J_xb]``.
    """
    D, g_a, _ = points_squared_gradient(vec(x_a), vec(x_b))
    return D, np.asarray(g_a) @ (J_a - J_b)


def point_to_line_squared(p, x, J_x, l, J_l):
    """Squared distance from a fixed point p to the moving line (x, l), MATH.md section 3.

    u = p - x, m = u x l, D = |m|^2, J = 2 m' (skew(l) J_x + skew(u) J_l).
    """
    D, g_x, g_l = point_to_line_squared_gradient(vec(p), vec(x), vec(l))
    return D, np.asarray(g_x) @ J_x + np.asarray(g_l) @ J_l


def moving_point_to_line_squared(x_b, J_b, x_a, J_a, l_a, J_la):
    """Squared distance from moving point x_b (other arm) to moving line (x_a, l_a) (C_s).

    u = x_b - x_a, m = u x l_a, D = |m|^2,
    J = 2 m' [skew(l_a) J_xa + skew(u) J_la, -skew(l_a) J_xb]  (full-width Jacobians).
    """
    D, g_b, g_a, g_l = moving_point_to_line_squared_gradient(vec(x_b), vec(x_a), vec(l_a))
    return D, np.asarray(g_a) @ (J_a - J_b) + np.asarray(g_l) @ J_la


def point_to_plane(x, J_x, normal, offset):
    """Signed distance d = n' x - o from point x to the plane {y : n' y = o}; J = n' J_x."""
    return float(normal @ x - offset), normal @ J_x


# ---------------------------------------------------------------- rotations <-> quaternions
def quat_from_matrix(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, float)
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def matrix_from_quat(q) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); normalised first (identity for a zero one)."""
    q = np.asarray(q, float)
    n = np.linalg.norm(q)
    if n < 1e-12:
        return np.eye(3)
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
