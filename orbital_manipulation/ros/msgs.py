"""QoS profiles and the conversions between numpy and the messages the nodes exchange.

QoS
    ``STREAM_PUB``: reliable, keep last 10 (every subscriber matches it, ``ros2 topic echo`` too).
    ``STREAM_SUB``: best effort, keep last 1: control loops want the newest sample only and
    also match a best-effort publisher (e.g. a device driver). ``LATCHED``: reliable,
    transient local, keep last 10 (a late subscriber gets the recent history) (``/robot_description``,
    ``/controller/mode``, ``/controller/margin_names``, ``<arm>/status``). ``RECORD``: reliable, keep last 1000.

Conversions
    numpy <-> PoseStamped / JointState / Point, rotation matrix <-> quaternion (x, y, z, w).
"""

from __future__ import annotations

import array

import numpy as np

from orbital_manipulation.core.geometry import matrix_from_quat, quat_from_matrix
from orbital_manipulation.ros.interfaces import qos_profile

# ------------------------------------------------------------------ QoS profiles
STREAM_PUB = qos_profile("stream_pub")     # the profiles are defined in ros/interfaces.py (QOS)
STREAM_SUB = qos_profile("stream_sub")
LATCHED = qos_profile("latched")
RECORD = qos_profile("record")


# ------------------------------------------------------------------ conversions
def pose_msg(position, rotation=None, stamp=None, frame_id: str = "world"):
    """geometry_msgs/PoseStamped from a position (3,) and a rotation matrix (identity if None)."""
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    p = msg.pose.position
    p.x, p.y, p.z = (float(v) for v in position)
    o = msg.pose.orientation
    if rotation is None:
        o.x, o.y, o.z, o.w = 0.0, 0.0, 0.0, 1.0
    else:
        o.x, o.y, o.z, o.w = (float(v) for v in quat_from_matrix(rotation))
    return msg


def pose_from_msg(msg):
    """(position (3,), rotation matrix) of a PoseStamped or Pose; raises ValueError if not finite."""
    pose = getattr(msg, "pose", msg)
    p = np.array([pose.position.x, pose.position.y, pose.position.z])
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("pose is not finite")
    n = np.linalg.norm(q)
    R = np.eye(3) if n < 1e-9 else matrix_from_quat(q / n)
    return p, R


def position_from_msg(msg) -> np.ndarray:
    """Position (3,) of a PoseStamped/Pose/PointStamped/Point (no finiteness check)."""
    obj = getattr(msg, "pose", None)
    obj = obj.position if obj is not None else getattr(msg, "point", msg)
    if hasattr(obj, "position"):
        obj = obj.position
    return np.array([obj.x, obj.y, obj.z])


def joint_state_msg(names, position, velocity=None, stamp=None, frame_id: str = ""):
    """sensor_msgs/JointState with ``position`` (and ``velocity``) filled."""
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = float_array(position)
    if velocity is not None:
        msg.velocity = float_array(velocity)
    return msg


def time_msg(ns: int):
    """builtin_interfaces/Time (rclpy's) of ``ns`` nanoseconds."""
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def set_stamp(stamp, ns: int) -> None:
    """Write ``ns`` (nanoseconds) into a builtin_interfaces/Time in place."""
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def float_array(values) -> array.array:
    """``values`` as array('d'): what a message's float64[] field takes without checking every
    element in Python (the generated setters' fast path)."""
    return array.array("d", np.ascontiguousarray(values, dtype=float).tobytes())


def joint_positions(msg, names) -> np.ndarray:
    """Positions of ``names`` from a JointState, reordered by name when the message names its joints.

    Raises ValueError with a reason (missing joint, wrong length, not finite).
    """
    pos = np.asarray(msg.position, float)
    if len(msg.name) == 0:
        if pos.shape != (len(names),):
            raise ValueError(f"expected {len(names)} positions, got {pos.size}")
        out = pos
    else:
        if len(msg.name) != pos.size:
            raise ValueError(f"{len(msg.name)} names but {pos.size} positions")
        index = {n: i for i, n in enumerate(msg.name)}
        missing = [n for n in names if n not in index]
        if missing:
            raise ValueError(f"missing joint(s) {missing}")
        out = pos if list(msg.name) == list(names) else pos[[index[n] for n in names]]
    if not np.all(np.isfinite(out)):
        raise ValueError("positions are not finite")
    return out


def point_msg(position, stamp=None, frame_id: str = "world"):
    from geometry_msgs.msg import PointStamped

    msg = PointStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in position)
    return msg
