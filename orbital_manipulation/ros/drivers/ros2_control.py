"""An arm behind ros2_control: a ``position_controllers/JointGroupPositionController`` and the
``joint_state_broadcaster`` (ros2_controllers forward_command_controller/src/forward_controllers_base.cpp).

    command  std_msgs/Float64MultiArray on ``command_topic`` (``/<controller>/commands``): positions
             in rad, in the order of the controller's ``joints`` parameter (our ``joints``)
    state    sensor_msgs/JointState on ``state_topic``: the broadcaster's (hardware) order, maybe
             with joints the controller does not command; matched here by name

The controller re-applies its last command every cycle (no timeout), drops a message with a
non-finite value and is deactivated by one of the wrong length; it clamps nothing by default. So
every check is the guard's (devices/driver_guard.py), and a configured joint missing from the
state is a start-up error (exit 2) naming the joint and the topic.
"""

from __future__ import annotations

from orbital_manipulation.ros.drivers.connection import EXIT_MISMATCH, DriverConnection


class Ros2ControlConnection(DriverConnection):
    kind = "ros2_control"

    def __init__(self, node, backend, command_topic: str, state_topic: str, joints, connect_timeout: float = 0.0,
                 on_error=None, hosted: bool = False):
        self.joints = list(joints)
        if len(self.joints) != backend.n:
            raise ValueError(f"ros2_control.joints has {len(self.joints)} names, the arm has {backend.n} joints")
        self._names = None      # the last state's names and the index of each of our joints in it
        self._index = None
        super().__init__(node, backend, state_topic, command_topic, connect_timeout, on_error, hosted)

    def positions(self, msg):
        names = tuple(msg.name)
        if names != self._names:
            missing = [j for j in self.joints if j not in names]
            if missing:
                self.fail(EXIT_MISMATCH, f"{self.guard.name}: joint {missing[0]!r} is missing from the joint states "
                                         f"on {self.state_topic} (they name {list(names)}; "
                                         f"check ros2_control.joints)")
                return None
            self._names, self._index = names, [names.index(j) for j in self.joints]
        pos = msg.position
        if len(pos) != len(names):
            return []                 # the guard counts it as no state (wrong length)
        return [pos[k] for k in self._index]
