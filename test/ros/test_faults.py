"""Faults injected into real node processes: stall, kill, restart, stop the recorder.

One robot graph per module (two arm interfaces, the controller, a recorder), driven by a
probe that publishes a moving needle target. Each fault is injected while the arms move;
the time to standstill is measured from message stamps (the arms' measured_js header stamps,
the system clock, against the instant the signal was sent) and collected in ``TIMES``
(printed at the end of the module and, with ``OM_FAULTS_REPORT=file.json``, written there).
The tests assert the behaviour (the arms stop, the reason is reported, motion resumes from
the measured state without a jump, the bags are complete, readable and pass the independent
safety check), never a duration.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from node_helpers import DEFAULT, NodeProcess, Probe, write_params
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from orbital_manipulation.bags.io import stamp_ns
from orbital_manipulation.ros.msgs import STREAM_PUB, pose_msg, position_from_msg

ARMS = ("needle_arm", "light_guide_arm")
TIMES: dict[str, float] = {}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("fault_logs")


@pytest.fixture(scope="module")
def base(logs):
    """The default parameter file in fixed-RCM mode: the RCMs stay at the configured insertion
    points, so an arm interface can be restarted at its last measured configuration (the cell's
    start-up check wants the shaft through the insertion point)."""
    import yaml

    data = yaml.safe_load(DEFAULT.read_text())
    data["/**"]["ros__parameters"]["controller"]["mode"] = "fixed"
    path = logs / "fixed.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def probe():
    p = Probe("faults_probe")
    for a in ARMS:
        p.record(JointState, f"/{a}/measured_js")
        p.record(JointState, f"/{a}/servo_jp")
        p.latched(String, f"/{a}/status")
    p.record(PoseStamped, "/needle_arm/measured_cp", keep=False)
    p.record(String, "/controller/status")
    p.latched(String, "/recorder/status")
    p.pub = p.node.create_publisher(PoseStamped, "/needle_arm/servo_cp", STREAM_PUB)
    p.driver = Driver(p)
    yield p
    p.close()
    if TIMES:
        print("\ntime to standstill (s):", json.dumps(TIMES, indent=1))
        path = os.environ.get("OM_FAULTS_REPORT")
        if path:
            with open(path, "w") as fh:
                json.dump(TIMES, fh, indent=1)


def recorder(logs, base, name):
    params = write_params(logs / f"{name}.yaml", {"/**/recorder": {
        "bag_path": str(logs / name), "topics": [], "config_path": str(base)}})
    return NodeProcess("recorder", logs, params, label=name, base=base)


@pytest.fixture(scope="module")
def graph(logs, base, probe):
    nodes = {"rec_a": recorder(logs, base, "bag_a"),
             "needle_arm": NodeProcess("arm_interface", logs, ns="/needle_arm", base=base),
             "light_guide_arm": NodeProcess("arm_interface", logs, ns="/light_guide_arm", base=base),
             "controller": NodeProcess("vfi_controller", logs, base=base)}
    yield nodes
    for n in nodes.values():
        if n.proc.poll() is None:
            n.stop()


def status(probe):
    msgs = probe.msgs["/controller/status"]
    return json.loads(msgs[-1].data) if msgs else {}


class Driver:
    """Publishes a slow circle (2 mm radius, 4 s period) around the needle's start tip."""

    def __init__(self, probe):
        self.probe = probe
        self.center = None
        self.t0 = time.monotonic()
        self.last = 0.0

    def __call__(self):
        now = time.monotonic()
        if now - self.last < 0.01:      # 100 Hz is plenty for a 4 s circle
            return
        self.last = now
        cp = self.probe.msgs["/needle_arm/measured_cp"]
        if self.center is None:
            if not cp:
                return
            self.center = position_from_msg(cp[-1]) + np.array([-0.002, 0.0, 0.0])
        a = 2 * math.pi * (time.monotonic() - self.t0) / 4.0
        self.probe.pub.publish(pose_msg(self.center + 0.002 * np.array([math.cos(a), math.sin(a), 0.0])))


def drive_until(probe, driver, cond, timeout, what):
    def step():
        driver()
        return cond()
    probe.spin_until(step, timeout, what)


