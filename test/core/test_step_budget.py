"""The retry of a failed solve and the bounded step time (docs/reference/reach.md sec. 2 and 3).

* A solve that ends at MAX_ITER_REACHED is retried once, cold, in a fresh ProxSuite QP with
  ProxSuite's defaults; the retry is accepted only if the controller's own check of the solution
  passes; no state holds the controller forever while a feasible step exists.
* The retry and the step check's re-solves spend a budget of solver iterations and (with a clock)
  wall time; beyond it the step holds with "step overrun". The tests use a budget of zero
  iterations or an injected clock, never the machine's timing.
"""

import copy
import itertools
from pathlib import Path

import numpy as np
import proxsuite
import pytest

from orbital_manipulation.core import safety_check as sc
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.parameters import SHARED
from orbital_manipulation.core.qp import RETRY_GUESSES, RETRY_MAX_ITER
from orbital_manipulation.core.simulation import constant, simulate
from orbital_manipulation.core.spec import ConfigError, validate
from orbital_manipulation.core.step_check import OVERRUN, StepBudget

DATA = Path(__file__).resolve().parents[1] / "data"
MAX_ITER = proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED
SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED


def with_params(params, **changes):
    """A copy of the controller parameters with dotted keys changed: with_params(p, **{"qp.max_iter": 1})."""
    p = copy.deepcopy(params)
    for key, value in changes.items():
        node = p
        *path, last = key.split(".")
        for part in path:
            node = node[part]
        node[last] = value
    return p


def needle_tip(cell, q):
    return cell.state(q).arms[0].t + cell.center


# ------------------------------------------------------------------ the frozen QP (test/data)
def frozen_qp(data, rho, preconditioner, max_iter):
    """A fresh ProxSuite QP of the saved problem, cold (the controller's state after a hold)."""
    n, m = data["H"].shape[0], data["C"].shape[0]
    qp = proxsuite.proxqp.dense.QP(n, 0, m, True)
    s = qp.settings
    s.eps_abs, s.eps_rel = float(data["eps_abs"]), 0.0
    s.eps_primal_inf = s.eps_dual_inf = 1e-15
    s.max_iter = max_iter
    s.default_rho = rho
    s.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
    s.verbose = False
    qp.init(data["H"], data["g"], None, None, data["C"], np.full(m, -1e20), data["u"], data["l_box"], data["u_box"],
            compute_preconditioner=preconditioner)
    qp.solve()
    return qp


def test_the_saved_failing_qp_fails_with_the_controllers_settings_and_the_retry_settings_solve_it():
    """test/data/max_iter_qp.npz: the matrices of a cold solve of the controller's QP, at a real
    state of the study, that ends at MAX_ITER_REACHED with the controller's settings although
    qdot = 0 is strictly feasible (every w > 0, 0 inside the box). Its ``note`` says how it was
    made: the chaotic real failure was not reproduced in a fresh QP, so this one is the same
    state with a tiny max_iter (3)."""
    data = np.load(DATA / "max_iter_qp.npz")
    assert np.all(data["u"] > 0) and np.all(data["l_box"] < 0) and np.all(data["u_box"] > 0)
    failing = frozen_qp(data, rho=float(data["rho"]), preconditioner=False, max_iter=int(data["max_iter"]))
    assert failing.results.info.status == MAX_ITER
    retry = frozen_qp(data, rho=1e-6, preconditioner=True, max_iter=RETRY_MAX_ITER)
    assert retry.results.info.status == SOLVED
    x = retry.results.x
    assert np.all(data["C"] @ x <= data["u"] + 1e-6)
    assert np.all(x >= data["l_box"] - 1e-6) and np.all(x <= data["u_box"] + 1e-6)


