"""The VFI controller: a mode's constraint stack and the QP of paper eq. 1/4, solved with ProxSuite.

    minimise  beta (f_t1 + f_lambda1) + (1 - beta)(f_t2 + f_lambda2)
    s.t.      W qdot <= w,   lb <= qdot <= ub
    f_ti = |J_ti qdot_i + eta (t_i - t_i,d)|^2,  f_lambdai = lambda |qdot_i|^2

The box holds both the joint velocity limits and C_j (joint limits as a VFI), MATH.md sec. 2.
Every VFI row is normalised by |W_k|. A failed or infeasible solve, or bad input, returns zero
velocity and a reason: the arms hold still.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import proxsuite

from orbital_manipulation.core.constraints import (SAFE, VFI, ForwardConeConstraint, IlluminationConstraint, OrbitalDistance,
                          OrbitalTrocarConstraint, RCMConstraint, Registration, RetinaConstraint,
                          RotationLimit, ShaftConstraint, TipDistanceConstraint, TrocarConstraint,
                          microscope_constraint, robots_constraint)
from orbital_manipulation.core.cell import ARM_BLOCK
from orbital_manipulation.core.config import ConfigError
from orbital_manipulation.core.eye import EyeModel, orbital_distance
from orbital_manipulation.core.step_check import OVERRUN, StepBudget, check_step

MODES = ("fixed", "orbital")
# ProxSuite numerics besides MATH.md section 2 (measured on closed-loop runs, both modes):
# - no ProxSuite equilibration (compute_preconditioner=False): the rows are normalised here, and
#   an equilibration computed once at init freezes the scaling of the first problem, whose C_R
#   rows are exactly zero (insertion points registered at the current RCMs): in fixed mode the
#   warm-started solver then hit max_iter (~2000 inner iterations, tens of ms) every ~100 steps.
# - proximal rho = 1e-7 (ProxSuite's default 1e-6): the light guide's cost curvature is
#   (1 - beta) lambda = 1e-5, so the default proximal term slowed every solve's progress along
#   it; measured on the bench's closed loop: fixed-RCM stack 9.6 -> 3.8 iterations per solve,
#   130 -> 68 us, the orbital stack unchanged (5 iterations), tracking the same to 0.1 um.
#   rho regularises the iterations, not the answer: the tolerance stays eps_abs. (1e-8 gained
#   little more, 60 us, and in some runs left the needle held short of a target on the eye wall.)
# (Starting warm solves from a small mu_in = 1e-6 halves the iterations but lands on measurably
# less optimal steps in the flat directions of H: closed-loop tests then progress less. Not used.)
# - ProxSuite 0.8 declares some feasible, degenerate problems of this cell primal infeasible
#   (C_t and C_i.forward nearly opposite, the instrument rolls in no row, the light guide's cost
#   1e-5): it returned x ~ 0 at a state where 0 is strictly feasible, the arms held, the next step
#   met the same problem, and the arms held for good. Such a solve is retried once with
#   primal_infeasibility_solving (``_StackQP.retry_infeasible``), which ends
#   SOLVED_CLOSEST_PRIMAL_FEASIBLE at the true optimum in ~30 iterations; the independent check
#   of the solution (``result``) still rejects a truly infeasible one. Not on for every solve: on
#   a truly infeasible problem it runs to max_iter (12 ms instead of 0.3 ms), and the step
#   check's shrunk-box re-solves meet such problems by design (the controller then crawled).
_SOLVED = (proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED,
           proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
_INFEASIBLE = proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE
_MAX_ITER = proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED
RETRY_MAX_ITER = 100     # the spurious cases converge in ~30 iterations
RESOLVE_MAX_ITER = 300   # one re-solve of the step check (measured up to 204 iterations)
# - ProxSuite 0.8 also ends some feasible problems of this cell at MAX_ITER_REACHED (issue 12:
#   orbital targets (-1, -5) and (-2, -5) mm, primal residual 1.4e-9 against eps_abs 1e-9 although
#   qdot = 0 is strictly feasible). After the hold the next step met the same problem in a fresh
#   QP with the same settings and failed again, for good. Such a solve is retried once cold in a
#   fresh QP with ProxSuite's own defaults (rho 1e-6, its preconditioner; ``retry_cold``), which
#   solves it in ~36 iterations; the retry is accepted only if ``result``'s independent check
#   passes, and it counts into the step budget (``StepBudget``) like the step check's re-solves.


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
    timing: dict = field(default_factory=dict)      # kinematics / constraints / setup / solve / check (s)
    state: object = None             # CellState at q (None when the input was rejected)
    rows: int = 0
    retries: int = 0                 # retried solves (MAX_ITER_REACHED / spurious PRIMAL_INFEASIBLE)
    resolves: int = 0                # the step check's extra solves (corrections, shrunk boxes)
    extra_iterations: int = 0        # ProxSuite iterations of the retries and re-solves (the step budget)
    step_time: float = 0.0           # wall time of the whole step (s)


@dataclass
class StepStats:
    """Counters over a controller's steps for the status and the bench (issue 10.4, 12.2)."""

    steps: int = 0
    retries: int = 0                 # failed solves retried (MAX_ITER_REACHED, spurious PRIMAL_INFEASIBLE)
    retries_solved: int = 0          # ... whose retry was accepted (the step went on)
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


