"""Force feedback (/touch/servo_cf, devices.haptic.ForceFeedback): the hand is pushed back when a
constraint or the eye wall holds the needle.

The closed-loop tests run the real controller (Pinocchio + ProxSuite) with the haptic bridge core
between a scripted device and the controller: the device pushes at constant speed into the eye
wall, and (light guide held) away from the light guide into C_t. Inputs reach the force law at
100 Hz, as on the topics. Checked: zero while the needle follows freely, then monotone growth as
the binding margin goes to zero, bounded by max_force (and reaching it), pushing the hand back,
no step larger than rate_limit * dt; zero at once on clutch release, stale input or a fault.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from orbital_manipulation.devices.haptic import (
    MAX_FORCE_DT,
    ForceFeedback,
    ForceParams,
    HapticBridge,
    HapticParams,
    rpy_matrix,
)

T_CTRL = 0.001      # controller period of the closed loop (s): the real T (a longer step trips the step check)
EVERY = 10          # inputs and force at 100 Hz
MONOTONE_TOL = 1e-3  # N: 0.03 % of the 3.3 N range, far below what a Touch renders


def closed_loop(cell, params, direction, duration, speed=0.003, light_guide_task="damp", fp=None):
    """Scripted device moving the hand at ``speed`` (needle space, m/s) along ``direction``; returns
    per 10 ms: time, |F|, normalised binding margin, binding constraint, F, hand - c, margins."""
    from orbital_manipulation.core.controller import Controller

    p = copy.deepcopy(params)
    p["light_guide_task"] = light_guide_task
    if "step_budget" in p:      # offline: no step deadline; the push must not hold on a budget overrun
        p["step_budget"]["max_iter"] = 100000
    ctl = Controller(cell, p, q=cell.q0)
    ctl.period = T_CTRL
    hp = HapticParams(scale=0.1, cutoff_hz=6.0, max_speed=0.01, center=tuple(cell.center), radius=cell.radius - 0.002)
    bridge = HapticBridge(hp)
    force = ForceFeedback(fp or ForceParams(), cell.center, hp.radius)
    q = cell.q0.copy()
    tip = cell.tips(q)[0][0]
    bridge.set_tip(tip)
    bridge.set_buttons([1], 0.0)
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    target, rows = tip.copy(), []
    for k in range(int(round(duration / T_CTRL))):
        t = k * T_CTRL
        if k % EVERY == 0:
            target = bridge.device(u * (speed / hp.scale) * t, t).target
            tip = cell.tips(q)[0][0]
            bridge.set_tip(tip)
            force.set_tip(tip, t)
        res = ctl.step(q, target)
        assert res.ok, res.status
        q = q + T_CTRL * res.qdot
        if k % EVERY == 0:
            force.set_status({"held": None}, t)
            force.set_margins(res.margins, t)
            F = force.update(bridge.hand, bridge.engaged, t)
            rows.append(dict(t=t, f=float(np.linalg.norm(F)), m=force.margin, binding=force.binding, F=F,
                             hand=bridge.hand - cell.center, margins=dict(res.margins)))
    return rows


def check_push(rows, fp: ForceParams, label: str):
    f = np.array([r["f"] for r in rows])
    m = np.array([r["m"] for r in rows])
    dt = 0.01
    steps = np.linalg.norm(np.diff([r["F"] for r in rows], axis=0), axis=1)
    assert steps.max() <= fp.rate_limit * dt + 1e-9, f"{label}: force step {steps.max():.3f} N"
    assert f.max() <= fp.max_force + 1e-9
    assert np.all(f[m >= 1.0] == 0.0), f"{label}: force with every margin above the onset"
    on = np.flatnonzero(f > 0)
    assert on.size, f"{label}: no force at all"
    # monotone: never decreasing while the device keeps pushing, and decreasing in the margin, to
    # within MONOTONE_TOL (the QP's chatter near a boundary, low-passed, leaves micro-newton ripples)
    assert np.diff(f[on[0]:]).min() >= -MONOTONE_TOL, f"{label}: force decreased during the push"
    order = np.argsort(-m[on], kind="stable")
    assert np.diff(f[on][order]).min() >= -MONOTONE_TOL, f"{label}: force not monotone in the margin"
    assert f[-1] == pytest.approx(fp.max_force, abs=0.01), f"{label}: not saturated at the end ({f[-1]:.3f} N)"
    for r in rows[on[0]:]:      # pushes the hand back: against its motion beyond the needle
        assert r["F"] @ r["hand"] <= 1e-12 or r["f"] == 0.0
    return f, m


def test_force_grows_monotonically_into_the_eye_wall_and_saturates(cell, params):
    fp = ForceParams()
    t0 = cell.tips(cell.q0)[0][0] - cell.center
    rows = closed_loop(cell, params, t0, duration=1.6, speed=0.006)                 # radially out: the clamp ball
    f, m = check_push(rows, fp, "eye wall")
    first = next(r for r in rows if r["f"] > 0)
    assert first["binding"] == "eye wall"
    assert all(r["f"] == 0.0 for r in rows if r["t"] < 0.3)          # free motion before the wall
    print("\neye wall: t (s), margin (normalised), |F| (N)")
    for r in rows[::10]:
        print(f"  {r['t']:.2f}  {r['m']:+.3f} ({r['binding']})  {r['f']:.3f}")


def test_force_grows_monotonically_into_C_t_with_the_light_guide_held(cell, params):
    fp = ForceParams()
    t2 = cell.tips(cell.q0)[1][0] - cell.center
    # away from the light guide
    rows = closed_loop(cell, params, -t2, duration=3.2, speed=0.006, light_guide_task="hold")
    f, m = check_push(rows, fp, "C_t")
    on = next(i for i, r in enumerate(rows) if r["f"] > 0)
    assert rows[on]["m"] < 1.0 and rows[on]["margins"]["C_t"] < fp.onset, \
        "C_t not within the onset at the force's start"
    assert min(r["margins"]["C_t"] for r in rows) < 0.1e-3
    print("\nC_t: t (s), C_t margin (mm), binding, |F| (N)")
    for r in rows[::15]:
        print(f"  {r['t']:.2f}  {1e3 * r['margins']['C_t']:.3f}  {r['binding']} {r['m']:+.3f}  {r['f']:.3f}")


def test_no_force_in_free_motion(cell, params):
    """A slow circle well inside the eye (the needle follows): the force stays exactly zero."""
    from orbital_manipulation.core.controller import Controller

    ctl = Controller(cell, copy.deepcopy(params), q=cell.q0)
    ctl.period = T_CTRL
    hp = HapticParams(scale=0.1, cutoff_hz=6.0, max_speed=0.01, center=tuple(cell.center), radius=cell.radius - 0.002)
    bridge, force = HapticBridge(hp), ForceFeedback(ForceParams(), cell.center, hp.radius)
    q = cell.q0.copy()
    bridge.set_tip(cell.tips(q)[0][0])
    bridge.set_buttons([1], 0.0)
    target, seen = None, 0
    for k in range(int(1.5 / T_CTRL)):
        t = k * T_CTRL
        if k % EVERY == 0:
            a = 2 * math.pi * t / 3.0
            dev = 0.01 * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])      # 1 mm circle of the needle
            target = bridge.device(dev, t).target
            tip = cell.tips(q)[0][0]
            bridge.set_tip(tip)
            force.set_tip(tip, t)
        res = ctl.step(q, target)
        q = q + T_CTRL * res.qdot
        if k % EVERY == 0:
            force.set_status({"held": None}, t)
            force.set_margins(res.margins, t)
            F = force.update(bridge.hand, bridge.engaged, t)
            assert not F.any(), (t, F, force.margin, force.binding)
            seen += 1
    assert seen == 150 and force.reason == ""


def ready_force(**kw):
    fp = ForceParams(**kw)
    ff = ForceFeedback(fp, (0.0, 0.0, 0.0), 0.010)
    ff.set_tip([0.0, 0.0, -0.0095], 0.0)
    ff.set_status({"held": None}, 0.0)
    ff.set_margins({"C_r": 0.0005, "D_OM.upper": 1e-6}, 0.0)
    return fp, ff


def ramp_up(ff, hand, t_end=1.0):
    t = 0.0
    while t < t_end:
        t = round(t + 0.01, 6)
        ff.set_tip([0.0, 0.0, -0.0095], t)
        ff.set_status({"held": None}, t)
        ff.set_margins({"C_r": 0.0005, "D_OM.upper": 1e-6}, t)
        F = ff.update(hand, True, t)
    return F, t


def test_rate_limit_bounds_every_step_even_for_a_sudden_push():
    fp, ff = ready_force(rate_limit=20.0)
    hand = np.array([0.0, 0.0, -0.02])           # 10 mm beyond the tip at once: full force wanted
    last, t = np.zeros(3), 0.0
    for _ in range(50):
        t = round(t + 0.01, 6)
        ff.set_tip([0.0, 0.0, -0.0095], t)
        ff.set_status({"held": None}, t)
        ff.set_margins({"C_r": 0.0005}, t)
        F = ff.update(hand, True, t)
        assert np.linalg.norm(F - last) <= 20.0 * 0.01 + 1e-12
        last = F
    assert np.linalg.norm(last) == pytest.approx(3.3, abs=1e-3)
    assert last[2] > 0                            # pushes the hand back up, towards the needle


@pytest.mark.parametrize("fault", ["clutch", "status_stale", "tip_stale", "margins_stale", "held", "nan", "disabled"])
def test_force_drops_to_zero_at_once(fault):
    fp, ff = ready_force()
    hand = np.array([0.0, 0.0, -0.02])
    F, t = ramp_up(ff, hand)
    assert np.linalg.norm(F) == pytest.approx(3.3, abs=1e-3)
    t += 0.01
    engaged = True
    if fault == "clutch":
        engaged = False
    elif fault == "status_stale":
        t += fp.timeout
        ff.set_tip([0.0, 0.0, -0.0095], t)
        ff.set_margins({"C_r": 0.0005}, t)
    elif fault == "tip_stale":
        t += fp.timeout
        ff.set_status({"held": None}, t)
        ff.set_margins({"C_r": 0.0005}, t)
    elif fault == "margins_stale":
        t += fp.timeout
        ff.set_status({"held": None}, t)
        ff.set_tip([0.0, 0.0, -0.0095], t)
    elif fault == "held":
        ff.set_status({"held": "solver: failed"}, t)
    elif fault == "nan":
        ff.set_margins({"C_r": math.inf}, t)
    elif fault == "disabled":
        ff.p.enabled = False
    F = ff.update(hand, engaged, t)
    assert not F.any() and ff.reason, (fault, F, ff.reason)
    # and it ramps up again from zero afterwards (no jump back)
    if fault in ("clutch", "held", "nan"):
        ff.set_status({"held": None}, t)
        ff.set_margins({"C_r": 0.0005}, t)
        F2 = ff.update(hand, True, t + 0.01)
        assert np.linalg.norm(F2) <= fp.rate_limit * 0.01 + 1e-12


def test_no_input_means_no_force():
    ff = ForceFeedback(ForceParams(), (0.0, 0.0, 0.0), 0.01)
    assert not ff.update([0.0, 0.0, -0.02], True, 0.0).any() and "no needle tip" in ff.reason


def test_ignored_margins_do_not_bind_and_angular_margins_use_their_onset():
    fp, ff = ready_force()
    ff.set_margins({"D_OM.lower": 0.0, "C_i": 0.025, "C_r": 0.01}, 0.0)
    m, name = ff.binding_margin()
    assert name == "C_i" and m == pytest.approx(0.5)


def test_device_frame_rotation():
    R = rpy_matrix([90.0, 0.0, 0.0])              # Touch: y up -> world z up
    f_dev = ForceFeedback.device_force([0.0, 0.0, 1.0], R)
    assert np.allclose(f_dev, [0.0, 1.0, 0.0])    # world up is the device's y


# ------------------------------------------------------------------ the real node over DDS
def test_bridge_node_publishes_servo_cf_bounded_rate_limited_and_zero_on_release_and_stale(tmp_path, cell):
    """haptic_bridge (a real process) with the probe as device, needle arm and controller: the needle
    stays where it is while the hand pushes on down into the eye wall, then the clutch is released;
    then pushing again with the controller's status going silent."""
    import json as _json
    import time

    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from node_helpers import NodeProcess, Probe
    from sensor_msgs.msg import Joy
    from std_msgs.msg import Float64MultiArray, String

    from orbital_manipulation.bags.io import stamp_ns
    from orbital_manipulation.ros.msgs import LATCHED, STREAM_PUB, pose_msg

    fp = ForceParams()
    node = NodeProcess("haptic_bridge", tmp_path)
    probe = Probe("force_probe")
    try:
        n = probe.node
        pub = {"cp": n.create_publisher(PoseStamped, "/needle_arm/measured_cp", STREAM_PUB),
               "dev": n.create_publisher(PoseStamped, "/touch/measured_cp", STREAM_PUB),
               "btn": n.create_publisher(Joy, "/touch/buttons", STREAM_PUB),
               "status": n.create_publisher(String, "/controller/status", STREAM_PUB),
               "margins": n.create_publisher(Float64MultiArray, "/controller/margins", STREAM_PUB),
               "names": n.create_publisher(String, "/controller/margin_names", LATCHED)}
        pub["names"].publish(String(data=_json.dumps(["C_r", "D_OM.upper"])))
        probe.record(WrenchStamped, "/touch/servo_cf")
        forces = probe.msgs["/touch/servo_cf"]
        tip = cell.center + np.array([0.0, 0.0, -0.0095])          # 0.5 mm inside the clamp ball
        state = {"clutch": 1, "z": 0.0, "status": True, "last": 0.0, "t0": None}

        def tick():
            now = time.monotonic()
            if now - state["last"] < 0.01:                           # the probe's streams at 100 Hz
                return
            state["last"] = now
            stamp = n.get_clock().now().to_msg()
            pub["cp"].publish(pose_msg(tip, stamp=stamp))
            pub["btn"].publish(Joy(buttons=[state["clutch"]]))
            if state["status"]:
                pub["status"].publish(String(data=_json.dumps({"held": None, "mode": "orbital"})))
                pub["margins"].publish(Float64MultiArray(data=[0.0005, 1e-6]))
            if state["t0"] is not None:                            # the hand moves down at 40 mm/s (4 mm/s needle)
                state["z"] = -0.04 * (now - state["t0"])
            msg = pose_msg([0.0, 0.0, state["z"]], stamp=stamp)
            msg.header.frame_id = "touch_base"
            pub["dev"].publish(msg)

        def until(cond, timeout, what):
            def step():
                tick()
                return cond()
            probe.spin_until(step, timeout, what)

        def mag(m):
            return math.sqrt(m.wrench.force.x ** 2 + m.wrench.force.y ** 2 + m.wrench.force.z ** 2)

        until(lambda: len(forces) > 20, 60, "servo_cf from the bridge")
        assert all(mag(m) == 0.0 for m in forces), "force before any push"
        k0 = len(forces)
        state["t0"] = time.monotonic()
        until(lambda: forces and mag(forces[-1]) > fp.max_force - 0.01, 30, "the force saturating")
        until(lambda: len(forces) > k0 + 200, 30, "more servo_cf")   # keep pushing into saturation
        push = forces[k0:]
        mags = np.array([mag(m) for m in push])
        assert mags.max() <= fp.max_force + 1e-9
        assert all(m.header.frame_id == "touch_base" for m in push)
        assert all(m.wrench.force.z >= 0.0 and abs(m.wrench.force.x) < 1e-9 for m in push)   # back up, device frame
        t = np.array([stamp_ns(m.header.stamp) * 1e-9 for m in push])
        vectors = [[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in push]
        steps = np.linalg.norm(np.diff(vectors, axis=0), axis=1)
        allowed = fp.rate_limit * np.minimum(np.diff(t), MAX_FORCE_DT)
        # every change within the rate limit, except a drop to exactly zero: a fault (here: the
        # probe's 100 Hz streams stalling beyond the timeout on the loaded machine) zeroes at once
        dropped = mags[1:] == 0.0
        assert np.all((steps <= allowed + 1e-9) | dropped), (steps[~dropped].max(), np.diff(t).max())
        kept = np.where(dropped, 0.0, steps)
        print(f"\nnode: {len(push)} servo_cf during the push, largest step {kept.max():.3f} N "
              f"(allowed there {allowed[kept.argmax()]:.3f} N), max {mags.max():.3f} N, longest gap "
              f"{1e3 * np.diff(t).max():.1f} ms, rate limit {fp.rate_limit} N/s, {int(dropped.sum())} drops to 0 "
              f"(stale inputs)")
        # clutch release: the very next force is zero, and it stays zero
        state["clutch"] = 0
        k = len(forces)
        until(lambda: len(forces) > k + 10, 20, "servo_cf after the release")
        first_zero = next(i for i in range(k, len(forces)) if mag(forces[i]) == 0.0)
        assert all(mag(m) == 0.0 for m in forces[first_zero:])
        assert all(mag(m) >= fp.max_force - 0.1 for m in forces[k:first_zero]), "force decayed instead of dropping"
        # push again (re-engaged from the hand's new position), then the controller goes silent
        state.update(clutch=1, t0=time.monotonic(), z=0.0)
        until(lambda: forces and mag(forces[-1]) > 1.0, 30, "the force again")
        state["status"] = False
        k = len(forces)
        until(lambda: len(forces) > k and mag(forces[-1]) == 0.0, 20, "zero force on a silent controller")
        drop = next(i for i in range(k, len(forces)) if mag(forces[i]) == 0.0)
        assert mag(forces[drop - 1]) > 1.0, "the force ramped down instead of dropping at once"
        assert "timeout" not in node.output().lower() or node.proc.poll() is None
    finally:
        probe.close()
        assert node.stop() == 0, node.output()