def test_the_real_failing_qp_of_issue_12_is_solved_by_the_retry():
    """test/data/max_iter_real_warm.npz: the matrices of the real failure (orbital (-1, -5) mm,
    MAX_ITER_REACHED after 1000 warm-started iterations, primal residual 1.35e-9 > eps_abs; see
    its ``note``): qdot = 0 is strictly feasible, and the retry's fresh QP solves it well within
    its cap with a solution that passes the controller's check."""
    data = np.load(DATA / "max_iter_real_warm.npz")
    assert int(data["iters"]) == 1000 and float(data["pri_res"]) > float(data["eps_abs"])
    assert np.all(data["u"] > 1e-6) and np.all(data["l_box"] < 0) and np.all(data["u_box"] > 0)
    retry = frozen_qp(data, rho=1e-6, preconditioner=True, max_iter=RETRY_MAX_ITER)
    assert retry.results.info.status == SOLVED and retry.results.info.iter < RETRY_MAX_ITER
    x = retry.results.x
    assert np.all(data["C"] @ x <= data["u"] + 1e-6)
    assert np.all(x >= data["l_box"] - 1e-6) and np.all(x <= data["u_box"] + 1e-6)


def test_the_controller_moves_on_from_the_saved_state(cell, params):
    """The state of the saved solve (q, target, registration): the controller's step there is
    solved (retried if the main solve fails) and moves the needle tip towards the target."""
    data = np.load(DATA / "max_iter_qp.npz")
    p = with_params(params, **{"qp.max_iter": int(data["max_iter"]), "light_guide_task": "hold"})
    ctl = Controller(cell, p, mode=str(data["mode"]))
    reg = ctl.registration
    reg.insertion_points = [pt.copy() for pt in data["insertion_points"]]
    reg.orbital_distance_init = float(data["D_init"])
    reg.planes = {name: (data["planes_n"][k].copy(), float(data["planes_o"][k]))
                  for k, name in enumerate(("C_rot1", "C_rot2"))}
    reg.light_guide_hold = data["lg_hold"].copy()
    q, target = data["q"], data["target"]
    for _ in range(3):       # the same state again and again (as during a hold): never held
        res = ctl.step(q, target)
        assert res.ok, res.status
    tip_velocity = res.state.arms[0].J_t @ res.qdot
    assert tip_velocity @ (target - needle_tip(cell, q)) > 0


# ------------------------------------------------------------------ the retry
@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_every_solve_at_its_iteration_cap_is_retried_and_the_controller_moves_on(cell, params, mode):
    """qp.max_iter = 1: every main solve ends at MAX_ITER_REACHED (the failure frozen in place);
    each is retried once, accepted, counted, and the needle still gets to its target."""
    ctl = Controller(cell, with_params(params, **{"qp.max_iter": 1}), mode=mode)
    start = needle_tip(cell, cell.q0)
    goal = start + np.array([0.001, 0.0005, -0.0005])
    tr = simulate(ctl, constant(goal), 0.5)
    assert tr.failures == 0 and all(s == "solved" for s in tr.status)
    # every step whose answer is not ~0 (a cold start from 0 solves those in one iteration) fails and is retried
    assert ctl.stats.retries == ctl.stats.retries_solved >= 100
    assert np.linalg.norm(tr.needle_tip[-1] - goal) < 0.2 * np.linalg.norm(goal - start)
    assert sc.check_simulation(ctl, params, tr).ok


def test_a_retry_is_accepted_only_if_the_solution_passes_the_controllers_check(cell, params):
    ctl = Controller(cell, with_params(params, **{"qp.max_iter": 1}), mode="orbital")
    target = needle_tip(cell, cell.q0) + np.array([0.001, 0.0, 0.0])
    assert ctl.step(cell.q0, target).ok
    ctl._qps["orbital"].tol = -1.0          # no solution can pass the check now
    res = ctl.step(cell.q0, target)
    assert not res.ok and res.retries == 1 and "violates its constraints" in res.status
    assert np.array_equal(res.qdot, np.zeros(cell.n))
    assert ctl.stats.retries == 2 and ctl.stats.retries_solved == 1


