"""The VFI controller: a mode's constraint stack and the QP of paper eq. 1/4, solved with ProxSuite.

    minimise  beta (f_t1 + f_lambda1) + (1 - beta)(f_t2 + f_lambda2)
    s.t.      W qdot <= w,   lb <= qdot <= ub
    f_ti = |J_ti qdot_i + eta (t_i - t_i,d)|^2,  f_lambdai = lambda |qdot_i|^2

The box holds both the joint velocity limits and C_j (joint limits as a VFI), docs/math.md sec. 2.
Every VFI row is normalised by |W_k|. A failed or infeasible solve, or bad input, returns zero
velocity and a reason: the arms hold still.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from orbital_manipulation.core.cell import ARM_BLOCK
from orbital_manipulation.core.compiled import kernel, refresh_stale_caches
from orbital_manipulation.core.config import ConfigError
from orbital_manipulation.core.constraints import (CompiledStack, ForwardConeConstraint, IlluminationConstraint,
                                                   OrbitalDistance, OrbitalTrocarConstraint, RCMConstraint, Registration,
                                                   RetinaConstraint, RotationLimit, ShaftConstraint,
                                                   TipDistanceConstraint, TrocarConstraint, microscope_constraint,
                                                   robots_constraint)
from orbital_manipulation.core.eye import EyeModel, orbital_distance
from orbital_manipulation.core.qp_solver import import_proxsuite
from orbital_manipulation.core.step_check import ATTEMPTS, OVERRUN, StepBudget, check_step, first_crossing

proxsuite = import_proxsuite()     # the build OM_PROXSUITE_BUILD names (default: ProxSuite's own choice)

MODES = ("fixed", "orbital")
# ProxSuite numerics besides docs/math.md section 2 (measured on closed-loop runs, both modes):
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
#   primal_infeasibility_solving (``_StackQP.retry_solver``), which ends
#   SOLVED_CLOSEST_PRIMAL_FEASIBLE at the true optimum in ~30 iterations; the independent check
#   of the solution (``result``) still rejects a truly infeasible one. Not on for every solve: on
#   a truly infeasible problem it runs to max_iter (12 ms instead of 0.3 ms), and the step
#   check's shrunk-box re-solves meet such problems by design (the controller then crawled).
_SOLVED = (proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED,
           proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
_INFEASIBLE = proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE
_MAX_ITER = proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED
#: ``controller.qp.backend`` -> ProxSuite's dense factorisation. ProxSuite's automatic choice for
#: this cell (12 variables, 24 rows and the box) is PrimalLDLT, which factors H + rho I + C^T C / mu:
#: as mu_in falls that matrix loses conditioning, and on 4500 main QPs captured from the bench's
#: closed loop (AMD EPYC VM, session 9) it ended 57 warm solves at MAX_ITER_REACHED or a spurious
#: PRIMAL_INFEASIBLE (each a retry), median 7 and p99 56 iterations; PrimalDualLDLT (the KKT
#: system) failed none, median 4 and p99 8 iterations, solve median 111 -> 60 us, p99 780 -> 140 us
#: (docs/reach.md sec. 3)
BACKENDS = {"primal_dual_ldlt": proxsuite.proxqp.dense.DenseBackend.PrimalDualLDLT,
            "primal_ldlt": proxsuite.proxqp.dense.DenseBackend.PrimalLDLT,
            "automatic": proxsuite.proxqp.dense.DenseBackend.Automatic}
RETRY_MAX_ITER = 100     # the spurious cases converge in ~30 iterations
#: the cold retry's starting points, tried in this order (``_StackQP.retry_solver``)
RETRY_GUESSES = (proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS,
                 proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS)
RESOLVE_MAX_ITER = 300   # one re-solve of the step check (measured up to 204 iterations)
#: s per outer iteration of a retry until one is measured (``StepBudget.retry_iteration_time``):
#: a cold outer iteration runs about ten inner ones, 100-250 us on the 2-core VMs of docs/results.md
RETRY_ITERATION_TIME = 100e-6
#: one second-order correction of the step check. Replayed from three graph bags (2128 + 1300 +
#: 2300 steps): the 81 corrections that solved took 4-5 iterations, the 87 that did not (a needle
#: on the D_OM band's edge) ran to the cap (300+ iterations, 5 ms) before the shrunk box passed
#: in ~20. Session 8, two 250 Hz bags with the needle on that edge, replayed with the real clock:
#: 3 of 233 corrections solved at a cap of 40 and 4 of 385 at 10, and the 10 left the step check
#: the time for its shrunk boxes: budget overruns 55 -> 8 and 41 -> 14 (offline, without a clock,
#: the same steps solved with either cap)
CORRECT_MAX_ITER = 10
# - ProxSuite 0.8 also ends some feasible problems of this cell at MAX_ITER_REACHED (docs/reach.md sec. 2:
#   orbital targets (-1, -5) and (-2, -5) mm, primal residual 1.4e-9 against eps_abs 1e-9 although
#   qdot = 0 is strictly feasible). After the hold the next step met the same problem in a fresh
#   QP with the same settings and failed again, for good. Such a solve is retried once cold in a
#   fresh QP with ProxSuite's own defaults (rho 1e-6, its preconditioner; ``retry_solver``), which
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
    timing: dict = field(default_factory=dict)      # kinematics / constraints / setup (incl. update) / solve / check (s)
    state: object = None             # CellState at q (None when the input was rejected)
    rows: int = 0
    retries: int = 0                 # 1 if a retry of a failed solve ran in this step (Retry: it may span steps)
    resolves: int = 0                # the step check's extra solves (corrections, shrunk boxes)
    extra_iterations: int = 0        # ProxSuite iterations of the retries and re-solves (the step budget)
    step_time: float = 0.0           # wall time of the whole step (s)


@dataclass
class StepStats:
    """Counters over a controller's steps for the status and the bench (docs/reach.md sec. 2 and 3)."""

    steps: int = 0
    retries: int = 0                 # steps that ran a retry (MAX_ITER_REACHED, spurious PRIMAL_INFEASIBLE; one spanning steps counts in each)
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


