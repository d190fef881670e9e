"""The ProxSuite side of the controller: the dense QP of a constraint stack (``StackQP``), its
settings and the retry of a failed solve (``Retry``). The numerics behind each setting:
docs/reference/reach.md sections 2-3 and docs/notebook/proxsuite.md.

Every ``StackQP`` and ``Retry`` is registered in ``_LIVE`` (weakly) and ``release_all`` drops their
ProxSuite objects at interpreter exit (``atexit``): one still referenced then, e.g. by a daemon
thread's controller, would outlive nanobind ("nanobind: leaked N instances" on stderr).
"""

from __future__ import annotations

import atexit
import weakref

import numpy as np

from orbital_manipulation.core.cell import ARM_BLOCK
from orbital_manipulation.core.constraints import CompiledStack
from orbital_manipulation.core.objective import joint_limit_box_into, max_violation, same_vector
from orbital_manipulation.core.qp_solver import import_proxsuite
from orbital_manipulation.core.step_check import OVERRUN

proxsuite = import_proxsuite()     # the build OM_PROXSUITE_BUILD names (default: ProxSuite's own choice)

# no ProxSuite equilibration (rows normalised here) and proximal rho 1e-7: docs/notebook/proxsuite.md
#: statuses accepted (then checked independently, ``StackQP.result``); CLOSEST_PRIMAL_FEASIBLE is what
#: a retry of a spurious PRIMAL_INFEASIBLE ends with (docs/notebook/proxsuite.md)
SOLVED = (proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED,
           proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
INFEASIBLE = proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE     # retried: ``Retry`` kind "infeasible"
MAX_ITER_REACHED = proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED     # retried: ``Retry`` kind "cold"
#: ``controller.qp.backend`` -> ProxSuite's dense factorisation; PrimalDualLDLT (the KKT system) keeps
#: its conditioning as mu falls, PrimalLDLT does not (docs/reference/reach.md sec. 3, docs/notebook/proxsuite.md)
BACKENDS = {"primal_dual_ldlt": proxsuite.proxqp.dense.DenseBackend.PrimalDualLDLT,
            "primal_ldlt": proxsuite.proxqp.dense.DenseBackend.PrimalLDLT,
            "automatic": proxsuite.proxqp.dense.DenseBackend.Automatic}
RETRY_MAX_ITER = 100     # the spurious cases converge in ~30 iterations
#: the cold retry's starting points, tried in this order (``StackQP.retry_solver``)
RETRY_GUESSES = (proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS,
                 proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS)
RESOLVE_MAX_ITER = 300   # one re-solve of the step check (measured up to 204 iterations)
#: s per outer iteration of a retry until one is measured (``StepBudget.retry_iteration_time``):
#: a cold outer iteration runs about ten inner ones (docs/notebook/proxsuite.md)
RETRY_ITERATION_TIME = 100e-6
#: one second-order correction of the step check: the ones that solve take 4-5 iterations, a low cap
#: leaves the step check the time for its shrunk boxes (docs/notebook/proxsuite.md)
CORRECT_MAX_ITER = 10

_LIVE = weakref.WeakSet()      # every StackQP and Retry: their ProxSuite objects are dropped at exit
_CLOSED = [False]


@atexit.register
def release_all() -> None:
    """Drop every live ProxSuite object (interpreter exit); a QP asked for afterwards is refused."""
    _CLOSED[0] = True
    for holder in list(_LIVE):
        holder.release()




class Retry:
    """The retry of a failed main solve (docs/notebook/proxsuite.md, docs/reference/reach.md sec. 2), which may
    span steps: each step runs it up to the step's retry deadline (``StepBudget.retry_deadline``,
    ``step_budget.retry_fraction`` T); one that has not converged by then holds the step
    (``step overrun``) and goes on in the next one, warm from its own iterate, if that step is at
    the same q in the same mode (the arms held still: the same rows and box; the objective is
    that step's). ``RETRY_MAX_ITER`` outer iterations over all its steps, then it has failed.

    ``kind``: ``"infeasible"`` (the main QP again, with ProxSuite's primal_infeasibility_solving)
    or ``"cold"`` (a fresh QP with ProxSuite's defaults from ``RETRY_GUESSES[guess]``); its
    ``solver`` is made when it first runs (``StackQP.run_retry``), so a step whose time is
    spent only notes it, and the next step begins it."""

    __slots__ = ("q", "mode", "qp", "kind", "solver", "guess", "outer", "steps", "__weakref__")

    def __init__(self, q, mode: str, qp: "StackQP", kind: str, guess: int = 0):
        self.q, self.mode, self.qp, self.kind, self.guess = q.copy(), mode, qp, kind, guess
        self.solver = None
        self.outer = 0          # ProxSuite outer iterations spent, over all its steps
        self.steps = 0          # steps it ran in
        _LIVE.add(self)

    def resumes_at(self, q, mode: str, qp: "StackQP") -> bool:
        """True if a step at ``q`` in ``mode`` (bound to ``qp``) meets this retry's problem."""
        return mode == self.mode and qp is self.qp and same_vector(self.q, q)

    def close(self) -> None:
        """The main QP's settings back (an infeasible-kind retry changed them)."""
        if self.kind == "infeasible" and self.solver is not None:
            self.solver.settings.primal_infeasibility_solving = False

    def release(self) -> None:
        self.solver = None


class Retries:
    """A controller's retries of failed main solves: the one under way (``pending``: it goes on in
    the next step at the same q) and the ``RETRY_GUESSES`` index the next cold one begins with."""

    def __init__(self):
        self.pending: Retry | None = None
        self.start = 0

    def drop(self) -> None:
        if self.pending is not None:
            self.pending.close()
            self.pending = None

    def run(self, qp: "StackQP", q, mode: str, failure, budget):
        """The retry of a failed main solve (``Retry``): begun here (``failure``: the main solve's
        ProxSuite status) or gone on with (``failure``: the pending Retry). Returns (qdot, status,
        retry solves run in this step): ``"solved"``, a ``step overrun`` (not converged by the retry
        deadline: it goes on in the next step at this q), or why it failed (then the next cold retry
        begins with the other starting point; offline, without a deadline, it is tried at once)."""
        tried = 0
        while True:
            retry = self.pending
            if retry is None:
                retry = self.pending = Retry(q, mode, qp, "infeasible", 0) if failure == INFEASIBLE else \
                    Retry(q, mode, qp, "cold", self.start)
            if not budget.available(retry=True):
                return None, f"{OVERRUN}: {budget.overrun} (the retry goes on next step)", tried
            qdot, status, done = qp.run_retry(retry, budget)
            tried += 1
            if not done:
                return None, (f"{OVERRUN}: the retry did not converge by the step's deadline "
                              "(it goes on next step)"), tried
            self.drop()
            if retry.kind == "infeasible":
                return qdot, status, tried
            if status == "solved":
                self.start = 0
                qp.fresh = True    # the main QP's warm start is its failed iterate: start the next one cold
                return qdot, status, tried
            # a failed cold retry: the next one begins from the other starting point, in this step
            # while the budget allows (each starting point once); a later step at this q begins
            # with the one after this step's first
            if tried == 1:
                first = retry.guess
            self.start = (retry.guess + 1) % len(RETRY_GUESSES)
            if tried == len(RETRY_GUESSES) or not budget.available(retry=True):
                self.start = (first + 1) % len(RETRY_GUESSES)
                return None, status, tried
            failure = MAX_ITER_REACHED


class StackQP:
    """A constraint stack bound to its ProxSuite dense QP, updated in place and warm-started.

    ``rows(state)`` evaluates the whole stack in one compiled call (``constraints.CompiledStack``)
    into one of two preallocated ``StackRows``: the one loaded into the QP this step
    (``current``) and a scratch one for the step check's evaluations at q + T qdot, the last of
    which is the next step's (kept as ``memo``).
    """

    def __init__(self, ctl, stack, state):
        """``ctl``: the ``Controller`` (its cell, gains and ``params["qp"]``)."""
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
        _LIVE.add(self)

    def release(self) -> None:
        """Drop the ProxSuite object (``release_all``); a later solve is refused (``new_qp``)."""
        self.solver = None

    def rows(self, state):
        """Every VFI row at ``state`` (docs/reference/math.md section 2): W_k = +-J_d_k / |J_d_k|, w_k = eta_k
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
        factorisation ``qp.backend`` names (``BACKENDS``). Refused once ``release_all`` ran."""
        if _CLOSED[0]:
            raise RuntimeError("ProxSuite's solvers were released: the interpreter is exiting")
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
        primal_infeasibility_solving (docs/notebook/proxsuite.md), warm from its failed iterate
        (``Retry.close`` turns the setting off). ``"cold"``: a fresh QP with this step's problem
        and ProxSuite's defaults (proximal rho 1e-6, its preconditioner) instead of the failed warm
        start (docs/notebook/proxsuite.md), from ``RETRY_GUESSES[retry.guess]``: the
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
        return None, status, not (info.status == MAX_ITER_REACHED and retry.outer < RETRY_MAX_ITER)

    def result(self, solver=None):
        """(qdot, status, iterations); checks the solution against W qdot <= w and the box."""
        res = (solver or self.solver).results
        info = res.info
        iters = int(info.iter)
        status = info.status
        if status != SOLVED[0] and status != SOLVED[1]:
            return None, f"QP not solved ({status.name})", iters
        x = res.x
        viol = max_violation(self.A, x, self.b)         # rows W, I, -I against w, ub, -lb
        if not viol <= self.tol:                         # also catches NaN
            if not np.all(np.isfinite(x)):
                return None, "QP returned non-finite velocities", iters
            return None, f"QP solution violates its constraints by {viol:.2e}", iters
        return x.copy(), "solved", iters

