"""ControlLoop: what the controller does between two control steps, ROS-free.

One plain object, driven by whoever owns the clock: the composed control host's loop thread
(``ros/control_host.py``: backends read -> ``tick`` -> backends commanded, every period T), the
``vfi_controller`` node of the distributed layout (joint states and commands over topics), or a
test. It owns the ``Controller`` (built at the first joint states of both arms) and decides, at
every tick, one of:

* a **step**: both arms' set-points of one coordinated step (position = q + T' qdot, velocity
  qdot; T' is the time since the previous planned step, between T and ``max_step``);
* a **hold**: zero velocity and no position (stop where you are), with its reason;
* a **resend** of the last step's set-points (an arm did not report them after ``step_timeout``);
* nothing (lockstep wait: an arm has not reported the last step yet; or a hold repeated
  not yet due).

Lockstep: the next step is planned only once both arms have reported joint states stamped at
or after the last command and at its set-points, so every coordinated step is executed in full
by both arms (the orbital-manipulation constraints need both RCMs to move together). A step a
hold interrupted is finished first when the arms return.

Holds and their reasons (``Tick.status``; ``Tick.key`` names the kind, for logging once per
change): ``waiting`` (no joint states of an arm yet), ``rejected`` (an arm's joint state was
refused: NaN, wrong length, outside the joint limits; until the arm's next good one), ``stale``
(joint states older than ``state_timeout``), ``hold`` (hold requested; ``resume`` releases it),
``finishing`` (finishing an interrupted step), ``command`` (an arm refused or failed its
command: ``command_failed``), ``solver`` (the QP or the step check refused the
step; a held ``StepResult`` with status ``step overrun`` from the controller's own budget is a
``overrun``), ``overrun`` (the step took longer than ``step_deadline`` of wall-clock time: its
result is dropped, the arms hold this cycle, the next cycle plans again from the measured
state), ``error`` (the controller raised). Mode switches (``request_mode``) are applied at the
next step boundary (both arms at their set-points: ``Controller.set_mode`` re-registers the RCMs
there), reported in ``Tick.registered``.

Times: ``now`` is a monotonic clock in seconds (receipt of joint states, staleness, the step
period), ``stamp_ns`` the clock that stamps commands and joint states (ROS time in the nodes;
the host uses the same system clock for both). The wall-clock time of each ``Controller.step``
is measured with ``timer`` (``time.perf_counter``; injectable for tests).
"""

from __future__ import annotations

import math
import time
import traceback

import numpy as np

from orbital_manipulation.core.compiled import kernel
from orbital_manipulation.core.controller import MODES, Controller, StartupError
from orbital_manipulation.core.tick import Command, Tick

MAX_STEP_PERIOD = 0.01     # s: the longest step integrated at once (= the arms' default command_timeout)
SETPOINT_TOL = 1e-9        # rad: an arm "at its set-point"
LIMIT_TOL = 1e-9           # rad: a joint state this far outside a joint limit is still accepted


@kernel
def first_outside(q, lower, upper):
    """Index of the first entry of ``q`` below ``lower`` or above ``upper`` (-1: none)."""
    for j in range(q.shape[0]):
        if q[j] < lower[j] or q[j] > upper[j]:
            return j
    return -1


@kernel
def off_setpoint(q, q_des, tol):
    """max |q - q_des| >= tol (an arm not at its set-point)."""
    for j in range(q.shape[0]):
        if abs(q[j] - q_des[j]) >= tol:
            return True
    return False


OVERRUN_STATUS = "step overrun"