def moving(probe, arm="needle_arm", since=None, window=0.5):
    """Did the arm's measured position change within the last ``window`` s of its stamps (and
    after ``since``)? (Positions, not the velocity field: the sim arm makes each step at once and
    reports velocity 0 between steps, so on a slow loop most samples say 0 while the arm moves.)"""
    msgs = probe.msgs[f"/{arm}/measured_js"]
    if not msgs:
        return False
    start = stamp_ns(msgs[-1].header.stamp) - int(window * 1e9)
    if since is not None:
        start = max(start, since)
    recent = []
    for m in reversed(msgs):
        if stamp_ns(m.header.stamp) < start:
            break
        recent.append(m.position)
    return len(recent) > 1 and float(np.max(np.ptp(np.array(recent), axis=0))) > 1e-5


def standstill_after(probe, arm, t_ns):
    """Stamp (ns) of the first measured_js after t_ns from which the arm reports zero velocity
    and does not move any more (at least 20 samples), or None."""
    msgs = [m for m in probe.msgs[f"/{arm}/measured_js"] if stamp_ns(m.header.stamp) > t_ns]
    for k, m in enumerate(msgs):
        tail = msgs[k:]
        if len(tail) < 20:
            return None
        if all(not np.any(np.asarray(x.velocity)) for x in tail) and \
                all(np.array_equal(x.position, tail[0].position) for x in tail):
            return stamp_ns(m.header.stamp)
    return None


def wait_tracking(probe, driver, timeout=60):
    drive_until(probe, driver, lambda: status(probe).get("ok") and moving(probe), timeout,
                "the controller tracking and the needle moving")


# ------------------------------------------------------------------ the recorder
def test_recorder_sigterm_leaves_a_complete_bag_that_passes_the_safety_check(probe, graph, logs):
    from rosbags.highlevel import AnyReader

    from orbital_manipulation.bags.samples import check_bag

    driver = probe.driver
    wait_tracking(probe, driver)
    start = len(probe.msgs["/needle_arm/servo_jp"])
    drive_until(probe, driver, lambda: len(probe.msgs["/needle_arm/servo_jp"]) - start > 400, 60,
                "400 control steps of motion")
    assert graph["rec_a"].stop(signal.SIGTERM) == 0, graph["rec_a"].output()
    bag = logs / "bag_a"
    assert (bag / "metadata.yaml").is_file() and (bag / "params.yaml").is_file()
    with AnyReader([bag]) as reader:
        counts = {}
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)       # every message decodes
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
        assert sum(counts.values()) == reader.message_count
    assert counts.get("/needle_arm/measured_js", 0) > 100 and counts.get("/needle_arm/servo_jp", 0) > 100
    report = check_bag(bag)
    assert report.samples > 100
    assert report.ok, report.summary()


# ------------------------------------------------------------------ a target beyond reach
def _check_recorded(probe, cell, params, since_ns, start_q):
    """The independent safety check over the coordinated steps both arms executed (their joint
    states reached the set-points), as the probe received them since ``since_ns``."""
    from orbital_manipulation.core import safety_check as sc

    series, commands = [], []
    for i, arm in enumerate(ARMS):
        msgs = [m for m in probe.msgs[f"/{arm}/measured_js"] if stamp_ns(m.header.stamp) > since_ns]
        ts = np.array([stamp_ns(m.header.stamp) for m in msgs], dtype=np.int64)
        series.append((ts, np.array([m.position for m in msgs]), np.array([m.velocity for m in msgs])))
        commands.append({stamp_ns(m.header.stamp): (np.asarray(m.position), np.asarray(m.velocity))
                         for m in probe.msgs[f"/{arm}/servo_jp"]
                         if stamp_ns(m.header.stamp) > since_ns and len(m.position)})
    stamps, q, vel, _, _ = sc.executed_steps(series, commands)
    return sc.check_trajectory(cell, params, q, "fixed", times=(stamps - stamps[0]) * 1e-9, velocities=vel,
                               start_q=start_q)


