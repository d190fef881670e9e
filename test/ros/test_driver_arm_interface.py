"""The distributed layout's arm_interface with ``backend: ros2_control`` as a real process, against
a driver fake in the test process: it follows, and it ends with the issue's exit codes on a joint
missing from the driver's state (2) and on a driver that never speaks (1)."""

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from node_helpers import DEFAULT, write_params
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from orbital_manipulation.ros.drivers.fakes import FakeRos2Control

JOINTS = [f"joint{k}" for k in range(1, 7)]
CMD, STATE = "/ai/ctrl/commands", "/ai/joint_states"


def wait_until(cond, timeout=20.0, what="condition"):
    end = time.monotonic() + timeout
    ev = threading.Event()
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        ev.wait(0.01)


def start_arm_interface(tmp_path, connect_timeout=10.0):
    params = write_params(tmp_path / "driver.yaml", {"/needle_arm/arm_interface": {
        "backend": "ros2_control", "connect_timeout": connect_timeout,
        "ros2_control": {"command_topic": CMD, "state_topic": STATE, "joints": JOINTS, "period": 0.008}}})
    log = open(tmp_path / "arm_interface.log", "w")
    code = "from orbital_manipulation.ros.nodes.arm_interface import main; main()"
    proc = subprocess.Popen([sys.executable, "-c", code, "--ros-args", "--params-file", str(DEFAULT),
                             "--params-file", str(params), "-r", "__ns:=/needle_arm"],
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    return proc, tmp_path / "arm_interface.log"


def stop(proc, timeout=15.0):
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def test_follows_through_the_driver(tmp_path, ros, cell):
    ctx, add = ros
    q0 = cell.q0[cell.slices[0]]
    fake = add(FakeRos2Control(q0, 0.008, CMD, STATE, JOINTS, record=True, context=ctx))
    probe = add(Node("probe_ai", context=ctx))
    js, status = [], []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    probe.create_subscription(JointState, "/needle_arm/measured_js", js.append, 10)
    probe.create_subscription(String, "/needle_arm/status", lambda m: status.append(json.loads(m.data)), latched)
    servo = probe.create_publisher(JointState, "/needle_arm/servo_jp", 10)
    proc, log = start_arm_interface(tmp_path)
    try:
        wait_until(lambda: js and fake.received, what=f"measured_js and set-points:\n{log.read_text()}")
        np.testing.assert_allclose(js[-1].position, q0)              # the reference, at the measured state
        assert list(js[-1].name) == list(cell.joint_names[cell.slices[0]])
        np.testing.assert_allclose(fake.received[0][1], q0)
        wait_until(lambda: status and status[-1]["state"] == "following", what="following")
        target = q0 + 1e-4
        msg = JointState(position=[float(v) for v in target])
        wait_until(lambda: (servo.publish(msg), np.allclose(fake.command, target))[1], what="the set-point applied")
        fake.fault = "stall"
        wait_until(lambda: status[-1]["state"] == "holding" and "stale state" in status[-1]["reason"],
                   what="the stale hold")
        assert "needle_arm" in status[-1]["reason"]
    finally:
        code = stop(proc)
    assert code == 0, log.read_text()


def test_a_missing_joint_exits_2_naming_joint_and_topic(tmp_path, ros, cell):
    ctx, add = ros
    add(FakeRos2Control(cell.q0[cell.slices[0]], 0.008, CMD, STATE, JOINTS[:5] + ["wrist"], context=ctx))
    proc, log = start_arm_interface(tmp_path)
    try:
        code = proc.wait(30)
    finally:
        stop(proc)
    out = log.read_text()
    assert code == 2, out
    assert "'joint6'" in out and STATE in out


def test_no_driver_exits_1_naming_the_topic(tmp_path, ros):
    proc, log = start_arm_interface(tmp_path, connect_timeout=1.0)
    try:
        code = proc.wait(30)
    finally:
        stop(proc)
    out = log.read_text()
    assert code == 1, out
    assert STATE in out


@pytest.mark.parametrize("kind, topic", [("ros2_control", "/needle_arm/joint_states"),
                                         ("sas", "/light_guide_arm/sas_driver/get/joint_states")])
def test_the_fake_driver_cli_speaks_on_the_configured_topics(tmp_path, ros, cell, kind, topic):
    """``fake-driver <kind>`` (ros/drivers/fake_cli.py) with config/default.yaml's relative names."""
    ctx, add = ros
    probe = add(Node(f"probe_cli_{kind}", context=ctx))
    states = []
    probe.create_subscription(JointState, topic, states.append, 10)
    code = ("import argparse, sys; from orbital_manipulation.ros.drivers import fake_cli as m; "
            "p = argparse.ArgumentParser(); m.add_arguments(p); sys.exit(m.main(p.parse_args(sys.argv[1:])))")
    log = open(tmp_path / f"fake_{kind}.log", "w")
    proc = subprocess.Popen([sys.executable, "-c", code, kind], stdout=log, stderr=subprocess.STDOUT,
                            env=dict(os.environ))
    try:
        wait_until(lambda: len(states) > 5 or proc.poll() is not None, what=f"states on {topic}")
    finally:
        assert stop(proc) == 0, (tmp_path / f"fake_{kind}.log").read_text()
    assert states, (tmp_path / f"fake_{kind}.log").read_text()
    i = 0 if kind == "ros2_control" else 1
    q0 = cell.q0[cell.slices[i]]
    if kind == "ros2_control":      # the broadcaster's order (reversed) and one extra joint
        assert list(states[-1].name) == [f"joint{k}" for k in range(6, 0, -1)] + ["gripper_joint"]
        np.testing.assert_allclose(states[-1].position[:6], q0[::-1])
    else:                           # nameless, by index
        assert not states[-1].name
        np.testing.assert_allclose(states[-1].position, q0)
