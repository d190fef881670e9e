"""haptic_bridge: the haptic device's pose and clutch -> the desired needle tip.

    ros2 run orbital_manipulation haptic_bridge --ros-args --params-file config/default.yaml

Subscribes:
    /touch/measured_cp     geometry_msgs/PoseStamped  device pose (device frame, m)
    /touch/buttons         sensor_msgs/Joy            button ``clutch_button`` (0) held = engaged
    /needle_arm/measured_cp geometry_msgs/PoseStamped the needle tip (world): the clutch anchor
    /spacenav/joy          sensor_msgs/Joy            instead of /touch/*, with ``input: spacenav``
Publishes:
    /needle_arm/servo_cp   geometry_msgs/PoseStamped  desired needle tip (world; orientation = the
                           needle's measured one, only the position is a command), one per device
                           sample (header stamp = the device sample's stamp, for latency tracing)
                           and at ``watchdog_rate_hz`` while holding with no device samples
    /haptic/status         std_msgs/String (latched)  JSON {"state": engaged|released|silent|
                           rejected|waiting, "rejected": count}, on every change
    /touch/servo_cf        geometry_msgs/WrenchStamped  force command to the device (CRTK servo_cf; device
                           frame = the frame_id of the device samples; N; torque 0): pushes the hand
                           back when a constraint or the eye wall holds the needle
                           (devices.haptic.ForceFeedback), one per device sample, at once zero on
                           clutch release / fault, and at ``watchdog_rate_hz`` while zero
Force feedback inputs (100 Hz): /controller/status (String JSON: "held"), /controller/margins
(Float64MultiArray) with /controller/margin_names (latched), and the measured tip above.

Live parameters: ``scale``, ``max_speed`` and ``cutoff_hz`` take effect while running
(``ros2 param set``; checked by the schema, a new scale re-anchors without a jump); every other
parameter is read-only.

The maths is orbital_manipulation.devices.haptic.HapticBridge (clutch without a jump, scaling, rotation,
tremor low-pass, speed limit, clamp to the ball |x - c| <= r - clamp_margin, silent/bad input
-> hold). A real device connects by remapping its topics onto /touch/* (``launch --input crtk
--device /arm`` remaps a CRTK Touch's ``measured_cp``, ``button1`` and ``servo_cf``).

``input: spacenav`` (``launch --input spacenav``): rate control from /spacenav/joy
(sensor_msgs/Joy) instead of /touch/*: devices.spacenav.SpaceNavRate turns the puck's axes into a
virtual device position that goes through the same HapticBridge (button ``clutch_button`` of the
same Joy held = engaged); no force is published. On shutdown a zero force goes to /touch/servo_cf
(a CRTK driver keeps the last force until a zero wrench comes).
"""

from __future__ import annotations

import collections
import json
import threading
import time

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import Joy
from std_msgs.msg import Float64MultiArray, String

from orbital_manipulation.bags.io import decode_cdr, stamp_ns
from orbital_manipulation.devices.haptic import ForceFeedback, ForceParams, HapticBridge, HapticParams
from orbital_manipulation.devices.spacenav import SpaceNavParams, SpaceNavRate
from orbital_manipulation.ros.diagnostics import Diagnostics
from orbital_manipulation.ros.interfaces import BRIDGE_INPUT_NAME, BRIDGE_INPUT_NAMESPACE, absolute
from orbital_manipulation.ros.msgs import LATCHED, STREAM_PUB, STREAM_SUB, pose_from_msg, pose_msg, time_msg
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.runner import main_for

#: the device's message type (/touch/measured_cp), as the typestore names it
DEVICE_TYPE = "geometry_msgs/msg/PoseStamped"