@pytest.fixture(scope="module")
def pushed_outside(probe, graph, cell_and_params):
    """Pushes the needle towards a target 5 cm below the eye centre until it stopped at a
    boundary, once per module; returns the push's start (system clock, ns)."""
    cell = cell_and_params[0]
    driver = probe.driver
    drive_until(probe, driver, lambda: moving(probe), 30, "motion")
    since = time.time_ns()
    far = cell.center + np.array([0.0, 0.0, -0.05])       # 5 cm below the eye centre: through the retina
    start = position_from_msg(probe.msgs["/needle_arm/measured_cp"][-1])
    t0 = time.monotonic()
    ramp = 2.5     # s: the target moves from the tip to `far` at 20 mm/s, so the arms move before they hold

    def push():
        s = min(1.0, (time.monotonic() - t0) / ramp)
        probe.pub.publish(pose_msg(start + s * (far - start)))
        tip = position_from_msg(probe.msgs["/needle_arm/measured_cp"][-1]) - cell.center
        at_wall = np.linalg.norm(tip) > cell.radius - 0.5e-3
        st = status(probe)
        worst = st.get("worst") or [None, None]
        # stopped at a boundary: the eye wall, or another constraint on the way (the light guide
        # may not follow, C_t / C_i binding), or the step check holding the step
        bound = worst[1] is not None and worst[1] < 5e-5
        return s >= 1.0 and (at_wall or bound or "held: the step would cross" in (st.get("held") or ""))
    probe.spin_until(push, 60, "the needle stopped at a boundary on its way to a target outside the eye")
    probe.spin_until(lambda: all(stamp_ns(probe.msgs[f"/{a}/measured_js"][-1].header.stamp) > since + 10**9
                                 for a in ARMS), 30, "the joint states of the push received")
    return since


def test_a_target_outside_the_eye_stops_the_needle_at_the_wall_without_a_violation(probe, pushed_outside, cell, params):
    """A target 5 cm below the eye centre: the needle eye wall C_w (docs/reference/math.md sec. 5) stops the
    tip at the retina, or another constraint stops it on the way; no constraint is crossed."""
    params = dict(params, mode="fixed")
    since = pushed_outside
    last = {a: (stamp_ns(probe.msgs[f"/{a}/measured_js"][-1].header.stamp) - since) * 1e-9 for a in ARMS}
    report = _check_recorded(probe, cell, params, since, cell.q0)
    assert report.samples > 5, (report.samples, last)     # executed steps of the push (most are held)
    assert report.ok, report.summary()
    tip = position_from_msg(probe.msgs["/needle_arm/measured_cp"][-1]) - cell.center
    assert np.linalg.norm(tip) < cell.radius


def test_tracking_resumes_after_a_target_outside_the_eye(probe, pushed_outside):
    since = time.time_ns()
    drive_until(probe, probe.driver, lambda: status(probe).get("ok") and moving(probe, since=since),
                60, "tracking the circle again")


# ------------------------------------------------------------------ controller stalled / killed
def _arm_standstill(probe, t_ns, what):
    stops = {}
    for arm in ARMS:
        probe.spin_until(lambda arm=arm: standstill_after(probe, arm, t_ns) is not None, 20,
                         f"{arm} at a standstill after {what}")
        stops[arm] = (standstill_after(probe, arm, t_ns) - t_ns) * 1e-9
    return stops


def _last_command_ns(probe, before_ns=None):
    msgs = probe.msgs["/needle_arm/servo_jp"]
    return max(stamp_ns(m.header.stamp) for m in msgs if before_ns is None or stamp_ns(m.header.stamp) <= before_ns)


