"""The interface contract in one place: node list, topic names, message types, QoS, rates.

Used by the nodes and the control host (topic names), the launcher (node list, layouts), the
recorder (``CONTRACT_TOPICS``, ``LATCHED_TOPICS``), the bench and the tests.
This module imports no rclpy at import time (the tools read it ROS-free);
``qos_profile(kind)`` builds the rclpy ``QoSProfile`` of a kind on demand.

Names are CRTK-style (as dVRK): arm ``needle_arm`` (R1), ``light_guide_arm`` (R2), haptic
device ``touch``. Topic and service names below are absolute and written only here: a node
takes every name it publishes, subscribes, serves or calls through ``absolute(name)``,
``relative(name)`` (the robot-side nodes: a node started in a namespace then publishes under
it) or ``arm_relative(leaf)`` (the arm interface, started in ``/<arm>``), which refuse a name
that is not in the contract; ``test/ros/test_interfaces.py`` checks every such call of the nodes
without starting one.
"""

from __future__ import annotations

from dataclasses import dataclass

from orbital_manipulation.bags.topics import ARMS, PACKED_COMMAND_TOPIC, PACKED_JOINT_TOPIC

#: the rclpy nodes (console scripts ``ros2 run orbital_manipulation <node>``)
NODES = ("arm_interface", "vfi_controller", "haptic_bridge", "eye_model", "touch_device", "recorder", "viewer")
#: the composed control host (one process: vfi_controller + both arm_interface nodes, one loop thread)
HOST = "control_host"
#: every executable the package installs for ``ros2 run`` (console scripts in setup.py)
EXECUTABLES = NODES + (HOST,)
#: the layouts of the launcher: ``composed`` (default) runs the control host, ``distributed``
#: the controller and the two arm interfaces as separate processes in lockstep over topics
LAYOUTS = ("composed", "distributed")


@dataclass(frozen=True)
class Topic:
    name: str           # absolute name
    type: str           # ROS 2 message type, pkg/msg/Name
    qos: str            # kind of QoS (see QOS): "stream" | "latched"
    source: str         # the node (or external driver) that publishes it
    rate: str           # how often, in words (the host's decimation is stated here)


def _arm_topics():
    out = []
    for a in ARMS:
        out += [
            Topic(f"/{a}/measured_js", "sensor_msgs/msg/JointState", "stream", f"{a}/arm_interface",
                  "distributed: at arm_interface.rate_hz and after every set-point (control rate); "
                  "composed: arm_interface.rate_hz (decimated; the full-rate record is /controller/measured_js)"),
            Topic(f"/{a}/servo_jp", "sensor_msgs/msg/JointState", "stream", "vfi_controller",
                  "distributed: every command (control rate); composed: every hold and change of hold, "
                  "steps decimated to arm_interface.rate_hz (full rate: /controller/servo_jp)"),
            Topic(f"/{a}/measured_cp", "geometry_msgs/msg/PoseStamped", "stream", f"{a}/arm_interface",
                  "arm_interface.cp_rate_hz"),
            Topic(f"/{a}/status", "std_msgs/msg/String", "latched", f"{a}/arm_interface", "on change"),
        ]
    return out


