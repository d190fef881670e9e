"""ControlLoop (core/control_loop.py) driven directly, without ROS: a fake clock, sim arm backends
that execute each step at once (as the composed host's), every hold reason, recovery, a mode
switch at a step boundary, a step overrun, lockstep and resends."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orbital_manipulation.core.control_loop import ControlLoop
from orbital_manipulation.core.controller import StartupError
from orbital_manipulation.devices.arm_backend import SimBackend

T = 0.001


class Rig:
    """Two sim backends, a fake clock; ``cycle()`` = read both -> tick -> command both (the host's order)."""

    def __init__(self, cell, params, **kw):
        params["rate_hz"] = 1.0 / T
        self.cell = cell
        self.now = 100.0
        self.stamp = 1_000_000_000
        ticks = iter(range(10**9))
        # the step's wall clock: 10 us per call unless a test gives its own (timing is the bench's job)
        kw.setdefault("timer", lambda: 1e-5 * next(ticks))
        self.loop = ControlLoop(cell, params, state_timeout=0.05, step_timeout=0.05, hold_repeat=0.0, **kw)
        self.arms = [SimBackend(cell.q0[s], cell.lower[s], cell.upper[s], cell.velocity_limit[s], 0.01)
                     for s in cell.slices]
        self.read_arm = [True, True]    # False: that arm's read is not delivered (silent arm)
        self.override = [None, None]    # a bad reading to deliver instead
        self.obey = [True, True]        # False: that arm ignores commands (lags)

    def advance(self, dt=T):
        self.now += dt
        self.stamp += int(round(dt * 1e9))

    def cycle(self, dt=T):
        self.advance(dt)
        for i, arm in enumerate(self.arms):
            arm.step(dt)
            if self.override[i] is not None:
                self.loop.joint_state(i, self.override[i], self.stamp, self.now)
            elif self.read_arm[i]:
                assert self.loop.joint_state(i, arm.read(), self.stamp, self.now) is None
        self.stamp += 1000
        t = self.loop.tick(self.now, self.stamp)
        if t.command is not None:
            for i, arm in enumerate(self.arms):
                if self.obey[i]:
                    qd = [] if t.command.q_des is None else t.command.q_des[i]
                    assert arm.command(qd, t.command.qdot[i]) is None
        return t

    def q(self):
        return np.concatenate([a.read() for a in self.arms])

    def tip(self):
        return self.cell.tips(self.q())[0][0]


@pytest.fixture
def rig(cell, params):
    return Rig(cell, params)


def track(rig, n=20):
    if rig.loop.target is None:
        rig.loop.set_target(rig.tip())
    out = [rig.cycle() for _ in range(n)]
    assert out[-1].ok and out[-1].key is None and out[-1].command.kind == "step", out[-1]
    return out


def test_waits_for_both_arms_then_registers_and_tracks(rig):
    rig.read_arm[1] = False
    t = rig.cycle()
    assert not t.ok and t.key == "waiting" and "light_guide_arm" in t.status and t.command is None
    rig.read_arm[1] = True
    t = rig.cycle()
    assert t.registered == rig.loop.mode and t.registration_q is not None
    assert t.registration_stamp_ns < t.command.stamp_ns      # registered before the first command
    assert t.key == "no target" and t.command.kind == "step"    # holds the start tip until a target
    tip0 = rig.tip()
    rig.loop.set_target(tip0 + np.array([0.001, 0.0, 0.0]))
    track(rig, 200)
    assert rig.tip()[0] > tip0[0] + 1e-4                       # moved towards the target
    st = rig.loop.status()
    assert st["ok"] and st["steps"] >= 200 and st["max_step_us"] > 0 and st["overruns"] == 0


def test_each_arm_executes_every_step_in_the_same_cycle(rig):
    rig.cycle()
    rig.loop.set_target(rig.tip() + np.array([0.0, 0.001, 0.0]))
    for _ in range(50):
        t = rig.cycle()
        # the next cycle's read shows both halves of the step at their set-points
        rig.advance(0.0)
        for arm, qd in zip(rig.arms, t.command.q_des):
            np.testing.assert_array_equal(arm.read(), qd)
    assert rig.loop.lockstep_waits == 0


@pytest.mark.parametrize("bad, words", [
    (lambda q: np.r_[math.nan, q[1:]], "not finite"),
    (lambda q: q[:5], "expected 6 positions"),
    (lambda q: np.r_[q[:2], 10.0, q[3:]], "outside its joint limits"),
])
def test_a_rejected_joint_state_holds_at_once_naming_the_arm_and_recovers(rig, bad, words):
    rig.cycle()
    track(rig)
    rig.override[0] = bad(rig.arms[0].read())
    q_before = rig.q()
    t = rig.cycle()
    assert not t.ok and t.key == "rejected" and "needle_arm" in t.status and words in t.status, t.status
    assert t.command.kind == "hold" and t.command.q_des is None
    assert all(np.all(v == 0) for v in t.command.qdot)
    for _ in range(5):
        assert rig.cycle().key == "rejected"
    np.testing.assert_allclose(rig.q(), q_before, atol=0)        # nothing moved while held
    rig.override[0] = None
    track(rig)


def test_stale_joint_states_hold_and_fresh_ones_resume(rig):
    rig.cycle()
    track(rig)
    rig.read_arm[1] = False
    held = None
    for _ in range(80):                      # 80 ms > state_timeout
        t = rig.cycle()
        if t.key == "stale":
            held = t
            break
    assert held is not None and "light_guide_arm" in held.status and held.command.kind == "hold"
    rig.read_arm[1] = True
    track(rig)


def test_hold_request_holds_until_resume(rig):
    rig.cycle()
    rig.loop.set_target(rig.tip() + np.array([0.001, 0.0, 0.0]))
    track(rig)
    rig.loop.hold()
    q = None
    for _ in range(10):
        t = rig.cycle()
        assert t.key == "hold" and "hold requested" in t.status
        q = rig.q() if q is None else q
    np.testing.assert_array_equal(rig.q(), q)
    assert rig.loop.resume() is True and rig.loop.resume() is False
    track(rig)
    assert np.max(np.abs(rig.q() - q)) > 0


def test_mode_switch_is_applied_at_a_step_boundary_and_re_registers(rig):
    rig.cycle()
    rig.loop.set_target(rig.tip() + np.array([0.0005, 0.0005, 0.0]))
    track(rig)
    other = "fixed" if rig.loop.mode == "orbital" else "orbital"
    rig.obey[1] = False                                      # the light guide lags: no boundary yet
    assert rig.cycle().command.kind == "step"                # made by the needle arm only
    ok, _ = rig.loop.request_mode(other)
    assert ok and rig.loop.mode != other                     # not at once
    t = rig.cycle()
    assert t.waited and rig.loop.mode != other
    rig.obey[1] = True
    last = t
    # the light-guide arm gets the step again (resend after step_timeout) or the loop waits
    for _ in range(100):
        t = rig.cycle()
        if t.registered:
            break
        last = t
    assert t.registered == other and rig.loop.mode == other, (t, last)
    assert t.registration_stamp_ns < t.command.stamp_ns
    np.testing.assert_array_equal(t.registration_q, np.concatenate(rig.loop.q))
    # registered where both arms stood at the last step's set-points
    assert rig.loop.controller.mode == other and t.command.kind == "step"
    assert rig.loop.request_mode("sideways")[0] is False


def test_a_lagging_arm_gets_the_step_again_after_step_timeout(rig):
    rig.cycle()
    rig.loop.set_target(rig.tip() + np.array([0.001, 0.0, 0.0]))
    track(rig)
    rig.obey[0] = False
    t = rig.cycle()                          # this step only the light guide made
    assert t.command.kind == "step"
    rig.obey[0] = True
    kinds = [rig.cycle() for _ in range(70)]  # 70 ms > step_timeout
    resends = [k for k in kinds if k.command is not None and k.command.kind == "resend"]
    assert resends and resends[0].waited and rig.loop.resends >= 1
    np.testing.assert_array_equal(resends[0].command.q_des[0], t.command.q_des[0])
    assert kinds[-1].ok and kinds[-1].command.kind == "step"


def test_an_interrupted_step_is_finished_before_the_next_plan(rig):
    rig.cycle()
    rig.loop.set_target(rig.tip() + np.array([0.001, 0.0, 0.0]))
    track(rig)
    rig.obey[0] = False                      # the needle arm misses the step ...
    step = rig.cycle().command
    rig.obey[0] = True
    rig.loop.hold()                          # ... and a hold interrupts it
    assert rig.cycle().key == "hold"
    rig.loop.resume()
    t = rig.cycle()
    assert t.key == "finishing" and t.command.kind == "finish"
    np.testing.assert_array_equal(t.command.q_des[0], step.q_des[0])
    track(rig)


def test_a_step_longer_than_its_deadline_holds_with_step_overrun_and_recovers(cell, params):
    slow = {"on": False}
    clock = {"t": 0.0}

    def timer():                             # the step's wall clock: 3 T per step while "slow"
        clock["t"] += 1.5 * T if slow["on"] else 1e-5
        return clock["t"]

    rig = Rig(cell, params, timer=timer)
    rig.cycle()
    rig.loop.set_target(rig.tip() + np.array([0.001, 0.0, 0.0]))
    track(rig)
    slow["on"] = True
    q = rig.q()
    t = rig.cycle()
    assert not t.ok and t.key == "overrun" and t.status.startswith("step overrun"), t.status
    assert t.command.kind == "hold" and t.result is not None
    np.testing.assert_array_equal(rig.q(), q)            # the late result was not applied
    st = rig.loop.status()
    assert st["overruns"] == 1 and st["max_step_us"] >= 1400 and not st["ok"] and "overrun" in st["held"]
    slow["on"] = False
    track(rig)
    assert rig.loop.status()["overruns"] == 1


def test_a_held_step_result_from_the_controller_is_a_hold_with_its_reason(rig):
    rig.cycle()
    track(rig)
    real = rig.loop.controller.step

    def held(q, target):
        res = real(q, target)
        res.ok, res.status, res.qdot = False, "step overrun (correction re-solves over budget)", 0 * res.qdot
        return res

    rig.loop.controller.step = held
    t = rig.cycle()
    assert t.key == "overrun" and t.status.startswith("step overrun") and rig.loop.overruns == 1
    rig.loop.controller.step = lambda q, target: (_ for _ in ()).throw(FloatingPointError("boom"))
    t = rig.cycle()
    assert t.key == "error" and "FloatingPointError: boom" in t.status and t.traceback
    rig.loop.controller.step = real
    track(rig)


def test_an_unsolvable_target_is_a_solver_hold(rig, monkeypatch):
    rig.cycle()
    track(rig)
    real = rig.loop.controller.step

    def infeasible(q, target):
        res = real(q, target)
        res.ok, res.status = False, "primal infeasible"
        return res

    monkeypatch.setattr(rig.loop.controller, "step", infeasible)
    t = rig.cycle()
    assert t.key == "solver" and t.status == "solver: primal infeasible" and t.command.kind == "hold"


def test_a_start_outside_the_safe_set_raises_startup_error(cell, params):
    rig = Rig(cell, params)
    rig.arms[0].q[1] -= np.radians(3.0)       # needle shoulder back: the needle tip leaves the eye
    with pytest.raises(StartupError):
        rig.cycle()


def test_warm_up_leaves_the_loop_as_it_was_and_keeps_a_failure_to_the_first_tick(rig, monkeypatch):
    """warm_up (the host's, before its loop starts) builds and steps a throwaway controller at q0:
    the loop still waits for both arms and registers at their measured states; a q0 outside the
    safe set raises nothing there (the first tick checks the measured states)."""
    rig.loop.warm_up()
    assert rig.loop.controller is None and rig.loop.steps == 0 and rig.loop.last_result is None
    bad = rig.cell.q0.copy()
    bad[1] -= np.radians(3.0)                   # needle shoulder back: the tip leaves the eye
    monkeypatch.setattr(rig.cell, "q0", bad)
    rig.loop.warm_up()                          # nothing raised, nothing kept
    assert rig.loop.controller is None
    rig.read_arm[1] = False
    t = rig.cycle()
    assert t.key == "waiting" and rig.loop.controller is None
    rig.read_arm[1] = True
    track(rig)
    assert rig.loop.controller is not None and rig.loop.steps > 0


def test_the_first_command_planned_with_a_target_is_reported_with_its_stamp(rig):
    rig.cycle()
    track(rig)
    rig.loop.take_target_uses()
    rig.loop.set_target(rig.tip(), stamp_ns=42)
    t = rig.cycle()
    assert rig.loop.take_target_uses() == [[42, t.command.stamp_ns]]
    rig.cycle()
    assert rig.loop.take_target_uses() == []       # the same target again: not a new use
    stamped = ControlLoop(rig.cell, rig.loop.params, state_timeout=0.05, step_timeout=0.05,
                          stamp_clock=lambda: 777)
    for i, arm in enumerate(rig.arms):
        stamped.joint_state(i, arm.read(), 1, 0.0)
    assert stamped.tick(0.001).command.stamp_ns == 777      # stamped when issued, by its clock
