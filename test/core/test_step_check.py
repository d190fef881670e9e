"""The controller's discrete-time step check (orbital_manipulation/step_check.py).

Regression cases found with the independent checker: without the step check the controller
leaves the C_R tube of the light guide (fixed mode, a target the needle cannot reach) and
takes the needle through the retina (orbital mode, a target below the eye). Each case runs
once with the check disabled (the violation must show, so the test can fail) and once as
shipped (no violation, and the arms are not simply frozen). The eye-wall case runs on the
paper's stacks (without the needle's eye wall C_w, an extension that keeps the tip inside to
first order): the step check alone must keep the tip in the eye; with C_w it slides along the
wall instead of being held at it.
"""

import numpy as np
import pytest

import orbital_manipulation.core.controller as controller_module
from orbital_manipulation.core import safety_check as sc
from orbital_manipulation.core import step_check
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import constant, simulate

CASES = [
    ("fixed", (-0.0062, 0.0067, 0.0042), "C_R.light_guide_arm"),
    ("orbital", (0.0, 0.0, -0.018), "inside_eye.needle_arm"),
]


def _accept_everything(controller, q, qdot, margins, resolve, correct=None, budget=None, start=0):
    return qdot, None, None, 0


def paper_stacks(ctl):
    """The paper's stacks: the controller without the needle's eye wall C_w (before its first step)."""
    for mode, stack in ctl.stacks.items():
        ctl.stacks[mode] = [c for c in stack if c.name != "C_w"]
    return ctl


@pytest.mark.parametrize("mode, target, constraint", CASES)
def test_step_check_keeps_an_unreachable_target_from_breaking_a_constraint(cell, params, monkeypatch,
                                                                           mode, target, constraint):
    goal = constant(cell.center + np.asarray(target))
    with monkeypatch.context() as m:
        m.setattr(controller_module, "check_step", _accept_everything)
        ctl = paper_stacks(Controller(cell, params, mode=mode))
        unchecked = simulate(ctl, goal, 0.6)
    rep = sc.check_simulation(ctl, params, unchecked)
    assert constraint in {v.constraint for v in rep.violations}, rep.summary()

    ctl = paper_stacks(Controller(cell, params, mode=mode))
    checked = simulate(ctl, goal, 0.6)
    rep = sc.check_simulation(ctl, params, checked)
    assert rep.ok, rep.summary()
    moved = np.linalg.norm(checked.needle_tip[-1] - checked.needle_tip[0])
    assert moved > 0.002, f"the needle tip moved only {moved * 1e3:.2f} mm towards the target"
    held = [s for s in checked.status if s.startswith("held: the step would cross")]
    if mode == "orbital":   # the needle stops at the eye wall: the step that would leave it is refused
        assert held and "needle_arm tip would leave the eye" in held[-1]


def test_ordinary_motion_is_unchanged_by_the_step_check(cell, params, monkeypatch):
    """In ordinary motion every first step passes: no re-solve, no hold, the QP's own step is
    commanded unchanged, and the state the check computed at q + T qdot is what the next step
    reuses (bitwise the kinematics at that q).

    (Not compared with a second, unchecked run: ProxSuite 0.8 is not bitwise reproducible, two
    fresh QPs with bitwise-identical data differed by 7e-15 in qdot here, and 400 closed-loop
    steps amplify that to 5e-10 rad.)"""
    from orbital_manipulation.core.simulation import circle

    tip = cell.state(cell.q0).arms[0].t + cell.center
    target = circle(tip + [0.0, 0.0, -0.001], 0.002, 1.0)
    calls, unchanged = [], []

    def counting(*args, **kw):
        out = step_check.check_step(*args, **kw)
        calls.append(out[3])
        unchanged.append(out[0] is args[2] and out[1] is None)
        return out

    with monkeypatch.context() as m:
        m.setattr(controller_module, "check_step", counting)
        ctl = Controller(cell, params, mode="orbital")
        checked = simulate(ctl, target, 0.4)
    assert len(calls) > 300 and not any(calls), "the step check re-solved an ordinary step"
    assert all(unchanged) and checked.failures == 0
    q_next, state_next = ctl._next_state
    fresh = cell.state(q_next)
    for kept, new in zip(state_next.arms, fresh.arms):
        assert np.array_equal(kept.t, new.t) and np.array_equal(kept.p, new.p)