def joint_limit_box(q, lower, upper, velocity_limit, gain):
    """C_j in the QP box: lb = max(-qdot_max, eta_j (q_min - q)), ub = min(qdot_max, eta_j (q_max - q))."""
    lb = np.maximum(-velocity_limit, gain * (lower - q))
    ub = np.minimum(velocity_limit, gain * (upper - q))
    return np.minimum(lb, ub), ub


def build_stack(cell, mode: str, params: dict, registration: Registration):
    """The paper's constraint stack of a mode (MATH.md section 5, last paragraph)."""
    c = params["constraints"]
    names = cell.names
    stack = []
    if mode == "fixed":
        for i in range(2):
            stack.append(RCMConstraint(i, names[i], registration, **c["rcm"]))
        for i in range(2):
            stack.append(TrocarConstraint(i, names[i], registration, **c["trocar"]))
    else:
        stack.append(OrbitalDistance("lower", registration, **c["orbital"]))
        stack.append(OrbitalDistance("upper", registration, **c["orbital"]))
        for i in range(2):
            stack.append(OrbitalTrocarConstraint(i, names[i], **c["orbital_trocar"]))
        for plane in ("C_rot1", "C_rot2"):
            for i in range(2):
                stack.append(RotationLimit(plane, i, names[i], registration, c["rotation"]["gain"]))
    stack.append(RetinaConstraint(cell.radius, c["retina"]["margin"], c["retina"]["gain"]))
    stack.append(eye_wall_constraint(cell.radius, **c["eye_wall"]))
    stack.append(ShaftConstraint(**c["shaft"]))
    for i, arm in enumerate(cell.arms):
        for p in cell.configs[names[i]]["microscope_points"] if cell.configs else ():
            stack.append(microscope_constraint(i, names[i], p, cell.objective_height, **c["microscope"]))
    for i, arm in enumerate(cell.arms):
        normal = robots_plane_normal(cell, i)
        for p in cell.configs[names[i]]["robot_points"] if cell.configs else ():
            stack.append(robots_constraint(i, names[i], p, normal, **c["robots"]))
    stack.append(TipDistanceConstraint(**c["tip"]))
    stack.append(IlluminationConstraint(math.radians(c["illumination"]["half_angle_deg"]),
                                        c["illumination"]["gain"]))
    stack.append(ForwardConeConstraint(c["illumination"]["gain"]))
    return stack