def test_stalled_controller_arms_stop_on_command_timeout_and_resume(probe, graph, logs, base, cell):
    from orbital_manipulation.bags.samples import check_bag

    rec = graph["rec_b"] = recorder(logs, base, "bag_b")
    driver = probe.driver
    # recording: recorder B's status says the joint states and commands of both arms arrive

    def recording():
        msgs = probe.msgs["/recorder/status"]
        if not msgs:
            return False
        topics = json.loads(msgs[-1].data)["topics"]
        return json.loads(msgs[-1].data)["bag"].endswith("bag_b") and all(
            topics.get(f"/{a}/{t}", 0) > 0 for a in ARMS for t in ("measured_js", "servo_jp"))
    drive_until(probe, driver, lambda: moving(probe) and recording(), 60, "recorder B recording")
    ctl = graph["controller"]
    t_sig = time.time_ns()
    ctl.proc.send_signal(signal.SIGSTOP)
    try:
        stops = _arm_standstill(probe, t_sig, "SIGSTOP of the controller")
        for arm in ARMS:
            probe.spin_until(lambda arm=arm: json.loads(probe.msgs[f"/{arm}/status"][-1].data)["reason"]
                             == "command timeout", 10, f"{arm} reporting the command timeout")
        TIMES["controller SIGSTOP -> needle_arm standstill"] = stops["needle_arm"]
        TIMES["controller SIGSTOP -> light_guide_arm standstill"] = stops["light_guide_arm"]
    finally:
        ctl.proc.send_signal(signal.SIGCONT)
    t_cont = time.time_ns()
    drive_until(probe, driver, lambda: moving(probe, since=t_cont) and all(
        json.loads(probe.msgs[f"/{a}/status"][-1].data)["state"] == "following" for a in ARMS), 30,
        "motion after SIGCONT, both arms following")
    # enough executed steps in bag B for the replay check to mean something (however slow the loop)
    drive_until(probe, driver, lambda: sum(1 for m in probe.msgs["/needle_arm/servo_jp"]
                                           if len(m.position) and stamp_ns(m.header.stamp) > t_cont) > 150, 60,
                "150 control steps after SIGCONT")
    assert rec.stop(signal.SIGINT) == 0, rec.output()
    # this bag starts mid-run: the controller registered at the arms' start, cell.q0
    report = check_bag(logs / "bag_b", start_q=cell.q0)
    assert report.samples > 100
    assert report.ok, report.summary()


@pytest.fixture(scope="module")
def restarted_controller(probe, graph, logs, base):
    """SIGKILL of the controller while the arms move, then a new controller, once per module.
    Waits until both arms stood still after the kill and the new controller tracks; returns
    the restart's instant (system clock, ns), the times to standstill (s) per arm and the new
    controller's status once it tracked."""
    driver = probe.driver
    drive_until(probe, driver, lambda: moving(probe), 30, "motion")
    t_sig = time.time_ns()
    graph["controller"].proc.kill()
    graph["controller"].wait(10)
    stops = _arm_standstill(probe, t_sig, "SIGKILL of the controller")
    TIMES["controller SIGKILL -> needle_arm standstill"] = stops["needle_arm"]
    TIMES["controller SIGKILL -> light_guide_arm standstill"] = stops["light_guide_arm"]
    # restart: it registers at the measured joint states and plans from them (no jump)
    probe.msgs["/controller/status"].clear()
    t_restart = time.time_ns()
    graph["controller"] = NodeProcess("vfi_controller", logs, label="vfi_controller_2", base=base)
    drive_until(probe, driver, lambda: status(probe).get("ok") and moving(probe, since=t_restart), 60,
                "the restarted controller tracking")
    return {"t_restart": t_restart, "stops": stops, "status": status(probe)}


def test_killed_controller_arms_stop_and_a_restarted_one_resumes_without_a_jump(restarted_controller):
    # the fixture waited for each of these (a timeout fails it, naming what did not happen)
    stops = restarted_controller["stops"]
    assert set(stops) == set(ARMS) and all(t >= 0 for t in stops.values()), stops   # both stood still
    assert restarted_controller["status"].get("ok"), restarted_controller["status"]  # the new one solves


def test_the_restarted_controller_commands_continue_from_the_measured_position(probe, cell, restarted_controller):
    _assert_commands_continue_from_measured(probe, cell, restarted_controller["t_restart"])


def _assert_commands_continue_from_measured(probe, cell, since_ns):
    """Every set-point after ``since_ns`` is within one control step at the velocity limits of
    the newest measured position before it (the arms never get a jump)."""
    from orbital_manipulation.ros.nodes.vfi_controller import MAX_STEP_PERIOD

    T = max(1.0 / 1000.0, MAX_STEP_PERIOD)   # a step integrates the elapsed period, at most this
    for i, arm in enumerate(ARMS):
        vmax = cell.velocity_limit[cell.slices[i]]
        js = [(stamp_ns(m.header.stamp), np.asarray(m.position)) for m in probe.msgs[f"/{arm}/measured_js"]]
        stamps = np.array([s for s, _ in js])
        cmds = [m for m in probe.msgs[f"/{arm}/servo_jp"] if stamp_ns(m.header.stamp) > since_ns]
        assert cmds, f"no servo_jp for {arm} after the restart"
        for m in cmds[:200]:
            if not len(m.position):
                continue   # a hold (velocity 0, no position)
            t_cmd = stamp_ns(m.header.stamp)
            k = np.searchsorted(stamps, t_cmd, side="right") - 1
            step = np.abs(np.asarray(m.position) - js[k][1])
            # the controller planned from a measured q at most (t_cmd - stamp_k) newer than the
            # one seen here (the probe may miss samples); the arm moves at most vmax meanwhile
            allowed = vmax * ((t_cmd - js[k][0]) * 1e-9 + T) + 1e-9
            assert np.all(step <= allowed), (arm, step, allowed)


