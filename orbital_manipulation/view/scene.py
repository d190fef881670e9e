"""The live 3D + microscope view in the browser (viser), built from plain arrays (ROS-free).

One page for both uses:

* the ``viewer`` node (``orbital_manipulation.ros.nodes.viewer``) feeds it from topics;
* ``orbital_manipulation report --view BAG`` replays a recorded bag with a time slider
  (``view.replay.serve_bag``).

What it draws (world frame, metres, z up):

* both arms and instruments from a URDF (``/robot_description``: the cell URDF, no meshes) and
  joint positions by name: every link as a segment between consecutive Pinocchio frames
  (forward kinematics of the URDF), the instrument shaft thinner;
* the eye (a sphere about c, rotating with R_e), its fundus (the back cap, eye-fixed), the
  registered ports (eye-fixed) and the current insertion points (RCMs p_i = t_i - d_i l_i);
* the light guide's illumination cone (``controller.constraints.illumination.half_angle_deg``
  about the shaft, from the light-guide tip), the needle target (``controller/status``), the
  microscope's objective, view cone and view region on the fundus (``core.eye.view_region``);
* a microscope panel: the fundus as the surgeon sees it through the pupil (top view, +x right,
  +y up): seen now, seen before at the start pose (the static cap) and the extra region
  orbital manipulation has opened so far, computed with ``core.microscope``'s
  ``Microscope.visible`` / ``FundusGrid`` (``view.panel``); the needle (blue) and light-guide (yellow) tips;
* live numbers (mode, rate, worst margin and its constraint, hold reason, eye angle) and, when
  given callbacks, a mode toggle and hold / resume buttons.

The page opens on the eye close-up (both instrument tips, the eye and the light cone fill the
view: docs/view.png); the "camera" buttons switch to the whole cell and back.

Colours: needle arm blue, light-guide arm green, eye pale peach, fundus orange-red, target red.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from orbital_manipulation.core.eye import rcm_point, view_region
from orbital_manipulation.view.meshes import cap_mesh, cone_mesh, rotation_to_z, strip, wxyz_from_matrix
from orbital_manipulation.view.panel import MicroscopePanel, img_html

NEEDLE_RGB = (30, 90, 230)
LIGHT_RGB = (40, 170, 70)
INSTRUMENT_RGB = {0: (20, 40, 140), 1: (170, 140, 20)}
EYE_RGB = (255, 200, 150)
FUNDUS_RGB = (210, 70, 40)
TARGET_RGB = (230, 20, 20)
RCM_RGB = (240, 220, 0)
PORT_RGB = (0, 200, 220)
CONE_RGB = (255, 235, 90)
VIEW_RGB = (20, 200, 60)
ARM_PREFIXES = ("needle_arm_", "light_guide_arm_")
# camera positions relative to c (from +x, the ports' side; looking at c, z up), by button label
CAMERA_VIEWS = {"eye close-up": np.array([0.045, 0.0, 0.03]), "whole cell": np.array([1.5, 0.0, 0.45])}
INITIAL_VIEW = "eye close-up"


# ---------------------------------------------------------------- arms from the URDF
class CellLinks:
    """Forward kinematics of the cell URDF (``/robot_description``) with Pinocchio: link segments.

    Every frame whose parent frame sits elsewhere gives one segment (parent -> frame); segments
    are grouped per arm by the joint-name prefix of their parent joint, and the ones ending in
    an ``instrument`` frame are the instrument shaft.
    """

    def __init__(self, urdf_xml: str, prefixes=ARM_PREFIXES):
        import pinocchio as pin

        self._pin = pin
        self.model = pin.buildModelFromXML(urdf_xml)
        self.data = self.model.createData()
        self.joint_names = list(self.model.names)[1:]
        self.index = {n: self.model.joints[self.model.getJointId(n)].idx_q for n in self.joint_names}
        self.q = pin.neutral(self.model)
        self.pairs = []                       # (parent frame, frame, arm index, instrument?)
        for fid, f in enumerate(self.model.frames):
            if fid == 0 or f.parentFrame == fid:
                continue
            parent = self.model.frames[f.parentFrame].name
            arm = next((i for i, p in enumerate(prefixes) if f.name.startswith(p) and parent.startswith(p)), None)
            if arm is None:
                continue
            self.pairs.append((f.parentFrame, fid, arm, "instrument" in f.name))

    def set_joints(self, names, positions) -> int:
        """Joint positions by name (unknown names ignored); returns how many were set."""
        k = 0
        for n, v in zip(names, positions):
            i = self.index.get(n)
            if i is not None and math.isfinite(v):
                self.q[i] = v
                k += 1
        return k

    def segments(self, n_arms=2):
        """Per arm: (link segments (K, 2, 3), instrument segments (M, 2, 3)) at the current joints."""
        self._pin.framesForwardKinematics(self.model, self.data, self.q)
        out = [([], []) for _ in range(n_arms)]
        for a, b, arm, instrument in self.pairs:
            pa, pb = self.data.oMf[a].translation, self.data.oMf[b].translation
            if arm < n_arms and np.linalg.norm(pb - pa) > 1e-6:
                out[arm][1 if instrument else 0].append([pa.copy(), pb.copy()])
        return [(np.array(s, float).reshape(-1, 2, 3), np.array(i, float).reshape(-1, 2, 3)) for s, i in out]



# ---------------------------------------------------------------- what one frame shows
@dataclass
class ViewState:
    """Everything one picture needs (plain arrays; None = not known yet)."""

    joint_names: list = field(default_factory=list)
    joints: list = field(default_factory=list)
    eye_R: np.ndarray | None = None
    eye_angle: float | None = None
    status: dict = field(default_factory=dict)      # controller/status JSON
    time: float | None = None                       # replay: s since the start


def _fmt_margin(worst) -> str:
    if not worst or worst[0] is None or worst[1] is None:
        return "-"
    name, m = worst
    return f"{name} {1e3 * m:.3f} mm" if name not in ("illumination", "rotation", "C_i") else f"{name} {m:.4f}"


class CellView:
    """The page: a viser server on ``host``:``port`` drawing a :class:`ViewState`.

    ``controls`` (optional) maps ``"set_orbital"`` -> f(bool), ``"hold"`` / ``"resume"`` -> f():
    called from viser's thread when the user clicks; they must not block (the node's do
    ``call_async``).
    """

    def __init__(self, cell, controller_params: dict, urdf_xml: str, host: str = "127.0.0.1", port: int = 8080,
                 controls: dict | None = None, title: str = "orbital_manipulation", panel_pixels: int = 160,
                 expect_eye: bool = True):
        import viser

        self.cell = cell
        self.c = np.asarray(cell.center, float)
        self.r = float(cell.radius)
        self.half_angle = math.radians(controller_params["constraints"]["illumination"]["half_angle_deg"])
        self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.server.gui.configure_theme(control_layout="fixed", control_width="medium", show_share_button=False,
                                        show_logo=False, dark_mode=False)
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.position = tuple(self.c + CAMERA_VIEWS[INITIAL_VIEW])
        cam.look_at = tuple(self.c)
        cam.up = (0.0, 0.0, 1.0)
        cam.fov = math.radians(50.0)
        self.lock = threading.Lock()
        self.links = CellLinks(urdf_xml)
        self.panel = MicroscopePanel(cell, pixels=panel_pixels)
        self.ports_eye = None          # registered ports (eye frame, relative to c)
        self.expect_eye = expect_eye   # register the ports only once the eye pose is known
        self._last_numbers = None
        self._last_image_t = 0.0
        self._sent = {}
        self._reported_mode = None
        self._build_scene()
        self._build_gui(controls)

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    # ------------------------------------------------------------ construction
    def _build_scene(self):
        s = self.server.scene
        c, r = self.c, self.r
        s.add_grid("/floor", width=1.2, height=1.2, cell_size=0.1, section_size=0.5, position=(0.0, 0.0, 0.0))
        empty = np.zeros((1, 2, 3))
        self.h_arm = [s.add_line_segments(f"/arms/{k}/links", empty, colors=rgb, thickness=0.035)
                      for k, rgb in (("needle_arm", NEEDLE_RGB), ("light_guide_arm", LIGHT_RGB))]
        self.h_instrument = [s.add_line_segments(f"/arms/{k}/instrument", empty, colors=INSTRUMENT_RGB[i],
                                                 thickness=3.0, thickness_units="screen")
                             for i, k in enumerate(("needle_arm", "light_guide_arm"))]
        self.h_eye = s.add_frame("/eye", show_axes=False, position=tuple(c))
        s.add_icosphere("/eye/sphere", radius=r, color=EYE_RGB, opacity=0.45, subdivisions=4)
        # fundus: the back cap of the eye (polar angle <= 60 deg from the bottom pole), eye-fixed
        verts, faces = cap_mesh(0.995 * r, math.radians(60.0))
        s.add_mesh_simple("/eye/fundus", verts, faces, color=FUNDUS_RGB, side="double")
        self.h_ports = None
        self.h_rcm = s.add_point_cloud("/rcm", np.zeros((2, 3)) + c, colors=RCM_RGB, point_size=0.0007,
                                       point_shape="circle")
        self.h_target = s.add_icosphere("/target", radius=0.0006, color=TARGET_RGB, position=tuple(c))
        self.h_tips = s.add_point_cloud("/tips", np.zeros((2, 3)) + c, colors=np.array([INSTRUMENT_RGB[0],
                                        INSTRUMENT_RGB[1]], np.uint8), point_size=0.0008, point_shape="circle")
        length = 1.6 * r
        verts, faces = cone_mesh(length, self.half_angle)
        self.h_cone = s.add_mesh_simple("/illumination", verts, faces, color=CONE_RGB, opacity=0.35, side="double")
        # microscope: objective ring, view cone to the pupil, view region on the fundus
        h = self.cell.objective_height
        ring = [c + np.array([0.02 * math.cos(a), 0.02 * math.sin(a), h]) for a in np.linspace(0, 2 * math.pi, 33)]
        s.add_line_segments("/microscope/objective", strip(ring), colors=(90, 90, 90), thickness=2.0,
                            thickness_units="screen")
        apex = c + np.array([0.0, 0.0, h])
        rim = [c + np.array([self.cell.pupil_radius * math.cos(a), self.cell.pupil_radius * math.sin(a),
                             math.sqrt(r * r - self.cell.pupil_radius ** 2)]) for a in np.linspace(0, 2 * math.pi, 9)]
        s.add_line_segments("/microscope/view_cone", np.array([[apex, p] for p in rim[:-1]]), colors=VIEW_RGB,
                            thickness=1.0, thickness_units="screen")
        self.h_view = s.add_line_segments("/microscope/view_region", empty, colors=VIEW_RGB, thickness=2.0,
                                          thickness_units="screen")

    def _build_gui(self, controls):
        g = self.server.gui
        g.add_markdown("**Orbital manipulation** — needle arm blue, light-guide arm green")
        self.h_numbers = g.add_markdown("waiting for data ...")
        # an <img> with a data: URI (viser's image widget swaps blob URLs, which the browser
        # reports as failed loads when updates come fast)
        g.add_markdown("**microscope** (top view through the pupil, +x right, +y up)")
        self.h_image = g.add_html(img_html(np.zeros((self.panel.n, self.panel.n, 3), np.uint8)))
        g.add_markdown("<small>bright: visible now · orange: static view · green: opened by orbital "
                       "manipulation · dots: needle (blue), light guide (yellow) tips</small>")
        views = g.add_button_group("camera", tuple(CAMERA_VIEWS))

        @views.on_click
        def _(evt):
            if evt.client is None:
                return
            with evt.client.atomic():
                evt.client.camera.position = tuple(self.c + CAMERA_VIEWS[views.value])
                evt.client.camera.look_at = tuple(self.c)
                evt.client.camera.up_direction = (0.0, 0.0, 1.0)

        self.h_orbital = self.h_hold = self.h_resume = None
        if controls:
            with g.add_folder("controller"):
                hint = "on: orbital manipulation; off: fixed RCMs (controller/set_orbital)"
                self.h_orbital = g.add_checkbox("orbital manipulation", True, hint=hint)
                self.h_hold = g.add_button("hold", color="red", hint="controller/hold")
                self.h_resume = g.add_button("resume", color="green", hint="controller/resume")
                self.h_reply = g.add_markdown("")
            self._syncing = False

            @self.h_orbital.on_update
            def _(_evt):
                if not self._syncing:
                    controls["set_orbital"](bool(self.h_orbital.value))

            self.h_hold.on_click(lambda _evt: controls["hold"]())
            self.h_resume.on_click(lambda _evt: controls["resume"]())

    def reply(self, text: str) -> None:
        """Show a service reply under the controls."""
        if self.h_orbital is not None:
            self.h_reply.content = text

    # ------------------------------------------------------------ per frame
    def update(self, st: ViewState, image_period: float = 0.1) -> None:
        """Redraw from ``st`` (the microscope image at most every ``image_period`` s)."""
        with self.lock:
            self.links.set_joints(st.joint_names, st.joints)
            segs = self.links.segments()
            R = np.eye(3) if st.eye_R is None else np.asarray(st.eye_R, float)
            tips, rcms = [], []
            for i, (links, inst) in enumerate(segs):
                tip = inst[-1, 1] if len(inst) else (links[-1, 1] if len(links) else None)
                shaft = None
                if len(inst):
                    shaft = inst[-1, 1] - inst[0, 0]
                    shaft /= max(np.linalg.norm(shaft), 1e-12)
                tips.append(tip)
                p = rcm_point(tip - self.c, shaft, self.r) if tip is not None and shaft is not None else None
                rcms.append(None if p is None else p + self.c)
            with self.server.atomic():
                for i, (links, inst) in enumerate(segs):
                    self._set_points(self.h_arm[i], links)
                    self._set_points(self.h_instrument[i], inst)
                self.h_eye.wxyz = wxyz_from_matrix(R)
                if all(p is not None for p in rcms):
                    self._set_points(self.h_rcm, np.array(rcms))
                    if self.ports_eye is None and (st.eye_R is not None or not self.expect_eye):
                        # the ports in the eye frame: the RCMs of the first frame with the eye pose
                        self.ports_eye = [R.T @ (p - self.c) for p in rcms]
                        self.h_ports = self.server.scene.add_point_cloud(
                            "/eye/ports", np.array(self.ports_eye, np.float32), colors=PORT_RGB,
                            point_size=0.0009, point_shape="diamond")
                if all(t is not None for t in tips):
                    self._set_points(self.h_tips, np.array(tips))
                if tips[1] is not None and len(segs[1][1]):
                    inst = segs[1][1]
                    d = inst[-1, 1] - inst[0, 0]
                    self.h_cone.position = tuple(tips[1])
                    self.h_cone.wxyz = wxyz_from_matrix(rotation_to_z(d))
                target = st.status.get("target") if st.status else None
                if target is not None and len(target) == 3 and all(math.isfinite(v) for v in target):
                    self.h_target.position = tuple(float(v) for v in target)
                region = np.array(view_region(self.c, self.r, R, self.cell.view_half_angle))
                self._set_points(self.h_view, strip(self.c + 0.985 * (region - self.c)))   # just inside the fundus
            now = time.monotonic()
            if now - self._last_image_t >= image_period:
                self._last_image_t = now
                img = self.panel.image(R, [(tips[0], (60, 140, 255)), (tips[1], (255, 240, 60))])
                self.h_image.content = img_html(img)
            numbers = self.numbers(st)
            if numbers != self._last_numbers:
                self._last_numbers = numbers
                self.h_numbers.content = numbers
            mode = st.status.get("mode") if st.status else None
            if self.h_orbital is not None and mode in ("orbital", "fixed") and mode != self._reported_mode:
                # follow the controller's mode when it changes (not on every frame: that would undo
                # a click before the controller has switched)
                self._reported_mode = mode
                if self.h_orbital.value != (mode == "orbital"):
                    self._syncing = True
                    self.h_orbital.value = mode == "orbital"
                    self._syncing = False

    def _set_points(self, handle, points) -> None:
        """Send geometry only when it changed (a still arm is not re-sent, nor redrawn)."""
        if not len(points):
            return
        p = np.asarray(points, np.float32)
        last = self._sent.get(id(handle))
        if last is not None and last.shape == p.shape and np.array_equal(last, p):
            return
        self._sent[id(handle)] = p
        handle.points = p

    def numbers(self, st: ViewState) -> str:
        s = st.status or {}
        angle = st.eye_angle
        rows = [
            ("mode", s.get("mode", "-")),
            ("rate", f"{s['rate_hz']:.0f} Hz" if isinstance(s.get("rate_hz"), (int, float)) else "-"),
            ("worst margin", _fmt_margin(s.get("worst"))),
            ("hold", s.get("held") or "no"),
            ("eye angle", f"{math.degrees(angle):.2f} deg" if angle is not None else "-"),
            ("opened fundus", f"{1e6 * self.panel.extra_area:.1f} mm²"),
        ]
        if st.time is not None:
            rows.insert(0, ("t", f"{st.time:.2f} s"))
        return "\n".join(f"- **{k}**: {v}" for k, v in rows)

    def stop(self) -> None:
        self.server.stop()

