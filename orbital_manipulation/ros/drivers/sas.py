"""An arm behind the SmartArm Stack's ``sas_robot_driver`` (src/sas_robot_driver_ros.cpp).

    command  std_msgs/Float64MultiArray on ``<prefix>/set/target_joint_positions`` (rad, depth 1);
             the last target is held for ever
    state    sensor_msgs/JointState WITHOUT names on ``<prefix>/get/joint_states``: matched by index
    limits   std_msgs/Float64MultiArray on ``<prefix>/get/joint_positions_min`` and ``..._max`` (rad),
             published, not enforced

The driver's limits are read when it publishes them: the first state is held back until both
arrived (or for ``LIMITS_WAIT`` s, for a driver that publishes none). Driver limits narrower than
the configured ones refuse the start (exit 2), naming the joint: our limits must be the tighter.
"""

from __future__ import annotations

import math
import time

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from orbital_manipulation.ros.drivers.connection import EXIT_MISMATCH, DriverConnection

# the driver's own names under its prefix (not this package's contract, ros/interfaces.py)
STATE_SUFFIX, COMMAND_SUFFIX = "/get/joint_states", "/set/target_joint_positions"
LIMITS_SUFFIX = {"min": "/get/joint_positions_min", "max": "/get/joint_positions_max"}
LIMITS_WAIT = 0.5     # s after the first state: a driver that published no limits by then has none
LIMITS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
SLACK = 1e-9          # rad: a driver limit equal to ours up to round-off is not narrower


class SasConnection(DriverConnection):
    kind = "sas"

    def __init__(self, node, backend, prefix: str, joint_names, connect_timeout: float = 0.0, on_error=None,
                 hosted: bool = False):
        self.prefix = prefix.rstrip("/")
        self.joint_names = list(joint_names)
        self.limits = {"min": None, "max": None}
        self.limits_checked = False
        self._first_state = None
        super().__init__(node, backend, self.prefix + STATE_SUFFIX, self.prefix + COMMAND_SUFFIX, connect_timeout,
                         on_error, hosted)
        for which, suffix in LIMITS_SUFFIX.items():
            node.create_subscription(Float64MultiArray, self.prefix + suffix,
                                     lambda msg, w=which: self._on_limits(w, msg), LIMITS_QOS)

    def positions(self, msg):
        if not self.limits_checked:
            now = time.monotonic()
            self._first_state = self._first_state or now
            if now - self._first_state < LIMITS_WAIT:
                return None
            self.limits_checked = True
            self.node.get_logger().warning(f"{self.guard.name}: no joint limits on {self.prefix}/get/"
                                           f"joint_positions_min|max within {LIMITS_WAIT} s: using the configured ones")
        return list(msg.position)

    def _on_limits(self, which: str, msg) -> None:
        self.limits[which] = np.asarray(msg.data, float)
        if self.limits["min"] is None or self.limits["max"] is None or self.error is not None:
            return
        reason = self.narrower(self.limits["min"], self.limits["max"])
        if reason is not None:
            self.fail(EXIT_MISMATCH, reason)
        self.limits_checked = True

    def narrower(self, lo, hi) -> str | None:
        """Why the driver's limits [lo, hi] do not contain the configured ones, or None."""
        g, topic = self.guard, f"{self.prefix}/get/joint_positions_min|max"
        if lo.size != g.n or hi.size != g.n:
            return f"{g.name}: {topic} give {lo.size}/{hi.size} limits, the arm has {g.n} joints"
        for j in range(g.n):
            if lo[j] > g.lower[j] + SLACK or hi[j] < g.upper[j] - SLACK:
                return (f"{g.name}: the sas driver's limits of joint {self.joint_names[j]} are narrower than the "
                        f"configured ones: driver [{math.degrees(lo[j]):.2f}, {math.degrees(hi[j]):.2f}] deg, "
                        f"configured [{math.degrees(g.lower[j]):.2f}, {math.degrees(g.upper[j]):.2f}] deg ({topic}); "
                        f"narrow joint_lower_deg/joint_upper_deg to the driver's")
        return None