# ------------------------------------------------------------------ an arm interface killed
def test_killed_arm_interface_holds_the_other_arm_and_a_restart_resumes(probe, graph, logs, base, cell):
    driver = probe.driver
    drive_until(probe, driver, lambda: moving(probe), 30, "motion")
    t_sig = time.time_ns()
    graph["needle_arm"].proc.kill()
    graph["needle_arm"].wait(10)
    t_kill_mono = time.monotonic()
    probe.spin_until(lambda: "stale joint states of ['needle_arm']" in (status(probe).get("held") or ""), 20,
                     "the controller holding and naming the dead arm")
    TIMES["needle arm_interface SIGKILL -> controller reports the hold (receipt)"] = time.monotonic() - t_kill_mono
    probe.spin_until(lambda: standstill_after(probe, "light_guide_arm", t_sig) is not None, 20,
                     "the light guide at a standstill")
    TIMES["needle arm_interface SIGKILL -> light_guide_arm standstill"] = \
        (standstill_after(probe, "light_guide_arm", t_sig) - t_sig) * 1e-9
    # the probe may lag behind the streams: take in the light guide's samples of the next 0.5 s
    # (the needle's last ones, sent before the kill, are in by then) and use the newest stamp
    probe.spin_until(lambda: stamp_ns(probe.msgs["/light_guide_arm/measured_js"][-1].header.stamp) >
                     t_sig + 5 * 10**8, 20, "the light guide's joint states of 0.5 s after the kill")
    last = max(probe.msgs["/needle_arm/measured_js"], key=lambda m: stamp_ns(m.header.stamp))
    # lockstep: after the needle arm's last report the light guide got at most the one step the
    # controller planned from it (the needle may have made its half unreported), then nothing
    # new: the graph held within 2 control cycles of the arm's death
    after = {tuple(m.position) for m in probe.msgs["/light_guide_arm/servo_jp"]
             if len(m.position) and stamp_ns(m.header.stamp) > stamp_ns(last.header.stamp)}
    assert len(after) <= 1, len(after)
    TIMES["needle arm_interface SIGKILL -> new light-guide set-points after the needle's last report"] = len(after)
    # restart with the arm where it was (a real arm reports its position; the sim starts at
    # cell.needle_arm.initial_joints_deg, so give it the last measured position)
    q_deg = [math.degrees(v) for v in last.position]
    at = write_params(logs / "needle_restart.yaml", {"/**": {"cell": {"needle_arm": {"initial_joints_deg": q_deg}}}})
    # a hold request keeps the controller still until this probe sees the restarted arm (discovery
    # matches the controller and the probe at different instants: without it the arm could make
    # steps before the probe's first sample)
    assert probe.call(Trigger, "/controller/hold", Trigger.Request()).success
    t_restart = time.time_ns()
    graph["needle_arm"] = NodeProcess("arm_interface", logs, at, ns="/needle_arm", label="needle_arm_2", base=base)
    probe.spin_until(lambda: any(stamp_ns(m.header.stamp) > t_restart for m in probe.msgs["/needle_arm/measured_js"]),
                     30, "the restarted arm's joint states")
    first = next(m for m in probe.msgs["/needle_arm/measured_js"] if stamp_ns(m.header.stamp) > t_restart)
    np.testing.assert_allclose(first.position, last.position, atol=1e-6)   # restarted where it stopped
    t_resume = time.time_ns()
    assert probe.call(Trigger, "/controller/resume", Trigger.Request()).success
    drive_until(probe, driver, lambda: status(probe).get("ok") and moving(probe, since=t_resume), 60,
                "tracking again after the restart")
    _assert_commands_continue_from_measured(probe, cell, t_resume)