def test_a_needed_retry_beyond_the_budget_is_a_step_overrun(cell, params):
    p = with_params(params, **{"qp.max_iter": 1, "step_budget.max_iter": 0})
    ctl = Controller(cell, p, mode="orbital")
    res = ctl.step(cell.q0, needle_tip(cell, cell.q0) + np.array([0.001, 0.0, 0.0]))
    assert not res.ok and res.status.startswith(OVERRUN) and res.retries == 0
    assert ctl.stats.overruns == 1


# ------------------------------------------------------------------ the step budget
PUSH = ("fixed", (-0.0062, 0.0067, 0.0042))     # test_step_check: the light guide pushed out of its C_R tube


def run_push(cell, params, **kw):
    mode, target = PUSH
    ctl = Controller(cell, params, mode=mode, **kw)
    tr = simulate(ctl, constant(cell.center + np.asarray(target)), 0.3)
    return ctl, tr


def test_the_step_checks_re_solves_spend_the_budget(cell, params):
    """As configured the push needs re-solves (counted, within the budget, no overrun); with a
    budget of zero iterations each step that needs one holds with "step overrun" instead,
    and holding keeps every constraint."""
    ctl, tr = run_push(cell, params)
    assert ctl.stats.max_extra_iterations > 0 and ctl.stats.overruns == 0
    assert ctl.stats.max_extra_iterations <= params["step_budget"]["max_iter"]
    zero = with_params(params, **{"step_budget.max_iter": 0})
    ctl0, tr0 = run_push(cell, zero)
    over = [s for s in tr0.status if s.startswith(OVERRUN)]
    assert over and ctl0.stats.overruns == len(over) and ctl0.stats.max_extra_iterations == 0
    assert "extra solver iterations spent" in over[0]
    assert "solved" in tr0.status                    # steps that need no re-solve still go
    assert sc.check_simulation(ctl0, zero, tr0).ok


def test_the_time_budget_with_an_injected_clock(cell, params):
    """A clock that jumps 1 s at every reading: every extra solve would start after the step's
    deadline, so a step needing one holds with "step overrun"; no clock, no time limit."""
    readings = iter(range(10 ** 9))
    ctl, tr = run_push(cell, params, clock=lambda: float(next(readings)))
    over = [s for s in tr.status if s.startswith(OVERRUN)]
    assert over and "time budget" in over[0] and ctl.stats.overruns == len(over)
    assert "solved" in tr.status
    still = iter([0.0] * 10 ** 6)                     # a clock that stands still: time never runs out
    ctl, tr = run_push(cell, params, clock=lambda: next(still))
    over = [s for s in tr.status if s.startswith(OVERRUN)]
    assert ctl.stats.max_extra_iterations > 0 and ctl.stats.overruns == len(over)
    # no step holds on the time budget; a retry's slice is still bounded by its estimated time per
    # outer iteration (1.5 T / RETRY_ITERATION_TIME = 15 until one is measured, and a clock that
    # stands still measures none), so a retry needing more goes on in the next step (whether one
    # does depends on round-off in ProxSuite's vectorised builds: qp_solver.py)
    assert not any("time budget" in s for s in over)
    assert all("the retry did not converge" in s for s in over)


def test_step_budget_caps_each_solve_and_the_total():
    b = StepBudget(max_iter=150, per_solve=100)
    assert b.available() and b.cap() == 100
    b.spend(100)
    assert b.available() and b.cap() == 50
    b.spend(50)
    assert not b.available() and b.overrun == "150 of 150 extra solver iterations spent"
    t = iter([0.0, 2.0])
    b = StepBudget(max_iter=10, per_solve=10, clock=lambda: next(t), deadline=1.0)
    assert b.available() and not b.available() and "time budget" in b.overrun


