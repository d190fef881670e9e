"""Bad input to real node processes: each is rejected with a log line naming it, and
the node holds still instead of acting on it or crashing.

* haptic_bridge: device pose NaN/Inf, a 1 m jump, a stale stamp, a silent device -> the
  desired tip (servo_cp) stays at the last safe target; good input again -> no jump.
* vfi_controller (in namespace /bad, the probe plays both arms): joint states with wrong
  names, wrong length, NaN, outside the joint limits -> no motion is commanded (servo_jp
  velocity 0), the status and the log name what was rejected; good joint states -> tracking.
* parameter files: missing key, wrong type, negative gain, unknown key, an insertion point
  the initial shaft misses, an initial tip outside the eye -> the node exits with code 2 and
  an error naming the key.
"""

from __future__ import annotations

import copy
import json
import math
import time

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped
from node_helpers import DEFAULT, NodeProcess, Probe
from sensor_msgs.msg import JointState, Joy
from std_msgs.msg import String

from orbital_manipulation.ros.msgs import STREAM_PUB, joint_state_msg, pose_msg, position_from_msg


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("bad_input_logs")


@pytest.fixture(scope="module")
def probe():
    p = Probe("bad_input_probe")
    yield p
    p.close()


# ------------------------------------------------------------------ haptic bridge
@pytest.fixture(scope="module")
def bridge(logs, probe, cell_and_params):
    cell = cell_and_params[0]
    node = NodeProcess("haptic_bridge", logs)
    tip, R = cell.arms[0].tip_pose(cell.q0[cell.slices[0]])
    pubs = {"cp": probe.node.create_publisher(PoseStamped, "/needle_arm/measured_cp", STREAM_PUB),
            "dev": probe.node.create_publisher(PoseStamped, "/touch/measured_cp", STREAM_PUB),
            "btn": probe.node.create_publisher(Joy, "/touch/buttons", STREAM_PUB)}
    probe.record(PoseStamped, "/needle_arm/servo_cp")
    probe.latched(String, "/haptic/status")
    yield {"node": node, "pubs": pubs, "tip": tip, "R": R}
    assert node.stop() == 0, node.output()


class Device:
    """The probe as the haptic device and an ideal needle arm: publishes the needle tip (where
    the last servo_cp put it), the clutch held and a device position (``self.p``), each spin
    iteration at most every 5 ms."""

    def __init__(self, probe, b):
        self.probe, self.b = probe, b
        self.p = np.zeros(3)
        self.stamp_offset = 0.0
        self.silent = False
        self.last = 0.0

    def __call__(self):
        now = time.monotonic()
        if now - self.last < 0.005:
            return
        self.last = now
        clock = self.probe.node.get_clock()
        out = self.probe.msgs["/needle_arm/servo_cp"]
        tip = position_from_msg(out[-1]) if out else self.b["tip"]
        self.b["pubs"]["cp"].publish(pose_msg(tip, self.b["R"], stamp=clock.now().to_msg()))
        joy = Joy()
        joy.buttons = [1]
        self.b["pubs"]["btn"].publish(joy)
        if self.silent:
            return
        msg = pose_msg(self.p)
        t = clock.now().nanoseconds * 1e-9 - self.stamp_offset
        msg.header.stamp.sec, msg.header.stamp.nanosec = int(t), int((t % 1.0) * 1e9)
        self.b["pubs"]["dev"].publish(msg)


def haptic_state(probe):
    msgs = probe.msgs["/haptic/status"]
    return json.loads(msgs[-1].data)["state"] if msgs else None


def run(probe, dev, cond, timeout, what):
    def step():
        dev()
        return cond()
    probe.spin_until(step, timeout, what)


def targets_since(probe, k):
    return [position_from_msg(m) for m in probe.msgs["/needle_arm/servo_cp"][k:]]


def test_bridge_holds_on_nan_inf_jump_stale_and_silence_and_resumes_without_a_jump(probe, bridge):
    dev = Device(probe, bridge)
    out = probe.msgs["/needle_arm/servo_cp"]
    run(probe, dev, lambda: haptic_state(probe) == "engaged" and len(out) > 5, 60, "the bridge engaged")
    # move the device 20 mm (-> 2 mm of needle target) to have a target away from the start tip
    for x in np.linspace(0.0, 0.02, 40):
        dev.p = np.array([x, 0.0, 0.0])
        k = len(out)
        run(probe, dev, lambda: len(out) > k, 10, "servo_cp")
    run(probe, dev, lambda: np.linalg.norm(position_from_msg(out[-1]) - bridge["tip"]) > 0.0015, 20,
        "the target following the device")
    node = bridge["node"]
    cases = [("NaN", np.array([math.nan, 0.0, 0.0]), "rejected device position"),
             ("Inf", np.array([0.02, math.inf, 0.0]), "rejected device position"),
             ("1 m jump", np.array([1.02, 0.0, 0.0]), "jump of"),
             ("stale", None, "stale"),
             ("silent", None, "device silent")]
    for name, p, log_text in cases:
        good = dev.p.copy()
        held = position_from_msg(out[-1])
        k = len(out)
        if name == "stale":
            dev.stamp_offset = 5.0
        elif name == "silent":
            dev.silent = True
        else:
            dev.p = p
        state = "silent" if name == "silent" else "rejected"
        run(probe, dev, lambda: haptic_state(probe) == state, 20, f"the bridge holding on {name}")
        run(probe, dev, lambda: len(out) > k + 5, 20, f"servo_cp while holding ({name})")
        for x in targets_since(probe, k):
            assert np.all(np.isfinite(x)), name
            # holding: the target never leaves the last safe target (the tip it held at)
            assert np.linalg.norm(x - held) < 0.0025, (name, x, held)
        run(probe, dev, lambda: log_text in node.output(), 20, f"a log line naming the {name} input")
        # good input again: engaged, and the target continues from where it held (no jump)
        dev.p, dev.stamp_offset, dev.silent = good, 0.0, False
        k = len(out)
        run(probe, dev, lambda: haptic_state(probe) == "engaged" and len(out) > k + 5, 20, f"re-engaged after {name}")
        steps = np.linalg.norm(np.diff(np.array([held] + targets_since(probe, k)), axis=0), axis=1)
        assert steps.max() < 0.0005, (name, steps.max())
    assert node.proc.poll() is None, "the bridge must not crash on bad input"