class ControlLoop:
    """Lockstep, holds, stale/rejected inputs, resends, mode switches and overruns (see module)."""

    def __init__(self, cell, params: dict, *, state_timeout: float, step_timeout: float,
                 step_deadline: float | None = None, hold_repeat: float = 0.1, timer=time.perf_counter,
                 stamp_clock=time.time_ns):
        self.cell = cell
        self.params = params
        self.period = 1.0 / params["rate_hz"]
        self.max_step = max(self.period, MAX_STEP_PERIOD)
        self.state_timeout = float(state_timeout)
        self.step_timeout = float(step_timeout)
        # wall-clock time a step may take before its result is dropped (default: one period)
        self.step_deadline = self.period if step_deadline is None else float(step_deadline)
        self.hold_repeat = float(hold_repeat)   # a hold for the same reason is re-sent at most this often
        self.timer = timer
        self.stamp_clock = stamp_clock     # stamps a command when it is issued (after the step)
        self.names = [list(cell.joint_names[s]) for s in cell.slices]
        self._limits = [(cell.lower[s] - LIMIT_TOL, cell.upper[s] + LIMIT_TOL) for s in cell.slices]
        self.controller: Controller | None = None
        self.q = [None, None]
        self.q_time = [None, None]
        self.q_stamp = [0, 0]
        self.rejected = [None, None]    # why the arm's last joint state was refused (until a good one)
        self.target = None
        self.target_stamp = None
        self._used_stamp = None
        self.target_uses = []
        self.hold_target = None
        self.hold_requested = False
        self.pending_mode = None
        self.sent_ns = None
        self.sent_q = None
        self.sent_qdot = None
        self.sent_time = -np.inf
        self.unfinished = None
        self.hold_reason = None
        self.last_plan = None
        self.step_period = self.period
        self.steps = 0
        self.lockstep_waits = 0
        self.resends = 0
        self.overruns = 0
        self.step_time = 0.0            # wall-clock time of the last Controller.step (s)
        self.max_step_time = 0.0        # the longest so far
        self.last_result = None
        self.last_target = None
        self.last_tick: Tick | None = None
        self._ticks = []

    def warm_up(self) -> None:
        """Build and step a throwaway controller at the cell's ``q0``, so that the first tick (which
        builds the real one) does not pay the one-time costs inside the loop: the compiled kernels
        loaded or compiled, Pinocchio's and ProxSuite's first calls (docs/reference/control_host.md). A
        configuration that fails here fails its start-up check at the first tick, naming the
        constraint: nothing is raised or kept."""
        try:
            q = self.cell.q0
            Controller(self.cell, self.params, q=q).step(q, self.cell.tips(q)[0][0])
        except Exception:  # noqa: BLE001 - the first tick checks (and reports) the configuration
            pass

    # ------------------------------------------------------------ inputs
    def joint_state(self, i: int, q, stamp_ns: int, now: float) -> str | None:
        """The newest joint positions of arm ``i`` (ordered as the cell's joint names), measured at
        ``stamp_ns``, received at ``now``. Returns None, or why they were refused (then the arms
        hold until this arm's next good joint state)."""
        q = np.asarray(q, float)
        reason = None
        if q.shape != (len(self.names[i]),):
            reason = f"expected {len(self.names[i])} positions, got {q.size}"
        elif not math.isfinite(q.sum()):     # NaN and inf propagate into the sum
            reason = "positions are not finite"
        else:
            lower, upper = self._limits[i]
            j = first_outside(q, lower, upper)
            if j >= 0:      # never act on a configuration outside the joint limits
                reason = (f"{self.names[i][j]} = {q[j]:.4f} rad outside its joint limits "
                          f"[{lower[j] + LIMIT_TOL:.4f}, {upper[j] - LIMIT_TOL:.4f}]")
        if reason is not None:
            self.reject_state(i, reason)
            return reason
        self.q[i], self.q_time[i], self.q_stamp[i] = q, now, int(stamp_ns)
        self.rejected[i] = None
        return None

    def reject_state(self, i: int, reason: str) -> None:
        """Arm ``i``'s joint state (or its backend read) failed: hold, naming the arm, until a good one."""
        self.rejected[i] = reason

    def set_target(self, p, stamp_ns: int | None = None) -> str | None:
        """The desired needle tip (world), stamped ``stamp_ns`` (the device sample's stamp, which
        the haptic bridge copies); returns why it was refused (the previous one is kept)."""
        p = np.asarray(p, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            return "target is not a finite 3-vector"
        self.target = p
        self.target_stamp = stamp_ns
        return None

    def take_target_uses(self) -> list:
        """[[target stamp, stamp of the first command planned with it], ...] since the last call:
        the device-to-arm-command latency, both stamps on the same clock."""
        uses, self.target_uses = self.target_uses, []
        return uses

    def request_mode(self, mode: str) -> tuple[bool, str]:
        """Switch to ``mode`` at the next step boundary (both arms at their set-points)."""
        if mode not in MODES:
            return False, f"unknown mode {mode!r} (expected one of {MODES})"
        if self.controller is None or self.current_q() is None:
            return False, "no joint states yet"
        self.pending_mode = mode
        return True, f"mode {mode} from the next control step"

    def command_failed(self, i: int, reason: str, now: float, stamp_ns: int | None = None) -> Tick:
        """Arm ``i`` refused or failed this tick's command: both arms hold in the same cycle (the
        caller sends the returned hold to both), naming the arm; the step the other arm may have
        made is finished when the arms are back (as after any hold)."""
        t = self._hold(f"{self.cell.names[i]} command failed: {reason}", "command", now, stamp_ns)
        self.last_tick = t
        return t

    def hold(self) -> None:
        self.hold_requested = True

    def resume(self) -> bool:
        """Release a requested hold; True if there was one."""
        was, self.hold_requested = self.hold_requested, False
        return was

    def reregister(self, q) -> None:
        """A real arm restarted at its measured joints (a driver guard's resume): register the RCMs
        at the full ``q`` and run the start-up check there (``StartupError`` if a constraint fails: a
        fault can leave the arms where no plan put them); the step a hold interrupted is dropped
        (it was planned before the hold). Both layouts call it (ros/host_drivers.py, vfi_controller)."""
        q = np.asarray(q, float)
        self.controller.register(q)
        self.controller.check_start(q)
        self.unfinished = None

    # ------------------------------------------------------------ state
    def current_q(self):
        if self.q[0] is None or self.q[1] is None:
            return None
        return np.concatenate(self.q)

    @property
    def mode(self) -> str:
        return self.controller.mode if self.controller is not None else self.params["mode"]

    def arms_done(self) -> bool:
        """Both arms reported joint states stamped at or after the last command, at its set-points."""
        if self.sent_ns is None:
            return True
        if min(self.q_stamp) < self.sent_ns:
            return False
        return self.sent_q is None or not any(off_setpoint(q, qd, SETPOINT_TOL) for q, qd in zip(self.q, self.sent_q))

    def ready(self, now: float) -> bool:
        """A step may be planned now (event-driven callers: both arms made the last one, at most every T)."""
        return (self.controller is not None and self.sent_ns is not None and self.arms_done()
                and self.last_plan is not None and now - self.last_plan >= self.period)

    def rate(self) -> float:
        """Steps and holds sent per second over the last second."""
        t = self._ticks
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0

    def status(self, t: Tick | None = None) -> dict:
        """The controller status (JSON-able): mode, ok, status, held, rate, counters, step times;
        ``t``: the tick to report (default: the last one that was not a lockstep wait)."""
        t = t or self.last_tick
        ok = bool(t.ok) if t else False
        text = t.status if t else "waiting for joint states"
        st = {"mode": self.mode, "ok": ok, "status": text, "held": None if ok else text,
              "rate_hz": round(self.rate(), 1), "steps": self.steps, "lockstep_waits": self.lockstep_waits,
              "resends": self.resends, "overruns": self.overruns,
              "step_period_ms": round(1e3 * self.step_period, 3),
              "step_time_us": round(1e6 * self.step_time, 1), "max_step_us": round(1e6 * self.max_step_time, 1)}
        if self.controller is not None:   # the step budget's counters (docs/reference/reach.md)
            stats = self.controller.stats
            st.update(retries=stats.retries, retries_solved=stats.retries_solved,
                      budget_overruns=stats.overruns, max_extra_iterations=stats.max_extra_iterations)
        res = self.last_result
        if res is not None:
            worst = min(res.margins.items(), key=lambda kv: kv[1]) if res.margins else (None, None)
            st.update(solve_time_us=round(1e6 * res.solve_time, 1), iterations=res.iterations, rows=res.rows,
                      target=[float(v) for v in self.last_target], worst=[worst[0], worst[1]])
        return st

    # ------------------------------------------------------------ the tick
    def _reg_stamp(self, stamp_ns) -> int:
        """The registration's stamp: before any command planned from it (a bag replay registers
        at the last sample at or before it)."""
        return int(stamp_ns) - 1 if stamp_ns is not None else int(self.stamp_clock())

    def tick(self, now: float, stamp_ns: int | None = None) -> Tick:
        """One control cycle at monotonic time ``now``; its command is stamped ``stamp_ns``, by
        default ``stamp_clock()`` when it is issued (after the step).

        Raises ``StartupError`` when the controller is built at configurations outside the safe set.
        """
        self._registration_stamp = None
        t = self._tick(now, stamp_ns)
        if t.registered:
            t.registration_stamp_ns = self._registration_stamp
        if not t.waited:
            self.last_tick = t
        return t

    def _tick(self, now: float, stamp_ns: int | None) -> Tick:
        missing = [a for a, tq in zip(self.cell.names, self.q_time) if tq is None]
        bad = [(a, r) for a, r in zip(self.cell.names, self.rejected) if r is not None]
        if missing and not bad:
            return Tick(None, False, f"waiting for joint states of {missing}", "waiting")
        registered = None
        if self.controller is None and not missing:
            q = np.concatenate(self.q)
            try:
                # the loop's timer arms the step budget's time limit (step_budget.time_fraction T)
                self.controller = Controller(self.cell, self.params, q=q, clock=self.timer)  # StartupError propagates
            except ValueError as exc:    # a shaft misses the eye sphere: a tip is outside the eye
                raise StartupError("C_tr" if self.params["mode"] == "fixed" else "C'_tr", str(exc)) from exc
            self.hold_target = self.cell.tips(q)[0][0]
            registered = self.controller.mode
            self._registration_stamp = self._reg_stamp(stamp_ns)
        stale = [a for a, tq in zip(self.cell.names, self.q_time) if tq is not None and now - tq > self.state_timeout]
        if not (stale or bad or missing or self.hold_requested) and not self.arms_done():
            self.lockstep_waits += 1
            return Tick(self._resend(now), True, "lockstep wait", None, waited=True)
        self._ticks.append(now)
        if now - self._ticks[0] > 1.0:
            cut = 0
            while now - self._ticks[cut] > 1.0:
                cut += 1
            del self._ticks[:cut]
        if bad:
            return self._hold("; ".join(f"rejected {a} joint state: {r}" for a, r in bad), "rejected", now, stamp_ns)
        if missing:
            return self._hold(f"waiting for joint states of {missing}", "waiting", now, stamp_ns)
        if stale:
            return self._hold(f"stale joint states of {stale} (older than {1e3 * self.state_timeout:.0f} ms)",
                              "stale", now, stamp_ns, registered)
        if self.hold_requested:
            return self._hold("hold requested (controller/resume releases it)", "hold", now, stamp_ns, registered)
        q = np.concatenate(self.q)
        cmd = self._finish_interrupted_step(stamp_ns, now)
        if cmd is not None:
            return Tick(cmd, False, "finishing the coordinated step a hold interrupted", "finishing")
        if self.pending_mode is not None:
            mode, self.pending_mode = self.pending_mode, None
            if mode != self.controller.mode:
                self.controller.set_mode(mode, q)
                registered = mode
                self._registration_stamp = self._reg_stamp(stamp_ns)
        target = self.target if self.target is not None else self.hold_target
        elapsed = self.period if self.last_plan is None else now - self.last_plan
        self.step_period = min(max(elapsed, self.period), self.max_step)
        self.controller.period = self.step_period   # the step check verifies q + T qdot at this T
        self.last_plan = now
        t0 = self.timer()
        try:
            result = self.controller.step(q, target)
        except Exception as exc:  # a bug in the core must not leave the arms moving: hold, say why
            t = self._hold(f"controller error: {type(exc).__name__}: {exc}", "error", now, stamp_ns, registered)
            t.traceback = traceback.format_exc()
            return t
        finally:
            self.step_time = self.timer() - t0
            self.max_step_time = max(self.max_step_time, self.step_time)
        self.steps += 1
        self.last_result, self.last_target = result, target
        if not result.ok:
            overrun = str(result.status).startswith(OVERRUN_STATUS)
            self.overruns += overrun
            t = self._hold(str(result.status) if overrun else f"solver: {result.status}",
                           "overrun" if overrun else "solver", now, stamp_ns, registered)
            t.result = result
            return t
        if self.step_time > self.step_deadline:
            self.overruns += 1
            t = self._hold(f"{OVERRUN_STATUS}: the step took {1e6 * self.step_time:.0f} us (deadline "
                           f"{1e6 * self.step_deadline:.0f} us); holding this cycle", "overrun", now, stamp_ns,
                           registered)
            t.result = result
            return t
        q_des = q + self.step_period * result.qdot
        cmd = self._send([q_des[sl] for sl in self.cell.slices], [result.qdot[sl] for sl in self.cell.slices],
                         stamp_ns, now, "step")
        if self.target_stamp is not None and self.target_stamp != self._used_stamp and self.target is target:
            self._used_stamp = self.target_stamp
            if len(self.target_uses) < 1000:
                self.target_uses.append([int(self.target_stamp), int(cmd.stamp_ns)])
        if self.target is not None:
            return Tick(cmd, True, "solved", None, result, registered, q if registered else None)
        return Tick(cmd, True, "solved (holding the start tip: no servo_cp yet)", "no target", result, registered,
                    q if registered else None)

    # ------------------------------------------------------------ helpers
    def _send(self, q_des, qdot, stamp_ns, now, kind) -> Command:
        stamp_ns = int(self.stamp_clock() if stamp_ns is None else stamp_ns)
        q_des = [np.asarray(v, float) for v in q_des]
        qdot = [np.asarray(v, float) for v in qdot]
        if kind == "resend":
            self.resends += 1
        else:
            self.sent_ns = stamp_ns
        self.sent_time = now
        self.sent_q, self.sent_qdot = q_des, qdot
        return Command(kind, q_des, qdot, stamp_ns if kind != "resend" else self.sent_ns)

    def _hold(self, reason, key, now, stamp_ns, registered=None) -> Tick:
        """Both arms stop where they are: zero velocity and no position set-point (a position would
        send an arm back to its last measured joint state, which may be older than where it is)."""
        q = self.current_q() if registered else None
        if self.sent_q is None and reason == self.hold_reason and now - self.sent_time < self.hold_repeat:
            # already holding for this reason: repeat at most every hold_repeat s, so an arm that
            # lags does not find its queue of commands flooded with holds and lose the last step
            return Tick(None, False, reason, key, registered=registered, registration_q=q)
        if self.sent_q is not None:       # a coordinated step was under way: finish it before the next
            self.unfinished = self.sent_q
        stamp_ns = int(self.stamp_clock() if stamp_ns is None else stamp_ns)
        self.sent_ns, self.sent_q, self.sent_qdot, self.sent_time = stamp_ns, None, None, now
        self.hold_reason = reason
        cmd = Command("hold", None, [np.zeros(len(n)) for n in self.names], stamp_ns)
        return Tick(cmd, False, reason, key, registered=registered, registration_q=q)

    def _resend(self, now) -> Command | None:
        """Lockstep: the last step's set-points again (absolute positions: repeating them is
        harmless) when an arm has reported joint states after the command but not its set-point
        for ``step_timeout``, until it does or its joint states go stale."""
        if self.sent_q is not None and min(self.q_stamp) >= self.sent_ns and now - self.sent_time > self.step_timeout:
            return self._send(self.sent_q, self.sent_qdot, self.sent_ns, now, "resend")
        return None

    def resend_distance(self) -> dict:
        """Per arm, the largest joint distance from the last step's set-points (rad)."""
        if self.sent_q is None:
            return {}
        return {a: float(np.max(np.abs(q - qd))) for a, q, qd in zip(self.cell.names, self.q, self.sent_q)}

    def _finish_interrupted_step(self, stamp_ns, now) -> Command | None:
        """After a hold: if the arms stand between the set-points a hold interrupted and where they
        were (each arm at most one step from them), send those set-points again so both halves of
        that step are made (the next plan waits for them)."""
        pending, self.unfinished = self.unfinished, None
        if pending is None:
            return None
        if all(np.max(np.abs(qa - qd)) < SETPOINT_TOL for qa, qd in zip(self.q, pending)):
            return None
        reach = [np.all(np.abs(qa - qd) <= self.cell.velocity_limit[sl] * self.max_step + 1e-9)
                 for qa, qd, sl in zip(self.q, pending, self.cell.slices)]
        if not all(reach):   # an arm is elsewhere (e.g. restarted): plan from where the arms are
            return None
        return self._send(pending, [np.zeros(len(n)) for n in self.names], stamp_ns, now, "finish")
