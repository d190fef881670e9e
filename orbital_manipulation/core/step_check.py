"""Discrete-time step check of the controller: a commanded step never crosses a constraint.

The vector-field inequalities are continuous-time conditions on the first-order rate of each
distance. Integrated at T = 1 ms they hold in ordinary motion, but not when the operator
pushes towards an unreachable target for a while: the QP then drives joints at their velocity
limits (the light guide, whose cost weight is (1 - beta) lambda = 1e-5, most of all) and the
motion *tangent* to a constraint boundary, which the first-order row leaves free, leaks
outward at second order every step. Measured on the default cell at T = 1 ms without this
check (targets ramped at 10 mm/s to points 2 mm inside the eye wall and held there for 3 s):
the light-guide shaft left the 0.5 mm C_R tube to 2.95 mm from its insertion point, the
needle tip left the illumination cone C_i by 0.145 rad, the RCM chord left the D_OM band by
11 um, and targets beyond the eye wall took the needle tip out through the retina.

The check (``check_step``): after the QP is solved, the step ``q + T qdot`` is evaluated on the
exact kinematics (``cell.state``), and it is accepted only if

* no constraint of the active stack crosses its boundary (error >= 0 before -> >= 0 after;
  an already violated one may not get worse), and
* both tips stay strictly inside the eye sphere (the needle has no retina constraint in the
  paper; a target beyond the eye wall would otherwise take it through the retina).

Otherwise the step is first corrected (``correct``, up to ``CORRECTIONS`` times): the QP is
solved again with every row that crossed tightened by twice its measured second-order leak,
W_k qdot <= (max(e_k, 0) + 2 min(leak_k, 0)) / T - 2 eps_abs, where e_k is the row's
(normalised) error now and leak_k = e_k(q + T qdot) - (e_k - T W_k qdot) what the exact
kinematics lost against the first-order prediction (the eps_abs term keeps the solver's own
tolerance, which matters on a boundary, inside it). This lets the arms keep sliding along a boundary (the paper's
behaviour) instead of stopping on it. If that does not pass, the QP is solved again with the
joint-velocity box shrunk by ``SHRINK`` (up to ``ATTEMPTS`` times; the second-order leak falls
with the square of the step, the first-order progress only linearly, so a smaller step passes),
each smaller step corrected once more if it still crosses, and, if no step passes, the arms hold
still (zero velocity) with the reason. In ordinary motion the first step passes and the only cost is
the one kinematics evaluation, which ``Controller`` reuses at the next step when the next
configuration is exactly ``q + T qdot`` (simulation).

Bounded step time (docs/reference/reach.md sec. 3, ``StepBudget``): every extra solve of a step (the controller's
retry of a failed solve, each correction and shrunk-box re-solve here) is capped in ProxSuite
iterations; together they may spend at most ``step_budget.max_iter`` iterations and, when the
controller has a clock, an extra solve may start only while the step is younger than
``step_budget.time_fraction`` T, and no extra solve may run past that deadline: its iteration
cap is also the time left over the measured time of one ProxSuite iteration (one capped
re-solve of 300 iterations took 5-8 ms here, and a graph run at 250 Hz once had 16.8 ms steps).
The controller's retry of a failed main solve has a deadline of its own,
``step_budget.retry_fraction`` T after the step began (it needs 16-70 outer iterations, ~0.1 ms
each, more than the time left after a failed main solve): capped there, a retry that has not
converged is not thrown away but goes on in the next step from its own iterate, while the arms
hold at the same q (``controller.Retry``). Run to its end in one step instead, a cold retry took
up to 11.5 ms inside a 1 ms loop; restarted from scratch in every step, it failed 61 times in a
30 s quick start.
A step that needs another solve beyond that holds with the reason ``OVERRUN`` ("step overrun"):
never a 15 ms chain of re-solves inside a 1 ms loop.

A step held on its budget leaves q where it was, so the next step meets the same check: it
begins at the stage where the last one ran out (``StepBudget.stage``; the stages: 0 the
corrections, k = 1..ATTEMPTS the k-th shrunk box), at least one stage later after each
consecutive overrun. Without that, a needle on the D_OM band's edge (margin 1e-10 m^2) held
216 steps in a row at 250 Hz: every step spent its budget on the same corrections.
"""