@kernel
def joint_limit_box_into(q, limits, scale, gain, lb, ub_neg_lb):
    """C_j in the QP box (docs/math.md sec. 2), joint velocity limits times ``scale``:
    lb = max(-qdot_max, eta_j (q_min - q)), ub = min(qdot_max, eta_j (q_max - q)), lb <= ub, with
    ``limits`` = (q_min, q_max, qdot_max); writes lb and [ub, -lb] (the box rows of the solution check)."""
    n = q.shape[0]
    for i in range(n):
        vmax = scale * limits[2, i]
        u = min(gain * (limits[1, i] - q[i]), vmax)
        lo = min(max(gain * (limits[0, i] - q[i]), -vmax), u)
        lb[i], ub_neg_lb[i], ub_neg_lb[n + i] = lo, u, -lo


def joint_limit_box(q, lower, upper, velocity_limit, gain):
    """C_j in the QP box: lb = max(-qdot_max, eta_j (q_min - q)), ub = min(qdot_max, eta_j (q_max - q))."""
    q = np.asarray(q, float)
    lb, out = np.empty_like(q), np.empty(2 * q.size)
    joint_limit_box_into(q, np.array([lower, upper, velocity_limit], float), 1.0, float(gain), lb, out)
    return lb, out[:q.size]


@kernel
def same_vector(a, b):
    """a == b entry by entry (the step check's q + T qdot against the next q)."""
    if a.shape[0] != b.shape[0]:
        return False
    for i in range(a.shape[0]):
        if a[i] != b[i]:
            return False
    return True


@kernel
def max_violation(A, x, b):
    """max_k (A x - b)_k: how far a QP solution is outside W x <= w and the box (NaN propagates)."""
    worst = -math.inf
    for k in range(A.shape[0]):
        acc = 0.0
        for j in range(A.shape[1]):
            acc += A[k, j] * x[j]
        v = acc - b[k]
        if v > worst or v != v:
            worst = v
    return worst