def eye_wall_constraint(radius, margin, gain) -> RetinaConstraint:
    """C_w (extension of the paper's stacks, MATH.md sec. 5, docs/reach.md): the needle tip stays in
    the eye, |t_1|^2 <= (r - m_w)^2 (safe zone): the form of C_r on the needle arm. m_w = 0 by
    default (fundus targets lie on the retina: the needle must be able to touch it)."""
    if not margin < radius:
        raise ConfigError("controller.constraints.eye_wall.margin",
                          f"must be smaller than the eye radius {radius}, got {margin}")
    wall = RetinaConstraint(radius, margin, gain, arm=0)
    wall.name = "C_w"
    return wall


def robots_plane_normal(cell, arm: int) -> np.ndarray:
    """C_ro plane: vertical, through c, perpendicular to the line joining the bases; normal towards ``arm``."""
    bases = [np.asarray(cell.configs[k]["base_xyz"], float) for k in cell.names]
    u = bases[arm] - bases[1 - arm]
    u[2] = 0.0
    return u / np.linalg.norm(u)


def rotation_planes(rcms, radius, height_fraction):
    """pi_rot1: vertical plane through c containing the initial chord, normal to the RCMs' side;
    pi_rot2: horizontal plane ``height_fraction * r`` above c, normal up (MATH.md section 4)."""
    p1, p2 = rcms
    chord = p1 - p2
    n1 = np.cross(chord, [0.0, 0.0, 1.0])
    norm = np.linalg.norm(n1)
    if norm < 1e-12:
        raise StartupError("C_rot1", "the initial chord between the RCMs is vertical: pi_rot1 is undefined")
    n1 /= norm
    if n1 @ (p1 + p2) < 0:
        n1 = -n1
    return {"C_rot1": (n1, 0.0), "C_rot2": (np.array([0.0, 0.0, 1.0]), height_fraction * radius)}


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
        self.stats = StepStats()
        self.registration = Registration()
        self.stacks = {m: build_stack(cell, m, params, self.registration) for m in MODES}
        self._qps = {}
        self._spent = {"kinematics": 0.0, "constraints": 0.0}
        self._next_state = None           # (q + T qdot, its CellState) from the last step check
        self._mode = mode or params["mode"]
        if self._mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self._mode!r}")
        q = cell.q0 if q is None else np.asarray(q, float)
        self.register(q, initial=True)
        self.check_start(q)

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
            self.registration.planes = rotation_planes(
                rcms, self.cell.radius, self.params["constraints"]["rotation"]["height_fraction"])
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
        for c in self.stack:
            _, w, d = c.row(state)
            if w < 0:
                raise StartupError(c.name, f"violated at start (margin {c.margin(d):.3g} {c.unit})")

    # ---------------------------------------------------------------- evaluation
    def margins(self, state) -> dict:
        """Margins of the active stack at a state (no solve)."""
        out = {}
        for c in self.stack:
            d, _ = c.evaluate(state)
            out[c.name] = c.margin(d)
        return out

    def constraint_rows(self, state):
        """(W, w, margins) of the active stack in stack order; each row normalised by |W_k|.

        The reference form, one ``row`` per constraint; ``step`` computes the same rows with
        one matrix product (``_StackQP.rows``).
        """
        stack = self.stack
        W = np.empty((len(stack), self.cell.n))
        w = np.empty(len(stack))
        margins = {}
        for k, c in enumerate(stack):
            Wk, wk, d = c.row(state)
            norm = float(np.linalg.norm(Wk))
            if norm > 1e-12:
                Wk, wk = Wk / norm, wk / norm
            W[k], w[k] = Wk, wk
            margins[c.name] = c.margin(d)
        return W, w, margins

    def objective(self, state, t1_desired, t2_desired):
        """H, g of 1/2 x'Hx + g'x for eq. 4 (targets relative to c)."""
        a, b = state.arms
        n1 = self.cell.sizes[0]
        beta = self.beta
        reg = np.concatenate([np.full(n1, beta), np.full(self.cell.n - n1, 1.0 - beta)]) * self.damping
        H = 2.0 * (beta * a.J_t.T @ a.J_t + (1.0 - beta) * b.J_t.T @ b.J_t + np.diag(reg))
        g = 2.0 * self.eta * (beta * a.J_t.T @ (a.t - t1_desired) + (1.0 - beta) * b.J_t.T @ (b.t - t2_desired))
        if self.rcm_cost > 0.0 and self._mode == "orbital":
            H += 2.0 * self.rcm_cost * (a.J_p.T @ a.J_p + b.J_p.T @ b.J_p)
        return H, g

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
        budget = StepBudget(self.budget["max_iter"], RESOLVE_MAX_ITER, self.clock,
                            None if self.clock is None else self.clock() + self.budget_time)
        cached, self._next_state = self._next_state, None
        try:
            # the step check evaluated q + T qdot last step: reuse that state when q is exactly it
            state = cached[1] if cached is not None and np.array_equal(cached[0], q) else self.cell.state(q)
        except ValueError as exc:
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
        qp.update(H, g, rows, lb, ub)
        t3 = clock()
        qp.solver.solve()
        t4 = clock()
        qdot, status, iters = qp.result()
        # ---- the retry of a failed solve (issue 12), within the step budget
        retries, failure = 0, qp.solver.results.info.status
        if failure in (_INFEASIBLE, _MAX_ITER):
            if not budget.available():
                status = f"{OVERRUN}: {budget.overrun}"
            else:
                retries = 1
                qdot, status, _ = qp.retry_infeasible(budget) if failure == _INFEASIBLE else qp.retry_cold(budget)
                if status == "solved" and failure == _MAX_ITER:
                    qp.fresh = True    # the main QP's warm start is its failed iterate: start the next one cold
        self._spent = {"kinematics": 0.0, "constraints": 0.0}     # in the step check (next_state, stack_margins)
        resolves = 0
        if status == "solved":   # discrete-time step check (step_check.py): no boundary crossed
            qdot, crossed, next_state, resolves = check_step(
                self, q, qdot, rows.stack_margins(), lambda scale: qp.resolve(q, scale, budget),
                lambda qdot_tried, state_next: qp.correct(qdot_tried, state_next, self.period, budget), budget)
            if crossed == OVERRUN:
                status = f"{OVERRUN}: {budget.overrun}"
            elif crossed is not None:
                status = f"held: the step would cross {crossed}"
            elif next_state is not None:
                self._next_state = (q + self.period * qdot, next_state)
        if status != "solved":
            self._qps.pop(mode, None)  # cold start next time
        t5 = clock()
        self.stats.record(t5 - t0, retries, retries and status == "solved", budget,
                          status.startswith(OVERRUN))
        # the step check's kinematics and rows at q + T qdot are the next step's (reused when q is
        # exactly that): counted here as this step's kinematics and constraints
        spent = self._spent
        timing = {"kinematics": t1 - t0 + spent["kinematics"], "constraints": t2 - t1 + spent["constraints"],
                  "setup": t3 - t2, "solve": t4 - t3,
                  "check": t5 - t4 - spent["kinematics"] - spent["constraints"]}
        common = dict(mode=mode, margins=margins, solve_time=t4 - t3, iterations=iters, timing=timing,
                      state=state, rows=qp.m, retries=retries, resolves=resolves,
                      extra_iterations=budget.spent, step_time=t5 - t0)
        if status != "solved":
            return self._hold(status, **common)
        return StepResult(qdot=qdot, ok=True, status=status, **common)

    # ---------------------------------------------------------------- fast path internals
    def _bind(self, mode, state) -> "_StackQP":
        """The active stack bound to its preallocated QP (made on first use and after a failure)."""
        qp = self._qps.get(mode)
        stack = self.stacks[mode]
        if qp is None or qp.stack is not stack or qp.m != len(stack):
            qp = _StackQP(self, stack, state)
            self._qps[mode] = qp
        return qp

    def next_state(self, q):
        """``cell.state(q)`` for the step check (timed into the step's kinematics)."""
        t0 = time.perf_counter()
        try:
            return self.cell.state(q)
        finally:
            self._spent["kinematics"] += time.perf_counter() - t0

    def stack_margins(self, state) -> list:
        """Margins of the active stack at ``state`` in stack order (what the discrete-time step
        check compares); the rows evaluated on the way are kept for the next step."""
        t0 = time.perf_counter()
        try:
            return self._bind(self._mode, state).rows(state).stack_margins()
        finally:
            self._spent["constraints"] += time.perf_counter() - t0

    def _objective(self, qp, state, target_world, t2d):
        """H, g of eq. 4 from the tip rows of G (block diagonal: one arm per block)."""
        a, b = state.arms
        c = self.cell._center
        t1d = target_world.tolist()
        e = [a.tv[0] - t1d[0] + c[0], a.tv[1] - t1d[1] + c[1], a.tv[2] - t1d[2] + c[2]]
        if t2d is None:
            e += [0.0, 0.0, 0.0]
        else:
            e += [b.tv[0] - t2d[0], b.tv[1] - t2d[1], b.tv[2] - t2d[2]]
        A = state.G[qp.tip_rows]                  # [J_t1; J_t2], zero-padded
        A *= qp.sqrt_weight                       # sqrt(beta), sqrt(1 - beta) per row
        H = A.T.dot(A)
        H += qp.H_damping                         # blkdiag(beta lambda I, (1 - beta) lambda I)
        H *= 2.0
        g = A.T.dot(np.array(e) * qp.g_scale)     # 2 eta [beta J_t1'(t1 - t1d); (1-beta) J_t2'(t2 - t2d)]
        if self.rcm_cost > 0.0 and self._mode == "orbital":
            H += 2.0 * self.rcm_cost * (a.J_p.T @ a.J_p + b.J_p.T @ b.J_p)
        return H, g