from __future__ import annotations

import numpy as np

from orbital_manipulation.core.compiled import kernel

SHRINK = 0.25        # joint-velocity box factor per re-solve
CORRECTIONS = 3      # second-order corrected re-solves before shrinking the box
ATTEMPTS = 5         # re-solves before holding (smallest box: 0.25^5 ~ 1e-3 of the limits)
ROUND_OFF = 1e-15    # errors are compared with this slack (m or m^2): float noise, not motion
OVERRUN = "step overrun"


class StepBudget:
    """What one step may still spend on extra solves: ProxSuite iterations and wall time.

    ``max_iter``: iterations of all extra solves together; ``per_solve``: cap of one solve;
    ``deadline``: ``clock()`` value after which no extra solve may start (None: no time limit);
    ``iteration_time``: seconds of one ProxSuite iteration measured on earlier extra solves
    (None: not yet known), which caps a solve at the time left; ``retry_deadline`` and
    ``retry_iteration_time`` the same for the controller's retry of a failed main solve. Ask ``available()`` before each
    extra solve; the solver caps itself at ``cap()`` and reports what it used with ``spend``.
    ``overrun`` says why the budget ran out (None while it lasts), ``stage`` at which stage of
    the step check (``check_step``).
    """

    __slots__ = ("left", "per_solve", "clock", "deadline", "spent", "overrun", "max_iter", "iteration_time",
                 "stage", "retry_deadline", "retry_iteration_time")

    def __init__(self, max_iter: int, per_solve: int, clock=None, deadline=None, iteration_time=None,
                 retry_deadline=None, retry_iteration_time=None):
        self.max_iter = self.left = int(max_iter)
        self.per_solve, self.clock, self.deadline = int(per_solve), clock, deadline
        self.retry_deadline = deadline if retry_deadline is None else retry_deadline
        self.spent, self.overrun = 0, None
        self.iteration_time = iteration_time
        self.retry_iteration_time = retry_iteration_time
        self.stage = 0

    def available(self, retry: bool = False) -> bool:
        """True while another extra solve may start (``retry``: the controller's retry of a failed
        main solve, against ``retry_deadline``); else False with ``overrun`` saying why."""
        deadline = self.retry_deadline if retry else self.deadline
        if self.left <= 0:
            self.overrun = f"{self.spent} of {self.max_iter} extra solver iterations spent"
        elif deadline is not None and self.clock() > deadline:
            self.overrun = "the step's time budget is spent"
        else:
            return True
        return False

    def cap(self, retry: bool = False) -> int:
        """Iterations the next solve may take: the budget's, one solve's, and the time left's
        before ``deadline`` (``retry``: ``retry_deadline``), at least one."""
        cap = min(self.left, self.per_solve)
        deadline, per = (self.retry_deadline, self.retry_iteration_time) if retry else \
            (self.deadline, self.iteration_time)
        if deadline is not None and per:
            cap = min(cap, max(1, int((deadline - self.clock()) / per)))
        return cap

    def spend(self, iterations: int, seconds: float | None = None, outer: int | None = None,
              retry: bool = False) -> None:
        """A solve took ``iterations`` (ProxSuite's ``info.iter``, inner iterations summed) and
        ``seconds`` over ``outer`` outer iterations (``info.iter_ext``, what ``max_iter`` and so
        ``cap`` count; default ``iterations``): from 10 of them on, it updates ``iteration_time``,
        a running mean of the seconds per outer iteration that follows the machine's speed. A retry's
        (``retry``: a cold QP, about twelve inner iterations per outer one where a warm re-solve
        takes one) updates ``retry_iteration_time`` instead, from 3 outer iterations on."""
        self.spent += iterations
        self.left -= iterations
        outer = iterations if outer is None else outer
        if seconds is not None and outer >= (3 if retry else 10) and seconds > 0.0:
            t = seconds / outer
            if retry:
                old = self.retry_iteration_time
                self.retry_iteration_time = t if not old else 0.7 * old + 0.3 * t
            else:
                self.iteration_time = t if not self.iteration_time else 0.7 * self.iteration_time + 0.3 * t


