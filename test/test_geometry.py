"""Distance primitives of MATH.md section 3: values against plain geometry, Jacobians against
central finite differences of the real arm kinematics at random configurations inside the eye."""

import numpy as np

from orbital_manipulation.core import geometry as G
from fd_helpers import random_inside_configs

H = 1e-7          # central differences: truncation error ~1e-8 relative, rounding ~1e-10
FD_RTOL = 1e-6


def fd_row(f, q):
    return np.array([(f(q + H * e) - f(q - H * e)) / (2 * H) for e in np.eye(len(q))])


def rel_err(J, J_fd):
    return float(np.max(np.abs(J - J_fd)) / max(np.max(np.abs(J_fd)), 1e-300))


def line_distance(p, x, l):
    """Distance from p to the line through x along unit l, by projection (independent formula)."""
    u = p - x
    return float(np.linalg.norm(u - (u @ l) * l))


def test_skew_is_the_cross_product(rng):
    for _ in range(10):
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(G.skew(a) @ b, np.cross(a, b))
        assert np.allclose(G.skew(a), -G.skew(a).T)


def test_primitive_values_match_plain_geometry(rng):
    for _ in range(20):
        x, p, xb = rng.normal(size=(3, 3))
        l = rng.normal(size=3)
        l /= np.linalg.norm(l)
        J = rng.normal(size=(3, 4))
        assert np.isclose(G.point_to_point_squared(x, J, p)[0], np.sum((x - p) ** 2))
        assert np.isclose(G.points_squared(x, J, xb, J)[0], np.sum((x - xb) ** 2))
        assert np.isclose(G.point_to_line_squared(p, x, J, l, J)[0], line_distance(p, x, l) ** 2)
        assert np.isclose(G.moving_point_to_line_squared(xb, J, x, J, l, J)[0], line_distance(xb, x, l) ** 2)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        d, _ = G.point_to_plane(x, J, n, 0.3)
        assert np.isclose(d, n @ x - 0.3)
        assert np.isclose(G.point_to_plane(x + 2 * abs(d) * n * -np.sign(d), J, n, 0.3)[0], -d)  # mirrored: sign flips


def test_primitive_jacobians_match_finite_differences(cell, rng):
    """Each primitive with the real J_t/J_l of both arms (full width, so two-arm blocks are checked)."""
    P = cell.insertion_points[0]
    n = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])

    def arms(q):
        return cell.state(q).arms

    prims = {
        "point_to_point_squared": lambda a, b: G.point_to_point_squared(a.t, a.J_t, P),
        "points_squared": lambda a, b: G.points_squared(a.t, a.J_t, b.t, b.J_t),
        "point_to_line_squared": lambda a, b: G.point_to_line_squared(P, a.t, a.J_t, a.l, a.J_l),
        "moving_point_to_line_squared": lambda a, b: G.moving_point_to_line_squared(b.t, b.J_t, a.t, a.J_t,
                                                                                    a.l, a.J_l),
        "point_to_plane": lambda a, b: G.point_to_plane(a.t, a.J_t, n, 0.001),
    }
    worst = {}
    for q in random_inside_configs(cell, rng, 8):
        a, b = arms(q)
        for name, f in prims.items():
            _, J = f(a, b)
            J_fd = fd_row(lambda x, f=f: f(*arms(x))[0], q)
            worst[name] = max(worst.get(name, 0.0), rel_err(J, J_fd))
            if name in ("points_squared", "moving_point_to_line_squared"):
                assert np.any(J[cell.slices[0]] != 0) and np.any(J[cell.slices[1]] != 0)  # both arms' blocks
    assert max(worst.values()) < FD_RTOL, worst


def test_dropping_an_arm_block_of_c_s_fails_finite_differences(cell, rng):
    """MATH.md sec. 3: the C_s Jacobian needs both arms; either block alone is wrong."""
    q = random_inside_configs(cell, rng, 1)[0]
    a, b = cell.state(q).arms
    _, J = G.moving_point_to_line_squared(b.t, b.J_t, a.t, a.J_t, a.l, a.J_l)
    J_fd = fd_row(lambda x: G.moving_point_to_line_squared(
        *(lambda s: (s[1].t, s[1].J_t, s[0].t, s[0].J_t, s[0].l, s[0].J_l))(cell.state(x).arms))[0], q)
    for keep in cell.slices:
        partial = np.zeros_like(J)
        partial[keep] = J[keep]
        assert rel_err(partial, J_fd) > 0.05
    assert rel_err(J, J_fd) < FD_RTOL