class _Rows:
    """The stack evaluated at one state, in row order: W qdot <= w (each row normalised by
    |W_k|), the signed errors (>= 0 inside), the norms and the margins."""

    __slots__ = ("qp", "state", "W", "w", "err", "norms", "margins")

    def __init__(self, qp, state, W, w, err, norms, margins):
        self.qp, self.state, self.W, self.w = qp, state, W, w
        self.err, self.norms, self.margins = err, norms, margins

    def stack_margins(self) -> list:
        return self.margins[self.qp.stack_order].tolist()

    def margin_dict(self) -> dict:
        return dict(zip(self.qp.names, self.stack_margins()))


class _StackQP:
    """A constraint stack bound to its ProxSuite dense QP, updated in place and warm-started.

    Rows with state-dependent gradients come first, rows with constant gradients (arm points to
    fixed planes) last: their coefficients on G are written once, and their distances, affine in
    the points (d = n'x - o), are one product. ``rows(state)`` evaluates the whole stack with
    one product W = C G (C: every row's gradient on the geometry, ``CellState``) and keeps the
    last evaluation: the step check's evaluation at q + T qdot is the next step's.
    """

    def __init__(self, ctl: Controller, stack, state):
        cell = ctl.cell
        self.stack, self.m, n = stack, len(stack), cell.n
        self.variable = [c for c in stack if not c.constant_gradient]
        self.constant = [c for c in stack if c.constant_gradient]
        self.ordered = self.variable + self.constant
        position = {id(c): k for k, c in enumerate(self.ordered)}
        self.names = [c.name for c in stack]
        self.stack_order = np.array([position[id(c)] for c in stack], dtype=int)
        self.custom_margin = [(k, c) for k, c in enumerate(self.ordered) if type(c).margin is not VFI.margin]
        self.sign = np.array([-1.0 if c.zone == SAFE else 1.0 for c in self.ordered])
        self.zone_sign = -self.sign            # W_k = +J for the safe zone, -J for the restricted zone
        self.gain = np.array([c.gain for c in self.ordered])
        self.width = width = state.G.shape[0]
        self.C = np.zeros((self.m, width))    # every row's coefficients on G
        mv, first_point = len(self.variable), width - state.points.size
        self.C_points = self.C[mv:, first_point:]     # constant rows act on collision points only
        self.offsets = np.zeros(len(self.constant))   # ... and are affine in them: d = C_points x - o
        for k, c in enumerate(self.constant):
            d, gradients = c.gradient(state)
            self.C[mv + k] = state.coefficients(gradients)
            self.offsets[k] = self.C_points[k] @ state.points - d
            if any(self.C[mv + k, :first_point]) or c.squared or type(c).margin is not VFI.margin:
                raise ValueError(f"{c.name}: a constant-gradient constraint must be a plain signed distance "
                                 "affine in collision points")
        # constant rows' signed errors in one product: e = sign (C_points x - o - d_safe)
        sign_c = self.sign[mv:]
        self.C_points_err = sign_c[:, None] * self.C_points
        self.shift_err = sign_c * (self.offsets + np.array([c.safe_value for c in self.constant]))
        custom = {k for k, _ in self.custom_margin}
        self.variable_info = [(c, self.sign[k], c.squared, k in custom) for k, c in enumerate(self.variable)]
        self.layout, self.places = None, None
        self.memo = self.current = None
        # W, then the box rows (I, -I) below it, so that one product checks the solution
        self.A = np.zeros((self.m + 2 * n, n))
        self.A[self.m:self.m + n] = np.eye(n)
        self.A[self.m + n:] = -np.eye(n)
        self.b = np.zeros(self.m + 2 * n)
        self.W, self.w = self.A[:self.m], self.b[:self.m]
        self.ub, self.neg_lb = self.b[self.m:self.m + n], self.b[self.m + n:]
        self.lb = np.zeros(n)
        self.lower = np.full(self.m, -1e20)
        # objective constants (eq. 4)
        beta = ctl.beta
        self.tip_rows = np.array([0, 1, 2, ARM_BLOCK, ARM_BLOCK + 1, ARM_BLOCK + 2])   # J_t1, J_t2 in G
        weight = np.array([beta] * 3 + [1.0 - beta] * 3)
        self.sqrt_weight = np.sqrt(weight)[:, None]
        self.g_scale = 2.0 * ctl.eta * np.sqrt(weight)
        n1 = cell.sizes[0]
        self.H_damping = np.diag(np.r_[np.full(n1, beta), np.full(n - n1, 1.0 - beta)] * ctl.damping)
        self.cell, self.joint_gain = cell, ctl.joint_gain
        self.solver, self.tol = None, 1e-6
        self.fresh = False                    # True: the next update starts a fresh (cold) QP
        self.settings = ctl.params["qp"]

    def _place(self, layout, state):
        """Where the variable rows' gradients go in C (flat indices, in the order ``rows`` lists
        them): made on the first evaluation, and again if a constraint changes its gradient keys."""
        self.C[:len(self.variable)] = 0.0
        places = []
        for k, keys in enumerate(layout):
            for key in keys:
                o, size = state.slots[key]
                places.extend(range(k * self.width + o, k * self.width + o + size))
        self.layout, self.places = layout, np.array(places, dtype=np.intp)

    def rows(self, state) -> _Rows:
        """Every VFI row at ``state`` (MATH.md section 2): W_k = +-J_d_k / |J_d_k|, w_k = eta_k
        error_k / |J_d_k|; safe-zone rows keep +J_d, restricted ones -J_d."""
        memo = self.memo
        if memo is not None and memo.state is state:
            return memo
        values, layout, err_v, margin_v = [], [], [], []
        for c, sign, squared, custom in self.variable_info:
            d, gradients = c.gradient(state)
            layout.append(tuple(gradients))
            for g in gradients.values():
                if isinstance(g, float):
                    values.append(g)
                else:
                    values += g
            safe = c.safe_value                 # after gradient: the D_OM band's follows the registration
            e = sign * (d - safe)               # the signed error, >= 0 inside
            err_v.append(e)
            if custom:                          # the margin (VFI.margin): C_i in rad,
                margin_v.append(c.margin(d))
            elif squared:                       # squared distances back to plain ones
                margin_v.append(sign * (math.sqrt(max(d, 0.0)) - math.sqrt(max(safe, 0.0))))
            else:
                margin_v.append(e)
        C, mv = self.C, len(err_v)
        if layout != self.layout:
            self._place(layout, state)
        C.flat[self.places] = values            # each gradient into its row's slots on G
        W = C.dot(state.G)
        err, margins = np.empty(self.m), np.empty(self.m)
        err[:mv], margins[:mv] = err_v, margin_v
        if self.constant:                       # plane rows: signed distances, margin = error
            np.dot(self.C_points_err, state.points, out=err[mv:])
            err[mv:] -= self.shift_err
            margins[mv:] = err[mv:]
        norms = np.sqrt(np.einsum("ij,ij->i", W, W))
        norms[norms <= 1e-12] = 1.0
        W *= (self.zone_sign / norms)[:, None]
        self.memo = _Rows(self, state, W, self.gain * err / norms, err, norms, margins)
        return self.memo

    def box(self, q):
        """C_j in the box (joint_limit_box), written into the preallocated bounds."""
        cell, ub, lb = self.cell, self.ub, self.lb
        np.multiply(self.joint_gain, np.subtract(cell.lower, q, out=lb), out=lb)
        np.maximum(lb, -cell.velocity_limit, out=lb)
        np.multiply(self.joint_gain, np.subtract(cell.upper, q, out=ub), out=ub)
        np.minimum(ub, cell.velocity_limit, out=ub)
        np.minimum(lb, ub, out=lb)
        np.negative(lb, out=self.neg_lb)
        return lb, ub

    def resolve(self, q, scale, budget):
        """Solve again with the joint-velocity limits times ``scale`` (step_check); qdot or None.
        The rows are this step's VFIs again (a second-order correction tried before is undone).
        At most ``budget.cap()`` iterations, spent from the step budget."""
        cell, ub, lb = self.cell, self.ub, self.lb
        vmax = scale * cell.velocity_limit
        lb[:] = np.maximum(self.joint_gain * (cell.lower - q), -vmax)
        ub[:] = np.minimum(self.joint_gain * (cell.upper - q), vmax)
        np.minimum(lb, ub, out=lb)
        np.negative(lb, out=self.neg_lb)
        self.solver.update(u=self.w, l_box=lb, u_box=ub)
        self._solve_within(budget)
        return self.result()[0]

    def _solve_within(self, budget, solver=None, limit=None):
        """One extra solve of this step (retry, re-solve) capped at ``budget.cap()`` iterations
        (and at ``limit``)."""
        solver = solver or self.solver
        s = solver.settings
        s.max_iter = max(min(budget.cap(), limit or budget.cap()), 1)
        try:
            solver.solve()
        finally:
            s.max_iter = int(self.settings["max_iter"])
        budget.spend(int(solver.results.info.iter))

    def correct(self, qdot, state_next, period, budget):
        """Second-order correction (step_check): solve again with every row k that crossed its
        boundary at ``q + T qdot`` bounded by
        W_k qdot <= (max(e_k, 0) + 2 min(leak_k, 0)) / T - 2 eps_abs      (normalised units),
        leak_k = e_k(q + T qdot) - (e_k - T W_k qdot) what the exact kinematics lost against the
        first-order prediction; 2 eps_abs keeps the solver's own tolerance inside the boundary.

        Returns the new qdot, or None when no row crossed or the tightened QP has no solution.
        """
        now, err_next = self.current, self.rows(state_next).err
        e_now, e_next = (now.err / now.norms).tolist(), (err_next / now.norms).tolist()
        Wq = self.W.dot(qdot).tolist()
        bounds = self.solver.model.u.copy()
        slack = 2.0 * self.settings["eps_abs"]
        tightened = False
        for k in range(self.m):
            if e_next[k] >= min(e_now[k], 0.0):
                continue
            leak = min(e_next[k] - (e_now[k] - period * Wq[k]), 0.0)
            bound = (max(e_now[k], 0.0) + 2.0 * leak) / period - slack
            if bound < bounds[k]:
                bounds[k], tightened = bound, True
        if not tightened:
            return None
        self.solver.update(u=bounds)
        self._solve_within(budget)
        return self.result()[0]

    def update(self, H, g, rows: _Rows, lb, ub):
        """Load this step's objective, rows and box into the QP (created on first use)."""
        self.current = rows
        self.W[:], self.w[:] = rows.W, rows.w
        self.H, self.g = H, g
        W, w = self.W, self.w
        if self.solver is None or self.fresh:
            self.fresh = False
            qp = proxsuite.proxqp.dense.QP(self.cell.n, 0, self.m, True)
            s = qp.settings
            s.eps_abs = self.settings["eps_abs"]
            s.eps_rel = 0.0
            s.eps_primal_inf = 1e-15
            s.eps_dual_inf = 1e-15
            s.max_iter = int(self.settings["max_iter"])
            s.default_rho = self.settings["rho"]
            s.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            s.verbose = False
            qp.init(H, g, None, None, W, self.lower, w, lb, ub, compute_preconditioner=False)
            self.solver = qp
        else:
            self.solver.update(H=H, g=g, C=W, u=w, l_box=lb, u_box=ub)

    def retry_infeasible(self, budget):
        """Solve again, once, with ProxSuite's primal_infeasibility_solving (see the note at
        ``_SOLVED``): (qdot, status, iterations) as ``result``; the settings are restored."""
        s = self.solver.settings
        s.primal_infeasibility_solving = True
        try:
            self._solve_within(budget, limit=RETRY_MAX_ITER)
        finally:
            s.primal_infeasibility_solving = False
        return self.result()

    def retry_cold(self, budget):
        """Solve this step's QP again, once, in a fresh ProxSuite QP with ProxSuite's defaults:
        proximal rho 1e-6, its preconditioner, no warm start (see the note at ``_MAX_ITER``).
        (qdot, status, iterations) as ``result``: the solution is checked against this step's
        rows and box like every other."""
        qp = proxsuite.proxqp.dense.QP(self.cell.n, 0, self.m, True)
        s = qp.settings
        s.eps_abs, s.eps_rel = self.settings["eps_abs"], 0.0
        s.eps_primal_inf = s.eps_dual_inf = 1e-15
        s.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
        s.verbose = False
        qp.init(self.H, self.g, None, None, self.W, self.lower, self.w, self.lb, self.ub,
                compute_preconditioner=True)
        self._solve_within(budget, qp, limit=RETRY_MAX_ITER)
        return self.result(qp)

    def result(self, solver=None):
        """(qdot, status, iterations); checks the solution against W qdot <= w and the box."""
        res = (solver or self.solver).results
        info = res.info
        iters = int(info.iter)
        if info.status not in _SOLVED:
            return None, f"QP not solved ({info.status.name})", iters
        x = res.x
        viol = float((self.A.dot(x) - self.b).max())    # rows W, I, -I against w, ub, -lb
        if not viol <= self.tol:                         # also catches NaN
            if not np.all(np.isfinite(x)):
                return None, "QP returned non-finite velocities", iters
            return None, f"QP solution violates its constraints by {viol:.2e}", iters
        return x.copy(), "solved", iters
