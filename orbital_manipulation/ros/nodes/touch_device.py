"""touch_device: a scripted haptic device that publishes like a real one (for the default and tests).

    ros2 run orbital_manipulation touch_device --ros-args --params-file config/default.yaml

Publishes:
    /touch/measured_cp  geometry_msgs/PoseStamped  device pose (frame ``frame_id``, m), at ``rate_hz``
    /touch/buttons      sensor_msgs/Joy            [clutch, 0] at ``buttons_rate_hz`` and on change

The motion is a named pattern of orbital_manipulation.devices.patterns (``pattern``: circle, raster,
csv) with a clutch schedule. With ``wait_for_subscriber`` the pattern clock starts when the first
subscriber of /touch/measured_cp has matched (the device sits at ``home``, clutch released, until
then), so a run does not lose its first seconds to discovery. ``wait_for.measured_cp`` and
``wait_for.buttons`` name nodes that must subscribe to that topic first: ``launch`` names its
recorder and the haptic bridge's, so the bag and the bridge see the pattern from t = 0 (on a loaded
machine one subscriber matched 2.6 s after another, and a bag lost the first clutch engage).
"""

from __future__ import annotations

from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import Joy

from orbital_manipulation.core.spec import ConfigError
from orbital_manipulation.devices.patterns import PatternError, make_pattern
from orbital_manipulation.ros.diagnostics import Diagnostics
from orbital_manipulation.ros.interfaces import absolute
from orbital_manipulation.ros.msgs import STREAM_PUB
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.realtime import apply_realtime
from orbital_manipulation.ros.runner import main_for


class TouchDevice(OMNode):
    def __init__(self):
        super().__init__("touch_device")
        p = self.params
        try:
            self.pattern = make_pattern(p["pattern"], p)
        except PatternError as exc:
            raise ConfigError(exc.key, str(exc).split(": ", 1)[1]) from exc
        self.home = p["home"]
        self.frame_id = p["frame_id"]
        self.wait = p["wait_for_subscriber"]
        self.wait_for = {"measured_cp": list(p["wait_for"]["measured_cp"]), "buttons": list(p["wait_for"]["buttons"])}
        self.t0 = None
        self.clutch = False
        self.pub = self.create_publisher(PoseStamped, absolute("/touch/measured_cp"), STREAM_PUB)
        self.pub_buttons = self.create_publisher(Joy, absolute("/touch/buttons"), STREAM_PUB)
        self.create_timer(1.0 / p["rate_hz"], self.tick)
        self.create_timer(1.0 / p["buttons_rate_hz"], self.publish_buttons)
        self.diagnostics = Diagnostics(self, hardware_id="scripted haptic device")
        self.diagnostics.update(Diagnostics.OK, "waiting for a subscriber" if self.wait else "playing",
                                lambda: {"pattern": p["pattern"], "clutch": self.clutch,
                                         "t (s)": 0.0 if self.t0 is None
                                         else (self.get_clock().now().nanoseconds - self.t0) * 1e-9})
        # the sampling thread (this one: the executor's timer) at real-time priority, as a real
        # device's driver: a sample is stamped, then published; preempted between the two by the
        # control host's threads, its latency grows (docs/reference/control_host.md)
        for w in apply_realtime(int(p["sched_priority"]), []):
            self.get_logger().warning(w.replace("the loop", "the device"))
        self.get_logger().info(f"pattern {p['pattern']} at {p['rate_hz']:.0f} Hz, clutch schedule "
                               f"{p['clutch_schedule']}" + (", waiting for a subscriber" if self.wait else "")
                               + "".join(f", {t} by {', '.join(n)}" for t, n in self.wait_for.items()
                                         if self.wait and n))

    def tick(self) -> None:
        now = self.get_clock().now()
        if self.t0 is None and self.listened():
            self.t0 = now.nanoseconds
            self.get_logger().info("pattern clock started")
            self.diagnostics.update(Diagnostics.OK, "playing")
        if self.t0 is None:
            position, quat, clutch = self.home, (0.0, 0.0, 0.0, 1.0), False
        else:
            t = (now.nanoseconds - self.t0) * 1e-9
            position, quat = self.pattern.pose(t)
            clutch = self.pattern.clutch(t)
        msg = PoseStamped()
        msg.header.stamp = now.to_msg()
        msg.header.frame_id = self.frame_id
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in quat)
        if clutch != self.clutch:
            self.clutch = clutch
            self.publish_buttons()
            self.get_logger().info("clutch " + ("held" if clutch else "released"))
        self.pub.publish(msg)

    def listened(self) -> bool:
        """Whether the pattern clock may start: with ``wait_for_subscriber``, a subscriber of
        /touch/measured_cp has matched, and each node named in ``wait_for`` subscribes to its topic
        (discovered by name, and at least as many subscribers matched)."""
        if not self.wait:
            return True
        if self.pub.get_subscription_count() == 0:
            return False
        for pub, names in ((self.pub, self.wait_for["measured_cp"]), (self.pub_buttons, self.wait_for["buttons"])):
            if not names:
                continue
            present = {i.node_name for i in self.get_subscriptions_info_by_topic(pub.topic_name)}
            if any(n not in present for n in names) or pub.get_subscription_count() < len(set(names)):
                return False
        return True

    def publish_buttons(self) -> None:
        msg = Joy()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.frame_id
        msg.buttons = [int(self.clutch), 0]
        self.pub_buttons.publish(msg)


main = main_for(TouchDevice, "touch_device")
