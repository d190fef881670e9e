"""The safety between the controller's planned set-points and a real arm driver (ROS-free).

A real driver (ros2_control's JointGroupPositionController, the SmartArm Stack, DENSO b-CAP slave
mode) executes one position set-point per driver ``period`` and checks nothing: no NaN check, no
step bound, no command timeout (docs/notebook/drivers.md). One ``DriverGuard`` per arm does every
check on our side:

* ``on_state(t, q)``: a measured state; a non-finite one or one of the wrong length is no state.
* ``on_plan(t, q_planned, q_from=None)``: the controller's newest planned set-point (every T).
  The joint reference r starts at the measured state and advances by each planned step
  ``q_planned - q_from`` (``q_from`` default: r, i.e. the controller planned from ``reference``),
  each step scaled down (direction kept) to ``velocity_limit`` x its time and clamped to the limits.
* ``due(t, slack)``: called by the sender once per driver period: exactly one set-point, r (or the hold
  set-point while holding; the first after a start or resume is the measured state it began at),
  clamped to [lower, upper] and to ``velocity_limit x period`` from the previous one sent
  (direction kept; counted in ``limited``). Never a NaN, never a wrong length.

Tracking. The arm follows the sent stream with a servo lag of a few periods, so the measured state
is compared with the *tube* of the reference over the expected lag: per joint the interval spanned
by the set-points sent in the last ``lag_periods + 1`` periods and the current reference. Its
distance from the measured state is the tracking error; a lag of up to ``lag_periods`` at any speed
(up to the velocity limits) stays inside the tube, with no tolerance spent on it. Widening the
tolerance by ``velocity_limit x lag x period`` instead would make the tolerance 5-10 times larger
at the arms' velocity limits, and a freeze would be caught that much later. The price of the tube:
a freeze is seen once the reference of ``lag_periods + 1`` periods ago departed by the tolerance.
Comparing with r, not with the last set-point: a controller that plans from the measured state of a
frozen arm sends set-points one small step from it, while r departs (docs/reference/drivers.md).

Holds (both arms hold together: ``pair`` in one process; across processes a ``RemotePartner``
fed by the other arm's status topic):

============  ==========================  ====================================================
fault         hold set-point              resumes
============  ==========================  ====================================================
stale state   the last set-point sent     on its own, once fresh finite states have arrived
              (no fresh finite state for  for ``settle`` s and the arm stands within the
              ``state_timeout``)          tolerance of the hold (else -> a tracking fault)
tracking      the measured state (an arm  only by ``resume(t)`` with a fresh state: an arm that
              that starts following again reports its state but stopped following is a
              does not jump)              driver problem (a DENSO out of slave mode) the
                                          operator must see and clear at the driver first
partner       the last set-point sent     when the other arm's fault clears
driver error  the last set-point sent     never (``fault``: e.g. the driver's limits are narrower)
unsafe        the measured state          only by ``resume(t)``, and again only where the arms'
                                          measured configuration passes the controller's
                                          start-up check (``unsafe``: a resume after a fault
                                          found the two arms where no plan put them)
============  ==========================  ====================================================

A hold drops the plan: nothing planned before it is ever sent. A resume restarts r at the measured
state and sets ``needs_reregistration``: the host re-registers the RCMs at the measured joints,
then calls ``acknowledge_registration()``.

Threads: the state, the plan and the sender may come from three threads; one lock per guard.
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np

FOLLOWING, HOLDING, WAITING = "following", "holding", "waiting"
STALE, TRACKING, PARTNER, DRIVER_ERROR = "stale state", "tracking fault", "partner", "driver error"
UNSAFE = "unsafe configuration"


#: a step over its bound by less than this (relative) is the QP's round-off: still scaled, not counted
COUNT_ABOVE = 1e-6


def step_bounded(q, previous, bound):
    """``q`` moved back towards ``previous`` so that |q - previous| <= bound on every joint
    (the whole step scaled, direction kept). Returns (q, limited)."""
    d = q - previous
    ratio = float(np.max(np.abs(d) / bound))
    if ratio <= 1.0:
        return q, False
    return previous + d / ratio, ratio > 1.0 + COUNT_ABOVE


def segment_samples(setpoints, per_segment: int):
    """What a position driver executes: linear interpolation in joint space between consecutive
    set-points, ``per_segment`` samples per segment (the last set-point included)."""
    sp = np.asarray(setpoints, float)
    s = np.arange(per_segment) / per_segment
    seg = sp[:-1, None, :] + s[None, :, None] * (sp[1:] - sp[:-1])[:, None, :]
    return np.vstack([seg.reshape(-1, sp.shape[1]), sp[-1:]])


def check_segments(cell, params, setpoints, modes, per_segment: int = 16, **kwargs):
    """``core.safety_check.check_trajectory`` along the period-long segments between the set-points
    (both arms, N x n), not only at the set-points. ``modes``: one, or one per set-point."""
    from orbital_manipulation.core.safety_check import check_trajectory

    q = segment_samples(setpoints, per_segment)
    if not isinstance(modes, str):
        modes = list(np.repeat(list(modes)[:-1], per_segment)) + [list(modes)[-1]]
    return check_trajectory(cell, params, q, modes, **kwargs)


class DriverGuard:
    """The checks between one arm's planned set-points and its driver (see the module docstring)."""

    def __init__(self, lower, upper, velocity_limit, period: float, state_timeout: float,
                 tracking_tolerance: float, tracking_timeout: float, name: str = "arm", source: str = "",
                 plan_period: float = 0.001, lag_periods: int = 3, settle: float | None = None):
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.velocity_limit = np.asarray(velocity_limit, float)
        self.n = self.lower.size
        for label, a in (("upper", self.upper), ("velocity_limit", self.velocity_limit)):
            if a.shape != (self.n,):
                raise ValueError(f"{label} has {a.size} values, expected {self.n}")
        self.period, self.state_timeout = float(period), float(state_timeout)
        self.tracking_tolerance, self.tracking_timeout = float(tracking_tolerance), float(tracking_timeout)
        self.name, self.source = name, source or "its state topic"
        self.plan_period, self.lag_periods = float(plan_period), int(lag_periods)
        self.settle = self.state_timeout if settle is None else float(settle)
        self.step_bound = self.velocity_limit * self.period
        self.partners: list[DriverGuard] = []
        self._lock = threading.RLock()
        self.q_meas = None           # last fresh finite state, its time
        self.t_meas = -math.inf
        self.ref = None              # the joint reference r (None before the first state)
        self._start = None           # the measured state r restarted at, until it is sent
        self._dead = False           # a driver error before anything was sent: never send
        self.last_sent = None
        self._next_due = -math.inf
        self._t_plan = None          # time of the last plan taken into r
        self._sent_history = deque(maxlen=self.lag_periods + 2)
        self._over_since = None      # first state whose tracking error exceeded the tolerance
        self._fresh_since = None     # first fresh state after a stale hold began
        self.hold = None             # (kind, reason, hold set-point) or None
        self.needs_reregistration = False
        self.sent = self.limited = self.bad_states = self.ignored_plans = 0
        self.last_bad_state = ""
        self.tracking_detectable = None   # when the last tracking fault's error first exceeded the tolerance
        self.hold_state_time = None       # the last fresh state's time when the last hold began
        self.hold_sent = None             # when the last hold's first set-point was sent
        self.holds: list[tuple[float, str, str]] = []   # (t, kind, reason) of every hold begun

    # ------------------------------------------------------------ inputs
    def _finite(self, q):
        a = np.asarray(q, float).ravel() if q is not None else np.empty(0)
        if a.shape != (self.n,):
            return None, f"{a.size} values, expected {self.n}"
        if not np.isfinite(a).all():
            return None, f"non-finite value in joint {int(np.flatnonzero(~np.isfinite(a))[0]) + 1}"
        return a, ""

    def on_state(self, t: float, q) -> bool:
        """A measured state; returns False (and counts it) if it is no state (non-finite, wrong length)."""
        a, why = self._finite(q)
        with self._lock:
            if a is None:
                self.bad_states += 1
                self.last_bad_state = why
                return False
            self.q_meas, self.t_meas = a, float(t)
            if self.ref is None and self.hold is None:
                self._restart(a)
            if self.hold is not None and self.hold[0] == STALE and self._fresh_since is None:
                self._fresh_since = float(t)
            self._check_tracking(float(t))
            return True

    def on_plan(self, t: float, q_planned, q_from=None) -> str | None:
        """The newest planned set-point; None, or why it was rejected. Ignored (not queued) while
        holding, and until the measured state a (re)start began at has been sent."""
        a, why = self._finite(q_planned)
        if a is None:
            return f"planned set-point: {why}"
        with self._lock:
            if self.ref is None or self.hold is not None or self._start is not None:
                self.ignored_plans += 1
                return None
            # planned from r itself (GuardedBackend): r takes the planned set-point bit for bit
            planned = a if q_from is None or np.array_equal(q_from, self.ref) else self.ref + (a - q_from)
            dt = self.plan_period if self._t_plan is None else min(max(t - self._t_plan, self.plan_period),
                                                                    self.period)
            self._t_plan = float(t)
            target, limited = step_bounded(planned, self.ref, self.velocity_limit * dt)
            clamped = np.clip(target, self.lower, self.upper)
            self.limited += bool(limited or (clamped != target).any())
            self.ref = clamped
            return None

    # ------------------------------------------------------------ the sender
    def due(self, t: float, slack: float | None = None):
        """The set-point to send at ``t`` (one per period), or None (not due, or no state yet).
        ``slack`` (default half a period): how much before its time a set-point may be taken; a
        caller on a finer grid (the control host's loop, every T) passes half its own period, so
        that it takes each set-point at the first of its cycles that reaches the due time."""
        slack = 0.5 * self.period if slack is None else float(slack)
        with self._lock:
            if self.ref is None or self._dead or t < self._next_due - slack:
                return None
            self._supervise(t)
            target = self.ref if self.hold is None else self.hold[2]
            if self._start is not None and self.hold is None:    # the first set-point after a (re)start
                target, self._start = self._start, None
            sp = np.clip(target, self.lower, self.upper)
            limited = (sp != target).any()
            if self.last_sent is not None:
                sp, lim = step_bounded(sp, self.last_sent, self.step_bound)
                limited = limited or lim
            self.limited += bool(limited)
            self.last_sent = sp
            if self.hold is not None and self.hold_sent is None:
                self.hold_sent = float(t)
            self._sent_history.append(sp)
            self.sent += 1
            self._next_due = self._next_due + self.period if t - self._next_due < self.period else t + self.period
            return sp.copy()

    @property
    def next_due(self) -> float:
        """When the next set-point is due (the sender's wake-up time; -inf before the first)."""
        return self._next_due

    # ------------------------------------------------------------ supervision
    def _supervise(self, t: float) -> None:
        if (self.hold is None or self.hold[0] == PARTNER) and t - self.t_meas > self.state_timeout:
            bad = f" (last rejected: {self.last_bad_state})" if self.last_bad_state else ""
            self._begin(t, STALE, f"no fresh finite state on {self.source} for "
                                  f"{1e3 * (t - self.t_meas):.0f} ms{bad}", self._held_last(), replace=True)
        elif self.hold is not None and self.hold[0] == STALE and self._fresh(t) and self._fresh_since is not None \
                and t - self._fresh_since >= self.settle:
            off = float(np.max(np.abs(self.q_meas - self.hold[2])))
            if off > self.tracking_tolerance:
                self._begin(t, TRACKING, f"stands {1e3 * off:.1f} mrad from its hold set-point after a stale "
                                         f"state", self.q_meas.copy(), replace=True)
            else:
                self._resume_locked()
        self._check_tracking(t)
        own = self.own_fault
        partner = next((g for g in self.partners if g.own_fault), None)
        if own is None and partner is not None and self.hold is None:
            self._begin(t, PARTNER, f"{partner.name} holds ({partner.hold[0]})", self._held_last())
        elif self.hold is not None and self.hold[0] == PARTNER and partner is None:
            if self._fresh(t):
                self._resume_locked()

    def _fresh(self, t: float) -> bool:
        return t - self.t_meas <= self.state_timeout

    def _held_last(self):
        return (self.last_sent if self.last_sent is not None else self.ref).copy()

    def tracking_error(self):
        """Per joint: distance of the measured state from the reference's lag tube (rad)."""
        with self._lock:
            pts = list(self._sent_history) + [self.ref]
            lo, hi = np.min(pts, axis=0), np.max(pts, axis=0)
            return np.maximum(np.maximum(lo - self.q_meas, self.q_meas - hi), 0.0)

    def _check_tracking(self, t: float) -> None:
        if self.hold is not None or self.q_meas is None:
            self._over_since = None
            return
        err = self.tracking_error()
        if float(err.max()) <= self.tracking_tolerance:
            self._over_since = None
            return
        if self._over_since is None:
            self._over_since = min(t, self.t_meas)
        if t - self._over_since >= self.tracking_timeout:
            self.tracking_detectable = self._over_since
            j = int(np.argmax(err))
            self._begin(t, TRACKING, f"not following: joint {j + 1} {1e3 * err[j]:.1f} mrad from the reference "
                                     f"for {1e3 * (t - self._over_since):.0f} ms", self.q_meas.copy())

    def _begin(self, t, kind, reason, q_hold, replace=False) -> None:
        if self.hold is not None and not replace:
            return
        self.hold = (kind, f"{self.name}: {kind}: {reason}", np.clip(q_hold, self.lower, self.upper))
        self.holds.append((float(t), kind, self.hold[1]))
        self.hold_state_time, self.hold_sent = self.t_meas, None
        self._fresh_since = None
        self._over_since = None

    def _restart(self, q) -> None:
        """r restarts at the measured state; nothing planned before is kept."""
        self.ref = np.clip(q, self.lower, self.upper)
        self._start = self.ref.copy()
        self._t_plan = None
        self._sent_history.clear()
        self._over_since = None
        self.needs_reregistration = True

    def _resume_locked(self) -> None:
        self.hold = None
        self._restart(self.q_meas)

    # ------------------------------------------------------------ operator side
    def resume(self, t: float) -> str | None:
        """Leave a hold (needed after a tracking fault); None, or why not (no fresh state)."""
        with self._lock:
            if self.hold is None:
                return None
            if self.q_meas is None or not self._fresh(t):
                return f"{self.name}: no fresh state on {self.source}: cannot resume"
            if self.hold[0] == DRIVER_ERROR:
                return f"{self.hold[1]}: cannot resume"
            if self.hold[0] == PARTNER and any(g.own_fault for g in self.partners):
                return f"{self.name}: {self.hold[1]}"
            self._resume_locked()
            return None

    def fault(self, t: float, reason: str) -> None:
        """A driver error (e.g. its limits are narrower than ours): hold at the last set-point, for good."""
        with self._lock:
            self._dead = self.last_sent is None       # nothing was ever sent: nothing will be
            q = np.zeros(self.n) if self.ref is None else self._held_last()
            self._begin(t, DRIVER_ERROR, reason, q, replace=True)

    def unsafe(self, t: float, reason: str) -> None:
        """The measured configuration fails the controller's start-up check (after a resume): hold
        at the measured state until the operator has moved the arms clear and resumes again."""
        with self._lock:
            q = self._held_last() if self.q_meas is None else self.q_meas.copy()
            self._begin(t, UNSAFE, reason, q, replace=True)
            self.needs_reregistration = False

    def acknowledge_registration(self) -> None:
        self.needs_reregistration = False

    def take_status(self) -> tuple[str, str, str | None, bool]:
        """(state, reason, the hold's kind or None, whether r restarted since the last call), taken
        together under the lock: an arm interface of the distributed layout reports a restart in the
        same status as the following it begins (the controller re-registers there)."""
        with self._lock:
            restarted, self.needs_reregistration = self.needs_reregistration, False
            return (*self.status, None if self.hold is None else self.hold[0], restarted)

    @property
    def own_fault(self):
        """(kind, reason) of this arm's own hold (not a partner's), or None."""
        h = self.hold
        return None if h is None or h[0] == PARTNER else (h[0], h[1])

    @property
    def holding(self) -> bool:
        return self.hold is not None or self.ref is None

    @property
    def reference(self):
        """The joint reference r (what the controller plans from), or None before the first state."""
        with self._lock:
            return None if self.ref is None else self.ref.copy()

    @property
    def status(self) -> tuple[str, str]:
        """(state, reason): following / holding / waiting, the reason naming the arm."""
        h = self.hold
        if h is not None:
            return HOLDING, h[1]
        if self.ref is None:
            return WAITING, f"{self.name}: no state yet on {self.source}"
        return FOLLOWING, ""


def pair(*guards: DriverGuard) -> None:
    """Both arms hold together: when one holds for its own fault, the others hold at their last
    set-point (each re-sending it every period) until it clears."""
    for g in guards:
        g.partners = [o for o in guards if o is not g]


class RemotePartner:
    """The other arm's guard when it runs in another process (the distributed layout: one
    arm_interface per arm), as that arm's ``status`` topic reports it. Put in a guard's
    ``partners``, it holds that guard while the other arm holds for its own fault, as ``pair`` does
    in one process. ``update`` takes the status JSON (``"fault"``: the hold's kind or null)."""

    def __init__(self, name: str):
        self.name = name
        self.hold = None     # (kind, reason) of the other arm's own hold, or None

    def update(self, status: dict) -> None:
        kind = status.get("fault")
        self.hold = None if not kind or kind == PARTNER else (str(kind), str(status.get("reason", "")))

    @property
    def own_fault(self):
        return self.hold

