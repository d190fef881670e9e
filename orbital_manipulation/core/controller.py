"""The VFI controller: a mode's constraint stack and the QP of paper eq. 1/4, solved with ProxSuite.

    minimise  beta (f_t1 + f_lambda1) + (1 - beta)(f_t2 + f_lambda2)
    s.t.      W qdot <= w,   lb <= qdot <= ub
    f_ti = |J_ti qdot_i + eta (t_i - t_i,d)|^2,  f_lambdai = lambda |qdot_i|^2

The box holds both the joint velocity limits and C_j (joint limits as a VFI), docs/reference/math.md sec. 2.
Every VFI row is normalised by |W_k|. A failed or infeasible solve, or bad input, returns zero
velocity and a reason: the arms hold still.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from orbital_manipulation.core.compiled import refresh_stale_caches
from orbital_manipulation.core.constraints import CompiledStack, Registration
from orbital_manipulation.core.constraints.assembly import build_stack, rotation_planes
from orbital_manipulation.core.eye import EyeModel, orbital_distance
from orbital_manipulation.core.objective import max_violation, objective_into, same_vector
from orbital_manipulation.core.qp import (
    INFEASIBLE,
    MAX_ITER_REACHED,
    RESOLVE_MAX_ITER,
    RETRY_ITERATION_TIME,
    Retries,
    StackQP,
)
from orbital_manipulation.core.step_check import ATTEMPTS, OVERRUN, StepBudget, check_step, first_crossing

MODES = ("fixed", "orbital")


class StartupError(RuntimeError):
    """The configuration starts outside the safe set; ``constraint`` names the violated VFI."""

    def __init__(self, constraint: str, message: str):
        super().__init__(f"constraint {constraint}: {message}")
        self.constraint = constraint


@dataclass
class StepResult:
    """One control step: the command and everything worth recording about it."""

    qdot: np.ndarray
    ok: bool
    status: str                      # "solved" or why the arms hold
    mode: str
    margins: dict = field(default_factory=dict)     # constraint name -> margin (m or rad, >= 0 holds)
    solve_time: float = 0.0          # ProxSuite solve (s)
    iterations: int = 0
    timing: dict = field(default_factory=dict)      # kinematics / constraints / setup (incl. update) / solve / check
    state: object = None             # CellState at q (None when the input was rejected)
    rows: int = 0
    retries: int = 0                 # 1 if a retry of a failed solve ran in this step (Retry: it may span steps)
    resolves: int = 0                # the step check's extra solves (corrections, shrunk boxes)
    extra_iterations: int = 0        # ProxSuite iterations of the retries and re-solves (the step budget)
    step_time: float = 0.0           # wall time of the whole step (s)


@dataclass
class StepStats:
    """Counters over a controller's steps for the status and the bench (docs/reference/reach.md sec. 2 and 3)."""

    steps: int = 0
    retries: int = 0                 # steps that ran a retry (a retry spanning steps counts in each)
    retries_solved: int = 0          # ... where it was accepted (the step went on)
    overruns: int = 0                # steps held because the step budget ran out ("step overrun")
    max_step_s: float = 0.0          # the longest step (wall time)
    max_extra_iterations: int = 0    # the most solver iterations one step spent on retries and re-solves

    def record(self, step_time, retries, solved, budget, overrun) -> None:
        self.steps += 1
        self.retries += retries
        self.retries_solved += int(bool(solved))
        self.overruns += int(overrun)
        if step_time > self.max_step_s:
            self.max_step_s = step_time
        if budget.spent > self.max_extra_iterations:
            self.max_extra_iterations = budget.spent

    def to_dict(self) -> dict:
        return {"steps": self.steps, "retries": self.retries, "retries_solved": self.retries_solved,
                "overruns": self.overruns, "max_step_us": round(1e6 * self.max_step_s, 1),
                "max_extra_iterations": self.max_extra_iterations}



_WARNED = []


def _warn_step_check_off():
    if not _WARNED:
        _WARNED.append(True)
        logging.getLogger(__name__).warning(
            "controller.step_check is false: steps are not checked on the exact kinematics, "
            "constraints can leak at the sampling period (for studies only, never on a robot)")