@kernel
def objective_into(G, x, target, t2d, hold, rcm_cost, consts, index, out):
    """H, g of 1/2 x'Hx + g'x for paper eq. 4 from the tip rows of G (docs/math.md sec. 2):
    with A = diag(sqrt w) [J_t1; J_t2] (w = beta x3, 1 - beta x3; full-width, zero-padded):
    H = 2 (A'A + blkdiag(beta lambda I, (1 - beta) lambda I)) [+ 2 c_rcm (J_p1'J_p1 + J_p2'J_p2)],
    g = A' (2 eta sqrt(w) e), e = [t_1 - t_1d; t_2 - t_2d] (t_1d ``target`` in the world; the
    light-guide error is 0 unless ``hold``: then t_2d = ``t2d``, relative to c).
    consts = (c, sqrt w, 2 eta sqrt w, damping); index = (rows of J_t1, J_t2 in G, rows of J_p1,
    J_p2); out = (H row by row, g, e)."""
    n = G.shape[1]
    H, g, e = out[:n * n].reshape((n, n)), out[n * n:n * n + n], out[n * n + n:]
    center, sqrt_weight, g_scale, damping = consts[0:3], consts[3:9], consts[9:15], consts[15:]
    rows, rcm_rows = index[0:6], index[6:12]
    for r in range(3):
        e[r] = x[rows[r]] - target[r] + center[r]
        e[3 + r] = x[rows[3 + r]] - t2d[r] if hold else 0.0
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for r in range(6):
                acc += (G[rows[r], i] * sqrt_weight[r]) * (G[rows[r], j] * sqrt_weight[r])
            if rcm_cost > 0.0:
                for r in range(6):
                    acc += rcm_cost * G[rcm_rows[r], i] * G[rcm_rows[r], j]
            if i == j:
                acc += damping[i]
            H[i, j] = 2.0 * acc
            H[j, i] = 2.0 * acc
        acc = 0.0
        for r in range(6):
            acc += (G[rows[r], i] * sqrt_weight[r]) * (e[r] * g_scale[r])
        g[i] = acc


def build_stack(cell, mode: str, params: dict, registration: Registration):
    """The paper's constraint stack of a mode (docs/math.md section 5, last paragraph)."""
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
    if c["eye_wall"]["enabled"]:      # false: exactly the paper's stacks
        stack.append(eye_wall_constraint(cell.radius, c["eye_wall"]["margin"], c["eye_wall"]["gain"]))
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
    """C_w (extension of the paper's stacks, docs/math.md sec. 5, docs/reach.md): the needle tip stays in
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
    pi_rot2: horizontal plane ``height_fraction * r`` above c, normal up (docs/math.md section 4)."""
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


_WARNED = []


def _warn_step_check_off():
    if not _WARNED:
        _WARNED.append(True)
        logging.getLogger(__name__).warning(
            "controller.step_check is false: steps are not checked on the exact kinematics, "
            "constraints can leak at the sampling period (for studies only, never on a robot)")