@kernel
def first_crossing(margins_next, margins_now, round_off):
    """The first row whose margin crossed its boundary (fell below min(margin now, 0) by more than
    ``round_off``: a held one may not get worse either), or -1."""
    for k in range(margins_next.shape[0]):
        if not margins_next[k] >= min(margins_now[k], 0.0) - round_off:
            return k
    return -1


def step_violation(controller, q_next, margins_now):
    """Why the configuration ``q_next`` is not acceptable, or None.

    ``margins_now``: the active stack's margins at the current q, in stack order (m or rad,
    >= 0 holds; a margin has the sign of the VFI's error and moves with it). Returns
    ``(reason, state_next)``; ``state_next`` is None if the kinematics failed.
    """
    cell = controller.cell
    try:
        state = controller.next_state(q_next)
    except ValueError as exc:       # a shaft line that misses the eye sphere
        return f"kinematics ({exc})", None
    r2 = cell.radius * cell.radius
    for name, t2 in zip(cell.names, state.tip_squared.tolist()):     # |t_i|^2 from the kinematics kernel
        if t2 >= r2:
            return f"the {name} tip would leave the eye", state
    # every margin at once (Controller.stack_margins: the compiled rows at q_next, kept for the next step)
    crossed = first_crossing(controller.stack_margins(state), np.asarray(margins_now, float), ROUND_OFF)
    if crossed >= 0:
        return controller.stack[crossed].name, state
    return None, state


def check_step(controller, q, qdot, margins_now, resolve, correct=None, budget=None, start=0):
    """Accept ``qdot`` or find a smaller step that passes.

    Returns ``(qdot, reason, state_next, resolves)``.
    ``resolve(scale)`` solves the QP again with the joint-velocity limits times ``scale`` and
    returns the new qdot or None; ``correct(qdot, state_next)`` solves it again with the rows
    that crossed at ``q + T qdot`` tightened (None: nothing to tighten or no solution).
    ``reason`` is None when the returned step passed (the first
    one or a re-solved one: then ``qdot`` is the re-solved step), otherwise the constraint the
    step would cross, or ``OVERRUN`` when ``budget`` (a ``StepBudget``; None: unlimited) ran out
    before a step passed, and ``qdot`` is zero (hold); ``budget.stage`` then says at which stage.
    ``start``: the stage to begin with (0: the corrections, k >= 1: the k-th shrunk box), after a
    held step that overran. ``state_next`` is the state at the accepted ``q + T qdot`` (None when
    holding or when the kinematics failed); ``resolves`` counts the extra QP solves.
    """
    T = controller.period
    reason, state = step_violation(controller, q + T * qdot, margins_now)
    if reason is None:
        return qdot, None, state, 0
    resolves = 0
    hold = np.zeros_like(qdot)

    def passes(candidate):
        """(candidate, state) if the step passes, else (None, state at it)."""
        if candidate is None:
            return None, None
        why, st = step_violation(controller, q + T * candidate, margins_now)
        return (candidate if why is None else None), st

    def spent(stage):
        if budget is None or budget.available():
            return False
        budget.stage = stage
        return True

    candidate, candidate_state = qdot, state
    while start == 0 and correct is not None and candidate_state is not None and resolves < CORRECTIONS:
        if spent(0):
            return hold, OVERRUN, None, resolves
        candidate = correct(candidate, candidate_state)
        resolves += 1
        if candidate is None:
            break
        accepted, candidate_state = passes(candidate)
        if accepted is not None:
            return accepted, None, candidate_state, resolves
    for stage in range(max(start, 1), ATTEMPTS + 1):
        if spent(stage):
            return hold, OVERRUN, None, resolves
        scale = SHRINK ** stage
        candidate = resolve(scale)
        resolves += 1
        accepted, candidate_state = passes(candidate)
        if accepted is not None:
            return accepted, None, candidate_state, resolves
        if candidate is not None and correct is not None and candidate_state is not None:
            if spent(stage):
                return hold, OVERRUN, None, resolves
            candidate = correct(candidate, candidate_state)   # the smaller step, corrected
            resolves += 1
            accepted, candidate_state = passes(candidate)
            if accepted is not None:
                return accepted, None, candidate_state, resolves
    return hold, reason, None, resolves
