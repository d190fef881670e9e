"""Orbital-manipulation geometry (docs/reference/math.md section 4) and the kinematic eye model (section 7).

J_d, J_p and J_OM against central finite differences at random configurations with both tips
inside the eye; p'J_p = 0 and |p| = r; and the paper's misprinted forms (its d(h1)/dt = eq. 17
and the "+ d J_l" of eq. 19) shown to FAIL the same finite differences.
"""

import numpy as np
import pytest
from fd_helpers import random_inside_configs

from orbital_manipulation.core import eye as E
from orbital_manipulation.core.constraints import OrbitalDistance, Registration

H = 1e-7          # central differences: truncation error ~1e-8 relative, rounding ~1e-10
FD_RTOL = 1e-6


def fd(f, q):
    return np.stack([(np.asarray(f(q + H * e)) - np.asarray(f(q - H * e))) / (2 * H) for e in np.eye(len(q))],
                    axis=-1)


def rel_err(J, J_fd):
    return float(np.max(np.abs(J - J_fd)) / max(np.max(np.abs(J_fd)), 1e-300))


@pytest.fixture
def configs(cell, rng):
    return random_inside_configs(cell, rng, 10)


def test_rcm_point_lies_on_the_sphere_and_slides_on_it(cell, configs):
    for q in configs:
        for a in cell.state(q).arms:
            assert abs(np.linalg.norm(a.p) - cell.radius) < 1e-12
            assert np.allclose(a.p, a.t - a.d * a.l)
            assert a.d > 0                                    # the RCM is behind the tip along the shaft
            assert np.max(np.abs(a.p @ a.J_p)) < 1e-12 * np.max(np.abs(a.J_p))   # p' J_p = 0


def test_J_d_J_p_J_OM_match_finite_differences(cell, configs):
    om = OrbitalDistance("upper", Registration(), 0.0, 1.0)
    worst = {"J_d": 0.0, "J_p": 0.0, "J_OM": 0.0}
    for q in configs:
        st = cell.state(q)
        for i, a in enumerate(st.arms):
            worst["J_d"] = max(worst["J_d"], rel_err(a.J_d, fd(lambda x: cell.state(x).arms[i].d, q)))
            worst["J_p"] = max(worst["J_p"], rel_err(a.J_p, fd(lambda x: cell.state(x).arms[i].p, q)))
        J_OM = om.evaluate(st).J                     # eq. 20, the D_OM constraint's kernel
        D_fd = fd(lambda x: E.orbital_distance(*(s.p for s in cell.state(x).arms)), q)
        worst["J_OM"] = max(worst["J_OM"], rel_err(J_OM, D_fd))
    assert max(worst.values()) < FD_RTOL, worst


def test_paper_misprints_fail_finite_differences(cell, configs):
    """Eq. 17 literally (J_h1 = 2 J_h2 - 2 t'J_t) and eq. 19's '+ d J_l' are wrong; the corrected forms are right."""
    for q in configs[:4]:
        st = cell.state(q)
        for i, a in enumerate(st.arms):
            J_g = a.l @ a.J_t + a.t @ a.J_l                  # J_h2 of the paper, eq. 16 (correct)
            J_d_paper = J_g + (2.0 * J_g - 2.0 * a.t @ a.J_t)   # eq. 17 as printed
            J_d_fd = fd(lambda x: cell.state(x).arms[i].d, q)
            assert rel_err(J_d_paper, J_d_fd) > 0.1                   # measured 91 % to 410 %
            assert rel_err(a.J_d, J_d_fd) < FD_RTOL               # the corrected form (cell.state)
            J_p_paper = a.J_t - np.outer(a.l, a.J_d) + a.d * a.J_l    # eq. 19 as printed
            J_p_fd = fd(lambda x: cell.state(x).arms[i].p, q)
            # off by 2 d J_l: measured 0.07 % to 7 % of |J_p| over random configurations, >= 1e4 x the
            # finite-difference error of the corrected form (~1e-8)
            assert rel_err(J_p_paper, J_p_fd) > 100 * FD_RTOL
            assert np.max(np.abs(a.p @ J_p_paper)) > 1e6 * np.max(np.abs(a.p @ a.J_p))   # not tangent to the sphere
            assert rel_err(a.J_t - np.outer(a.l, a.J_d) - a.d * a.J_l, J_p_fd) < FD_RTOL   # eq. 19 corrected
            assert np.allclose(a.J_t - np.outer(a.l, a.J_d) - a.d * a.J_l, a.J_p, rtol=0, atol=1e-15)


def test_compact_form_of_J_p(cell, configs):
    """docs/reference/math.md: J_p = (I - l p'/(p'l)) (J_t - d J_l)."""
    for q in configs[:3]:
        for a in cell.state(q).arms:
            P = np.eye(3) - np.outer(a.l, a.p) / (a.p @ a.l)
            assert np.allclose(P @ (a.J_t - a.d * a.J_l), a.J_p, atol=1e-12)


def test_shaft_missing_the_sphere_raises():
    with pytest.raises(ValueError, match="outside the eye"):
        E.tip_to_rcm_distance(np.array([0.0, 0.02, 0.0]), np.array([1.0, 0.0, 0.0]), 0.012)


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_eye_rotation_recovers_a_rigid_rotation(cell, rng):
    p0 = cell.insertion_points
    for _ in range(10):
        axis, angle = rng.normal(size=3), rng.uniform(0.0, 0.6)
        R = rotation(axis, angle)
        Re = E.eye_rotation(p0, [R @ p for p in p0])
        assert np.allclose(Re, R, atol=1e-10)
        assert np.isclose(E.rotation_angle(Re), angle, atol=1e-7)
        assert np.isclose(np.linalg.det(Re), 1.0)
    Rz = rotation([0, 0, 1], 0.4)                      # a turn about the vertical: no tilt
    assert np.isclose(E.tilt_angle(Rz), 0.0, atol=1e-7)
    assert np.isclose(E.tilt_angle(rotation([1, 0, 0], 0.3)), 0.3, atol=1e-7)


def test_eye_model_maps_eye_fixed_points_and_stays_still_in_fixed_mode(cell):
    eye = E.EyeModel(cell.center, cell.radius, cell.insertion_points)
    R = rotation([1, 1, 0], 0.2)
    moved = [R @ p for p in cell.insertion_points]
    eye.update(moved, orbital=False)
    assert np.array_equal(eye.R, np.eye(3)) and eye.angle == 0.0
    eye.update(moved, orbital=True)
    assert np.isclose(eye.angle, 0.2, atol=1e-7)
    x = np.array([0.001, -0.002, -0.011])
    assert np.allclose(eye.to_world(x), cell.center + R @ x)
    assert np.allclose(eye.to_eye(eye.to_world(x)), x)
