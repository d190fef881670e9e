"""The whole graph on real backends, against the driver fakes, as real processes:
``launch --arms ros2_control|sas``. In both layouts a graph on sas fakes (child processes, their
received set-points logged) follows; a stall and a freeze injected into one fake hold BOTH arms,
each status naming the arm and the reason; a stale hold resumes on its own, a tracking fault only
with /controller/resume, re-registered; nothing outside the limits or the step bound reaches a
driver; the bag passes the safety replay up to the freeze. Then ``--fake-drivers`` runs in both
layouts, and the start-up errors: a missing joint -> exit 2, no driver -> exit 1, each naming it."""

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from orbital_manipulation.bags.samples import check_bag, read_joint_samples
from orbital_manipulation.ros.drivers.fakes import FakeRos2Control
from orbital_manipulation.tools.bench.drivers import FakeChild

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


@pytest.mark.parametrize("layout", ["composed", "distributed"])
def test_the_graph_holds_both_arms_on_a_stall_and_a_freeze(tmp_path, ros, cell, layout):
    """The fakes run in processes of their own (``tools/bench/drivers.py`` ``FakeChild``: faults by
    stdin, the set-points received written at the end; SCHED_FIFO where granted, as a driver runs)."""
    ctx, add = ros
    fakes = {a: FakeChild("sas", a, 0.004, tmp_path) for a in ARMS}
    probe = add(Node("probe_driver_graph", context=ctx))
    status = {a: [] for a in ARMS}
    ctl, regs = [], []
    for a in ARMS:
        probe.create_subscription(String, f"/{a}/status", lambda m, a=a: status[a].append(json.loads(m.data)),
                                  LATCHED)
    probe.create_subscription(String, "/controller/status", lambda m: ctl.append(json.loads(m.data)), 10)
    probe.create_subscription(JointState, "/controller/registration", regs.append, LATCHED)
    resume = probe.create_client(Trigger, "/controller/resume")
    proc, log = launch(tmp_path, "--arms", "sas", "--layout", layout, "--duration", "0", "--connect-timeout", "60")

    def states(*want):
        return all(status[a] and status[a][-1]["state"] == w for a, w in zip(ARMS, want))

    def call_resume():
        wait_until(resume.service_is_ready, 10, "/controller/resume")
        future = resume.call_async(Trigger.Request())
        wait_until(future.done, 10, "the resume response")
        return future.result()

    def following(timeout=60.0):
        """Both arms following, the controller solving; a tracking fault the machine's load caused
        before a fault is injected (a starved fake lags) is resumed."""
        def ok():
            if any(status[a] and "tracking fault" in status[a][-1]["reason"] for a in ARMS):
                call_resume()
            return states("following", "following") and ctl and ctl[-1]["ok"]
        wait_until(ok, timeout, "both arms following", proc, log)

    def steps_made(n):
        s0 = ctl[-1]["steps"]
        wait_until(lambda: ctl[-1]["steps"] >= s0 + n, 60, f"{n} more steps", proc, log)

    try:
        wait_until(lambda: ctl, 90, "the controller's status", proc, log)
        following()
        steps_made(1500)
        following()
        n_regs = len(regs)
        # a stall of the needle arm's driver: both arms hold (stale, partner); it resumes on its own
        fakes["needle_arm"].fault("stall")
        wait_until(lambda: states("holding", "holding"), 10, "both arms holding on the stall", proc, log)
        assert "needle_arm: stale state" in status["needle_arm"][-1]["reason"]
        assert "needle_arm" in status["light_guide_arm"][-1]["reason"]
        wait_until(lambda: ctl[-1]["held"] and "needle_arm: stale state" in ctl[-1]["held"], 10,
                   "/controller/status naming the stall", proc, log)
        if layout == "composed":
            assert ctl[-1]["drivers"]["needle_arm"][0] == "holding"
        fakes["needle_arm"].fault("none")
        wait_until(lambda: states("following", "following") and ctl[-1]["ok"], 20, "resumed after the stall", proc,
                   log)
        wait_until(lambda: len(regs) > n_regs, 10, "re-registered after the stall", proc, log)
        following()
        steps_made(200)
        # a freeze of the light guide's arm: a tracking fault, both hold; only /controller/resume releases it
        n_regs = len(regs)
        t_freeze_ns = time.time_ns()
        fakes["light_guide_arm"].fault("freeze")
        wait_until(lambda: status["light_guide_arm"][-1]["state"] == "holding"
                   and "tracking fault" in status["light_guide_arm"][-1]["reason"], 20, "the tracking fault", proc, log)
        wait_until(lambda: states("holding", "holding"), 5, "both arms holding on the freeze", proc, log)
        assert "light_guide_arm" in status["needle_arm"][-1]["reason"]
        # the controller's statuses from its own hold on (it learns of the guards' later than this
        # probe in the distributed layout; one topic keeps its order)
        wait_until(lambda: ctl[-1]["held"] and "light_guide_arm: tracking fault" in ctl[-1]["held"], 10,
                   "/controller/status naming the freeze", proc, log)
        fakes["light_guide_arm"].fault("none")      # the arm follows again: the hold stays until a resume
        n_ctl, n_status = len(ctl), {a: len(status[a]) for a in ARMS}
        wait_until(lambda: len(ctl) >= n_ctl + 50, 30, "50 more controller statuses", proc, log)
        moved = [c for c in ctl[n_ctl:] if not c["held"]]
        assert not moved, f"the controller moved during a tracking-fault hold: {moved[:2]}"
        assert all(len(status[a]) == n_status[a] for a in ARMS) and states("holding", "holding"), \
            "a tracking fault resumed on its own"
        res = call_resume()
        assert res.success, res.message

        def unsafe():
            return any(status[a] and "unsafe configuration" in status[a][-1]["reason"] for a in ARMS) or \
                bool(ctl and ctl[-1]["held"] and "not resumed" in ctl[-1]["held"]) or "not resumed:" in log.read_text()

        # the frozen arm stands where it stopped, its partner where the plan took it: motion resumes
        # only if that configuration passes the start-up check, else both arms hold, saying why (the
        # statuses published before the resume still name the tracking fault: not an outcome)
        wait_until(lambda: unsafe() or (states("following", "following") and ctl[-1]["ok"] and len(regs) > n_regs),
                   30, "resumed and re-registered, or refused as unsafe", proc, log)
        if not unsafe():
            following(30)    # (a stale hold of the load right after the resume may stand off: resumed too)
    finally:
        proc.send_signal(2)
        code = finish(proc)
        for f in fakes.values():
            f.close()
    # after the freeze the light guide stands where it stopped, the needle where the plan took it: a
    # configuration the controller never planned, which may be outside the VFIs
    # (docs/notebook/drivers_measured.md), so the launch may end 4 and the replay is checked up to the freeze
    assert code in (0, 4), log.read_text()[-3000:]
    assert_safe_until(tmp_path / "run", t_freeze_ns)
    for i, a in enumerate(ARMS):
        sl = cell.slices[i]
        assert_sent_inside(fakes[a], cell.lower[sl], cell.upper[sl], cell.velocity_limit[sl])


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