class Controller:
    """The two-arm VFI controller of the paper; ``step(q, target)`` -> joint velocities.

    ``mode`` is ``"fixed"`` (conventional fixed RCMs) or ``"orbital"``; ``set_mode`` switches at
    run time and re-registers the insertion points (and D_OM,init) at the current configuration.
    """

    def __init__(self, cell, params: dict, mode: str | None = None, q=None, clock=None):
        """``clock`` (a callable returning seconds, e.g. ``time.perf_counter``) enables the step
        budget's time limit, ``step_budget.time_fraction`` T; without one (simulations, studies,
        tests) only its iteration cap applies, so offline runs do not depend on the machine's load."""
        self.cell = cell
        self.params = params
        self.beta = params["beta"]
        self.eta = params["eta"]
        self.damping = params["damping"]
        self.joint_gain = params["joint_limit_gain"]
        self.period = 1.0 / params["rate_hz"]
        self.rcm_cost = params["rcm_velocity_cost"]
        self.clock = clock
        self.budget = params["step_budget"]
        self.budget_time = self.budget["time_fraction"] / params["rate_hz"]   # a fraction of the nominal T
        self.retry_time = self.budget["retry_fraction"] / params["rate_hz"]   # the retry's deadline (Retry)
        self.stats = StepStats()
        # off only to study the discrete-time leak of the VFIs (a campaign's injected fault)
        self.step_check = params.get("step_check", True)
        if not self.step_check:
            _warn_step_check_off()
        self.registration = Registration()
        self.stacks = {m: build_stack(cell, m, params, self.registration) for m in MODES}
        self._qps = {}
        self.retries = Retries()      # the retry of a failed solve under way, and where the next begins
        self._check_start = 0         # the step check's stage the next step begins with (after an overrun)
        self._iteration_time = None   # s per ProxSuite iteration of the extra solves (caps them at the time left)
        self._retry_iteration_time = RETRY_ITERATION_TIME   # ... of the retries (Retry)
        self._spent = {"kinematics": 0.0, "constraints": 0.0}
        self._next_state = None           # (q + T qdot, its CellState) from the last step check
        self._mode = mode or params["mode"]
        if self._mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self._mode!r}")
        refresh_stale_caches()      # compiled kernels: loaded from the disk cache, or compiled, here
        q = cell.q0 if q is None else np.asarray(q, float)
        self.register(q, initial=True)
        self.check_start(q)
        self._warm_up(q)

    def _warm_up(self, q) -> None:
        """Call every kernel of the step once (compiled, or loaded from the disk cache, here and not
        in the first control step)."""
        state = self.cell.state(q)
        qp = StackQP(self, self.stack, state)
        rows = qp.rows(state)
        qp.box(q)
        self._objective(qp, state, self.cell.center, None)
        same_vector(q, q)
        max_violation(qp.A, np.zeros(self.cell.n), qp.b)
        first_crossing(rows.margins, rows.margins, 0.0)

    # ---------------------------------------------------------------- registration
    @property
    def mode(self) -> str:
        return self._mode

    @property
    def stack(self):
        return self.stacks[self._mode]

    def register(self, q, initial: bool = False):
        """Register the RCMs at q: fixed-mode insertion points, D_OM,init, the rotation planes (at start)."""
        state = self.cell.state(q)
        rcms = [a.p.copy() for a in state.arms]
        self.registration.insertion_points = rcms
        self.registration.orbital_distance_init = orbital_distance(*rcms)
        if initial:
            try:
                self.registration.planes = rotation_planes(
                    rcms, self.cell.radius, self.params["constraints"]["rotation"]["height_fraction"])
            except ValueError as exc:
                raise StartupError("C_rot1", str(exc)) from exc
            self.registration.light_guide_hold = state.arms[1].t.copy()
            self.eye = EyeModel(self.cell.center, self.cell.radius, rcms)
            min_margin = self.params["constraints"]["rotation"]["min_start_margin"]
            for plane, (n, o) in self.registration.planes.items():
                for name, p in zip(self.cell.names, rcms):
                    if n @ p - o < min_margin:
                        raise StartupError(f"{plane}.{name}", f"RCM is {1e3 * (n @ p - o):.2f} mm from the plane, "
                                           f"at least {1e3 * min_margin:.2f} mm required")

    def set_mode(self, mode: str, q) -> None:
        """Switch between fixed and orbital manipulation at q (re-registers the insertion points)."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.register(np.asarray(q, float))
        self._mode = mode
        self._qps.clear()  # cold start after a switch; no rows of the old registration are kept
        self.retries.drop()

    def check_start(self, q) -> None:
        """Every VFI of the active stack and C_j must hold at q; raise StartupError naming the first that does not."""
        q = np.asarray(q, float)
        bad = np.flatnonzero((q < self.cell.lower) | (q > self.cell.upper))
        if bad.size:
            raise StartupError("C_j", f"joint(s) {[self.cell.joint_names[i] for i in bad]} outside their limits")
        try:
            state = self.cell.state(q)
        except ValueError as exc:  # a shaft misses the eye sphere: a tip is outside the eye
            raise StartupError("C_tr" if self._mode == "fixed" else "C'_tr", str(exc)) from exc
        rows = self.evaluate(state)
        for k, c in enumerate(self.stack):
            if rows.w[k] < 0:
                raise StartupError(c.name, f"violated at start (margin {rows.margins[k]:.3g} {c.unit})")

    # ---------------------------------------------------------------- evaluation
    def evaluate(self, state):
        """The active stack at a state (``constraints.StackRows``: W, w, errors, margins), new arrays."""
        return CompiledStack(self.stack, state.slots, self.cell.n, state.x.size).evaluate(state)

    def margins(self, state) -> dict:
        """Margins of the active stack at a state (no solve)."""
        return self.evaluate(state).margin_dict()

    # ---------------------------------------------------------------- the step
    def _hold(self, status, mode, **kw) -> StepResult:
        return StepResult(qdot=np.zeros(self.cell.n), ok=False, status=status, mode=mode, **kw)

    def step(self, q, needle_target, light_guide_target=None) -> StepResult:
        """One control step: joint velocities that track the needle target under every VFI.

        ``needle_target`` and ``light_guide_target`` are world positions; the light-guide target
        defaults to its current tip (``damp``) or its registered tip (``hold``).
        """
        mode = self._mode
        q = np.asarray(q, float)
        target = np.asarray(needle_target, float)
        # sum() is finite iff every entry is (NaN and inf propagate): one call instead of two
        if q.shape != (self.cell.n,) or not math.isfinite(q.sum()):
            return self._hold(f"rejected joint state (expected {self.cell.n} finite values)", mode)
        if target.shape != (3,) or not math.isfinite(target.sum()):
            return self._hold("rejected needle target (expected 3 finite values)", mode)
        if light_guide_target is not None:
            light_guide_target = np.asarray(light_guide_target, float)
            if light_guide_target.shape != (3,) or not math.isfinite(light_guide_target.sum()):
                return self._hold("rejected light-guide target (expected 3 finite values)", mode)
        clock = time.perf_counter
        t0 = clock()
        start = None if self.clock is None else self.clock()
        budget = StepBudget(self.budget["max_iter"], RESOLVE_MAX_ITER, self.clock,
                            None if start is None else start + self.budget_time, self._iteration_time,
                            None if start is None else start + self.retry_time, self._retry_iteration_time)
        cached, self._next_state = self._next_state, None
        try:
            # the step check evaluated q + T qdot last step: reuse that state when q is exactly it
            state = cached[1] if cached is not None and same_vector(cached[0], q) else self.cell.state(q)
        except ValueError as exc:
            self.retries.drop()
            return self._hold(f"kinematics: {exc}", mode)
        t1 = clock()
        qp = self._bind(mode, state)
        rows = qp.rows(state)          # the step check evaluated these already when q = its q + T qdot
        margins = rows.margin_dict()
        t2 = clock()
        if light_guide_target is not None:
            t2d = light_guide_target - self.cell.center
        elif self.params["light_guide_task"] == "hold":
            t2d = self.registration.light_guide_hold
        else:
            t2d = None
        H, g = self._objective(qp, state, target, t2d)
        lb, ub = qp.box(q)
        tu = clock()
        qp.update(H, g, rows, lb, ub)
        t3 = clock()
        retry = self.retries.pending
        if retry is not None and not retry.resumes_at(q, mode, qp):
            self.retries.drop()           # the arms moved (or the mode changed): a new problem
            retry = None
        if retry is None:
            qp.solver.solve()
            qdot, status, iters = qp.result()
            failure = qp.solver.results.info.status
        else:                            # the main QP failed at this q already: go on with the retry
            qdot, status, iters, failure = None, "retry", 0, retry
        t4 = clock()
        # ---- the retry of a failed solve, up to the step's retry deadline (Retry)
        retries = 0
        if failure in (INFEASIBLE, MAX_ITER_REACHED) or retry is not None:
            qdot, status, tried = self.retries.run(qp, q, mode, failure, budget)
            retries = min(tried, 1)
        self._spent = {"kinematics": 0.0, "constraints": 0.0}     # in the step check (next_state, stack_margins)
        resolves = 0
        if status == "solved" and self.step_check:   # discrete-time step check (step_check.py): no boundary crossed
            start = self._check_start
            qdot, crossed, next_state, resolves = check_step(
                self, q, qdot, rows.stack_margins(), lambda scale: qp.resolve(q, scale, budget),
                lambda qdot_tried, state_next: qp.correct(qdot_tried, state_next, self.period, budget), budget,
                start)
            # held on its budget: the next step (at the same q) begins where this one ran out, and at
            # least one stage later than this one began, so consecutive overruns cannot repeat the
            # same stage forever (step_check.py)
            self._check_start = 0 if crossed != OVERRUN else \
                (max(budget.stage, start + 1) if start < ATTEMPTS else 0)
            if crossed == OVERRUN:
                status = f"{OVERRUN}: {budget.overrun}"
            elif crossed is not None:
                status = f"held: the step would cross {crossed}"
            elif next_state is not None:
                self._next_state = (q + self.period * qdot, next_state)
        if status != "solved" and not status.startswith(OVERRUN) and self.retries.pending is None:
            # a failed solve's iterate is no warm start: the next step starts a new ProxSuite QP (the
            # compiled stack and its buffers are kept). A step held on its budget starts warm.
            qp.fresh = True
        self._iteration_time, self._retry_iteration_time = budget.iteration_time, budget.retry_iteration_time
        t5 = clock()
        self.stats.record(t5 - t0, retries, retries and status == "solved", budget,
                          status.startswith(OVERRUN))
        # the step check's kinematics and rows at q + T qdot are the next step's (reused when q is
        # exactly that): counted here as this step's kinematics and constraints
        spent = self._spent
        timing = {"kinematics": t1 - t0 + spent["kinematics"], "constraints": t2 - t1 + spent["constraints"],
                  "setup": t3 - t2, "update": t3 - tu, "solve": t4 - t3,
                  "check": t5 - t4 - spent["kinematics"] - spent["constraints"]}
        common = dict(mode=mode, margins=margins, solve_time=t4 - t3, iterations=iters, timing=timing,
                      state=state, rows=qp.m, retries=retries, resolves=resolves,
                      extra_iterations=budget.spent, step_time=t5 - t0)
        if status != "solved":
            return self._hold(status, **common)
        return StepResult(qdot=qdot, ok=True, status=status, **common)

    # ---------------------------------------------------------------- fast path internals
    def _bind(self, mode, state) -> "StackQP":
        """The active stack bound to its preallocated QP (made on first use and after a failure)."""
        qp = self._qps.get(mode)
        stack = self.stacks[mode]
        if qp is None or qp.stack is not stack or qp.m != len(stack):
            qp = StackQP(self, stack, state)
            self._qps[mode] = qp
        return qp

    def next_state(self, q):
        """``cell.state(q)`` for the step check (timed into the step's kinematics)."""
        t0 = time.perf_counter()
        try:
            return self.cell.state(q)
        finally:
            self._spent["kinematics"] += time.perf_counter() - t0

    def step_rows(self, state):
        """The active stack's rows at ``state`` as ``step`` evaluates them: through the QP's
        preallocated buffers (``StackQP.rows``), kept for the next step. The arrays are reused by
        the next evaluation (copy what you keep); ``evaluate`` gives new ones."""
        return self._bind(self._mode, state).rows(state)

    def stack_margins(self, state) -> np.ndarray:
        """Margins of the active stack at ``state`` in stack order (what the discrete-time step
        check compares); the rows evaluated on the way are kept for the next step."""
        t0 = time.perf_counter()
        try:
            return self.step_rows(state).stack_margins()
        finally:
            self._spent["constraints"] += time.perf_counter() - t0

    def _objective(self, qp, state, target_world, t2d):
        """H, g of eq. 4 (``objective_into``) into the QP's preallocated arrays."""
        rcm = self.rcm_cost if self._mode == "orbital" else 0.0
        hold = t2d is not None
        objective_into(state.G, state.x, target_world, t2d if hold else qp.no_target, hold, rcm, qp.objective_consts,
                       qp.objective_index, qp.objective_out)
        return qp.H, qp.g



def margin_names(controller: Controller) -> list[str]:
    """Union of every mode's constraint names, in stack order (fixed first, then orbital): the
    order of /controller/margins."""
    names = []
    for mode in MODES:
        for c in controller.stacks[mode]:
            if c.name not in names:
                names.append(c.name)
    return names
