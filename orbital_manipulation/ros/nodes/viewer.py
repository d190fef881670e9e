"""viewer: the live 3D and microscope view of the cell in the browser (viser), on 127.0.0.1 only.

    ros2 run orbital_manipulation viewer --ros-args --params-file config/default.yaml
    orbital_manipulation launch --view          (starts it with the graph)

Prints ``viewer: open http://127.0.0.1:<port>``. The page is ``view.scene.CellView`` (the
same page ``orbital_manipulation report --view BAG`` replays a bag in); this node only
translates topics into its ``ViewState`` and the buttons into service calls.

Subscribes (topic names are parameters; relative names as in the other nodes):
    robot_description            std_msgs/String (latched)   the cell URDF the arms are drawn from
                                 (until it arrives: the URDF of the parameter file's cell)
    <needle_js_topic>, <light_guide_js_topic>  sensor_msgs/JointState  joint positions by name.
                                 Subscribed raw (CDR bytes kept, best effort, depth 1) and
                                 deserialised only at the redraw, at ``rate_hz``: while the
                                 controller runs, measured_js comes at the control rate, and a
                                 1 kHz stream must cost this node next to nothing. Point these at
                                 a throttled stream where the graph offers one.
    <eye_topic>                  geometry_msgs/PoseStamped  eye rotation R_e
    <eye_angle_topic>            std_msgs/Float64           eye rotation angle (rad)
    <status_topic>               std_msgs/String            controller/status JSON (mode, rate_hz,
                                 worst, held, target)
Calls (asynchronously, from the page's controls; the reply shows under them):
    controller/set_orbital (std_srvs/SetBool), controller/hold, controller/resume (std_srvs/Trigger)
"""

from __future__ import annotations

import json
import math

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from std_srvs.srv import SetBool, Trigger

from orbital_manipulation.core.cell import Cell
from orbital_manipulation.core.geometry import matrix_from_quat
from orbital_manipulation.ros.interfaces import relative
from orbital_manipulation.ros.msgs import LATCHED, STREAM_SUB
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.runner import main_for

LATEST_RAW = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
HOST = "127.0.0.1"    # never served beyond this machine


class ViewerNode(OMNode):
    def __init__(self):
        super().__init__("viewer")
        from orbital_manipulation.view.scene import CellView, ViewState

        p = self.params
        self.cell = Cell.from_config(p["cell"])
        self.image_period = 1.0 / p["image_rate_hz"]
        self.raw_js = [None, None]
        self.state = ViewState()
        self._names = {}
        self._dirty = True
        self.srv_clients = {
            "set_orbital": self.create_client(SetBool, relative("/controller/set_orbital")),
            "hold": self.create_client(Trigger, relative("/controller/hold")),
            "resume": self.create_client(Trigger, relative("/controller/resume")),
        }
        self.view = CellView(self.cell, p["controller"], self.cell.urdf(), host=HOST, port=int(p["port"]),
                             controls={"set_orbital": lambda on: self.call("set_orbital", on),
                                       "hold": lambda: self.call("hold"), "resume": lambda: self.call("resume")},
                             panel_pixels=int(p["panel_pixels"]))
        self.url = self.view.url
        print(f"viewer: open {self.url}", flush=True)
        self.get_logger().info(f"serving the view at {self.url} (redraw {p['rate_hz']:.0f} Hz)")
        for i, key in enumerate(("needle_js_topic", "light_guide_js_topic")):
            self.create_subscription(JointState, p[key], lambda raw, i=i: self.on_js(i, raw), LATEST_RAW, raw=True)
        self.create_subscription(String, p["description_topic"], self.on_description, LATCHED)
        self.create_subscription(PoseStamped, p["eye_topic"], self.on_eye, STREAM_SUB)
        self.create_subscription(Float64, p["eye_angle_topic"], self.on_angle, STREAM_SUB)
        self.create_subscription(String, p["status_topic"], self.on_status, STREAM_SUB)
        self.create_timer(1.0 / p["rate_hz"], self.redraw)

    # ------------------------------------------------------------ inputs (cheap: store only)
    def on_js(self, i: int, raw: bytes) -> None:
        self.raw_js[i] = raw
        self._dirty = True

    def on_description(self, msg: String) -> None:
        from orbital_manipulation.view.scene import CellLinks

        try:
            links = CellLinks(msg.data)
        except Exception as exc:       # a URDF Pinocchio cannot read: keep drawing the configured cell
            self.log_state("description", f"rejected robot_description: {type(exc).__name__}: {exc}")
            return
        with self.view.lock:
            self.view.links = links
        self.get_logger().info(f"drawing the arms from robot_description ({len(links.joint_names)} joints)")
        self._dirty = True

    def on_eye(self, msg: PoseStamped) -> None:
        o = msg.pose.orientation
        q = np.array([o.x, o.y, o.z, o.w], float)
        if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-6:
            return self.log_state("eye", "rejected eye/measured_cp: not a rotation")
        self.state.eye_R = matrix_from_quat(q / np.linalg.norm(q))
        self._dirty = True

    def on_angle(self, msg: Float64) -> None:
        if math.isfinite(msg.data):
            self.state.eye_angle = float(msg.data)

    def on_status(self, msg: String) -> None:
        try:
            st = json.loads(msg.data)
        except ValueError:
            return self.log_state("status", "rejected controller/status: not JSON")
        if isinstance(st, dict):
            self.state.status = st
            self._dirty = True

    # ------------------------------------------------------------ the page
    def redraw(self) -> None:
        if not self._dirty:
            return
        self._dirty = False
        names, joints = [], []
        for raw in self.raw_js:
            if raw is None:
                continue
            try:
                m = deserialize_message(raw, JointState)
            except Exception as exc:  # noqa: BLE001 (a bad sample must not stop the view)
                self.log_state("js", f"rejected joint state: {exc}")
                continue
            if len(m.name) == len(m.position):
                names += list(m.name)
                joints += [float(v) for v in m.position]
        self.state.joint_names, self.state.joints = names, joints
        try:
            self.view.update(self.state, image_period=self.image_period)
        except Exception as exc:  # noqa: BLE001 (drawing must never take the node down)
            self.log_state("draw", f"redraw failed: {type(exc).__name__}: {exc}")

    def call(self, which: str, value: bool | None = None) -> None:
        """A service call from the page (viser's thread): asynchronous, the reply shown when it comes."""
        client = self.srv_clients[which]
        name = client.srv_name
        if not client.service_is_ready():
            self.view.reply(f"`{name}`: not available")
            return
        req = SetBool.Request(data=bool(value)) if which == "set_orbital" else Trigger.Request()
        future = client.call_async(req)

        def done(f):
            res = f.result()
            text = f"`{name}`: " + ("ok" if res is not None and res.success else "refused") + \
                (f" ({res.message})" if res is not None and res.message else "")
            self.view.reply(text)
            self.get_logger().info(text.replace("`", ""))

        future.add_done_callback(done)
        self.view.reply(f"`{name}`: sent")

    def cleanup(self) -> None:
        self.view.stop()


main = main_for(ViewerNode, "viewer")
