"""Faults in the composed layout: the control host (ros/control_host.py) holding the
controller and both arm interfaces in one loop thread.

Part 1, the host in this test process (real rclpy nodes over real DDS, a Probe in its own
context listening): faults injected into the running host's loop by replacing a method of the
real object (a step that takes three periods, a backend read that raises, a backend that refuses
its command). Each must hold both arms in the same cycle (the first command stamped after the
faulty call is a hold, on the full-rate record /controller/servo_jp), name the fault and the arm
in /controller/status (and /<arm>/status), and resume once the fault is gone.

Part 2 (test_host_graph.py): real processes, peers dying and the host killed.

No timing is asserted: only the order of events and what is reported.
"""

from __future__ import annotations

import gc
import json
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped
from node_helpers import DEFAULT, Probe
from std_msgs.msg import String
from test_faults import Driver  # the slow 2 mm circle on /needle_arm/servo_cp
from trajectory_msgs.msg import JointTrajectory

from orbital_manipulation.bags.io import joint_points, stamp_ns
from orbital_manipulation.ros.msgs import STREAM_PUB

RATE = 250.0
T = 1.0 / RATE
ARMS = ("needle_arm", "light_guide_arm")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("host_faults")


@pytest.fixture(scope="module")
def base(logs):
    """The default parameters at 250 Hz (a test process shares its GIL with the host)."""
    data = yaml.safe_load(DEFAULT.read_text())
    data["/**"]["ros__parameters"]["controller"]["rate_hz"] = RATE
    # normal scheduling: part 1 runs the host inside the test process (its threads would be FIFO)
    data["/**/control_host"]["ros__parameters"]["sched_priority"] = 0
    data["/**/control_host"]["ros__parameters"]["cpu_affinity"] = []         # nor pinned threads in it
    data["/**/control_host"]["ros__parameters"]["cpu_dma_latency_us"] = -1
    # the host without its own haptic bridge: these tests (and a bridge process in
    # test_host_graph) drive it on /needle_arm/servo_cp, the external-bridge configuration
    data["/**/control_host"]["ros__parameters"]["hosted_bridge"] = False
    path = logs / "host.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def make_probe(name):
    p = Probe(name)
    p.record(JointTrajectory, "/controller/servo_jp")
    p.record(String, "/controller/status")
    for a in ARMS:
        p.latched(String, f"/{a}/status")
    p.record(PoseStamped, "/needle_arm/measured_cp", keep=False)
    p.pub = p.node.create_publisher(PoseStamped, "/needle_arm/servo_cp", STREAM_PUB)
    return p


def status(probe):
    msgs = probe.msgs["/controller/status"]
    return json.loads(msgs[-1].data) if msgs else {}


def drive_until(probe, cond, timeout, what):
    driver = probe.driver

    def step():
        driver()
        return cond()
    probe.spin_until(step, timeout, what)


def commands(probe):
    """Every command of the host's full-rate record, in order: its JointTrajectory batches
    unpacked into one (stamp_ns, name, position, velocity) per command."""
    return [SimpleNamespace(stamp_ns=t, name=list(names), position=list(pos), velocity=list(vel))
            for t, names, pos, vel in joint_points(SimpleNamespace(
                stamps=[stamp_ns(m.header.stamp) for m in probe.msgs["/controller/servo_jp"]],
                messages=probe.msgs["/controller/servo_jp"]))]


def commands_after(probe, t_ns):
    return [m for m in commands(probe) if m.stamp_ns > t_ns]


def tracking(probe, since_ns=0):
    """Status ok and a few steps (with set-points) commanded after ``since_ns``."""
    steps = [m for m in commands_after(probe, since_ns) if len(m.position)]
    return status(probe).get("ok") is True and len(steps) > 10


# ------------------------------------------------------------------ part 1: the host in this process
@pytest.fixture(scope="module")
def host(base):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from orbital_manipulation.ros.control_host import ControlHost

    context = rclpy.get_default_context()
    rclpy.init(args=["--ros-args", "--params-file", str(base)])
    h = ControlHost()
    executor = SingleThreadedExecutor()
    for n in h.ros_nodes:
        executor.add_node(n)
    stop = threading.Event()

    def spin():
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    yield h
    stop.set()
    thread.join(5)
    h.cleanup()
    assert gc.isenabled()           # the collector is back once the loop stopped
    for n in h.ros_nodes:
        executor.remove_node(n)
        n.destroy_node()
    rclpy.try_shutdown()
    sys.setswitchinterval(0.005)


@pytest.fixture(scope="module")
def probe(host):
    p = make_probe("host_faults_probe")
    p.driver = Driver(p)
    yield p
    p.close()


def first_command_after(probe, t_ns, what):
    drive_until(probe, lambda: commands_after(probe, t_ns), 20, f"a command after {what}")
    return commands_after(probe, t_ns)[0]