class Retry:
    """The retry of a failed main solve (see the notes at ``_SOLVED`` and ``_MAX_ITER``), which may
    span steps: each step runs it up to the step's retry deadline (``StepBudget.retry_deadline``,
    ``step_budget.retry_fraction`` T); one that has not converged by then holds the step
    (``step overrun``) and goes on in the next one, warm from its own iterate, if that step is at
    the same q in the same mode (the arms held still: the same rows and box; the objective is
    that step's). ``RETRY_MAX_ITER`` outer iterations over all its steps, then it has failed.

    ``kind``: ``"infeasible"`` (the main QP again, with ProxSuite's primal_infeasibility_solving)
    or ``"cold"`` (a fresh QP with ProxSuite's defaults from ``RETRY_GUESSES[guess]``); its
    ``solver`` is made when it first runs (``_StackQP.run_retry``), so a step whose time is
    spent only notes it, and the next step begins it."""

    __slots__ = ("q", "mode", "qp", "kind", "solver", "guess", "outer", "steps")

    def __init__(self, q, mode: str, qp: "_StackQP", kind: str, guess: int = 0):
        self.q, self.mode, self.qp, self.kind, self.guess = q.copy(), mode, qp, kind, guess
        self.solver = None
        self.outer = 0          # ProxSuite outer iterations spent, over all its steps
        self.steps = 0          # steps it ran in

    def resumes_at(self, q, mode: str, qp: "_StackQP") -> bool:
        """True if a step at ``q`` in ``mode`` (bound to ``qp``) meets this retry's problem."""
        return mode == self.mode and qp is self.qp and same_vector(self.q, q)

    def close(self) -> None:
        """The main QP's settings back (an infeasible-kind retry changed them)."""
        if self.kind == "infeasible" and self.solver is not None:
            self.solver.settings.primal_infeasibility_solving = False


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
        self._retry_start = 0         # RETRY_GUESSES index the next cold retry begins with
        self._retry = None            # a Retry that has not converged yet (goes on at the same q)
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
        qp = _StackQP(self, self.stack, state)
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
        self._drop_retry()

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
            self._drop_retry()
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
        retry = self._retry
        if retry is not None and not retry.resumes_at(q, mode, qp):
            self._drop_retry()           # the arms moved (or the mode changed): a new problem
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
        if failure in (_INFEASIBLE, _MAX_ITER) or retry is not None:
            qdot, status, tried = self._run_retry(qp, q, mode, failure, budget)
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
        if status != "solved" and not status.startswith(OVERRUN) and self._retry is None:
            # a failed solve: its iterate is no warm start, the next step's QP starts cold (a new
            # ProxSuite object; the compiled stack and its buffers are kept: rebuilding them cost
            # ~0.3 ms, in real time right after a hold). A step held because its budget ran out
            # had a solved main QP: the next one starts warm from it.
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

    def _run_retry(self, qp, q, mode, failure, budget):
        """The retry of a failed main solve (``Retry``): begun here (``failure``: the main solve's
        ProxSuite status) or gone on with (``failure``: the Retry). Returns (qdot, status, retry
        solves run in this step):
        ``"solved"``, a ``step overrun`` (not converged by the retry deadline: it goes on in the
        next step at this q), or why it failed (then the next cold retry begins with the other
        starting point; offline, without a deadline, it is tried at once)."""
        tried = 0
        while True:
            retry = self._retry
            if retry is None:
                retry = self._retry = Retry(q, mode, qp, "infeasible", 0) if failure == _INFEASIBLE else \
                    Retry(q, mode, qp, "cold", self._retry_start)
            if not budget.available(retry=True):
                return None, f"{OVERRUN}: {budget.overrun} (the retry goes on next step)", tried
            qdot, status, done = qp.run_retry(retry, budget)
            tried += 1
            if not done:
                return None, f"{OVERRUN}: the retry did not converge by the step's deadline (it goes on next step)", tried
            self._drop_retry()
            if retry.kind == "infeasible":
                return qdot, status, tried
            if status == "solved":
                self._retry_start = 0
                qp.fresh = True    # the main QP's warm start is its failed iterate: start the next one cold
                return qdot, status, tried
            # a failed cold retry: the next one begins from the other starting point, in this step
            # while the budget allows (each starting point once); a later step at this q begins
            # with the one after this step's first
            if tried == 1:
                first = retry.guess
            self._retry_start = (retry.guess + 1) % len(RETRY_GUESSES)
            if tried == len(RETRY_GUESSES) or not budget.available(retry=True):
                self._retry_start = (first + 1) % len(RETRY_GUESSES)
                return None, status, tried
            failure = _MAX_ITER

    def _drop_retry(self) -> None:
        if self._retry is not None:
            self._retry.close()
            self._retry = None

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

    def step_rows(self, state):
        """The active stack's rows at ``state`` as ``step`` evaluates them: through the QP's
        preallocated buffers (``_StackQP.rows``), kept for the next step. The arrays are reused by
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


class _StackQP:
    """A constraint stack bound to its ProxSuite dense QP, updated in place and warm-started.

    ``rows(state)`` evaluates the whole stack in one compiled call (``constraints.CompiledStack``)
    into one of two preallocated ``StackRows``: the one loaded into the QP this step
    (``current``) and a scratch one for the step check's evaluations at q + T qdot, the last of
    which is the next step's (kept as ``memo``).
    """

    def __init__(self, ctl: Controller, stack, state):
        cell = ctl.cell
        self.stack, self.m, n = stack, len(stack), cell.n
        self.compiled = CompiledStack(stack, state.slots, n, state.x.size)
        self.names = self.compiled.names
        self.buffers = [self.compiled.new_rows(), self.compiled.new_rows()]
        self.memo = self.current = None
        # W, then the box rows (I, -I) below it, so that one kernel call checks the solution
        self.A = np.zeros((self.m + 2 * n, n))
        self.A[self.m:self.m + n] = np.eye(n)
        self.A[self.m + n:] = -np.eye(n)
        self.b = np.zeros(self.m + 2 * n)
        self.W, self.w = self.A[:self.m], self.b[:self.m]
        self.ub, self.neg_lb = self.b[self.m:self.m + n], self.b[self.m + n:]
        self.box_rows = self.b[self.m:]                 # [ub, -lb]
        self.lb = np.zeros(n)
        self.lower = np.full(self.m, -1e20)
        # objective constants (eq. 4), packed for objective_into; H, g are views of its output
        beta = ctl.beta
        tip_rows = [0, 1, 2, ARM_BLOCK, ARM_BLOCK + 1, ARM_BLOCK + 2]                          # J_t1, J_t2 in G
        rcm_rows = [6, 7, 8, ARM_BLOCK + 6, ARM_BLOCK + 7, ARM_BLOCK + 8]                      # J_p1, J_p2
        self.objective_index = np.array(tip_rows + rcm_rows, dtype=np.int64)
        sqrt_weight = np.sqrt([beta] * 3 + [1.0 - beta] * 3)
        n1 = cell.sizes[0]
        damping = np.r_[np.full(n1, beta), np.full(n - n1, 1.0 - beta)] * ctl.damping
        self.objective_consts = np.r_[cell.center, sqrt_weight, 2.0 * ctl.eta * sqrt_weight, damping]
        self.objective_out = np.zeros(n * n + n + 6)
        self.H, self.g = self.objective_out[:n * n].reshape(n, n), self.objective_out[n * n:n * n + n]
        self.no_target = np.zeros(3)
        self.limits = np.array([cell.lower, cell.upper, cell.velocity_limit])
        self.cell, self.joint_gain = cell, ctl.joint_gain
        self.solver, self.tol = None, 1e-6
        self.fresh = False                    # True: the next update starts a fresh (cold) QP
        self.settings = ctl.params["qp"]

    def rows(self, state):
        """Every VFI row at ``state`` (docs/math.md section 2): W_k = +-J_d_k / |J_d_k|, w_k = eta_k
        error_k / |J_d_k|; safe-zone rows keep +J_d, restricted ones -J_d."""
        memo = self.memo
        if memo is not None and memo.state is state:
            return memo
        buffer = self.buffers[1] if self.buffers[0] is self.current else self.buffers[0]
        self.memo = self.compiled.evaluate(state, buffer)
        return self.memo

    def box(self, q, scale=1.0):
        """C_j in the box (``joint_limit_box_into``), written into the preallocated bounds."""
        joint_limit_box_into(q, self.limits, scale, self.joint_gain, self.lb, self.box_rows)
        return self.lb, self.ub

    def resolve(self, q, scale, budget):
        """Solve again with the joint-velocity limits times ``scale`` (step_check); qdot or None.
        The rows are this step's VFIs again (a second-order correction tried before is undone).
        At most ``budget.cap()`` iterations, spent from the step budget."""
        lb, ub = self.box(q, scale)
        self.solver.update(u=self.w, l_box=lb, u_box=ub)
        self._solve_within(budget)
        return self.result()[0]

    def _solve_within(self, budget, solver=None, limit=None, retry=False):
        """One extra solve of this step (retry, re-solve) capped at ``budget.cap(retry)``
        iterations (and at ``limit``): the time left before the step's (retry) deadline."""
        solver = solver or self.solver
        s = solver.settings
        cap = budget.cap(retry)
        s.max_iter = max(min(cap, limit or cap), 1)
        t0 = budget.clock() if budget.clock is not None else None
        try:
            solver.solve()
        finally:
            s.max_iter = int(self.settings["max_iter"])
        info = solver.results.info
        budget.spend(int(info.iter), None if t0 is None else budget.clock() - t0, int(info.iter_ext), retry)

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
        self._solve_within(budget, limit=CORRECT_MAX_ITER)
        return self.result()[0]

    def new_qp(self):
        """A ProxSuite dense QP of this stack's size (``n`` variables, ``m`` rows, box), in the
        factorisation ``qp.backend`` names (``BACKENDS``)."""
        return proxsuite.proxqp.dense.QP(self.cell.n, 0, self.m, True, proxsuite.proxqp.dense.HessianType.Dense,
                                         BACKENDS[self.settings["backend"]])

    def update(self, H, g, rows, lb, ub):
        """Load this step's objective, rows and box into the QP (created on first use)."""
        self.current = rows
        self.W[:], self.w[:] = rows.W, rows.w
        self.H, self.g = H, g
        W, w = self.W, self.w
        if self.solver is None or self.fresh:
            self.fresh = False
            qp = self.new_qp()
            s = qp.settings
            s.eps_abs = self.settings["eps_abs"]
            s.eps_rel = 0.0
            s.eps_primal_inf = 1e-15
            s.eps_dual_inf = 1e-15
            s.max_iter = int(self.settings["max_iter"])
            s.max_iter_in = int(self.settings["max_iter_in"])
            s.default_rho = self.settings["rho"]
            s.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            s.verbose = False
            qp.init(H, g, None, None, W, self.lower, w, lb, ub, compute_preconditioner=False)
            self.solver = qp
        else:
            self.solver.update(H=H, g=g, C=W, u=w, l_box=lb, u_box=ub)

    def retry_solver(self, retry: Retry):
        """The QP ``retry`` runs in. ``"infeasible"``: the main QP again with ProxSuite's
        primal_infeasibility_solving (see the note at ``_SOLVED``), warm from its failed iterate
        (``Retry.close`` turns the setting off). ``"cold"``: a fresh QP with this step's problem
        and ProxSuite's defaults (proximal rho 1e-6, its preconditioner) instead of the failed warm
        start (see the note at ``_MAX_ITER``), from ``RETRY_GUESSES[retry.guess]``: the
        equality-constrained initial guess (the hard problems of a perturbed state: 16-36
        iterations) or no initial guess (a state of the manipulability study where the first one
        failed again and again while the arms held at the same q)."""
        if retry.kind == "infeasible":
            self.solver.settings.primal_infeasibility_solving = True
            return self.solver
        qp = self.new_qp()
        s = qp.settings
        s.eps_abs, s.eps_rel = self.settings["eps_abs"], 0.0
        s.eps_primal_inf = s.eps_dual_inf = 1e-15
        s.max_iter_in = int(self.settings["max_iter_in"])
        s.initial_guess = RETRY_GUESSES[retry.guess]
        s.verbose = False
        qp.init(self.H, self.g, None, None, self.W, self.lower, self.w, self.lb, self.ub,
                compute_preconditioner=True)
        return qp

    def run_retry(self, retry: Retry, budget):
        """Run ``retry`` up to the step's retry deadline: (qdot, status, done); not ``done``: it
        stopped at the deadline and may go on (``RETRY_MAX_ITER`` outer iterations in all). A
        solution is checked against this step's rows and box like every other."""
        solver = retry.solver
        if solver is None:
            solver = retry.solver = self.retry_solver(retry)
        elif retry.kind == "cold":
            solver.update(H=self.H, g=self.g)      # this step's objective; rows and box: the same q
        self._solve_within(budget, solver, limit=RETRY_MAX_ITER - retry.outer, retry=True)
        info = solver.results.info
        retry.outer += int(info.iter_ext)
        retry.steps += 1
        solver.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        qdot, status, _ = self.result(solver)
        if status == "solved":
            return qdot, status, True
        return None, status, not (info.status == _MAX_ITER and retry.outer < RETRY_MAX_ITER)

    def result(self, solver=None):
        """(qdot, status, iterations); checks the solution against W qdot <= w and the box."""
        res = (solver or self.solver).results
        info = res.info
        iters = int(info.iter)
        status = info.status
        if status != _SOLVED[0] and status != _SOLVED[1]:
            return None, f"QP not solved ({status.name})", iters
        x = res.x
        viol = max_violation(self.A, x, self.b)         # rows W, I, -I against w, ub, -lb
        if not viol <= self.tol:                         # also catches NaN
            if not np.all(np.isfinite(x)):
                return None, "QP returned non-finite velocities", iters
            return None, f"QP solution violates its constraints by {viol:.2e}", iters
        return x.copy(), "solved", iters


def margin_names(controller: Controller) -> list[str]:
    """Union of every mode's constraint names, in stack order (fixed first, then orbital): the
    order of /controller/margins."""
    names = []
    for mode in MODES:
        for c in controller.stacks[mode]:
            if c.name not in names:
                names.append(c.name)
    return names