# ------------------------------------------------------------------ controller joint states
@pytest.fixture(scope="module")
def controller(logs, probe):
    node = NodeProcess("vfi_controller", logs, ns="/bad", label="bad_vfi_controller")
    probe.record(JointState, "/bad/needle_arm/servo_jp")
    probe.record(String, "/bad/controller/status")
    yield node
    assert node.stop() == 0, node.output()


def test_controller_refuses_bad_joint_states_and_holds(probe, controller, cell):
    pubs = [probe.node.create_publisher(JointState, f"/bad/{a}/measured_js", STREAM_PUB) for a in cell.names]
    names = [list(cell.joint_names[s]) for s in cell.slices]
    q = [cell.q0[s].copy() for s in cell.slices]
    bad = {"msg": None}
    last = [0.0]

    def arms():
        now = time.monotonic()
        if now - last[0] < 0.002:
            return
        last[0] = now
        stamp = probe.node.get_clock().now().to_msg()
        pubs[0].publish(bad["msg"] if bad["msg"] is not None else joint_state_msg(names[0], q[0], stamp=stamp))
        pubs[1].publish(joint_state_msg(names[1], q[1], stamp=stamp))

    st = probe.msgs["/bad/controller/status"]
    cmd = probe.msgs["/bad/needle_arm/servo_jp"]

    def status():
        return json.loads(st[-1].data) if st else {}

    run(probe, arms, lambda: status().get("ok") and cmd, 60, "the controller commanding")
    wrong_names = joint_state_msg([n.replace("needle_arm_", "other_arm_") for n in names[0]], q[0])
    short = joint_state_msg(names[0][:5], q[0][:5])
    nan = joint_state_msg(names[0], np.r_[math.nan, q[0][1:]])
    lim = cell.upper[cell.slices[0]].copy()
    outside = joint_state_msg(names[0], np.r_[q[0][:2], lim[2] + 0.05, q[0][3:]])
    cases = [("wrong names", wrong_names, "missing joint"), ("wrong length", short, "missing joint"),
             ("NaN", nan, "not finite"), ("outside the joint limits", outside, "limit")]
    for name, msg, log_text in cases:
        bad["msg"] = msg
        run(probe, arms, lambda: (status().get("held") or "") != "" and not status().get("ok"), 20,
            f"the controller holding on {name}")
        k = len(cmd)
        run(probe, arms, lambda: len(cmd) > k + 5, 20, f"commands while holding ({name})")
        for m in cmd[k:]:
            assert not np.any(np.asarray(m.velocity)), (name, list(m.velocity))
            assert np.all(np.isfinite(m.position)), name
            if len(m.position):
                np.testing.assert_allclose(m.position, q[0], atol=1e-12)   # never the bad q
        run(probe, arms, lambda: log_text in controller.output(), 20, f"a log line naming the {name} input")
        bad["msg"] = None
        run(probe, arms, lambda: status().get("ok"), 20, f"tracking again after {name}")
    assert controller.proc.poll() is None


# ------------------------------------------------------------------ parameter files
def _complete(**edits):
    """The default parameter file with ``edits`` applied to the /** section (None deletes)."""
    data = copy.deepcopy(yaml.safe_load(DEFAULT.read_text()))
    for dotted, value in edits.items():
        d = data["/**"]["ros__parameters"]
        parts = dotted.split(".")
        for p in parts[:-1]:
            d = d[p]
        if value is None:
            del d[parts[-1]]
        else:
            d[parts[-1]] = value
    return data


@pytest.mark.parametrize("what, edits, key", [
    ("missing key", {"controller.constraints.rcm.gain": None}, "controller.constraints.rcm.gain"),
    ("wrong type", {"controller.eta": "fast"}, "controller.eta"),
    ("negative gain", {"controller.constraints.shaft.gain": -1.0}, "controller.constraints.shaft.gain"),
    ("unknown key", {"controller.constraints.rcm.safe_distanse": 0.001}, "controller.constraints.rcm.safe_distanse"),
    ("insertion point off the initial shaft", {"cell.needle_arm.insertion_azimuth_deg": 100.0},
     "cell.needle_arm.insertion_polar_deg"),
    ("initial tip outside the eye", {"cell.eye.radius": 0.004}, "cell.needle_arm.initial_joints_deg"),
])
def test_controller_refuses_to_start_on_a_bad_parameter_file_naming_the_key(logs, what, edits, key):
    path = logs / f"bad_{key.replace('.', '_')}.yaml"
    path.write_text(yaml.safe_dump(_complete(**edits), sort_keys=False))
    proc = NodeProcess("vfi_controller", logs, path, label=f"bad_params_{key}", base=None)
    code = proc.wait(120)
    out = proc.output()
    assert code == 2, (what, code, out)
    assert f"parameter '{key}'" in out, (what, out)
    assert "Traceback" not in out, out
