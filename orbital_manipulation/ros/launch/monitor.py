"""The launcher's monitor: a small rclpy node that tells when the graph is connected and prints
live progress."""

from __future__ import annotations

import collections
import json
import math
import time

from orbital_manipulation.bags.figures import tracking_errors
from orbital_manipulation.ros.interfaces import BRIDGE_INPUT_NAME, BRIDGE_INPUT_NAMESPACE, absolute
from orbital_manipulation.ros.launch.config import NodeSpec, node_specs

#: the control-rate streams the monitor takes only the first message of, and that the recorder
#: must subscribe before the other nodes start
FIRST_ONLY = (absolute("/needle_arm/measured_js"), absolute("/light_guide_arm/measured_js"),
              absolute("/needle_arm/servo_jp"))


class Monitor:
    """A small rclpy node in the launcher: connection conditions and live progress."""

    def __init__(self, input_mode: str, device=None):
        """``device``: the external input device (``inputs.DeviceInput``; None: the scripted
        touch_device on /touch/*), whose samples the monitor counts (``device_spoke``) and stamps
        for the live latency."""
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState, Joy
        from std_msgs.msg import String

        from orbital_manipulation.bags.io import stamp_ns
        from orbital_manipulation.ros.msgs import LATCHED, STREAM_SUB

        self.rclpy = rclpy
        self.node = rclpy.create_node("om_launcher")
        self.count = {}
        self.last = {}
        self.input_mode = input_mode
        self.device_topic = device.topic if device is not None else absolute("/touch/measured_cp")
        self._once = {}
        self._done = []

        def counter(topic, keep=False, once=False):
            def cb(msg):
                self.count[topic] = self.count.get(topic, 0) + 1
                if keep:
                    self.last[topic] = msg
                if once and topic in self._once:      # only the first message matters: stop
                    self._done.append(self._once.pop(topic))
            return cb

        def sub(msgtype, topic, qos=STREAM_SUB, keep=False, once=False, raw=False):
            s = self.node.create_subscription(msgtype, topic, counter(topic, keep, once), qos, raw=raw)
            if once:
                self._once[topic] = s

        # high-rate streams: only their first message (the monitor must not load the machine)
        for topic in FIRST_ONLY:
            sub(JointState, topic, once=True, raw=True)
        # live latency: device sample -> the first arm command planned with it, both from stamps
        # (the controller's status ``target_uses``), the bag summary's "controller's stamps" figure
        self.touch_stamps = collections.deque(maxlen=4000)
        self.touch_set = set()
        self.latency_ns: list[int] = []

        def on_touch(msg):
            st = stamp_ns(msg.header.stamp)
            if len(self.touch_stamps) == self.touch_stamps.maxlen:
                self.touch_set.discard(self.touch_stamps[0])
            self.touch_stamps.append(st)
            self.touch_set.add(st)
            self.count[self.device_topic] = self.count.get(self.device_topic, 0) + 1

        def on_status(msg):
            topic = "/controller/status"
            self.count[topic] = self.count.get(topic, 0) + 1
            self.last[topic] = msg
            if self.measuring:
                try:
                    uses = json.loads(msg.data).get("target_uses", ())
                except (ValueError, AttributeError):
                    uses = ()
                self.latency_ns += [int(c) - int(t) for t, c in uses if int(t) in self.touch_set]

        def on_target(msg):
            st = stamp_ns(msg.header.stamp)
            self.count["/needle_arm/servo_cp"] = self.count.get("/needle_arm/servo_cp", 0) + 1
            self.last["/needle_arm/servo_cp"] = msg
            p = msg.pose.position
            self.targets.append((st, (p.x, p.y, p.z)))

        self.measuring = False
        # the recent targets (stamp, position): the live tip error pairs the newest tip with the
        # target in force at its stamp, not with the newest target (10 s of them at 100 Hz)
        self.targets = collections.deque(maxlen=1000)
        self.node.create_subscription(Joy if device is not None and device.kind == "joy" else PoseStamped,
                                      self.device_topic, on_touch, STREAM_SUB)
        self.node.create_subscription(PoseStamped, absolute("/needle_arm/servo_cp"), on_target, STREAM_SUB)
        sub(PoseStamped, absolute("/needle_arm/measured_cp"), keep=True)
        sub(PoseStamped, absolute("/eye/measured_cp"), keep=True)
        self.node.create_subscription(String, absolute("/controller/status"), on_status, STREAM_SUB)
        sub(String, absolute("/haptic/status"), LATCHED, keep=True)
        # what the recorder has written (every second): the run's duration starts once the bag holds
        # both arms' joint states and the commands, not when the graph could have sent them (the
        # recorder's readers may match the publishers seconds after the monitor's on a loaded machine)
        sub(String, absolute("/recorder/status"), LATCHED, keep=True)
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)

    def spin(self, seconds: float):
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            self.executor.spin_once(timeout_sec=min(left, 0.05))
            while self._done:
                self.node.destroy_subscription(self._done.pop())

    def missing(self, specs: list[NodeSpec]) -> list[str]:
        """What the connected graph still lacks, each naming the node responsible."""
        out = []
        present = {(ns.rstrip("/") or "") + "/" + n for n, ns in self.node.get_node_names_and_namespaces()}
        for s in node_specs(specs):
            full = (s.namespace or "") + "/" + s.name
            if full not in present:
                out.append(f"{s.label}: not in the ROS graph")
        firsts = {
            "/needle_arm/measured_js": "needle_arm/arm_interface: no /needle_arm/measured_js",
            "/light_guide_arm/measured_js": "light_guide_arm/arm_interface: no /light_guide_arm/measured_js",
            "/needle_arm/servo_jp": "vfi_controller: no /needle_arm/servo_jp",
            "/controller/status": "vfi_controller: no /controller/status",
            "/needle_arm/servo_cp": "haptic_bridge: no /needle_arm/servo_cp (needs /needle_arm/measured_cp)",
            "/eye/measured_cp": "eye_model: no /eye/measured_cp",
        }
        if self.input_mode == "scripted":
            firsts["/touch/measured_cp"] = "touch_device: no /touch/measured_cp"
        for topic, text in firsts.items():
            if not self.count.get(topic):
                out.append(text)
        subs = {i.node_name for i in self.node.get_subscriptions_info_by_topic("/needle_arm/servo_jp")}
        if "recorder" not in subs:
            out.append("recorder: not subscribed to /needle_arm/servo_jp")
        else:
            unwritten = self.unrecorded()
            if unwritten:
                out.append(f"recorder: nothing written yet of {', '.join(unwritten)}")
        subs = {(i.node_namespace, i.node_name)
                for i in self.node.get_subscriptions_info_by_topic(self.device_topic)}
        if ("/", "haptic_bridge") not in subs and (BRIDGE_INPUT_NAMESPACE, BRIDGE_INPUT_NAME) not in subs:
            out.append(f"haptic_bridge: not subscribed to {self.device_topic}")
        return out

    def unrecorded(self) -> list[str]:
        """The control-rate streams (``FIRST_ONLY``) the recorder records but of which its last
        status shows no message written (all of them before its first status)."""
        msg = self.last.get("/recorder/status")
        if msg is None:
            return list(FIRST_ONLY)
        try:
            written = json.loads(msg.data).get("topics", {})
        except (ValueError, AttributeError):
            return list(FIRST_ONLY)
        return [t for t in FIRST_ONLY if t in written and not written[t]]

    def recorder_ready(self) -> bool:
        """The recorder subscribes to both arms' joint states and the needle commands."""
        return all("recorder" in {i.node_name for i in self.node.get_subscriptions_info_by_topic(t)}
                   for t in FIRST_ONLY)

    def device_spoke(self) -> bool:
        """Whether a sample of the input device has arrived."""
        return self.count.get(self.device_topic, 0) > 0

    def tracking_error(self) -> float | None:
        """The newest measured needle tip against the target in force when it was measured (the
        bag summary's pairing, ``tracking_errors``), in m; None before both arrived."""
        tip = self.last.get("/needle_arm/measured_cp")
        if tip is None or not self.targets:
            return None
        stamps, positions = zip(*self.targets)
        from orbital_manipulation.bags.io import stamp_ns

        err = tracking_errors(stamps, positions, [stamp_ns(tip.header.stamp)],
                              [[tip.pose.position.x, tip.pose.position.y, tip.pose.position.z]])
        return float(err[0]) if err.size else None

    def progress(self) -> str:
        parts = []
        st = self.last.get("/controller/status")
        status = {}
        if st is not None:
            try:
                status = json.loads(st.data)
            except ValueError:
                pass
        if "rate_hz" in status:
            parts.append(f"control {float(status['rate_hz']):6.0f} Hz")
        err = self.tracking_error()
        if err is not None:
            parts.append(f"tip error {1e3 * err:5.2f} mm")
        eye = self.last.get("/eye/measured_cp")
        if eye is not None:
            w = min(1.0, abs(eye.pose.orientation.w))
            parts.append(f"eye {math.degrees(2 * math.acos(w)):5.1f} deg")
        if status:
            parts.append(f"{status.get('mode', '?')} {status.get('held') or status.get('status', '')}"[:40])
        hs = self.last.get("/haptic/status")
        if hs is not None:
            try:
                parts.append("clutch " + json.loads(hs.data).get("state", "?"))
            except ValueError:
                pass
        return "  ".join(parts)

    def close(self):
        try:
            self.executor.remove_node(self.node)
            self.node.destroy_node()
        except Exception:
            pass


