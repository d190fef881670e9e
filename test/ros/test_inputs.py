"""Real input devices through `orbital_manipulation launch` (real processes over DDS, localhost): a
small rclpy node in the test process stands in for each device's driver.

- ``--input crtk``: a fake CRTK device (sawSensablePhantom's topics: ``<device>/measured_cp``,
  ``<device>/button1``, recording ``<device>/servo_cf``): the needle target follows with the clutch
  held, not while released; a force pushed up against the eye wall is zeroed on release and at
  shutdown (the driver keeps the last force until a zero wrench comes).
- ``--input spacenav``: a fake spacenav ``/spacenav/joy``: the needle target moves at axes x
  max_speed, not inside the deadband, and holds on NaN axes and on silence.
- ``--input topic``: no device -> exit 1 after ``--connect-timeout 2`` naming the topic; a device
  that starts late -> the bag starts once it has spoken and the run lasts ``--duration``.

The graph runs at 250 Hz (arms 50 Hz) so that it fits on a shared 2-core machine, as test_graph.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from node_helpers import LaunchProcess

CENTER = np.array([0.0, 0.0, 0.30])      # config/default.yaml: the eye centre c
RHO = 0.012 - 0.002                      # the bridge's clamp ball: radius - clamp_margin
MAX_SPEED = 0.005                        # haptic_bridge.spacenav.max_speed (default)


def write_config(path: Path) -> Path:
    arm = {"ros__parameters": {"rate_hz": 50.0}}
    data = {"/**": {"ros__parameters": {"controller": {"rate_hz": 250.0}}},
            "/needle_arm/arm_interface": arm, "/light_guide_arm/arm_interface": arm}
    path.write_text(yaml.safe_dump(data))
    return path


def launch(tmp: Path, *args) -> LaunchProcess:
    """`launch --bag TMP/bag --quiet --config <the test's rates> ARGS` (``.bag``: the bag folder)."""
    bag = tmp / "bag"
    run = LaunchProcess(["--bag", bag, "--quiet", "--config", write_config(tmp / "rates.yaml"), *args], tmp)
    run.bag = bag
    return run


class FakeDevice:
    """A device driver stand-in: an rclpy node (own context, own executor thread) that publishes
    like ``kind`` ("crtk": sawSensablePhantom under ``ns``; "touch": the /touch/* contract;
    "spacenav": /spacenav/joy) once ``start()`` is called, and records what the graph sends back
    (``forces``: (time, |servo_cf|)), the needle target (``targets``: (time, xyz)) and the bridge's
    state (``states``)."""

    def __init__(self, kind: str, ns: str = "/arm_j", rate_hz: float = 200.0):
        import rclpy
        from geometry_msgs.msg import PoseStamped, WrenchStamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import Joy
        from std_msgs.msg import String

        from orbital_manipulation.ros.msgs import LATCHED, STREAM_PUB, STREAM_SUB

        self.kind, self.rclpy, self.Pose, self.Joy = kind, rclpy, PoseStamped, Joy
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("fake_input_device", context=self.ctx)
        self.lock = threading.Lock()
        self.position, self.velocity = np.zeros(3), np.zeros(3)
        self.axes, self.clutch, self.publishing = [0.0] * 6, False, False
        self.forces, self.targets, self.states = [], [], []
        self.first_sample_ns = None
        if kind == "spacenav":
            self.pub_joy = self.node.create_publisher(Joy, "/spacenav/joy", STREAM_PUB)
        else:
            pose, buttons = ((f"{ns}/measured_cp", f"{ns}/button1") if kind == "crtk"
                             else ("/touch/measured_cp", "/touch/buttons"))
            self.pub_pose = self.node.create_publisher(PoseStamped, pose, STREAM_PUB)
            self.pub_buttons = self.node.create_publisher(Joy, buttons, STREAM_PUB)
            force = f"{ns}/servo_cf" if kind == "crtk" else "/touch/servo_cf"
            self.node.create_subscription(WrenchStamped, force, self._on_force, STREAM_SUB)
        self.node.create_subscription(PoseStamped, "/needle_arm/servo_cp", self._on_target, STREAM_SUB)
        self.node.create_subscription(String, "/haptic/status", self._on_state, LATCHED)
        self.dt = 1.0 / rate_hz
        self.node.create_timer(self.dt, self._tick)
        self.node.create_timer(0.05, self._buttons)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:   # noqa: BLE001 - shutting down
                break

    def _on_force(self, msg):
        f = msg.wrench.force
        self.forces.append((time.monotonic(), math.sqrt(f.x * f.x + f.y * f.y + f.z * f.z)))

    def _on_target(self, msg):
        p = msg.pose.position
        self.targets.append((time.monotonic(), np.array([p.x, p.y, p.z])))

    def _on_state(self, msg):
        self.states.append((time.monotonic(), json.loads(msg.data)["state"]))

    def start(self):
        self.publishing = True
        return self

    def _tick(self):
        if not self.publishing:
            return
        now = self.node.get_clock().now()
        if self.first_sample_ns is None:
            self.first_sample_ns = now.nanoseconds
        if self.kind == "spacenav":
            msg = self.Joy()
            msg.header.stamp = now.to_msg()
            with self.lock:
                msg.axes = [float(a) for a in self.axes]
                msg.buttons = [int(self.clutch), 0]
            self.pub_joy.publish(msg)
            return
        with self.lock:
            self.position = self.position + self.velocity * self.dt
            p = self.position
        msg = self.Pose()
        msg.header.stamp = now.to_msg()
        msg.header.frame_id = "fake_device"
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
        msg.pose.orientation.w = 1.0
        self.pub_pose.publish(msg)

    def _buttons(self):
        if self.publishing and self.kind != "spacenav":
            msg = self.Joy()
            msg.header.stamp = self.node.get_clock().now().to_msg()
            msg.buttons = [int(self.clutch)] if self.kind == "crtk" else [int(self.clutch), 0]
            self.pub_buttons.publish(msg)

    def set(self, **state):
        with self.lock:
            for k, v in state.items():
                setattr(self, k, np.asarray(v, float) if k == "velocity" else v)
        if "clutch" in state:
            self._buttons()

    def wait(self, condition, timeout, what):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.02)   # polling a condition the executor thread updates

    def target_since(self, t0):
        return [(t, p) for t, p in list(self.targets) if t >= t0]

    def state(self):
        return self.states[-1][1] if self.states else None

    def close(self):
        self.publishing = False
        self.ctx.try_shutdown()
        self.thread.join(5)


@pytest.fixture
def device_factory():
    made = []

    def make(*args, **kw):
        made.append(FakeDevice(*args, **kw))
        return made[-1]

    yield make
    for d in made:
        d.close()


def displacement(samples):
    assert len(samples) >= 2, "no needle target in the window"
    return samples[-1][1] - samples[0][1]


# ------------------------------------------------------------------ --input topic: waiting for a device
def test_no_device_exits_1_after_the_connect_timeout_naming_the_topic(tmp_path):
    t0 = time.monotonic()
    run = launch(tmp_path, "--input", "topic", "--connect-timeout", "2", "--duration", "5")
    rc = run.finish(timeout=60)
    assert rc == 1, run.output
    assert time.monotonic() - t0 < 40
    assert "/touch/measured_cp" in run.output and "--connect-timeout 2 s" in run.output, run.output
    assert sum("waiting for the input device" in line for line in run.lines) == 1, run.output
    assert not run.bag.exists()                   # nothing started, nothing recorded


def test_a_late_device_starts_the_bag_and_the_duration_when_it_has_spoken(tmp_path, device_factory):
    from rosbags.highlevel import AnyReader

    dev = device_factory("touch")
    run = launch(tmp_path, "--input", "topic", "--connect-timeout", "0", "--duration", "3")
    deadline = time.monotonic() + 60
    while not any("waiting for the input device" in line for line in run.lines):
        assert time.monotonic() < deadline and run.proc.poll() is None, run.output
        time.sleep(0.1)
    time.sleep(4.0)        # the device starts late on purpose: the launcher must not record the wait
    assert run.proc.poll() is None and not run.bag.exists(), run.output
    dev.start()
    assert run.finish(timeout=240) == 0, run.output
    assert sum("waiting for the input device" in line for line in run.lines) == 1, run.output
    with AnyReader([run.bag]) as reader:
        start, duration = reader.start_time, reader.duration * 1e-9
    assert start >= dev.first_sample_ns, (start, dev.first_sample_ns)
    summary = json.loads((run.bag / "summary.json").read_text())
    assert summary["exit_code"] == 0 and 2.5 < summary["duration_s"] < 3.0 + 5.0, summary.get("duration_s")
    assert duration < 3.0 + 60.0                  # the run and the graph's start-up, not the wait
    wall = [ln for ln in run.lines if ln.startswith("graph connected")]
    assert wall and "running 3 s" in wall[0]


# ------------------------------------------------------------------ --input crtk
def test_crtk_device_follows_with_the_clutch_and_its_force_is_zeroed(tmp_path, device_factory):
    dev = device_factory("crtk", "/arm_j").start()
    run = launch(tmp_path, "--input", "crtk", "--device", "/arm_j", "--duration", "0").wait_connected()
    try:
        dev.wait(lambda: dev.state() == "released", 30, "the bridge released")
        time.sleep(0.5)            # the needle settles at its start (the released target is its tip)
        # released: the device moves, the needle target does not
        t0 = time.monotonic()
        dev.set(velocity=[0.02, 0.0, 0.0])
        time.sleep(0.8)
        assert np.linalg.norm(displacement(dev.target_since(t0))) < 2e-4
        # held: the target follows, scaled (0.1) and unrotated (rotation_rpy_deg 0)
        dev.set(velocity=[0.0, 0.0, 0.0], clutch=True)
        dev.wait(lambda: dev.state() == "engaged", 10, "engaged")
        t0 = time.monotonic()
        dev.set(velocity=[0.015, 0.0, 0.0])
        time.sleep(1.0)
        dev.set(velocity=[0.0, 0.0, 0.0])
        time.sleep(0.5)
        d = displacement(dev.target_since(t0))
        assert 0.8e-3 < d[0] < 2.0e-3 and abs(d[1]) < 3e-4 and abs(d[2]) < 3e-4, d
        # the hand far past the eye wall: the force builds; released: zero at once
        dev.set(velocity=[0.0, -0.3, 0.0])
        dev.wait(lambda: dev.forces and dev.forces[-1][1] > 0.5, 15, "a force against the eye wall")
        dev.set(velocity=[0.0, 0.0, 0.0], clutch=False)
        t_release = time.monotonic()
        time.sleep(0.6)
        after = [f for t, f in list(dev.forces) if t > t_release + 0.2]
        assert after and max(after) == 0.0, after[:10]
        # again, then shut the graph down with the force on: the last wrench the device gets is zero
        dev.set(clutch=True)
        dev.wait(lambda: dev.state() == "engaged", 10, "engaged again")
        dev.set(velocity=[0.0, 0.3, 0.0])
        dev.wait(lambda: dev.forces and dev.forces[-1][1] > 0.5, 15, "the force again")
    finally:
        rc = run.finish(interrupt=True)
    time.sleep(0.5)
    assert rc == 0, run.output
    assert dev.forces[-1][1] == 0.0, dev.forces[-5:]


# ------------------------------------------------------------------ --input spacenav
def test_spacenav_moves_the_target_at_axes_times_max_speed_and_holds_on_nan_and_silence(tmp_path,
                                                                                        device_factory):
    dev = device_factory("spacenav", rate_hz=100.0).start()
    run = launch(tmp_path, "--input", "spacenav", "--duration", "0").wait_connected()
    try:
        dev.wait(lambda: dev.targets, 30, "a needle target")
        dev.set(clutch=True)
        dev.wait(lambda: dev.state() == "engaged", 10, "engaged")
        # rate: 0.6 x max_speed along x, measured while the target is well inside the clamp ball
        dev.set(axes=[0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
        time.sleep(0.4)
        t0 = time.monotonic()
        time.sleep(1.2)
        window = [(t, p) for t, p in dev.target_since(t0) if np.linalg.norm(p - CENTER) < RHO - 5e-4]
        (ta, pa), (tb, pb) = window[0], window[-1]
        v = (pb - pa) / (tb - ta)
        assert abs(v[0] - 0.6 * MAX_SPEED) < 0.25 * 0.6 * MAX_SPEED and abs(v[1]) < 3e-4 and abs(v[2]) < 3e-4, v
        # inside the deadband (0.1): still
        dev.set(axes=[0.08, -0.05, 0.0, 0.0, 0.0, 0.0])
        time.sleep(0.3)
        t0 = time.monotonic()
        time.sleep(0.8)
        assert np.linalg.norm(displacement(dev.target_since(t0))) < 5e-5
        # NaN axes: rejected, the target holds
        dev.set(axes=[float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0])
        dev.wait(lambda: dev.state() == "rejected", 5, "rejected")
        t0 = time.monotonic()
        time.sleep(0.5)
        assert np.linalg.norm(displacement(dev.target_since(t0))) < 1e-4
        # good axes again, then silence: the bridge holds ("silent") and the target stops
        dev.set(axes=[-0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
        dev.wait(lambda: dev.state() == "engaged", 5, "engaged after NaN")
        time.sleep(0.3)
        dev.publishing = False
        dev.wait(lambda: dev.state() == "silent", 5, "silent")
        t0 = time.monotonic()
        time.sleep(0.5)
        assert np.linalg.norm(displacement(dev.target_since(t0))) < 1e-4
    finally:
        rc = run.finish(interrupt=True)
    assert rc == 0, run.output
