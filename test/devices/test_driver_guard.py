"""The driver guard (ROS-free): one set-point per period, limits, step bound, stale and tracking holds,
both arms together, and the constraints along the segments a position driver executes."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orbital_manipulation.devices.arm_backend import GuardedBackend, make_backend
from orbital_manipulation.devices.driver_guard import (
    FOLLOWING,
    HOLDING,
    PARTNER,
    STALE,
    TRACKING,
    UNSAFE,
    WAITING,
    DriverGuard,
    RemotePartner,
    pair,
    segment_samples,
    step_bounded,
)

N = 3
LOWER, UPPER = np.full(N, -1.0), np.full(N, 1.0)
VMAX = np.array([0.2, 0.4, 0.5])
PERIOD, T = 0.008, 0.001
STATE_TIMEOUT, TOL, TRACK_TIMEOUT = 0.05, 0.005, 0.1


def guard(period=PERIOD, name="needle_arm", **kw):
    return DriverGuard(LOWER, UPPER, VMAX, period, STATE_TIMEOUT, TOL, TRACK_TIMEOUT, name=name,
                       source="/needle_arm/joint_states", **kw)


class Arm:
    """A position-driven arm: it moves to each received set-point over one period (linearly), reports
    its state every period, optionally frozen (ignores commands) or with ``delay`` periods of lag."""

    def __init__(self, q0, delay=0):
        self.q = np.array(q0, float)
        self.queue = []
        self.delay = delay
        self.frozen = False

    def receive(self, sp):
        self.queue.append(np.array(sp))
        if len(self.queue) > self.delay and not self.frozen:
            self.q = self.queue[-1 - self.delay].copy()


def run(g, arm, plan, duration, t0=0.0, state=True, sent=None):
    """Drive ``g`` at 1 ms: plan(t, q_read) -> planned set-point; states and sends at the period."""
    sent = [] if sent is None else sent
    steps = int(round(duration / T))
    for k in range(steps):
        t = t0 + k * T
        if g.reference is not None:
            q = g.reference
            g.on_plan(t, plan(t, q), q_from=q)
        sp = g.due(t)
        if sp is not None:
            sent.append((t, sp))
            arm.receive(sp)
            if state:
                g.on_state(t + 1e-6, arm.q)
    return sent


def towards(goal, speed_fraction=0.5):
    goal = np.asarray(goal, float)

    def plan(t, q):
        return q + np.clip(goal - q, -speed_fraction * VMAX * T, speed_fraction * VMAX * T)

    return plan


def test_nothing_before_a_state_then_the_measured_state_first():
    g = guard()
    assert g.due(0.0) is None and g.status[0] == WAITING and "/needle_arm/joint_states" in g.status[1]
    assert g.on_plan(0.0, np.ones(N)) is None      # ignored, not queued
    q0 = np.array([0.1, -0.2, 0.3])
    g.on_state(0.001, q0)
    assert g.needs_reregistration
    g.on_plan(0.002, q0 + 0.0001)                   # before the measured state was sent: ignored
    np.testing.assert_array_equal(g.due(0.003), q0)
    g.on_plan(0.004, q0 + 0.0001)                   # then taken
    np.testing.assert_array_equal(g.due(0.003 + PERIOD), q0 + 0.0001)
    g2 = guard()
    g2.on_state(0.0, q0)
    np.testing.assert_array_equal(g2.due(0.001), q0)
    assert g2.status == (FOLLOWING, "")


def test_one_set_point_per_period_with_a_jittery_sender():
    g = guard()
    g.on_state(0.0, np.zeros(N))
    rng = np.random.default_rng(1)
    times = []
    for k in range(1, 2000):       # the sender polls every 1 ms +- 0.3 ms
        t = k * T + rng.uniform(-0.3e-3, 0.3e-3)
        g.on_state(t, np.zeros(N))
        if g.due(t) is not None:
            times.append(t)
    rate = (len(times) - 1) / (times[-1] - times[0])
    assert abs(rate * PERIOD - 1.0) < 0.01
    assert np.diff(times).min() > 0.5 * PERIOD


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.floats(-5.0, 5.0) | st.just(float("nan")) | st.just(float("inf")),
                         min_size=N, max_size=N), min_size=5, max_size=60),
       st.sampled_from([0.001, 0.002, 0.004, 0.008]))
def test_every_set_point_is_finite_inside_the_limits_and_within_the_step_bound(plans, period):
    g = guard(period=period)
    g.on_state(0.0, np.zeros(N))
    last = None
    t = 0.0
    for p in plans:
        for _ in range(3):
            t += T
            g.on_state(t, g.last_sent if g.last_sent is not None else np.zeros(N))
            g.on_plan(t, p)
            sp = g.due(t)
            if sp is None:
                continue
            assert sp.shape == (N,) and np.isfinite(sp).all()
            assert (sp >= LOWER).all() and (sp <= UPPER).all()
            if last is not None:
                assert (np.abs(sp - last) <= VMAX * period * (1 + 1e-9)).all()
            last = sp


def test_an_over_speed_plan_is_clamped_direction_kept():
    g = guard()
    g.on_state(0.0, np.zeros(N))
    g.due(0.0)
    goal = np.array([0.5, -0.5, 0.5])
    g.on_plan(0.001, goal)               # a jump: r advances by at most vmax T, direction kept
    r = g.reference
    assert (np.abs(r) <= VMAX * T + 1e-15).all() and g.limited == 1
    d = r / np.linalg.norm(r)
    np.testing.assert_allclose(d, goal / np.linalg.norm(goal))
    q, lim = step_bounded(np.array([1.0, 0.0, 0.0]), np.zeros(N), VMAX * PERIOD)
    assert lim and q[0] == pytest.approx(VMAX[0] * PERIOD)


def test_a_non_finite_plan_is_rejected_and_a_non_finite_state_is_no_state():
    g = guard()
    g.on_state(0.0, np.zeros(N))
    assert "non-finite" in g.on_plan(0.001, [0.0, np.nan, 0.0])
    assert "values" in g.on_plan(0.001, [0.0, 0.0])
    assert not g.on_state(0.002, [np.nan, 0.0, 0.0]) and g.bad_states == 1
    assert not g.on_state(0.002, [0.0, 0.0]) and g.bad_states == 2


def test_stale_state_holds_the_last_set_point_and_resumes_on_its_own():
    g = guard()
    arm = Arm(np.zeros(N))
    g.on_state(0.0, arm.q)
    goal = np.array([0.3, 0.3, 0.3])
    sent = run(g, arm, towards(goal), 0.2)
    t_stall = 0.2
    sent2 = run(g, arm, towards(goal), 0.2, t0=t_stall, state=False)
    held = [(t, sp) for t, sp in sent2 if g.holds and t >= g.holds[0][0]]
    assert g.holds and g.holds[0][1] == STALE
    t_hold = held[0][0]
    last_state = sent[-1][0]
    assert t_hold - last_state <= STATE_TIMEOUT + PERIOD + 1e-9
    # what the host reports of it (HostDrivers.driver_status): the last state's time, the first held send
    assert g.hold_state_time == last_state + 1e-6 and g.hold_sent == t_hold
    pre = [sp for t, sp in sent2 if t < t_hold][-1]
    for _, sp in held:                   # the last set-point sent before, re-sent every period
        np.testing.assert_array_equal(sp, pre)
    assert g.status[0] == HOLDING and "needle_arm" in g.status[1] and "/needle_arm/joint_states" in g.status[1]
    g.acknowledge_registration()
    # fresh states again: resumes after settle, at the measured joints, nothing queued replayed
    t = t_stall + 0.2
    run(g, arm, towards(goal), 0.1, t0=t)
    assert g.status == (FOLLOWING, "") and g.needs_reregistration


def test_a_frozen_arm_holds_at_its_measured_state_and_needs_resume():
    g = guard()
    arm = Arm(np.zeros(N), delay=2)
    g.on_state(0.0, arm.q)
    goal = np.array([0.5, -0.5, 0.5])
    sent = run(g, arm, towards(goal, 1.0), 0.2)      # at the velocity limits with 2 periods lag: no fault
    assert not g.holds, g.holds
    arm.frozen = True
    q_frozen = arm.q.copy()
    run(g, arm, towards(goal, 1.0), 0.4, t0=0.2, sent=sent)
    assert g.holds and g.holds[0][1] == TRACKING
    t_hold = g.holds[0][0]
    # the departure becomes visible when the lag tube's far end left the frozen arm by the tolerance
    err_t = next(t for t, _ in sent if t >= 0.2 and _tube_departure(sent, t, q_frozen, g) > TOL)
    assert t_hold - err_t <= TRACK_TIMEOUT + PERIOD + 1e-9
    assert g.hold_sent is not None and g.hold_sent - g.tracking_detectable <= TRACK_TIMEOUT + PERIOD + 1e-9
    # hold set-point: towards the measured state (step-bounded), then exactly it
    np.testing.assert_allclose(sent[-1][1], q_frozen)
    assert g.status[0] == HOLDING and "not following" in g.status[1]
    arm.frozen = False
    run(g, arm, towards(goal, 1.0), 0.3, t0=0.6)    # fresh states do not resume a tracking fault
    assert g.status[0] == HOLDING
    assert g.resume(0.9 + 1.0) is not None           # no fresh state at that time
    assert g.resume(0.9) is None and g.needs_reregistration
    np.testing.assert_array_equal(g.reference, arm.q)


def test_an_unsafe_configuration_holds_both_arms_at_the_measured_state_until_resumed():
    """After a resume the host checks the measured configuration (ros/host_drivers.py): where it fails,
    both arms hold where they stand, with the reason, and only a resume (with fresh states) leaves it."""
    a, b = guard(name="needle_arm"), guard(name="light_guide_arm")
    pair(a, b)
    arm_a, arm_b = Arm(np.zeros(N)), Arm(np.full(N, 0.1))
    a.on_state(0.0, arm_a.q)
    b.on_state(0.0, arm_b.q)
    run(a, arm_a, towards([0.3, 0.0, 0.0]), 0.1)
    q_a = arm_a.q.copy()
    for g in (a, b):                                            # the host marks both
        g.unsafe(0.1, "not resumed: C_i violated at the measured joints")
    assert a.hold[0] == UNSAFE == b.hold[0] and "C_i" in a.status[1] and not a.needs_reregistration
    np.testing.assert_allclose(a.hold[2], q_a)
    run(a, arm_a, towards([0.6, 0.0, 0.0]), 0.1, t0=0.1)       # fresh states and plans: still holding
    b.on_state(0.2, arm_b.q)
    assert a.status[0] == HOLDING and b.status[0] == HOLDING and b.due(0.2) is not None
    np.testing.assert_allclose(arm_a.q, q_a)
    assert a.resume(0.2) is None and a.needs_reregistration


def _tube_departure(sent, t, q, g):
    pts = [sp for ts, sp in sent if t - (g.lag_periods + 1) * g.period - 1e-9 <= ts <= t]
    return float(np.max(np.maximum(np.maximum(np.min(pts, 0) - q, q - np.max(pts, 0)), 0.0)))


def test_a_frozen_arm_is_caught_when_the_controller_plans_from_the_measured_state():
    g = guard()
    arm = Arm(np.zeros(N))
    g.on_state(0.0, arm.q)
    arm.frozen = True
    goal = np.array([0.5, 0.5, 0.5])
    for k in range(400):
        t = k * T
        g.on_plan(t, towards(goal, 1.0)(t, arm.q), q_from=arm.q)   # one small step from the frozen arm
        sp = g.due(t)
        if sp is not None:
            arm.receive(sp)
            g.on_state(t, arm.q)
    assert g.holds and g.holds[0][1] == TRACKING


def test_a_lagging_arm_at_the_velocity_limits_is_no_fault():
    for delay in (0, 1, 2, 3):
        g = guard()
        arm = Arm(np.zeros(N), delay=delay)
        g.on_state(0.0, arm.q)
        goal = np.array([0.9, -0.9, 0.9])
        run(g, arm, lambda t, q: q + np.sign(goal - q) * VMAX * T, 0.6)
        assert not g.holds, (delay, g.holds)


def test_both_arms_hold_together_and_resume_together():
    a, b = guard(name="needle_arm"), guard(period=0.004, name="light_guide_arm")
    pair(a, b)
    arms = {id(a): Arm(np.zeros(N)), id(b): Arm(np.zeros(N))}
    sent = {id(a): [], id(b): []}
    goal = np.array([0.3, 0.3, 0.3])
    a.on_state(0.0, np.zeros(N))
    b.on_state(0.0, np.zeros(N))
    for k in range(600):
        t = k * T
        for g in (a, b):
            q = g.reference
            g.on_plan(t, towards(goal)(t, q), q_from=q)
            sp = g.due(t)
            if sp is not None:
                sent[id(g)].append((t, sp))
                if not (g is a and t > 0.2):        # the needle arm's state stalls at 0.2 s
                    arms[id(g)].receive(sp)
                    g.on_state(t, arms[id(g)].q)
    assert a.holds[0][1] == STALE and b.holds[0][1] == PARTNER
    assert "needle_arm" in b.status[1]
    t_b = b.holds[0][0]
    held = [sp for t, sp in sent[id(b)] if t >= t_b]
    assert len(held) > 10 and all((sp == held[0]).all() for sp in held)
    # the needle arm's state returns: it resumes after settling, and the partner with it
    for k in range(600, 800):
        t = k * T
        for g in (a, b):
            sp = g.due(t)
            if sp is not None:
                arms[id(g)].receive(sp)
                g.on_state(t, arms[id(g)].q)
    assert a.status == (FOLLOWING, "") and b.status == (FOLLOWING, "")
    assert a.needs_reregistration and b.needs_reregistration


def test_a_remote_partner_holds_the_guard_as_the_other_arms_status_says():
    """The distributed layout: the other arm's guard is in another process; its status JSON (what
    ``take_status`` gives its arm_interface to publish) holds and releases this one."""
    a, b = guard(name="needle_arm"), guard(period=0.004, name="light_guide_arm")
    remote = RemotePartner("needle_arm")
    b.partners = [remote]
    arm_a, arm_b = Arm(np.zeros(N)), Arm(np.zeros(N))
    goal = np.array([0.3, 0.3, 0.3])
    a.on_state(0.0, np.zeros(N))
    b.on_state(0.0, np.zeros(N))
    assert a.take_status() == (FOLLOWING, "", None, True)     # the first state restarts r
    assert a.take_status() == (FOLLOWING, "", None, False)
    held_b = []
    for k in range(600):
        t = k * T
        for g, arm in ((a, arm_a), (b, arm_b)):
            q = g.reference
            g.on_plan(t, towards(goal)(t, q), q_from=q)
            sp = g.due(t)
            if sp is not None:
                if g is b and b.hold is not None:
                    held_b.append(sp)
                if not (g is a and t > 0.2):        # the needle arm's state stalls at 0.2 s
                    arm.receive(sp)
                    g.on_state(t, arm.q)
        state, reason, fault, _ = a.take_status()
        remote.update({"arm": "needle_arm", "state": state, "reason": reason, "fault": fault})
    assert a.hold[0] == STALE and b.hold[0] == PARTNER
    assert "needle_arm holds (stale state)" in b.status[1]
    assert len(held_b) > 10 and all((sp == held_b[0]).all() for sp in held_b)
    assert b.resume(0.6) is not None            # not while the other arm holds for its own fault
    # a partner's own partner hold is not a fault: it does not hold back
    remote.update({"arm": "needle_arm", "state": "holding", "reason": "x", "fault": PARTNER})
    assert remote.own_fault is None
    remote.update({"arm": "needle_arm", "state": "holding", "reason": reason, "fault": STALE})
    for k in range(600, 800):                   # the needle's state returns: both resume
        t = k * T
        for g, arm in ((a, arm_a), (b, arm_b)):
            sp = g.due(t)
            if sp is not None:
                arm.receive(sp)
                g.on_state(t, arm.q)
        state, reason, fault, _ = a.take_status()
        remote.update({"arm": "needle_arm", "state": state, "reason": reason, "fault": fault})
    assert a.status == (FOLLOWING, "") and b.status == (FOLLOWING, "")
    assert a.take_status()[3] is False and b.take_status()[3] is True   # both restarted (a's taken above)


def test_the_guarded_backend_is_the_controllers_seam():
    b = make_backend("ros2_control", lower=LOWER, upper=UPPER, velocity_limit=VMAX, period=PERIOD,
                     state_timeout=STATE_TIMEOUT, tracking_tolerance=TOL, tracking_timeout=TRACK_TIMEOUT,
                     name="needle_arm", source="/x")
    assert isinstance(b, GuardedBackend) and b.holding
    with pytest.raises(RuntimeError, match="no state yet on /x"):
        b.read()
    b.guard.on_state(b.clock(), np.full(N, 0.1))
    q = b.read()
    np.testing.assert_array_equal(b.guard.due(b.clock()), q)
    assert b.command(q + 1e-4, np.full(N, 0.1)) is None
    np.testing.assert_allclose(b.read(), q + 1e-4)
    assert b.command([], np.zeros(N)) is None                 # velocity only: holds in place
    assert b.command([0.0, np.nan, 0.0], None) == "position is not finite"
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("canbus")


def test_segment_samples_interpolate_linearly():
    sp = np.array([[0.0, 0.0], [1.0, 2.0], [1.0, 0.0]])
    s = segment_samples(sp, 4)
    assert s.shape == (9, 2)
    np.testing.assert_allclose(s[:5, 1], [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_array_equal(s[-1], sp[-1])


def test_a_partner_hold_becomes_a_stale_hold_when_the_own_state_stops_too():
    a, b = guard(name="needle_arm"), guard(name="light_guide_arm")
    pair(a, b)
    for g in (a, b):
        g.on_state(0.0, np.zeros(N))
    t = 0.0
    for k in range(40):                       # the needle arm's state stops at once, the other's at 0.1 s
        t = k * PERIOD
        if t < 0.1:
            b.on_state(t, np.zeros(N))
        a.due(t)
        b.due(t)
    assert a.hold[0] == STALE and b.hold[0] == STALE     # not PARTNER: b's own fault is seen by a
    assert b.own_fault is not None
