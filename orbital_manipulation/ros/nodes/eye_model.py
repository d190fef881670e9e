"""eye_model: the eye's rotation about its centre from both instruments (core: eye.EyeModel).

    ros2 run orbital_manipulation eye_model --ros-args --params-file config/default.yaml

From both arms' joint states it computes the RCM points p_i = t_i - d_i l_i (paper eq. 10) and
the eye rotation R_e that maps the insertion points onto the current RCMs (docs/reference/math.md section 7,
Kabsch on the RCM directions). The insertion points are the controller's: the RCMs at the joint
states of its latched ``controller/registration`` (the start and every mode switch; the mode in
``header.frame_id``), so ``eye/angle`` is the rotation the controller and the report compute.
Until a registration arrives the node publishes nothing (it says so once). In fixed-RCM mode
the eye does not rotate (R_e is kept); ``controller/mode`` is followed too.

Subscribes: needle_arm/measured_js, light_guide_arm/measured_js (JointState),
controller/registration (JointState, latched), controller/mode (String, latched)
Publishes at ``rate_hz``:
    eye/measured_cp  geometry_msgs/PoseStamped  eye centre c and rotation R_e ("world")
    eye/angle        std_msgs/Float64           rotation angle of R_e (rad)
    eye/tilt         std_msgs/Float64           angle between R_e(-z) and -z (rad): fundus turned away
and at ``markers_rate_hz`` (at most ``rate_hz``; a display's rate: building and publishing the
array was 45 % of this node's CPU at 30 Hz):
    eye/markers      visualization_msgs/MarkerArray ("world"), namespace "eye":
        0 eye sphere, 1 fundus (disk at the back of the eye, rotating with it), 2 RCM points,
        3 instruments (lines from each tip along the shaft, ``instrument_length``),
        4 microscope view region (where the view cone from the pupil meets the fundus), 5 tips
"""

from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, Float64, String
from visualization_msgs.msg import Marker, MarkerArray

from orbital_manipulation.core.cell import Cell
from orbital_manipulation.core.eye import EyeModel, view_region
from orbital_manipulation.core.geometry import quat_from_matrix
from orbital_manipulation.ros.diagnostics import Diagnostics
from orbital_manipulation.ros.interfaces import relative
from orbital_manipulation.ros.msgs import LATCHED, STREAM_PUB, STREAM_SUB, joint_positions, pose_msg
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.runner import main_for


def _point(v) -> Point:
    p = Point()
    p.x, p.y, p.z = (float(x) for x in v)
    return p


def _color(r, g, b, a) -> ColorRGBA:
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


