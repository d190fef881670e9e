"""Distance primitives of the vector-field inequalities and their gradients (docs/reference/math.md section 3).

Compiled kernels (``core/compiled.py``) over the step's geometry vector ``x`` (``CellState.x``:
per arm t, l, p, d, then the collision points, in the row order of the geometry Jacobian ``G``).
Each primitive returns its distance and *adds* ``scale`` times its gradient with respect to
every moving quantity into ``coef`` at that quantity's index in ``x``; the chain rule through
the arms' Jacobians, J = coef' G, is the stack's (``constraints/stack.py``). Fixed points and
planes are passed as 3-vectors.

Point-point and point-line distances are squared (differentiable at zero); point-plane
distances are signed and plain.
"""

from __future__ import annotations

import numpy as np

from orbital_manipulation.core.compiled import kernel


def skew(a: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@kernel
def point_to_point_squared(x, i, p, coef, scale):
    """D = |x - p|^2 from the point at x[i:i+3] to a fixed point p; dD/dx = 2 (x - p)."""
    u0, u1, u2 = x[i] - p[0], x[i + 1] - p[1], x[i + 2] - p[2]
    coef[i] += scale * 2.0 * u0
    coef[i + 1] += scale * 2.0 * u1
    coef[i + 2] += scale * 2.0 * u2
    return u0 * u0 + u1 * u1 + u2 * u2


@kernel
def points_squared(x, i_a, i_b, coef, scale):
    """D = |x_a - x_b|^2 between two moving points; dD/dx_a = 2 (x_a - x_b) = -dD/dx_b
    (J = 2 (x_a - x_b)' [J_xa, -J_xb] on full-width Jacobians)."""
    u0, u1, u2 = x[i_a] - x[i_b], x[i_a + 1] - x[i_b + 1], x[i_a + 2] - x[i_b + 2]
    g0, g1, g2 = scale * 2.0 * u0, scale * 2.0 * u1, scale * 2.0 * u2
    coef[i_a] += g0
    coef[i_a + 1] += g1
    coef[i_a + 2] += g2
    coef[i_b] -= g0
    coef[i_b + 1] -= g1
    coef[i_b + 2] -= g2
    return u0 * u0 + u1 * u1 + u2 * u2


@kernel
def _line_squared(u0, u1, u2, x, i_x, i_l, coef, scale):
    """|u x l|^2 with u = (point) - x and l = x[i_l:i_l+3]: m = u x l; adds dD/dx = 2 m x l
    at i_x and dD/dl = 2 m x u at i_l; returns (D, 2 m x l) for a moving point's -dD/dx."""
    l0, l1, l2 = x[i_l], x[i_l + 1], x[i_l + 2]
    m0, m1, m2 = u1 * l2 - u2 * l1, u2 * l0 - u0 * l2, u0 * l1 - u1 * l0
    gx0, gx1, gx2 = 2.0 * (m1 * l2 - m2 * l1), 2.0 * (m2 * l0 - m0 * l2), 2.0 * (m0 * l1 - m1 * l0)
    coef[i_x] += scale * gx0
    coef[i_x + 1] += scale * gx1
    coef[i_x + 2] += scale * gx2
    coef[i_l] += scale * 2.0 * (m1 * u2 - m2 * u1)
    coef[i_l + 1] += scale * 2.0 * (m2 * u0 - m0 * u2)
    coef[i_l + 2] += scale * 2.0 * (m0 * u1 - m1 * u0)
    return m0 * m0 + m1 * m1 + m2 * m2, gx0, gx1, gx2


@kernel
def point_to_line_squared(p, x, i_x, i_l, coef, scale):
    """Fixed point p to the moving line (x, l): u = p - x, m = u x l, D = |m|^2;
    dD/dx = 2 m x l, dD/dl = 2 m x u  (J = 2 m' (skew(l) J_x + skew(u) J_l))."""
    D, _, _, _ = _line_squared(p[0] - x[i_x], p[1] - x[i_x + 1], p[2] - x[i_x + 2], x, i_x, i_l, coef, scale)
    return D


@kernel
def moving_point_to_line_squared(x, i_b, i_a, i_l, coef, scale):
    """Moving point x_b (other arm) to the moving line (x_a, l_a) (C_s): u = x_b - x_a,
    m = u x l_a, D = |m|^2; dD/dx_a = 2 m x l_a = -dD/dx_b, dD/dl_a = 2 m x u
    (J = 2 m' [skew(l_a) J_xa + skew(u) J_la, -skew(l_a) J_xb]: both arms' blocks)."""
    D, g0, g1, g2 = _line_squared(x[i_b] - x[i_a], x[i_b + 1] - x[i_a + 1], x[i_b + 2] - x[i_a + 2],
                                  x, i_a, i_l, coef, scale)
    coef[i_b] -= scale * g0
    coef[i_b + 1] -= scale * g1
    coef[i_b + 2] -= scale * g2
    return D


@kernel
def point_to_plane(x, i, n, offset, coef, scale):
    """Signed distance d = n' x - o to the plane {y : n' y = o}; dd/dx = n."""
    coef[i] += scale * n[0]
    coef[i + 1] += scale * n[1]
    coef[i + 2] += scale * n[2]
    return n[0] * x[i] + n[1] * x[i + 1] + n[2] * x[i + 2] - offset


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
