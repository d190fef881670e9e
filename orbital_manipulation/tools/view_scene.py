"""The live 3D + microscope view in the browser (viser), built from plain arrays (ROS-free).

One page for both uses:

* the ``viewer`` node (``orbital_manipulation.ros.nodes.viewer``) feeds it from topics;
* ``orbital_manipulation report --view BAG`` replays a recorded bag with a time slider
  (:func:`serve_bag`).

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
  orbital manipulation has opened so far, computed with the field-of-view study's
  ``Microscope.visible`` / ``FundusGrid``; the needle (blue) and light-guide (yellow) tips;
* live numbers (mode, rate, worst margin and its constraint, hold reason, eye angle) and, when
  given callbacks, a mode toggle and hold / resume buttons.

Colours: needle arm blue, light-guide arm green, eye pale peach, fundus orange-red, target red.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from orbital_manipulation.core.eye import rotation_angle, tip_to_rcm_distance, view_region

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
CAMERA_OFFSET = np.array([1.5, 0.0, 0.45])        # initial camera: from +x (the ports' side), looking at c
CLOSE_UP_OFFSET = np.array([0.045, 0.0, 0.03])    # "eye close-up" button


def wxyz_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (viser's order)."""
    R = np.asarray(R, float)
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def rotation_to_z(d) -> np.ndarray:
    """A rotation matrix whose z axis is the unit vector d."""
    z = np.asarray(d, float) / np.linalg.norm(d)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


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