def test_the_host_tracks_and_records_both_arms_every_cycle(host, probe):
    drive_until(probe, lambda: tracking(probe), 60, "the host tracking the target")
    m = commands(probe)[-1]
    assert list(m.name) == list(host.cell.joint_names) and len(m.position) == 12 and len(m.velocity) == 12
    st = status(probe)
    assert st["layout"] == "composed" and st["max_step_us"] > 0 and st["cycles"] > 0
    # no cyclic garbage collection inside the loop's cycles while it runs (control_host.start)
    assert not gc.isenabled()


def test_a_step_overrun_holds_both_arms_that_cycle_and_the_loop_recovers(host, probe):
    drive_until(probe, lambda: tracking(probe), 60, "tracking")
    ctl = host.loop.controller
    real = ctl.step
    fault = {"left": 1, "t": None}

    def slow(q, target):
        if fault["left"]:
            fault["left"] -= 1
            fault["t"] = time.time_ns()
            time.sleep(3 * T)          # the fault injected: a step that takes three periods
        return real(q, target)

    ctl.step = slow
    try:
        drive_until(probe, lambda: fault["t"] is not None, 20,
                    f"the slow step (loop alive {host.loop_thread.is_alive()}, exit {host.exit_code})")
        cmd = first_command_after(probe, fault["t"], "the slow step")
        assert len(cmd.position) == 0 and not np.any(cmd.velocity), "the late step was commanded"
        drive_until(probe, lambda: status(probe).get("overruns", 0) >= 1, 20, "the overrun in the status")
    finally:
        ctl.step = real
    drive_until(probe, lambda: tracking(probe, fault["t"]), 60, "tracking again after the overrun")
    held = [json.loads(m.data) for m in probe.msgs["/controller/status"]]
    assert any((s.get("held") or "").startswith("step overrun") for s in held)


def test_a_backend_read_failure_holds_both_arms_that_cycle_naming_the_arm(host, probe):
    drive_until(probe, lambda: tracking(probe), 60, "tracking")
    backend = host.arms[0].backend
    real = backend.read
    fault = {"on": True, "t": None}

    def broken():
        if fault["on"]:
            if fault["t"] is None:
                fault["t"] = time.time_ns()
            raise OSError("b-CAP link lost")       # the fault injected
        return real()

    backend.read = broken
    try:
        drive_until(probe, lambda: fault["t"] is not None, 20, "the failing read")
        cmd = first_command_after(probe, fault["t"], "the failing read")
        assert len(cmd.position) == 0 and not np.any(cmd.velocity), "a step was commanded after a failed read"
        drive_until(probe, lambda: "needle_arm" in (status(probe).get("held") or "")
                    and "backend read failed" in (status(probe).get("held") or ""), 20, "the status naming the arm")
        assert "b-CAP link lost" in status(probe)["held"]
        drive_until(probe, lambda: "backend read failed" in json.loads(probe.msgs["/needle_arm/status"][-1].data)
                    ["reason"], 20, "/needle_arm/status naming the fault")
        k = len(commands(probe))
        drive_until(probe, lambda: len(commands(probe)) > k + 10, 20, "commands while failing")
        assert all(len(m.position) == 0 for m in commands(probe)[k:])
    finally:
        fault["on"] = False
        backend.read = real
    t_back = time.time_ns()
    drive_until(probe, lambda: tracking(probe, t_back), 60, "tracking again after the read failure")


def test_a_refused_command_holds_both_arms_that_cycle_naming_the_arm(host, probe):
    drive_until(probe, lambda: tracking(probe), 60, "tracking")
    backend = host.arms[1].backend
    real = backend.command
    fault = {"left": 5, "t": None}

    def refusing(q_des, qdot):
        if fault["left"] and len(q_des):
            fault["left"] -= 1
            if fault["t"] is None:
                fault["t"] = time.time_ns()
            return "driver refused the set-point"   # the fault injected
        return real(q_des, qdot)

    backend.command = refusing
    try:
        drive_until(probe, lambda: fault["t"] is not None, 20, "the refused command")
        # the step was stamped before it was commanded; the first command stamped after the
        # refusal is the hold the host sent both arms in that cycle
        cmd = first_command_after(probe, fault["t"], "the refused command")
        assert len(cmd.position) == 0 and not np.any(cmd.velocity)
        held = [json.loads(m.data).get("held") or "" for m in probe.msgs["/controller/status"]]
        drive_until(probe, lambda: any("light_guide_arm command failed: driver refused" in (json.loads(m.data)
                    .get("held") or "") for m in probe.msgs["/controller/status"]), 20, "the status naming the arm")
        assert held is not None
    finally:
        backend.command = real
    t_back = time.time_ns()
    drive_until(probe, lambda: tracking(probe, t_back), 60, "tracking again after the refused commands")