class EyeModelNode(OMNode):
    def __init__(self):
        super().__init__("eye_model")
        p = self.params
        self.cell = Cell.from_config(p["cell"])
        self.mode = p["controller"]["mode"]
        self.length = p["instrument_length"]
        self.names = [list(self.cell.joint_names[s]) for s in self.cell.slices]
        self.q = [None, None]
        self.eye = None
        self.pub_cp = self.create_publisher(PoseStamped, relative("/eye/measured_cp"), STREAM_PUB)
        self.pub_angle = self.create_publisher(Float64, relative("/eye/angle"), STREAM_PUB)
        self.pub_tilt = self.create_publisher(Float64, relative("/eye/tilt"), STREAM_PUB)
        self.pub_markers = self.create_publisher(MarkerArray, relative("/eye/markers"), STREAM_PUB)
        for i, a in enumerate(self.cell.names):
            self.create_subscription(JointState, relative(f"/{a}/measured_js"), lambda m, i=i: self.on_js(i, m),
                                     STREAM_SUB)
        self.create_subscription(String, relative("/controller/mode"), self.on_mode, LATCHED)
        self.create_subscription(JointState, relative("/controller/registration"), self.on_registration, LATCHED)
        self.registered_at = None
        self.markers_period = 1.0 / p["markers_rate_hz"]
        self._markers_sent = -math.inf      # s (node clock) of the last eye/markers
        self.diagnostics = Diagnostics(self, hardware_id="eye model")
        self.diagnostics.update(Diagnostics.WARN, "waiting for controller/registration", self.diagnostic_values)
        self.create_timer(1.0 / p["rate_hz"], self.tick)

    def on_js(self, i, msg) -> None:
        try:
            self.q[i] = joint_positions(msg, self.names[i])
        except ValueError as exc:
            self.log_state(f"js{i}", f"rejected {self.cell.names[i]}/measured_js: {exc}")

    def on_registration(self, msg) -> None:
        """The controller (re-)registered the insertion points at these joint states: the eye's
        reference from now on (R_e = I there, as the controller's own eye model)."""
        try:
            q = joint_positions(msg, list(self.cell.joint_names))
            rcms = [a.p for a in self.cell.state(q).arms]
        except ValueError as exc:
            self.log_state("registration", f"rejected controller/registration: {exc}")
            return
        self.eye = EyeModel(self.cell.center, self.cell.radius, rcms)
        self.registered_at = q
        if msg.header.frame_id in ("orbital", "fixed"):
            self.mode = msg.header.frame_id
        self.get_logger().info(f"insertion points registered by the controller ({self.mode} mode)")
        self.diagnostics.update(Diagnostics.OK, f"registered ({self.mode} mode)")

    def diagnostic_values(self) -> dict:
        if self.eye is None:
            return {"mode": self.mode}
        return {"mode": self.mode, "eye angle (deg)": math.degrees(self.eye.angle),
                "eye tilt (deg)": math.degrees(self.eye.tilt)}

    def on_mode(self, msg) -> None:
        if msg.data in ("orbital", "fixed") and msg.data != self.mode:
            self.get_logger().info(f"mode {msg.data}")
            self.mode = msg.data

    def tick(self) -> None:
        if self.eye is None:
            self.log_state("wait", "waiting for controller/registration (the insertion points the eye "
                           "rotation is measured from)", "info")
            return
        if self.q[0] is None or self.q[1] is None:
            return
        q = np.concatenate(self.q)
        state = self.cell.state(q)
        R = self.eye.update([a.p for a in state.arms], self.mode == "orbital")
        now = self.get_clock().now()
        stamp = now.to_msg()
        self.pub_cp.publish(pose_msg(self.cell.center, R, stamp=stamp))
        self.pub_angle.publish(Float64(data=float(self.eye.angle)))
        self.pub_tilt.publish(Float64(data=float(self.eye.tilt)))
        t = now.nanoseconds * 1e-9     # the markers' stamp: their spacing is exactly what was decided
        if t - self._markers_sent >= 0.999 * self.markers_period:   # a timer's jitter: not every other tick
            self._markers_sent = t
            self.pub_markers.publish(self.markers(state, R, stamp))

    def markers(self, state, R, stamp) -> MarkerArray:
        c, r = self.cell.center, self.cell.radius
        qx, qy, qz, qw = (float(v) for v in quat_from_matrix(R))

        def marker(mid, mtype, color, scale):
            m = Marker()
            m.header.frame_id = "world"
            m.header.stamp = stamp
            m.ns, m.id, m.type, m.action = "eye", mid, mtype, Marker.ADD
            m.pose.orientation.w = 1.0
            m.color = color
            m.scale.x, m.scale.y, m.scale.z = scale
            return m

        out = MarkerArray()
        sphere = marker(0, Marker.SPHERE, _color(0.9, 0.9, 0.9, 0.25), (2 * r, 2 * r, 2 * r))
        sphere.pose.position = _point(c)
        sphere.pose.orientation.x, sphere.pose.orientation.y = qx, qy
        sphere.pose.orientation.z, sphere.pose.orientation.w = qz, qw
        out.markers.append(sphere)
        rho = 0.6 * r
        fundus = marker(1, Marker.CYLINDER, _color(0.8, 0.3, 0.2, 0.8), (2 * rho, 2 * rho, 2e-4))
        fundus.pose.position = _point(c + R @ np.array([0.0, 0.0, -math.sqrt(r * r - rho * rho)]))
        fundus.pose.orientation = sphere.pose.orientation
        out.markers.append(fundus)
        rcm = marker(2, Marker.SPHERE_LIST, _color(1.0, 1.0, 0.0, 1.0), (8e-4, 8e-4, 8e-4))
        rcm.points = [_point(c + a.p) for a in state.arms]
        out.markers.append(rcm)
        lines = marker(3, Marker.LINE_LIST, _color(0.6, 0.6, 1.0, 1.0), (3e-4, 0.0, 0.0))
        for a in state.arms:
            lines.points += [_point(c + a.t), _point(c + a.t - self.length * a.l)]
        out.markers.append(lines)
        view = marker(4, Marker.LINE_STRIP, _color(0.2, 1.0, 0.2, 1.0), (2e-4, 0.0, 0.0))
        view.points = [_point(x) for x in view_region(c, r, R, self.cell.view_half_angle)]
        out.markers.append(view)
        tips = marker(5, Marker.SPHERE_LIST, _color(0.2, 0.4, 1.0, 1.0), (5e-4, 5e-4, 5e-4))
        tips.points = [_point(c + a.t) for a in state.arms]
        out.markers.append(tips)
        return out


main = main_for(EyeModelNode, "eye_model")
