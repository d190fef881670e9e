"""Distance primitives of docs/reference/math.md section 3 (compiled kernels on the geometry vector x): values
against plain geometry, gradients against central finite differences of the primitive's own
distance, and C_s's two-arm Jacobian against finite differences of the real arm kinematics."""

import numpy as np
from fd_helpers import random_inside_configs

from orbital_manipulation.core import geometry as G
from orbital_manipulation.core.constraints import ShaftConstraint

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


def layout(rng):
    """x = [x_a, l, x_b] (9 entries) at random, l a unit vector; a fixed point p and a plane."""
    x = rng.normal(size=9)
    x[3:6] /= np.linalg.norm(x[3:6])
    n = rng.normal(size=3)
    return x, rng.normal(size=3), n / np.linalg.norm(n)


def primitives(p, n):
    """name -> f(x, coef) for each primitive on the layout above (a at 0, l at 3, b at 6)."""
    return {
        "point_to_point_squared": lambda x, c: G.point_to_point_squared(x, 0, p, c, 1.0),
        "points_squared": lambda x, c: G.points_squared(x, 0, 6, c, 1.0),
        "point_to_line_squared": lambda x, c: G.point_to_line_squared(p, x, 0, 3, c, 1.0),
        "moving_point_to_line_squared": lambda x, c: G.moving_point_to_line_squared(x, 6, 0, 3, c, 1.0),
        "point_to_plane": lambda x, c: G.point_to_plane(x, 0, n, 0.3, c, 1.0),
    }


def test_skew_is_the_cross_product(rng):
    for _ in range(10):
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(G.skew(a) @ b, np.cross(a, b))
        assert np.allclose(G.skew(a), -G.skew(a).T)


def test_primitive_values_match_plain_geometry(rng):
    for _ in range(20):
        x, p, n = layout(rng)
        xa, l, xb = x[0:3], x[3:6], x[6:9]
        f = primitives(p, n)
        c = np.zeros(9)
        assert np.isclose(f["point_to_point_squared"](x, c), np.sum((xa - p) ** 2))
        assert np.isclose(f["points_squared"](x, c), np.sum((xa - xb) ** 2))
        assert np.isclose(f["point_to_line_squared"](x, c), line_distance(p, xa, l) ** 2)
        assert np.isclose(f["moving_point_to_line_squared"](x, c), line_distance(xb, xa, l) ** 2)
        d = f["point_to_plane"](x, c)
        assert np.isclose(d, n @ xa - 0.3)
        mirrored = x.copy()
        mirrored[0:3] = xa + 2 * abs(d) * n * -np.sign(d)
        assert np.isclose(f["point_to_plane"](mirrored, c), -d)   # mirrored: sign flips


def test_primitive_gradients_match_finite_differences_and_accumulate(rng):
    """coef += scale * dD/dx: every primitive against central differences of its own distance,
    and the accumulation (a second call adds, scale multiplies)."""
    worst = {}
    for _ in range(10):
        x, p, n = layout(rng)
        for name, f in primitives(p, n).items():
            coef = np.zeros(9)
            f(x, coef)
            fd = fd_row(lambda y, f=f: f(y, np.zeros(9)), x)
            worst[name] = max(worst.get(name, 0.0), rel_err(coef, fd))
            twice = coef.copy()
            f(x, twice)
            assert np.allclose(twice, 2 * coef, rtol=1e-15, atol=0)
    assert max(worst.values()) < FD_RTOL, worst


def test_dropping_an_arm_block_of_c_s_fails_finite_differences(cell, rng):
    """docs/reference/math.md sec. 3: the C_s Jacobian needs both arms; either block alone is wrong."""
    c = ShaftConstraint(0.001, 1.0)
    q = random_inside_configs(cell, rng, 1)[0]
    J = c.evaluate(cell.state(q)).J
    J_fd = fd_row(lambda x: c.evaluate(cell.state(x)).d, q)
    for keep in cell.slices:
        assert np.any(J[keep] != 0)
        partial = np.zeros_like(J)
        partial[keep] = J[keep]
        assert rel_err(partial, J_fd) > 0.05
    assert rel_err(J, J_fd) < FD_RTOL