def test_step_results_and_stats_report_the_step(cell, params):
    ctl = Controller(cell, params, mode="orbital")
    res = ctl.step(cell.q0, needle_tip(cell, cell.q0))
    assert res.ok and res.retries == 0 and res.resolves == 0 and res.extra_iterations == 0
    assert res.step_time > 0.0 and ctl.stats.max_step_s >= res.step_time
    d = ctl.stats.to_dict()
    assert set(d) == {"steps", "retries", "retries_solved", "overruns", "max_step_us", "max_extra_iterations"}
    assert d["steps"] == 1


@pytest.mark.parametrize("key, value", [("step_budget.max_iter", -1), ("step_budget.max_iter", 2.5),
                                        ("step_budget.time_fraction", -0.1), ("step_budget.time_fraction", "x"),
                                        ("step_budget.retry_fraction", 0.2), ("step_budget.retry_fraction", "x"),
                                        ("constraints.eye_wall.margin", -0.001),
                                        ("constraints.eye_wall.gain", 0.0)])
def test_budget_and_eye_wall_keys_are_validated(params, key, value):
    shared = {"controller": with_params(params, **{key: value})}
    with pytest.raises(ConfigError) as exc:
        validate(shared, {"controller": SHARED["controller"]})
    assert exc.value.key == "controller." + key


def test_an_eye_wall_margin_beyond_the_radius_is_refused(cell, params):
    with pytest.raises(ConfigError) as exc:
        Controller(cell, with_params(params, **{"constraints.eye_wall.margin": cell.radius}))
    assert exc.value.key == "controller.constraints.eye_wall.margin"


def failing_retry_setup(cell, params):
    """A controller whose every main solve fails (qp.max_iter 1) after one good step at q0, with
    its QP loaded for the next step there; (ctl, qp, target)."""
    ctl = Controller(cell, with_params(params, **{"qp.max_iter": 1}), mode="orbital")
    target = needle_tip(cell, cell.q0) + np.array([0.001, 0.0, 0.0])
    assert ctl.step(cell.q0, target).ok
    qp = ctl._bind("orbital", cell.state(cell.q0))
    qp.update(*ctl._objective(qp, cell.state(cell.q0), target, None), qp.rows(cell.state(cell.q0)), *qp.box(cell.q0))
    return ctl, qp, target


def test_a_step_whose_retries_all_failed_begins_the_next_retry_with_the_other_starting_point(cell, params):
    """A held step leaves q where it was, so the next step meets the same problem: its retry
    begins with the next of RETRY_GUESSES, even when the step's budget lets only one retry run
    (a clock past the retry deadline after the first)."""
    ctl, qp, _ = failing_retry_setup(cell, params)
    qp.tol = -1.0                                   # no solution can pass the check: every retry fails
    tried = []
    make = qp.retry_solver
    qp.retry_solver = lambda retry: (tried.append(RETRY_GUESSES[retry.guess]), make(retry))[1]
    for _ in range(4):
        # the first retry may start (clock 0 before its deadline 1), the second may not (clock 2)
        clock = itertools.chain([0.0], itertools.repeat(2.0))
        budget = StepBudget(4000, RETRY_MAX_ITER, lambda: next(clock), 1.0, retry_deadline=1.0)
        qdot, status, tried_here = ctl.retries.run(qp, cell.q0, "orbital", MAX_ITER, budget)
        assert qdot is None and status != "solved" and tried_here == 1 and ctl.retries.pending is None
    assert tried == [RETRY_GUESSES[0], RETRY_GUESSES[1], RETRY_GUESSES[0], RETRY_GUESSES[1]]
    # with the budget for both, both are tried in order; a solution that passes ends the sequence
    tried.clear()
    ctl.retries.start = 1
    qdot, status, _ = ctl.retries.run(qp, cell.q0, "orbital", MAX_ITER, StepBudget(4000, RETRY_MAX_ITER))
    assert tried == [RETRY_GUESSES[1], RETRY_GUESSES[0]] and status != "solved" and ctl.retries.start == 0
    qp.tol = 1e-6
    tried.clear()
    ctl.retries.start = 1
    qdot, status, _ = ctl.retries.run(qp, cell.q0, "orbital", MAX_ITER, StepBudget(4000, RETRY_MAX_ITER))
    assert status == "solved" and ctl.retries.start == 0 and tried == [RETRY_GUESSES[1]]


