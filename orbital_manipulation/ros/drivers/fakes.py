"""Driver fakes: one arm's driver as the real one behaves (docs/notebook/drivers.md), for tests and
for a first run without hardware. They prove our side of the contract, not the real driver.

``FakeRos2Control`` copies ros2_controllers ``forward_command_controller/src/forward_controllers_base.cpp``
(JointGroupPositionController) with a ``joint_state_broadcaster`` and a mock hardware whose state
follows the command (ros2_control ``mock_components/GenericSystem``):
    the last command is applied again every period (no timeout); a message with a non-finite value
    is dropped; one of the wrong length deactivates the controller (no command is applied after it,
    as after the controller manager's deactivation); limits are not clamped; the state is
    published in the broadcaster's own order (ours reversed) with an extra joint.
``FakeSas`` copies SmartArm Stack ``sas_robot_driver/src/sas_robot_driver_ros.cpp``:
    the last target is held for ever, states carry no joint names, the limits are published on
    ``get/joint_positions_min|max``; a non-finite target is dropped and one of the wrong length
    stops the driver from applying targets (the real one would throw in its loop).

Both: the state is the command ``lag_periods`` periods ago, published every ``period``. Faults by
the ``fault`` parameter (``ros2 param set /<node> fault stall``) or the ``fault`` attribute:
``stall`` (no state published), ``freeze`` (the arm ignores commands, the state keeps coming),
``nan`` (NaN positions). ``received`` keeps every command message (time, values) when ``record``.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from orbital_manipulation.ros.drivers.sas import COMMAND_SUFFIX, LIMITS_SUFFIX, STATE_SUFFIX

FAULTS = ("none", "stall", "freeze", "nan")
#: what the real drivers use: the system default QoS (reliable, keep last 10)
DRIVER_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
EXTRA_JOINT = "gripper_joint"     # a joint the position controller does not command


class FakeDriver(Node):
    """The behaviour both fakes share (see the module docstring); subclasses name the topics."""

    kind = "driver"

    def __init__(self, node_name: str, q0, period: float, command_topic: str, state_topic: str,
                 lag_periods: int = 0, fault: str = "none", record: bool = False, **kwargs):
        super().__init__(node_name, **kwargs)
        self.q = np.array(q0, float)
        self.n = self.q.size
        self.command = self.q.copy()
        self.period = float(period)
        self._pipe = deque([self.q.copy()] * (int(lag_periods) + 1), maxlen=int(lag_periods) + 1)
        self.active = True
        self.record = record
        self.received: list[tuple[float, list]] = []
        self.dropped = 0
        self.states_published = 0
        self.last_state_time = None
        self.declare_parameter("fault", fault)
        self.fault = fault
        self.add_on_set_parameters_callback(self._on_set)
        sub = self.create_subscription(Float64MultiArray, command_topic, self.on_command, DRIVER_QOS)
        self.pub_state = self.create_publisher(JointState, state_topic, DRIVER_QOS)
        self.command_topic, self.state_topic = sub.topic_name, self.pub_state.topic_name
        self.create_timer(self.period, self.update)

    def _on_set(self, params):
        for p in params:
            if p.name == "fault":
                if p.value not in FAULTS:
                    return SetParametersResult(successful=False, reason=f"fault must be one of {FAULTS}")
                self.fault = p.value
        return SetParametersResult(successful=True)

    def on_command(self, msg) -> None:
        data = list(msg.data)
        if self.record:
            self.received.append((time.monotonic(), data))
        if not self.active:
            return
        if len(data) != self.n:
            self.active = False
            self.get_logger().error(f"{self.kind}: command of {len(data)} values for {self.n} joints: deactivated, "
                                    "no command is applied any more")
            return
        if not all(math.isfinite(v) for v in data):
            self.dropped += 1
            return
        self.command = np.array(data)

    def update(self) -> None:
        if self.fault != "freeze":
            self._pipe.append(self.command.copy())
            self.q = self._pipe[0].copy()
        if self.fault == "stall":
            return
        q = np.full(self.n, np.nan) if self.fault == "nan" else self.q
        self.publish_state(q)
        self.states_published += 1
        self.last_state_time = time.monotonic()

    def publish_state(self, q) -> None:
        raise NotImplementedError


class FakeRos2Control(FakeDriver):
    kind = "ros2_control"

    def __init__(self, q0, period, command_topic, state_topic, joints, node_name="fake_ros2_control", **kw):
        self.joints = list(joints)
        # the broadcaster's (hardware) order: not the controller's, and one joint more
        self.state_names = list(reversed(self.joints)) + [EXTRA_JOINT]
        super().__init__(node_name, q0, period, command_topic, state_topic, **kw)

    def publish_state(self, q) -> None:
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = self.state_names
        msg.position = [float(v) for v in q[::-1]] + [0.0]
        self.pub_state.publish(msg)


class FakeSas(FakeDriver):
    kind = "sas"
    LIMITS_EVERY = 10      # periods between two publications of the limits

    def __init__(self, q0, period, prefix, lower, upper, node_name="fake_sas", **kw):
        prefix = prefix.rstrip("/")
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        super().__init__(node_name, q0, period, prefix + COMMAND_SUFFIX, prefix + STATE_SUFFIX, **kw)
        self.pub_min = self.create_publisher(Float64MultiArray, prefix + LIMITS_SUFFIX["min"], DRIVER_QOS)
        self.pub_max = self.create_publisher(Float64MultiArray, prefix + LIMITS_SUFFIX["max"], DRIVER_QOS)
        self._count = 0

    def publish_state(self, q) -> None:
        msg = JointState()           # no names: matched by index
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.position = [float(v) for v in q]
        self.pub_state.publish(msg)
        if self._count % self.LIMITS_EVERY == 0:
            for pub, values in ((self.pub_min, self.lower), (self.pub_max, self.upper)):
                m = Float64MultiArray()
                m.data = [float(v) for v in values]
                pub.publish(m)
        self._count += 1