#: every topic of the contract, in a stable order
TOPICS: tuple[Topic, ...] = (
    Topic("/touch/measured_cp", "geometry_msgs/msg/PoseStamped", "stream", "touch_device (or a device driver)",
          "touch_device.rate_hz"),
    Topic("/touch/buttons", "sensor_msgs/msg/Joy", "stream", "touch_device (or a device driver)",
          "touch_device.buttons_rate_hz and on change"),
    Topic("/spacenav/joy", "sensor_msgs/msg/Joy", "stream", "spacenav (a SpaceMouse driver; launch --input spacenav)",
          "on the puck's events; zeros once still"),
    Topic("/needle_arm/servo_cp", "geometry_msgs/msg/PoseStamped", "stream", "haptic_bridge", "per device sample"),
    Topic("/haptic/status", "std_msgs/msg/String", "latched", "haptic_bridge", "on change"),
    Topic("/touch/servo_cf", "geometry_msgs/msg/WrenchStamped", "stream", "haptic_bridge",
          "per device sample, at once zero on clutch release / fault, watchdog_rate_hz while zero"),
    *_arm_topics(),
    Topic("/eye/measured_cp", "geometry_msgs/msg/PoseStamped", "stream", "eye_model", "eye_model.rate_hz"),
    Topic("/eye/markers", "visualization_msgs/msg/MarkerArray", "stream", "eye_model",
          "eye_model.markers_rate_hz (at most rate_hz)"),
    Topic("/eye/angle", "std_msgs/msg/Float64", "stream", "eye_model", "eye_model.rate_hz"),
    Topic("/eye/tilt", "std_msgs/msg/Float64", "stream", "eye_model", "eye_model.rate_hz"),
    Topic("/controller/status", "std_msgs/msg/String", "stream", "vfi_controller",
          "vfi_controller.publish_rate_hz and on every change"),
    Topic("/controller/margins", "std_msgs/msg/Float64MultiArray", "stream", "vfi_controller",
          "vfi_controller.publish_rate_hz"),
    Topic("/controller/margin_names", "std_msgs/msg/String", "latched", "vfi_controller", "once"),
    Topic("/controller/mode", "std_msgs/msg/String", "latched", "vfi_controller", "on change"),
    Topic("/controller/registration", "sensor_msgs/msg/JointState", "latched", "vfi_controller",
          "at start and every mode switch"),
    Topic("/controller/rcm", "geometry_msgs/msg/PoseArray", "stream", "vfi_controller",
          "vfi_controller.publish_rate_hz"),
    # the composed host's full-rate record of the loop (both arms in one point, one stamp per
    # point; control_host.record_batch points per message):
    Topic("/controller/servo_jp", "trajectory_msgs/msg/JointTrajectory", "stream", "control_host",
          "composed only: one point per command of the loop (control rate), both arms' set-points and "
          "velocities, record_batch points per message"),
    Topic("/controller/measured_js", "trajectory_msgs/msg/JointTrajectory", "stream", "control_host",
          "composed only: one point per cycle (control rate), both arms' joint states as read by the loop, "
          "record_batch points per message"),
    Topic("/robot_description", "std_msgs/msg/String", "latched", "vfi_controller", "once"),
    Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "stream", "every node",
          "1 Hz and at once on a change of level or message (at most 10 Hz)"),
)

#: topics of the graph that the recorder does not record: its own progress (it would record
#: itself); published all the same, so named here like every other topic
UNRECORDED_TOPICS: tuple[Topic, ...] = (
    Topic("/recorder/status", "std_msgs/msg/String", "latched", "recorder",
          "every second: JSON {bag, messages, topics: {topic: messages written}}"),
)

BY_NAME = {t.name: t for t in TOPICS + UNRECORDED_TOPICS}

#: topic -> message type (what the recorder records by default)
CONTRACT_TOPICS: dict[str, str] = {t.name: t.type for t in TOPICS}
#: topics published transient local: subscribers (the recorder) subscribe the same way
LATCHED_TOPICS: tuple[str, ...] = tuple(t.name for t in TOPICS if t.qos == "latched")
#: topics that run at the control rate in the distributed layout (subscribers beware)
CONTROL_RATE_TOPICS = tuple(f"/{a}/{t}" for a in ARMS for t in ("measured_js", "servo_jp")) + (
    PACKED_JOINT_TOPIC, PACKED_COMMAND_TOPIC)



@dataclass(frozen=True)
class Service:
    name: str           # absolute name
    type: str           # ROS 2 service type, pkg/srv/Name
    server: str         # the node that serves it
    meaning: str


#: every service of the contract (the viewer and scripts call them)
SERVICES: tuple[Service, ...] = (
    Service("/controller/set_orbital", "std_srvs/srv/SetBool", "vfi_controller",
            "true = orbital manipulation, false = fixed RCMs; applied at the next lockstep boundary"),
    Service("/controller/hold", "std_srvs/srv/Trigger", "vfi_controller", "hold still until resumed"),
    Service("/controller/resume", "std_srvs/srv/Trigger", "vfi_controller", "release a hold"),
    # a real backend (ros2_control | sas): the operator clears a driver hold (a tracking fault) per arm
    *(Service(f"/{a}/driver_resume", "std_srvs/srv/Trigger", f"{a}/arm_interface",
              "real backend: leave the driver guard's hold (a tracking fault needs it) with a fresh state")
      for a in ARMS),
)


# ------------------------------------------------------------------ names as the nodes use them
#: every name a node may publish, subscribe, serve or call (absolute)
NAMES = frozenset(BY_NAME) | {s.name for s in SERVICES}