class HapticBridgeNode(OMNode):
    #: take effect while running (``ros2 param set /haptic_bridge scale 0.2``), checked by the schema
    LIVE = HapticBridge.LIVE

    def __init__(self, target_sink=None):
        """``target_sink(p, stamp_ns)``: in the control host (``control_host.hosted_bridge``),
        each target also goes straight to the control loop (the host's controller then reads no
        ``servo_cp``); returns why it was refused, or None. The host then also feeds the measured
        tip, the controller status and the margins in-process (``feed_tip``, ``feed_controller``)
        instead of this node subscribing to them: three 100 Hz topics fewer for its executor.

        Hosted, the device samples do not go through the executor: the device topic is read by
        the host's loop thread in its GIL reserve before each cycle and again at the cycle's
        start (``process_device``: the samples are
        taken from the subscription and run through the bridge's maths, so the target reaches the
        step of that cycle), and the host's publisher thread publishes what they produced
        (``publish_processed``), as a ros2_control controller manager reads its hardware
        interfaces in its loop. The subscription belongs to a node of its own,
        ``/haptic_bridge/device_input``, which no executor spins (an executor would take the
        samples first, through the GIL the loop needs)."""
        super().__init__("haptic_bridge")
        self.target_sink = target_sink
        self.hosted = target_sink is not None
        self._processed: collections.deque = collections.deque()   # hosted: (output, stamp) to publish
        # hosted: the loop thread runs the device samples, the publisher thread feeds the tip and
        # status and publishes, the executor thread runs the buttons and the watchdog
        self._lock = threading.Lock()
        p = self.params
        eye = p["cell"]["eye"]
        self.core = HapticBridge(HapticParams.from_config(p, eye["center"], eye["radius"]))
        self.frame_id = p["frame_id"]
        self._rot = None                     # the needle's measured orientation
        self._last_log = {}
        self._status = None
        self.pub = self.create_publisher(PoseStamped, absolute("/needle_arm/servo_cp"), STREAM_PUB)
        self.pub_status = self.create_publisher(String, absolute("/haptic/status"), LATCHED)
        self._input = None
        self.spacenav = SpaceNavRate(SpaceNavParams.from_config(p)) if p["input"] == "spacenav" else None
        if self.spacenav is not None:   # rate control: the executor runs the Joy samples
            self.create_subscription(Joy, absolute("/spacenav/joy"), self.on_spacenav, STREAM_SUB)
        elif self.hosted:   # read by the host's loop (process_device); no executor spins this node
            self._input = Node(BRIDGE_INPUT_NAME, namespace=BRIDGE_INPUT_NAMESPACE, context=self.context,
                               start_parameter_services=False)
            self._device_sub = self._input.create_subscription(PoseStamped, absolute("/touch/measured_cp"),
                                                               lambda msg: None, STREAM_SUB)
        else:
            self.create_subscription(PoseStamped, absolute("/touch/measured_cp"), self.on_device, STREAM_SUB)
        if self.spacenav is None:
            self.create_subscription(Joy, absolute("/touch/buttons"), self.on_buttons, STREAM_SUB)
        if not self.hosted:
            self.create_subscription(PoseStamped, absolute("/needle_arm/measured_cp"), self.on_tip, STREAM_SUB)
        self._last_pub = -1e9
        self._init_force(p, eye)
        self._watchdog_period = 1.0 / p["watchdog_rate_hz"]
        self.create_timer(self._watchdog_period, self.watchdog)
        self.diagnostics = Diagnostics(self, hardware_id="haptic device bridge")
        self.set_status("waiting")
        self.get_logger().info(
            f"scale {p['scale']}, rotation rpy {p['rotation_rpy_deg']} deg, low-pass {p['cutoff_hz']} Hz, "
            f"speed limit {1e3 * p['max_speed']:.1f} mm/s, clamp radius "
            f"{1e3 * (eye['radius'] - p['clamp_margin']):.1f} mm, timeout {1e3 * p['timeout']:.0f} ms")

    def cleanup(self) -> None:
        """A zero force to the device (a CRTK driver keeps the last one until told otherwise)."""
        if self.spacenav is None:
            try:
                with self._lock:
                    self.publish_force(lambda t: self.force.zero("shutdown"))
                # delivered before the node goes (reliable subscribers acknowledge it)
                self.pub_force.wait_for_all_acked(Duration(seconds=0.2))
                self.get_logger().info("zero force sent to the device (shutdown)")
            except Exception as exc:  # noqa: BLE001 - the context may be shutting down already
                print(f"haptic_bridge: no zero force sent at shutdown: {exc!r}", flush=True)
        if self._input is not None:
            self._input.destroy_node()

    def diagnostic_values(self) -> dict:
        c = self.core
        f = self.force
        return {"device state": c.status, "clutch": c.clutch, "rejected samples": c.rejected,
                "scale": c.p.scale, "max speed (mm/s)": 1e3 * c.p.max_speed, "cutoff (Hz)": c.p.cutoff_hz,
                # why the force is zero ("no needle tip", "controller status stale", ...), or "live"
                "force": f.reason or "live", "force (N)": float(np.linalg.norm(f.force)),
                "force binding": f.binding or ""}

    def apply_live(self, name: str, value) -> None:
        self.core.set_live(**{name: value})

    def now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def log(self, messages) -> None:
        """Log each line, at most once per second per kind (the text before the first ':')."""
        for m in messages:
            kind = m.split(":")[0][:40]
            t = time.monotonic()
            if t - self._last_log.get(kind, -1e9) >= 1.0 or not m.startswith("rejected"):
                self._last_log[kind] = t
                if m.startswith(("rejected", "device silent")):
                    self.get_logger().warn(m)
                else:
                    self.get_logger().info(m)

    def set_status(self, state: str) -> None:
        # /diagnostics: a silent device or rejected samples (the needle holds) are WARN
        self.diagnostics.update(Diagnostics.WARN if state in ("silent", "rejected") else Diagnostics.OK,
                                f"device {state}", self.diagnostic_values)
        if state != self._status:
            self._status = state
            msg = String()
            msg.data = json.dumps({"state": state, "rejected": self.core.rejected})
            self.pub_status.publish(msg)

    # ------------------------------------------------------------ inputs
    def on_tip(self, msg: PoseStamped) -> None:
        try:
            p, R = pose_from_msg(msg)
        except ValueError as exc:
            return self.log([f"rejected needle measured tip: {exc}"])
        self.feed_tip(p, R)

    def feed_tip(self, p, R) -> None:
        """The needle's measured tip (world) and orientation: the clutch anchor, the force's tip."""
        with self._lock:
            reason = self.core.set_tip(p)
            if reason:
                return self.log([reason])
            self._rot = R
            self.force.set_tip(p, self.now())

    def on_buttons(self, msg: Joy) -> None:
        with self._lock:
            self._drain()
            self.log(self.core.set_buttons(list(msg.buttons), self.now()))
            self.set_status(self.core.status)
            if not self.core.clutch:
                self.publish_force(lambda t: self.force.zero("clutch released"))

    def on_device(self, msg: PoseStamped) -> None:
        with self._lock:
            out, stamp = self._sample(msg)
            self.log(out.messages)
            self.publish(out, stamp)
            self.publish_force(lambda t: self.force.update(self.core.hand, out.engaged, t))

    def on_spacenav(self, msg: Joy) -> None:
        """A /spacenav/joy sample: its buttons (the clutch), then its axes as a virtual device
        position through the bridge's maths (devices.spacenav)."""
        with self._lock:
            now = self.now()
            messages = self.core.set_buttons(list(msg.buttons), now)
            stamp = stamp_ns(msg.header.stamp) * 1e-9
            position = self.spacenav.sample(msg.axes, now, self.core.p.scale)
            out = self.core.device(position, now, stamp or None)
            self.log(messages + out.messages)
            self.publish(out, msg.header.stamp if stamp else None)

    def _sample(self, msg: PoseStamped):
        """One device sample through the bridge's maths (the caller holds the lock): (output, the
        sample's header stamp, or None when it is unstamped)."""
        p = msg.pose.position
        stamp = stamp_ns(msg.header.stamp) * 1e-9
        out = self.core.device([p.x, p.y, p.z], self.now(), stamp or None)
        if msg.header.frame_id:
            self.force_frame = msg.header.frame_id
        return out, (msg.header.stamp if stamp else None)

    def process_device(self) -> bool:
        """(Hosted; the host's loop thread.) The device samples that arrived, oldest first,
        through the bridge's maths: each target goes to ``target_sink`` at once, what is to be
        published waits for ``publish_processed``. Never blocks: when another thread holds the
        bridge's lock the samples stay in the subscription for the next call (returns False)."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            self._drain()
        finally:
            self._lock.release()
        return True

    def _drain(self) -> None:
        """(Hosted.) The device samples waiting in the subscription through the maths (the caller
        holds the lock). The executor's buttons and watchdog callbacks drain first too, so the
        bridge sees samples and clutch changes in the order they arrived."""
        if self._input is None:
            return
        handle = self._device_sub.handle
        while True:
            # the sample's CDR bytes, decoded by the Jazzy typestore (rosbags): about half the cost of
            # rclpy's field-by-field conversion (measured: docs/notebook/control_host.md)
            with handle:         # what rclpy's executors do to take a message
                taken = handle.take_message(PoseStamped, True)
            if taken is None:
                return
            out, stamp = self._sample(decode_cdr(taken[0], DEVICE_TYPE))
            if out.target is not None:
                self._last_pub = time.monotonic()
                reason = self.target_sink(out.target, None if stamp is None else stamp_ns(stamp))
                if reason:
                    out.messages.append(f"rejected target: {reason}")
            self._processed.append((out, stamp))

    def publish_processed(self) -> bool:
        """(Hosted; the host's publisher thread.) Publishes what ``process_device`` produced: the
        log lines, servo_cp (for the record) and the force; returns whether there was any."""
        if not self._processed:
            return False
        with self._lock:
            while self._processed:
                out, stamp = self._processed.popleft()
                self.log(out.messages)
                # the decoded sample's stamp (rosbags) as rclpy's Time for servo_cp's header
                self.publish(out, None if stamp is None else time_msg(stamp_ns(stamp)), to_sink=False)
                self.publish_force(lambda t: self.force.update(self.core.hand, out.engaged, t))
        return True

    # ------------------------------------------------------------ force feedback (/touch/servo_cf)
    def _init_force(self, p, eye) -> None:
        self.force = ForceFeedback(ForceParams.from_config(p["force"]), eye["center"],
                                   eye["radius"] - p["clamp_margin"])
        self.force_frame = "touch_base"            # until a device sample names its frame
        self._margin_names = None
        self.pub_force = self.create_publisher(WrenchStamped, absolute("/touch/servo_cf"), STREAM_PUB)
        if not self.hosted:
            self.create_subscription(String, absolute("/controller/status"), self.on_controller_status, STREAM_SUB)
            self.create_subscription(Float64MultiArray, absolute("/controller/margins"), self.on_margins, STREAM_SUB)
            self.create_subscription(String, absolute("/controller/margin_names"), self.on_margin_names, LATCHED)

    def on_controller_status(self, msg: String) -> None:
        try:
            st = json.loads(msg.data)
        except ValueError:
            st = None
        if not isinstance(st, dict):
            return self.log(["rejected controller/status: not a JSON object"])
        self.feed_controller(st, None)

    def feed_controller(self, st: dict, margins: dict | None) -> None:
        """The controller's status (``held``) and, if given, its margins by name: the force's inputs."""
        with self._lock:
            now = self.now()
            self.force.set_status(st, now)
            if margins is not None:
                self.force.set_margins(margins, now)
            if st.get("held") and self.force.force.any():
                self.publish_force(lambda t: self.force.zero(f"controller holding: {st['held']}"))

    def on_margin_names(self, msg: String) -> None:
        try:
            names = json.loads(msg.data)
        except ValueError:
            names = None
        if isinstance(names, list) and all(isinstance(n, str) for n in names):
            self._margin_names = names

    def on_margins(self, msg: Float64MultiArray) -> None:
        if self._margin_names is None or len(msg.data) != len(self._margin_names):
            return
        with self._lock:
            self.force.set_margins(dict(zip(self._margin_names, (float(v) for v in msg.data))), self.now())

    def publish_force(self, compute) -> None:
        """Publish ``compute(t)`` (the world force at time t), stamped t, in the device frame
        (nothing for a SpaceMouse: it has no actuator)."""
        if self.spacenav is not None:
            return
        now = self.get_clock().now()
        f = ForceFeedback.device_force(compute(now.nanoseconds * 1e-9), self.core.R)
        msg = WrenchStamped()
        msg.header.stamp = now.to_msg()
        msg.header.frame_id = self.force_frame
        msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = (float(v) for v in f)
        self.pub_force.publish(msg)

    def watchdog(self) -> None:
        with self._lock:
            self._drain()
            self._watchdog()

    def _watchdog(self) -> None:
        out = self.core.check(self.now())
        self.log(out.messages)
        if not out.engaged or self.force.reason:       # silent device / stale inputs: keep the zero coming
            self.publish_force(lambda t: self.force.update(self.core.hand, out.engaged, t))
        if not out.engaged and time.monotonic() - self._last_pub > 0.5 * self._watchdog_period:
            self.publish(out, None)          # holding, device silent: keep the target alive
        else:
            self.set_status(out.status)

    def publish(self, out, stamp, to_sink: bool = True) -> None:
        """The status, the target to ``target_sink`` (unless ``to_sink`` is False: it went there
        already) and on servo_cp, stamped ``stamp`` (None: now)."""
        self.set_status(out.status if out.target is not None else "waiting")
        if out.target is None:
            return
        stamp = stamp if stamp is not None else self.get_clock().now().to_msg()
        self._last_pub = time.monotonic()
        if self.target_sink is not None and to_sink:
            reason = self.target_sink(out.target, stamp_ns(stamp))
            if reason:
                self.log([f"rejected target: {reason}"])
        self.pub.publish(pose_msg(out.target, self._rot, stamp=stamp, frame_id=self.frame_id))


main = main_for(HapticBridgeNode, "haptic_bridge")