def test_a_retry_not_converged_by_its_deadline_goes_on_in_the_next_step_at_the_same_q(cell, params):
    """Capped at its deadline (here 5 outer iterations a step: a clock that stands still and a
    measured 0.3 ms per iteration against the 1.5 ms retry deadline), a retry that has not
    converged holds the step ("step overrun") and goes on in the next step at the same q from its
    own iterate, until it solves: the same step as the retry run to its end at once (no clock).
    A step at another q starts afresh, and a mode switch drops it."""
    ctl, qp, target = failing_retry_setup(cell, params)
    free, _, _ = failing_retry_setup(cell, params)
    reference = free.step(cell.q0, target)            # no clock: the retry runs to its end in one step
    assert reference.ok and reference.retries == 1
    ctl.clock = lambda: 0.0
    held = 0
    for k in range(40):
        pending = ctl.retries.pending
        ctl._retry_iteration_time = 0.3e-3 if pending is None or pending.steps == 0 else ctl._retry_iteration_time
        res = ctl.step(cell.q0, target)
        if res.ok:
            break
        assert res.status.startswith(OVERRUN) and "goes on next step" in res.status, res.status
        assert np.array_equal(res.qdot, np.zeros(cell.n)) and ctl.retries.pending is not None
        held += 1
    assert res.ok and held >= 1 and ctl.retries.pending is None
    assert np.allclose(res.qdot, reference.qdot, atol=1e-6 * np.abs(reference.qdot).max())
    # a pending retry is dropped when the arms moved, or the mode changed
    res = ctl.step(cell.q0, target)
    assert not res.ok and ctl.retries.pending is not None and ctl.retries.pending.steps == 1
    q1 = cell.q0 + 1e-6
    ctl.step(q1, target)
    assert ctl.retries.pending is None or np.array_equal(ctl.retries.pending.q, q1)
    ctl.step(cell.q0, target)
    if ctl.retries.pending is not None:
        ctl.set_mode("fixed", cell.q0)
        assert ctl.retries.pending is None


def test_the_study_target_that_held_for_good_with_one_retry_starting_point_is_reached(cell, params):
    """Orbital target (+1, -4) mm of the manipulability study: with the main solve capped and a
    retry from the equality-constrained guess only, both failed at the same state step after step
    and the arms held for good (1000 held steps, 1.2 mm short). The retry's second starting point
    ends that: the needle reaches the target."""
    from orbital_manipulation.tools.studies.manipulability import fundus_targets, position, study_params

    ij, points = fundus_targets(cell.radius)
    k = [n for n, x in enumerate(ij) if tuple(x) == (1, -4)][0]
    r = position(cell, study_params(params), "orbital", points[k], target_id=k, ij=(1, -4))
    assert r.reached and r.stop == "reached", (r.stop, r.tip_error_mm, r.binding)