def crossing_step(cell, params):
    """(fixed-mode controller, q0, its margins, v): v moves the light-guide tip radially to
    0.5 mm from the eye wall in one step, past the C_r boundary (1 mm from the wall), still
    inside the eye."""
    ctl = Controller(cell, params, mode="fixed")
    q = cell.q0.copy()
    margins = list(ctl.margins(cell.state(q)).values())
    st = cell.state(q).arms[1]
    J = st.J_t[:, cell.slices[1]]
    v = np.zeros(cell.n)
    speed = (cell.radius - 0.0005 - np.linalg.norm(st.t)) / ctl.period
    v[cell.slices[1]] = np.linalg.pinv(J) @ (st.t / np.linalg.norm(st.t) * speed)
    return ctl, q, margins, v


def test_check_step_shrinks_the_box_then_holds(cell, params):
    """A step that crosses is re-solved with the box shrunk by SHRINK each time, then held."""
    ctl, q, margins, v = crossing_step(cell, params)
    scales = []
    qdot, reason, state, resolves = step_check.check_step(ctl, q, v, margins,
                                                          lambda s: scales.append(s) or v * 1.0)
    assert reason in {c.name for c in ctl.stack}, reason
    assert np.all(qdot == 0) and state is None and resolves == step_check.ATTEMPTS
    assert scales == pytest.approx([step_check.SHRINK ** k for k in range(1, step_check.ATTEMPTS + 1)])
    # a harmless step passes at once and returns the next state
    qdot, reason, state, resolves = step_check.check_step(ctl, q, np.zeros(cell.n), margins, None)
    assert reason is None and resolves == 0 and np.array_equal(state.q, q)


def test_a_push_along_a_boundary_slides_instead_of_freezing(cell, params):
    """Fixed mode, the needle pushed towards a target it cannot reach: the light guide ends up on
    its C_R boundary. The second-order correction keeps it sliding there (the paper's VFI
    behaviour) rather than holding every later step (measured without it: 1192 of 2000 held)."""
    target = cell.center + np.array([-0.0062, 0.0067, 0.0042])
    ctl = Controller(cell, params, mode="fixed")
    run = simulate(ctl, constant(target), 1.0)
    assert sc.check_simulation(ctl, params, run).ok
    held = sum(s.startswith("held") for s in run.status)
    assert held <= 0.01 * len(run.status), f"{held} of {len(run.status)} steps held"
    assert min(run.margins["C_R.light_guide_arm"]) < 1e-5   # it really is on the boundary


def test_eye_wall_lets_the_needle_slide_instead_of_holding_it(cell, params):
    """As shipped (C_w in the stack) the target below the eye meets the eye wall as a VFI: the
    tip stays inside (C_w and inside_eye hold), no step is held at the wall, and it keeps moving."""
    goal = constant(cell.center + np.array([0.0, 0.0, -0.018]))
    ctl = Controller(cell, params, mode="orbital")
    tr = simulate(ctl, goal, 1.0)
    rep = sc.check_simulation(ctl, params, tr)
    assert rep.ok, rep.summary()
    assert rep.worst["C_w"] >= 0.0 and rep.worst["inside_eye.needle_arm"] > 0.0
    assert not [s for s in tr.status if "would leave the eye" in s]
    wall = rep.margins["C_w"]                  # towards the wall at most exponentially (eta_w = 1/s)
    assert wall[-1] < 0.5 * wall[0] and np.all(np.diff(wall) <= 1e-12)