# ---------------------------------------------------------------- the microscope panel
class MicroscopePanel:
    """What the surgeon sees through the pupil, as an RGB image (top view of the fundus).

    Pixel (X, Y) (world, relative to c, |(X, Y)| < r) stands for the fundus point straight below
    it on the lower hemisphere, w = (X, Y, -sqrt(r^2 - X^2 - Y^2)); in eye coordinates
    e = R_e' w. Colours: never seen dark red; seen so far at the start pose (the static cap,
    R_e = I) dim orange; the extra region opened so far (seen at some earlier eye pose, outside
    the static cap) green; visible now bright. Visibility is the field-of-view study's
    ``Microscope.visible`` and its ``FundusGrid`` accumulates what was seen.
    """

    def __init__(self, cell, pixels: int = 160, grid_mm: float = 0.25):
        from orbital_manipulation.tools.studies.field_of_view import FundusGrid, Microscope

        self.micro = Microscope.from_cell(cell)
        self.grid = FundusGrid(cell.radius, grid_mm * 1e-3)
        self.r = cell.radius
        self.center = np.asarray(cell.center, float)
        self.n = int(pixels)
        ax = (np.arange(self.n) + 0.5) / self.n * 2.0 - 1.0
        X, Y = np.meshgrid(ax * self.r, -ax * self.r, indexing="xy")    # row 0 = +y (image up)
        rho2 = X ** 2 + Y ** 2
        self.disc = rho2 < (0.995 * self.r) ** 2
        self.w = np.column_stack([X[self.disc], Y[self.disc], -np.sqrt(self.r ** 2 - rho2[self.disc])])
        # grid index of every grid cell, to look up "seen" per pixel
        self._cell_index = np.full(self.grid.shape, -1, int)
        self._cell_index[self.grid.inside] = np.arange(int(self.grid.inside.sum()))
        self.static = self.micro.visible(self.grid.points, np.array([0.0, 0.0, 1.0]))
        self.seen = self.static.copy()
        self._last_up = None
        self._base = None
        self.extra_area = 0.0

    def _grid_lookup(self, e) -> np.ndarray:
        xy = self.grid.map_xy(e)
        n = self.grid.shape[0]
        ij = np.floor((xy - self.grid.axis[0]) / self.grid.spacing + 0.5).astype(int)
        ix, iy = np.clip(ij[:, 0], 0, n - 1), np.clip(ij[:, 1], 0, n - 1)
        return self._cell_index[iy, ix]

    def observe(self, R) -> bool:
        """Accumulate what is visible at eye rotation R; True if the eye moved (image changes)."""
        from orbital_manipulation.tools.studies.field_of_view import accumulate

        R = np.asarray(R, float)
        up = R[2, :] / np.linalg.norm(R[2, :])
        if self._last_up is not None and up @ self._last_up >= math.cos(math.radians(0.05)):
            return False
        self._last_up = up
        self.seen |= accumulate(self.micro, self.grid, [up])
        self.extra_area = self.grid.area(self.seen & ~self.static)
        e = self.w @ R               # rows: R' w
        idx = self._grid_lookup(e)
        ok = idx >= 0
        seen = np.zeros(len(e), bool)
        static = np.zeros(len(e), bool)
        seen[ok], static[ok] = self.seen[idx[ok]], self.static[idx[ok]]
        now = self.micro.visible(e, up)
        col = np.empty((len(e), 3), np.uint8)
        col[:] = (70, 12, 8)
        col[seen & static] = (150, 70, 25)
        col[seen & ~static] = (40, 150, 60)
        col[now] = (255, 150, 70)
        col[now & ~static] = (140, 255, 140)
        img = np.zeros((self.n, self.n, 3), np.uint8)
        img[self.disc] = col
        self._base = img
        return True

    def image(self, R, tips=()) -> np.ndarray:
        """The panel image at eye rotation R with the instrument tips (world) drawn as dots."""
        self.observe(R)
        img = self._base.copy()
        for p, rgb in tips:
            if p is None:
                continue
            x, y = (np.asarray(p, float) - self.center)[:2]
            u = (x / self.r + 1.0) / 2.0 * self.n
            v = (1.0 - y / self.r) / 2.0 * self.n
            yy, xx = np.ogrid[:self.n, :self.n]
            img[(xx - u) ** 2 + (yy - v) ** 2 <= (self.n / 40.0) ** 2] = rgb
        return img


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
        cam.position = tuple(self.c + CAMERA_OFFSET)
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
        verts, faces = _cap_mesh(0.995 * r, math.radians(60.0))
        s.add_mesh_simple("/eye/fundus", verts, faces, color=FUNDUS_RGB, side="double")
        self.h_ports = None
        self.h_rcm = s.add_point_cloud("/rcm", np.zeros((2, 3)) + c, colors=RCM_RGB, point_size=0.0007,
                                       point_shape="circle")
        self.h_target = s.add_icosphere("/target", radius=0.0006, color=TARGET_RGB, position=tuple(c))
        self.h_tips = s.add_point_cloud("/tips", np.zeros((2, 3)) + c, colors=np.array([INSTRUMENT_RGB[0],
                                        INSTRUMENT_RGB[1]], np.uint8), point_size=0.0008, point_shape="circle")
        length = 1.6 * r
        verts, faces = _cone_mesh(length, self.half_angle)
        self.h_cone = s.add_mesh_simple("/illumination", verts, faces, color=CONE_RGB, opacity=0.35, side="double")
        # microscope: objective ring, view cone to the pupil, view region on the fundus
        h = self.cell.objective_height
        ring = [c + np.array([0.02 * math.cos(a), 0.02 * math.sin(a), h]) for a in np.linspace(0, 2 * math.pi, 33)]
        s.add_line_segments("/microscope/objective", _strip(ring), colors=(90, 90, 90), thickness=2.0,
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
        self.h_image = g.add_html(_img_html(np.zeros((self.panel.n, self.panel.n, 3), np.uint8)))
        g.add_markdown("<small>bright: visible now · orange: static view · green: opened by orbital "
                       "manipulation · dots: needle (blue), light guide (yellow) tips</small>")
        views = g.add_button_group("camera", ("whole cell", "eye close-up"))

        @views.on_click
        def _(evt):
            if evt.client is None:
                return
            offset = CAMERA_OFFSET if views.value == "whole cell" else CLOSE_UP_OFFSET
            with evt.client.atomic():
                evt.client.camera.position = tuple(self.c + offset)
                evt.client.camera.look_at = tuple(self.c)
                evt.client.camera.up_direction = (0.0, 0.0, 1.0)

        self.h_orbital = self.h_hold = self.h_resume = None
        if controls:
            with g.add_folder("controller"):
                self.h_orbital = g.add_checkbox("orbital manipulation", True,
                                                hint="on: orbital manipulation; off: fixed RCMs (controller/set_orbital)")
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
                p = _rcm(tip - self.c, shaft, self.r) if tip is not None and shaft is not None else None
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
                self._set_points(self.h_view, _strip(self.c + 0.985 * (region - self.c)))   # just inside the fundus
            now = time.monotonic()
            if now - self._last_image_t >= image_period:
                self._last_image_t = now
                img = self.panel.image(R, [(tips[0], (60, 140, 255)), (tips[1], (255, 240, 60))])
                self.h_image.content = _img_html(img)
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


def _rcm(t, l, r) -> np.ndarray | None:
    """p = t - d l (paper eq. 10) with d the distance back along the shaft to the sphere (core.eye)."""
    t, l = np.asarray(t, float), np.asarray(l, float)
    try:
        d = tip_to_rcm_distance(t, l, r)
    except ValueError:           # the shaft misses the eye (an arm outside it): no insertion point
        return None
    return t - float(d) * l


def _img_html(img: np.ndarray, width_px: int = 240) -> str:
    """An RGB array as an inline PNG <img>."""
    import base64
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG")
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return (f'<img alt="microscope view" src="data:image/png;base64,{data}" '
            f'style="width:{width_px}px;image-rendering:pixelated;border-radius:50%"/>')


def _strip(points) -> np.ndarray:
    p = np.asarray(points, float)
    return np.stack([p[:-1], p[1:]], axis=1)


def _cap_mesh(radius, max_polar, n_theta=12, n_phi=36):
    """Spherical cap about the bottom pole (-z), polar angle <= max_polar: vertices, faces."""
    verts = [[0.0, 0.0, -radius]]
    for i in range(1, n_theta + 1):
        th = max_polar * i / n_theta
        for j in range(n_phi):
            ph = 2 * math.pi * j / n_phi
            verts.append([radius * math.sin(th) * math.cos(ph), radius * math.sin(th) * math.sin(ph),
                          -radius * math.cos(th)])
    faces = []
    for j in range(n_phi):
        faces.append([0, 1 + j, 1 + (j + 1) % n_phi])
    for i in range(1, n_theta):
        a0, b0 = 1 + (i - 1) * n_phi, 1 + i * n_phi
        for j in range(n_phi):
            j1 = (j + 1) % n_phi
            faces += [[a0 + j, b0 + j, b0 + j1], [a0 + j, b0 + j1, a0 + j1]]
    return np.array(verts, np.float32), np.array(faces, np.uint32)


def _cone_mesh(length, half_angle, n=32):
    """A cone with its apex at the origin opening along +z: vertices, faces."""
    rr = length * math.tan(half_angle)
    verts = [[0.0, 0.0, 0.0]] + [[rr * math.cos(2 * math.pi * j / n), rr * math.sin(2 * math.pi * j / n), length]
                                 for j in range(n)]
    faces = [[0, 1 + j, 1 + (j + 1) % n] for j in range(n)]
    return np.array(verts, np.float32), np.array(faces, np.uint32)


# ---------------------------------------------------------------- bag replay
@dataclass
class Replay:
    """A recorded session as arrays on one time axis (s since the first joint sample)."""

    times: np.ndarray
    joint_names: list
    q: np.ndarray
    eye_times: np.ndarray
    eye_R: list
    status_times: np.ndarray
    status: list

    def state(self, t: float) -> ViewState:
        """The newest sample of every stream at time t."""
        i = max(0, int(np.searchsorted(self.times, t, side="right")) - 1)
        st = ViewState(joint_names=self.joint_names, joints=list(self.q[i]), time=float(t))
        if len(self.eye_times):
            k = max(0, int(np.searchsorted(self.eye_times, t, side="right")) - 1)
            st.eye_R = self.eye_R[k]
        if len(self.status_times):
            k = max(0, int(np.searchsorted(self.status_times, t, side="right")) - 1)
            st.status = self.status[k]
        if st.eye_R is not None:
            st.eye_angle = rotation_angle(st.eye_R)
        return st


def load_replay(bag):
    """(cell, controller params, Replay) of a bag, read with the report's reader."""
    from orbital_manipulation.bags.data import load

    data = load(bag)
    if len(data.times) == 0:
        raise ValueError(f"{bag}: no paired joint samples of both arms")
    rep = Replay(np.asarray(data.times, float), list(data.cell.joint_names), np.asarray(data.q, float),
                 np.asarray(data.eye_times, float), list(data.eye_R), np.asarray(data.status_times, float),
                 list(data.status))
    return data.cell, data.params, rep


def serve_bag(bag, host: str = "127.0.0.1", port: int = 8080, block: bool = True):
    """``report --view BAG``: the same page with a time slider and a play toggle."""
    cell, params, rep = load_replay(bag)
    view = CellView(cell, params, cell.urdf(), host=host, port=port, title=f"replay {bag}",
                    expect_eye=bool(len(rep.eye_times)))
    t_end = float(rep.times[-1])
    g = view.server.gui
    with g.add_folder("replay"):
        slider = g.add_slider("time (s)", min=0.0, max=max(t_end, 1e-3), step=0.01, initial_value=0.0)
        play = g.add_checkbox("play", False)
        speed = g.add_slider("speed", min=0.1, max=4.0, step=0.1, initial_value=1.0)

    @slider.on_update
    def _(_evt):
        view.update(rep.state(float(slider.value)), image_period=0.0)

    view.update(rep.state(0.0), image_period=0.0)
    stop = threading.Event()

    def player():
        last = time.monotonic()
        while not stop.wait(1.0 / 30.0):
            now = time.monotonic()
            if play.value:
                t = float(slider.value) + (now - last) * float(speed.value)
                slider.value = 0.0 if t > t_end else round(t, 2)
            last = now

    threading.Thread(target=player, daemon=True, name="replay-player").start()
    view.stop_player = stop
    view.slider, view.play = slider, play
    print(f"replaying {bag} ({t_end:.2f} s) at {view.url}  (Ctrl-C to stop)", flush=True)
    if not block:
        return view
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        view.stop()
    return view
