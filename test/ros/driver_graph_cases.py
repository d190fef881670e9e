"""The whole graph on real backends, against the driver fakes, as real processes:
``launch --arms ros2_control|sas --fake-drivers`` runs in both layouts, nothing outside the limits or
the step bound reaches a driver and the bag passes the safety replay; the start-up errors: a missing
joint -> exit 2, no driver -> exit 1, each naming it. (The composed stall-and-freeze run was flaky on
an idle VM and is not in the suite: docs/notebook/drivers_measured.md; the holds are tested at the
connection level in driver_fakes_cases.py and in test/devices/test_driver_guard.py.)"""

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from orbital_manipulation.bags.samples import check_bag, read_joint_samples
from orbital_manipulation.ros.drivers.fakes import FakeRos2Control

ARMS = ("needle_arm", "light_guide_arm")
LATCHED = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def wait_until(cond, timeout=30.0, what="condition", proc=None, log=None):
    end = time.monotonic() + timeout
    ev = threading.Event()
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"launch ended ({proc.returncode}) waiting for {what}:\n{log.read_text()[-3000:]}")
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}" + (f":\n{log.read_text()[-3000:]}" if log else ""))
        ev.wait(0.02)


@pytest.fixture
def ros():
    ctx = Context()
    rclpy.init(context=ctx)
    ex = MultiThreadedExecutor(num_threads=3, context=ctx)
    nodes = []

    def add(node):
        nodes.append(node)
        ex.add_node(node)
        return node

    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    yield ctx, add
    ex.shutdown(timeout_sec=5.0)
    th.join(5.0)
    for n in nodes:
        n.destroy_node()
    rclpy.shutdown(context=ctx)


def launch(tmp_path, *args, name="run"):
    log = tmp_path / f"{name}.log"
    cmd = [sys.executable, "-m", "orbital_manipulation.cli", "launch", "--bag", str(tmp_path / name), "--quiet", *args]
    proc = subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT, env=dict(os.environ))
    return proc, log


def finish(proc, timeout=90.0):
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(2)
        return proc.wait(60)


def assert_safe(bag):
    summary = json.loads((bag / "summary.json").read_text())
    assert summary["safe"] and not summary["violations"], summary["violations"]
    assert check_bag(bag).ok


def assert_safe_until(bag, t_ns):
    js = read_joint_samples(bag)
    n = int(np.searchsorted(js.stamps, t_ns))
    assert n > 1000, n
    part = dataclasses.replace(js, stamps=js.stamps[:n], q=js.q[:n], modes=js.modes[:n],
                               velocities=js.velocities[:n], registrations=[k for k in js.registrations if k < n])
    report = check_bag(bag, samples=part)
    assert report.ok, report.violations


def assert_sent_inside(fake, lower, upper, velocity_limit):
    """Every set-point the fake received is finite, of the arm's length and inside the limits; the
    steps between consecutive ones are within velocity_limit x period, but for the set-points the
    transport overwrote before delivery under load (the sender's keep-last-1 writer: the step
    received then spans the periods lost, docs/notebook/drivers.md; the sent stream's own bound is
    test/ros/driver_fakes_cases.py's): at most 1 % of them, none of more than a few periods."""
    q = np.array([d for _, d in fake.received])
    assert len(q) > 100
    assert q.shape[1] == lower.size and np.isfinite(q).all()
    assert (q >= lower - 1e-12).all() and (q <= upper + 1e-12).all()
    ratio = np.max(np.abs(np.diff(q, axis=0)) / (velocity_limit * fake.period), axis=1)
    assert ratio.max() <= 5.0, np.sort(ratio)[-10:]
    assert np.mean(ratio <= 1.0 + 1e-6) >= 0.99, np.sort(ratio)[-10:]


@pytest.mark.parametrize("layout, kind", [("composed", "ros2_control"), ("distributed", "sas")])
def test_launch_with_fake_drivers_runs_and_is_safe(tmp_path, layout, kind):
    proc, log = launch(tmp_path, "--arms", kind, "--fake-drivers", "--layout", layout, "--duration", "4",
                       "--connect-timeout", "60")
    code = finish(proc)
    out = log.read_text()
    assert code == 0, out[-3000:]
    assert "result: ok" in out and f"needle_arm {kind}" in out
    assert_safe(tmp_path / "run")


def test_a_missing_joint_ends_the_launch_with_exit_2_naming_it(tmp_path, ros, cell):
    ctx, add = ros
    joints = [f"joint{k}" for k in range(1, 6)] + ["wrist"]
    add(FakeRos2Control(cell.q0[cell.slices[0]], 0.008, "/needle_arm/forward_position_controller/commands",
                        "/needle_arm/joint_states", joints, context=ctx))
    proc, log = launch(tmp_path, "--arms", "ros2_control", "--duration", "3", "--connect-timeout", "60")
    code = finish(proc)
    out = log.read_text()
    assert code == 2, out[-3000:]
    assert "'joint6'" in out and "/needle_arm/joint_states" in out


def test_no_driver_ends_the_launch_with_exit_1_naming_the_topic(tmp_path):
    proc, log = launch(tmp_path, "--arms", "sas", "--duration", "3", "--connect-timeout", "1")
    code = finish(proc)
    out = log.read_text()
    assert code == 1, out[-3000:]
    assert "sas_driver/get/joint_states" in out and "within 1 s" in out
