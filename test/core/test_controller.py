"""The controller's step and QP (paper eq. 1/4): bad input and infeasible problems hold still with
a reason, the mode switch re-registers the insertion points, the step result is complete."""

import numpy as np
import pytest

from orbital_manipulation.core.controller import MODES, Controller
from orbital_manipulation.core.objective import joint_limit_box


@pytest.fixture(params=MODES)
def ctl(request, cell, params):
    return Controller(cell, params, mode=request.param)


def needle_tip(cell, q):
    return cell.state(q).arms[0].t + cell.center


def assert_held(res, cell, words):
    assert not res.ok
    assert np.array_equal(res.qdot, np.zeros(cell.n))
    assert words in res.status, res.status


def test_step_at_rest_is_solved_with_zero_velocity_and_complete_result(ctl, cell):
    res = ctl.step(cell.q0, needle_tip(cell, cell.q0))
    assert res.ok and res.status == "solved" and res.mode == ctl.mode
    assert np.max(np.abs(res.qdot)) < 1e-6
    assert set(res.margins) == {c.name for c in ctl.stack} and res.rows == len(ctl.stack)
    assert min(res.margins.values()) > 0
    assert {"kinematics", "constraints", "solve"} <= set(res.timing)
    assert res.state is not None and res.iterations >= 0


def test_step_moves_the_needle_tip_towards_its_target(ctl, cell):
    q = cell.q0
    target = needle_tip(cell, q) + np.array([0.0005, 0.0, -0.0005])
    res = ctl.step(q, target)
    assert res.ok
    tip_velocity = res.state.arms[0].J_t @ res.qdot
    assert tip_velocity @ (target - needle_tip(cell, q)) > 0
    assert np.all(np.abs(res.qdot) <= cell.velocity_limit + 1e-9)


@pytest.mark.parametrize("bad_q", [lambda q: np.where(np.arange(q.size) == 3, np.nan, q),
                                   lambda q: q[:-1], lambda q: np.append(q, 0.0),
                                   lambda q: np.where(np.arange(q.size) == 0, np.inf, q)])
def test_bad_joint_state_holds_still(ctl, cell, bad_q):
    res = ctl.step(bad_q(cell.q0.copy()), needle_tip(cell, cell.q0))
    assert_held(res, cell, "rejected joint state")


@pytest.mark.parametrize("bad", [[np.nan, 0.0, 0.3], [0.0, 0.3], [0.0, 0.0, 0.3, 1.0], [np.inf, 0.0, 0.0]])
def test_bad_targets_hold_still(ctl, cell, bad):
    assert_held(ctl.step(cell.q0, bad), cell, "rejected needle target")
    assert_held(ctl.step(cell.q0, needle_tip(cell, cell.q0), bad), cell, "rejected light-guide target")


def test_tip_outside_the_eye_holds_still(ctl, cell):
    q = cell.q0.copy()
    q[1] -= np.radians(3.0)                     # needle shaft no longer crosses the eye sphere
    assert_held(ctl.step(q, needle_tip(cell, cell.q0)), cell, "kinematics")


def test_infeasible_qp_holds_still_with_a_reason(ctl, cell):
    """C_r with an impossible safe value (|t2|^2 <= -1 m^2) demands a recovery faster than the joint
    velocity box allows: the QP is infeasible and the step holds with the solver's reason."""
    retina = next(c for c in ctl.stack if c.name == "C_r")
    retina.safe_value = -1.0
    res = ctl.step(cell.q0, needle_tip(cell, cell.q0))
    assert_held(res, cell, "QP")
    assert res.margins["C_r"] < 0                          # the margins still say what is wrong
    retina.safe_value = (cell.radius - 0.001) ** 2          # restored: the next step solves again
    res = ctl.step(cell.q0, needle_tip(cell, cell.q0))
    assert res.ok, res.status


def test_joint_limit_box_holds_c_j(cell):
    q = cell.q0.copy()
    lower, upper = cell.lower.copy(), cell.upper.copy()
    upper[0] = q[0] + 1e-3
    lower[1] = q[1] - 1e-3
    lb, ub = joint_limit_box(q, lower, upper, cell.velocity_limit, 1.0)
    assert np.isclose(ub[0], 1e-3) and np.isclose(lb[1], -1e-3)
    assert np.all(lb <= ub) and np.all(ub <= cell.velocity_limit) and np.all(lb >= -cell.velocity_limit)
    q[0] = upper[0] + 0.01                       # already beyond: the box only lets it come back
    lb, ub = joint_limit_box(q, lower, upper, cell.velocity_limit, 1.0)
    assert ub[0] < 0 and lb[0] <= ub[0]


def test_set_mode_re_registers_insertion_points(cell, params):
    ctl = Controller(cell, params, mode="orbital")
    q = cell.q0.copy()
    for _ in range(300):                          # move in orbital mode: the RCMs leave their ports
        q = q + ctl.period * ctl.step(q, ctl.eye.to_world(np.array([0.004, 0.003, -0.0105]))).qdot
    st = cell.state(q)
    moved = [np.linalg.norm(a.p - p0) for a, p0 in zip(st.arms, cell.insertion_points)]
    assert min(moved) > 2e-4
    ctl.set_mode("fixed", q)
    assert ctl.mode == "fixed" and {c.name for c in ctl.stack} >= {"C_R.needle_arm", "C_R.light_guide_arm"}
    for a, p in zip(st.arms, ctl.registration.insertion_points):
        assert np.allclose(p, a.p)
    m = ctl.margins(st)
    assert np.isclose(m["C_R.needle_arm"], 0.0005) and np.isclose(m["C_R.light_guide_arm"], 0.0005)
    assert np.isclose(ctl.registration.orbital_distance_init, np.sum((st.arms[0].p - st.arms[1].p) ** 2))
    res = ctl.step(q, needle_tip(cell, q))
    assert res.ok and res.mode == "fixed"
    with pytest.raises(ValueError):
        ctl.set_mode("teleport", q)