def absolute(name: str) -> str:
    """``name`` itself, once checked against the contract (a topic or service of ``TOPICS``,
    ``UNRECORDED_TOPICS`` or ``SERVICES``); a name that is not there raises ``ValueError``
    naming it. For the nodes that publish at a fixed place whatever their namespace
    (``haptic_bridge``, ``touch_device``, ``/diagnostics``) and for the launcher's monitor."""
    if name not in NAMES:
        raise ValueError(f"{name!r} is not a topic or service of the contract (ros/interfaces.py: "
                         "TOPICS, UNRECORDED_TOPICS, SERVICES): add it there first")
    return name


def relative(name: str) -> str:
    """The relative form of a contract name: ``relative("/controller/status")`` is
    ``controller/status``, so a node started in a namespace publishes under it (what the
    robot-side nodes do); checked like ``absolute``."""
    return absolute(name)[1:]


def arm_relative(leaf: str) -> str:
    """The name of a per-arm topic relative to the arm's namespace, as an ``arm_interface``
    started in ``/<arm>`` uses it: ``arm_relative("measured_js")`` is ``measured_js`` once
    ``/<arm>/measured_js`` is checked for every arm of ``ARMS``."""
    for a in ARMS:
        absolute(f"/{a}/{leaf}")
    return leaf


# ------------------------------------------------------------------ QoS
#: kind -> (depth, reliable, transient_local)
QOS = {
    "stream_pub": (10, True, False),     # reliable, keep last 10: every subscriber matches it
    "stream_sub": (1, False, False),     # best effort, keep last 1: control loops want the newest only
    # reliable, transient local, keep last 10: a subscriber that matches late (discovery takes up
    # to 3 s on a loaded machine) still gets the history, e.g. both the start mode and a switch on
    # /controller/mode and /controller/registration (the replay registers at each)
    "latched": (10, True, True),
    "record": (1000, True, False),       # the recorder: reliable, keep last 1000
    "packed_pub": (200, True, False),    # the host's full-rate record: a deeper history for the recorder
}


def qos_profile(kind: str):
    """The rclpy QoSProfile of a kind of ``QOS``."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    depth, reliable, latched = QOS[kind]
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# ------------------------------------------------------------------ the node list per layout
@dataclass(frozen=True)
class NodeEntry:
    label: str            # what the user reads (needle_arm/arm_interface)
    executable: str       # console script
    name: str             # ROS node name (parameter schema key)
    namespace: str = ""


ARM_NODES = tuple(NodeEntry(f"{a}/arm_interface", "arm_interface", "arm_interface", f"/{a}") for a in ARMS)
CONTROLLER_NODE = NodeEntry("vfi_controller", "vfi_controller", "vfi_controller")
BRIDGE_NODE = NodeEntry("haptic_bridge", "haptic_bridge", "haptic_bridge")
#: the hosted bridge's device input: the node holding its /touch/measured_cp subscription, which
#: the host's loop reads (no executor spins it; nodes/haptic_bridge.py)
BRIDGE_INPUT_NAME, BRIDGE_INPUT_NAMESPACE = "device_input", "/haptic_bridge"
#: the rclpy nodes the control host holds (in one process); with ``control_host.hosted_bridge``
#: (default) also the haptic bridge, whose target then reaches the loop without a topic hop
HOSTED_NODES = (CONTROLLER_NODE,) + ARM_NODES


#: the browser view (``launch --view``), started last
VIEWER_NODE = NodeEntry("viewer", "viewer", "viewer")


def layout_nodes(layout: str = "composed", input_mode: str = "scripted", view: bool = False,
                 hosted_bridge: bool = True) -> list[tuple[NodeEntry, tuple]]:
    """The processes of a layout in start order (the recorder first, so it records from the
    start), each with the rclpy nodes it holds: ``[(process, (node, ...)), ...]``; ``view`` adds
    the viewer last; ``hosted_bridge`` (composed only: ``control_host.hosted_bridge``) puts the
    haptic bridge into the control host instead of a process of its own."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r} (expected one of {LAYOUTS})")
    out = [(NodeEntry("recorder", "recorder", "recorder"), ())]
    bridge_hosted = layout == "composed" and hosted_bridge
    if layout == "composed":
        out.append((NodeEntry("control_host", HOST, HOST), HOSTED_NODES + ((BRIDGE_NODE,) if bridge_hosted else ())))
    else:
        out += [(n, ()) for n in ARM_NODES + (CONTROLLER_NODE,)]
    out.append((NodeEntry("eye_model", "eye_model", "eye_model"), ()))
    if not bridge_hosted:
        out.append((BRIDGE_NODE, ()))
    if input_mode == "scripted":
        out.append((NodeEntry("touch_device", "touch_device", "touch_device"), ()))
    if view:
        out.append((VIEWER_NODE, ()))
    return out