def test_a_solve_is_capped_at_the_time_left():
    """With a measured iteration time, a solve may take only the iterations that fit before the
    step's deadline (one capped re-solve took 5-8 ms on a 4 ms period before this cap)."""
    now = [0.0]
    b = StepBudget(max_iter=4000, per_solve=300, clock=lambda: now[0], deadline=1e-3)
    assert b.cap() == 300                         # no iteration time measured yet
    b.spend(50, 50 * 10e-6)                       # 10 us per iteration
    assert b.iteration_time == pytest.approx(10e-6)
    now[0] = 0.6e-3
    assert b.cap() == 40                          # 0.4 ms left
    now[0] = 0.99999e-3
    assert b.cap() == 1 and b.available()         # still before the deadline: at least one
    b.spend(5, 1.0)                               # under 10 iterations: no estimate from it
    assert b.iteration_time == pytest.approx(10e-6)
    b.spend(20, 20 * 20e-6)                       # a slower stretch of the machine: the mean follows
    assert 10e-6 < b.iteration_time < 20e-6
    before = b.iteration_time
    b.spend(120, 12 * 1e-3, outer=12)             # 12 outer iterations of 10 inner each: per outer
    assert b.iteration_time == pytest.approx(0.7 * before + 0.3 * 1e-3)
    assert StepBudget(100, 300, iteration_time=1.0).cap() == 100   # no deadline: no time cap
    # the retry of a failed main solve: its own deadline and its own (cold, slower) iterations
    r = StepBudget(4000, 300, clock=lambda: 0.0, deadline=1e-3, retry_deadline=1.5e-3)
    r.spend(120, 12 * 100e-6, outer=12, retry=True)          # 100 us per outer iteration
    assert r.retry_iteration_time == pytest.approx(100e-6) and r.iteration_time is None
    assert r.cap(retry=True) == 15 and r.cap() == 300
    assert r.available(retry=True) and StepBudget(10, 10, lambda: 2.0, 1.0, retry_deadline=3.0).available(retry=True)
    assert not StepBudget(10, 10, lambda: 2.0, 1.0, retry_deadline=1.5).available(retry=True)


def test_after_an_overrun_the_step_check_begins_at_the_next_stage(cell, params):
    """check_step with a budget for one extra solve: from stage 0 it corrects, then overruns at
    stage 0; begun at stage 2 it re-solves at once with the box shrunk twice."""
    from test_step_check import crossing_step

    from orbital_manipulation.core import step_check

    ctl, q, margins, v = crossing_step(cell, params)     # past C_r in one step
    calls = []

    def resolve(scale):
        calls.append(("resolve", scale))
        budget.spend(1)
        return v.copy()

    def correct(qdot, state_next):
        calls.append(("correct",))
        budget.spend(1)
        return v.copy()

    budget = StepBudget(1, 300)       # one extra solve
    qdot, reason, _, _ = step_check.check_step(ctl, q, v, margins, resolve, correct, budget)
    assert reason == OVERRUN and budget.stage == 0 and calls == [("correct",)] and not qdot.any()
    calls.clear()
    budget = StepBudget(1, 300)       # one extra solve
    qdot, reason, _, _ = step_check.check_step(ctl, q, v, margins, resolve, correct, budget, start=2)
    assert reason == OVERRUN and budget.stage == 2
    assert calls == [("resolve", pytest.approx(step_check.SHRINK ** 2))]


def test_a_step_held_on_its_budget_passes_its_stage_to_the_next(cell, params, monkeypatch):
    """The controller's side of the carry-over: a step check that overran at stage k makes the
    next step begin at max(k, its own start + 1) (so consecutive overruns never repeat a stage
    for good, and wrap after the last); a step that passes makes the next begin at 0."""
    from orbital_manipulation.core import controller as controller_module
    from orbital_manipulation.core import step_check

    last = step_check.ATTEMPTS
    real, starts, script = step_check.check_step, [], iter([0, 0, 3, None, last, last, None])

    def scripted(controller, q, qdot, margins, resolve, correct=None, budget=None, start=0):
        starts.append(start)
        stage = next(script)
        if stage is None:
            return real(controller, q, qdot, margins, resolve, correct, budget, start)
        budget.stage = stage
        return np.zeros_like(qdot), OVERRUN, None, 1

    monkeypatch.setattr(controller_module, "check_step", scripted)
    ctl = Controller(cell, params, mode="orbital")
    target = needle_tip(cell, cell.q0) + np.array([0.0005, 0.0, 0.0])
    statuses = [ctl.step(cell.q0, target).status for _ in range(7)]
    assert [s.startswith(OVERRUN) for s in statuses] == [True, True, True, False, True, True, False]
    # overran at 0 -> 1; at 0 again -> 2; at 3 -> 3; passed -> 0; at the last -> the last; there
    # again -> wraps to 0
    assert starts == [0, 1, 2, 3, 0, step_check.ATTEMPTS, 0], starts
