"""The surgical cell: two arms with instruments, the eye, the microscope, the insertion points.

``Cell.from_config`` turns the validated ``cell`` parameters (config/default.yaml) and the
URDFs (urdf/) into Pinocchio arm models; ``Cell.state(q)`` evaluates one step's geometry for
the controller (every vector relative to the eye centre c, Jacobians full width).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from orbital_manipulation.core.compiled import kernel, refresh_stale_caches
from orbital_manipulation.core.eye import tip_to_rcm_distance_gradient
from orbital_manipulation.core.kinematics import ArmModel, lwa_linear, rpy_placement
from orbital_manipulation.core.resources import resolve
from orbital_manipulation.core.spec import ConfigError

ARM_KEYS = ("needle_arm", "light_guide_arm")


def sphere_point(radius, polar_deg, azimuth_deg) -> np.ndarray:
    """Point on the eye sphere (relative to c): polar angle from the top, azimuth from +x."""
    th, ph = np.radians(polar_deg), np.radians(azimuth_deg)
    return radius * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


# rows of one arm's block in the geometry Jacobian stack ``CellState.G`` (and entries of the
# geometry vector ``CellState.x``): t, l, p, d
GEOMETRY_ROWS = {"t": (0, 3), "l": (3, 3), "p": (6, 3), "d": (9, 1)}
ARM_BLOCK = 10


class CellState:
    """Both instruments at one configuration q = [q_1; q_2], relative to the eye centre c.

    ``x``: the step's geometry vector, per arm t_i, l_i, p_i, d_i (``GEOMETRY_ROWS``, 10 entries
    per arm), then the position of every collision point (3 each). ``G``: the geometry Jacobian,
    full width (n columns), row r the Jacobian of x[r]: per arm J_t, J_l, J_p, J_d, then the
    points' linear Jacobians. A constraint's kernel states the gradient of its distance with
    respect to x (``coef``) and its Jacobian row is J = coef' G (``constraints/stack.py``).
    ``slots`` maps ``(arm, X)`` to ``(first index in x, size)``; ``tip_squared`` holds |t_i|^2.
    ``arms`` (made on first access) gives per-arm numpy views for everything outside the step.
    """

    __slots__ = ("q", "x", "G", "slots", "tip_squared", "_cell", "_arms")

    def __init__(self, q, x, G, slots, tip_squared, cell):
        self.q, self.x, self.G, self.slots, self.tip_squared = q, x, G, slots, tip_squared
        self._cell, self._arms = cell, None

    @property
    def arms(self) -> tuple["ArmState", ...]:
        if self._arms is None:
            self._arms = tuple(ArmState(self, i, rows) for i, rows in enumerate(self._cell._point_rows))
        return self._arms

    @property
    def needle(self) -> "ArmState":
        return self.arms[0]

    @property
    def light_guide(self) -> "ArmState":
        return self.arms[1]


class ArmState:
    """One instrument of a ``CellState``: t, l, p (arrays), d, and full-width J_t, J_l, J_p, J_d
    and the collision points ``points`` (name -> (position, 3 x n Jacobian)), as copies of x and
    views of G."""

    def __init__(self, state: CellState, index: int, point_rows: dict):
        o, x, G = ARM_BLOCK * index, state.x, state.G
        self.index = index
        self.t, self.l, self.p = x[o:o + 3].copy(), x[o + 3:o + 6].copy(), x[o + 6:o + 9].copy()
        self.d = float(x[o + 9])
        self.J_t, self.J_l, self.J_p, self.J_d = G[o:o + 3], G[o + 3:o + 6], G[o + 6:o + 9], G[o + 9]
        self.points = {name: (x[r:r + 3].copy(), G[r:r + 3]) for name, r in point_rows.items()}


@kernel
def fill_arm_geometry(J, P, R, masks, center, radius, o, col0, point_rows, G, x):
    """One arm's block of x and G from its Pinocchio pass (docs/reference/math.md sec. 1, 4); returns |t|^2,
    or -1 when the shaft line misses the eye sphere.

    J: world-frame joint Jacobian (6 x n_i), P: world positions of the tip and the collision
    points, R: tip orientation (l = R e_z). With J_t, J_w the tip's LOCAL_WORLD_ALIGNED Jacobian
    (kinematics.lwa_linear): J_l = -[l]x J_w = J_w x l, J_d = a_t'J_t + a_l'J_l
    (eye.tip_to_rcm_distance_gradient), J_p = J_t - l J_d - d J_l (corrected eq. 19);
    p = t - d l (eq. 10). The arm's columns start at col0; its block at row o.
    """
    t0, t1, t2 = P[0, 0] - center[0], P[0, 1] - center[1], P[0, 2] - center[2]
    l0, l1, l2 = R[0, 2], R[1, 2], R[2, 2]
    h1_sq, d, at0, at1, at2, k = tip_to_rcm_distance_gradient(t0, t1, t2, l0, l1, l2, radius)
    if h1_sq <= 0.0:
        return -1.0
    al0, al1, al2 = k * t0, k * t1, k * t2
    px, py, pz = P[0, 0], P[0, 1], P[0, 2]
    for c in range(J.shape[1]):
        mask = masks[0, c]
        vt0, vt1, vt2 = lwa_linear(J, c, px, py, pz, mask)
        w0, w1, w2 = mask * J[3, c], mask * J[4, c], mask * J[5, c]
        jl0, jl1, jl2 = w1 * l2 - w2 * l1, w2 * l0 - w0 * l2, w0 * l1 - w1 * l0
        jd = at0 * vt0 + at1 * vt1 + at2 * vt2 + al0 * jl0 + al1 * jl1 + al2 * jl2
        col = col0 + c
        G[o, col], G[o + 1, col], G[o + 2, col] = vt0, vt1, vt2
        G[o + 3, col], G[o + 4, col], G[o + 5, col] = jl0, jl1, jl2
        G[o + 6, col] = vt0 - l0 * jd - d * jl0
        G[o + 7, col] = vt1 - l1 * jd - d * jl1
        G[o + 8, col] = vt2 - l2 * jd - d * jl2
        G[o + 9, col] = jd
        for j in range(point_rows.shape[0]):
            r = point_rows[j]
            G[r, col], G[r + 1, col], G[r + 2, col] = lwa_linear(J, c, P[j + 1, 0], P[j + 1, 1], P[j + 1, 2],
                                                                 masks[j + 1, c])
    x[o], x[o + 1], x[o + 2] = t0, t1, t2
    x[o + 3], x[o + 4], x[o + 5] = l0, l1, l2
    x[o + 6], x[o + 7], x[o + 8] = t0 - d * l0, t1 - d * l1, t2 - d * l2
    x[o + 9] = d
    for j in range(point_rows.shape[0]):
        r = point_rows[j]
        x[r], x[r + 1], x[r + 2] = P[j + 1, 0] - center[0], P[j + 1, 1] - center[1], P[j + 1, 2] - center[2]
    return t0 * t0 + t1 * t1 + t2 * t2


@kernel
def fill_geometry(J0, P0, R0, J1, P1, R1, masks, layout, sphere, G, x, tip_squared):
    """Both arms' blocks (``fill_arm_geometry``) in one call; returns the index of an arm whose shaft
    misses the eye sphere, or -1. ``layout[i]`` = (row block o, first column, number of points,
    point rows...), ``sphere`` = (c, r), ``masks[i]`` the arm's support masks (zero-padded)."""
    for i in range(2):
        J, P, R = (J0, P0, R0) if i == 0 else (J1, P1, R1)
        k = layout[i, 2]
        r2 = fill_arm_geometry(J, P, R, masks[i, :k + 1, :J.shape[1]], sphere[:3], sphere[3], layout[i, 0],
                               layout[i, 1], layout[i, 3:3 + k], G, x)
        if r2 < 0.0:
            return i
        tip_squared[i] = r2
    return -1


class Cell:
    def __init__(self, arms: list[ArmModel], center, radius, insertion_points, q0, objective_height,
                 pupil_radius=0.004, view_half_angle_deg=8.0, names=ARM_KEYS, configs=None):
        refresh_stale_caches()      # before the first kernel call of the process (compiled.py)
        self.arms = arms
        self.names = tuple(names)
        self.center = np.asarray(center, float)
        self.radius = float(radius)
        self.insertion_points = [np.asarray(p, float) for p in insertion_points]
        self.q0 = np.asarray(q0, float)
        self.objective_height = float(objective_height)
        self.pupil_radius = float(pupil_radius)
        self.view_half_angle = np.radians(view_half_angle_deg)
        self.sizes = [a.n for a in arms]
        self.n = sum(self.sizes)
        starts = np.cumsum([0] + self.sizes)
        self.slices = [slice(int(starts[i]), int(starts[i + 1])) for i in range(len(arms))]
        self.configs = configs or {}
        self.lower = np.concatenate([a.lower for a in arms])
        self.upper = np.concatenate([a.upper for a in arms])
        self.velocity_limit = np.concatenate([a.velocity_limit for a in arms])
        self.joint_names = [name for a in arms for name in a.joint_names]
        self._center = tuple(self.center.tolist())
        # the geometry Jacobian stack G (CellState): arm blocks, then the collision points
        self._slots, self._point_rows, r = {}, [], ARM_BLOCK * len(arms)
        for i, a in enumerate(arms):
            for key, (o, size) in GEOMETRY_ROWS.items():
                self._slots[(i, key)] = (ARM_BLOCK * i + o, size)
            self._point_rows.append({name: r + 3 * k for k, name in enumerate(a.point_ids)})
            for name, row in self._point_rows[-1].items():
                self._slots[(i, name)] = (row, 3)
            r += 3 * len(a.point_ids)
        self._G_rows = r
        # fill_geometry's constants: per arm (row block, first column, points, point rows), the sphere
        if len(arms) != 2:
            raise ValueError(f"the cell has two arms (needle, light guide), got {len(arms)}")
        most = max(len(rows) for rows in self._point_rows)
        self._layout = np.zeros((2, 3 + most), dtype=np.int64)
        self._masks = np.zeros((2, 1 + most, max(self.sizes)))
        for i, (a, rows) in enumerate(zip(arms, self._point_rows)):
            self._layout[i, :3 + len(rows)] = [ARM_BLOCK * i, self.slices[i].start, len(rows), *rows.values()]
            self._masks[i, :1 + len(rows), :a.n] = a.support_masks
        self._sphere = np.r_[self.center, self.radius]
        self._n_points = (r - ARM_BLOCK * len(arms)) // 3

    @property
    def geometry_size(self) -> int:
        """Entries of the geometry vector x (rows of G)."""
        return self._G_rows

    # ------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, cell_cfg: dict) -> "Cell":
        """Build the cell from validated ``cell`` parameters; errors name the offending key."""
        eye = cell_cfg["eye"]
        arms, q0, insertion = [], [], []
        for key in ARM_KEYS:
            a = cell_cfg[key]
            path = resolve(a["urdf"])
            if not path.is_file():
                raise ConfigError(f"cell.{key}.urdf", f"no such file: {path}")
            deg = lambda v: None if len(v) == 0 else np.radians(v)  # noqa: E731
            try:
                arm = ArmModel(path, a["tip_frame"], rpy_placement(a["base_xyz"], np.radians(a["base_rpy_deg"])),
                               tip_offset=a["tip_offset"], lower=deg(a["joint_lower_deg"]),
                               upper=deg(a["joint_upper_deg"]),
                               velocity_limit=None if len(a["velocity_limit"]) == 0 else a["velocity_limit"],
                               point_frames=list(dict.fromkeys(a["microscope_points"] + a["robot_points"])),
                               name=key, joint_prefix=a["joint_prefix"])
            except ValueError as exc:
                raise ConfigError(f"cell.{key}", str(exc)) from exc
            if len(a["initial_joints_deg"]) != arm.n:
                raise ConfigError(f"cell.{key}.initial_joints_deg",
                                  f"expected {arm.n} values (joints of the URDF), got {len(a['initial_joints_deg'])}")
            qi = np.radians(a["initial_joints_deg"])
            bad = np.flatnonzero((qi < arm.lower) | (qi > arm.upper))
            if bad.size:
                raise ConfigError(f"cell.{key}.initial_joints_deg", f"joint(s) {list(bad)} outside the joint limits")
            arms.append(arm)
            q0.append(qi)
            insertion.append(sphere_point(eye["radius"], a["insertion_polar_deg"], a["insertion_azimuth_deg"]))
        mic = cell_cfg["microscope"]
        cell = cls(arms, eye["center"], eye["radius"], insertion, np.concatenate(q0), mic["objective_height"],
                   mic["pupil_radius"], mic["view_half_angle_deg"], configs=cell_cfg)
        cell.check_initial_geometry()
        return cell

    def check_initial_geometry(self, tolerance=1e-3):
        """Refuse a cell whose initial tips are outside the eye or whose shafts miss the ports."""
        for i, key in enumerate(self.names):
            k = self.arms[i].kinematics(self.q0[self.slices[i]])
            t = k.tip - self.center
            if np.linalg.norm(t) >= self.radius:
                raise ConfigError(f"cell.{key}.initial_joints_deg",
                                  f"initial tip is {1e3 * np.linalg.norm(t):.2f} mm from the eye centre, "
                                  f"outside the eye (r = {1e3 * self.radius:.1f} mm)")
            u = self.insertion_points[i] - t
            miss = np.linalg.norm(np.cross(u, k.shaft))
            if miss > tolerance:
                raise ConfigError(f"cell.{key}.insertion_polar_deg",
                                  f"initial shaft passes {1e3 * miss:.2f} mm from the insertion point "
                                  f"(inconsistent insertion point / initial joints)")

    # ------------------------------------------------------------ per step
    def split(self, q):
        return [q[s] for s in self.slices]

    def state(self, q: np.ndarray) -> CellState:
        """Everything the constraints need at q, relative to c: per arm one Pinocchio pass
        (``ArmModel.geometry_pass``), then one compiled kernel for both arms (``fill_geometry``)
        that writes their geometry into x and their Jacobians into G (``CellState``)."""
        q = np.asarray(q, float)
        G = np.zeros((self._G_rows, self.n))
        x = np.zeros(self._G_rows)
        tip_squared = np.empty(2)
        a, b = self.arms
        J0, P0, R0 = a.geometry_pass(q[self.slices[0]])
        if b is a:      # the same arm model twice: its live views are overwritten by the second pass
            J0, R0 = J0.copy(order="F"), R0.copy(order="F")
        J1, P1, R1 = b.geometry_pass(q[self.slices[1]])
        bad = fill_geometry(J0, P0, R0, J1, P1, R1, self._masks, self._layout, self._sphere, G, x, tip_squared)
        if bad >= 0:
            raise ValueError(f"{self.names[bad]}: shaft line misses the eye sphere (tip outside the eye)")
        return CellState(q, x, G, self._slots, tip_squared, self)

    def tips(self, q):
        """World tip positions and shaft directions of both arms."""
        out = []
        for arm, qi in zip(self.arms, self.split(q)):
            p, R = arm.tip_pose(qi)
            out.append((p, R))
        return out

    # ------------------------------------------------------------ description
    def urdf(self) -> str:
        """One URDF of the whole cell (world, eye, both arms with prefixed names) for /robot_description."""
        robot = ET.Element("robot", name="orbital_manipulation_cell")
        ET.SubElement(robot, "link", name="world")
        eye = ET.SubElement(robot, "link", name="eye")
        vis = ET.SubElement(eye, "visual")
        ET.SubElement(vis, "origin", xyz="0 0 0", rpy="0 0 0")
        ET.SubElement(ET.SubElement(vis, "geometry"), "sphere", radius=f"{self.radius}")
        j = ET.SubElement(robot, "joint", name="eye_joint", type="fixed")
        ET.SubElement(j, "parent", link="world")
        ET.SubElement(j, "child", link="eye")
        ET.SubElement(j, "origin", xyz=" ".join(map(str, self.center)), rpy="0 0 0")
        for key, arm in zip(self.names, self.arms):
            a = self.configs.get(key, {})
            prefix = a.get("joint_prefix", key + "_")
            src = ET.parse(resolve(a["urdf"])).getroot() if a else None
            if src is None:
                continue
            roots = {l.get("name") for l in src.findall("link")} - {c.get("link") for c in src.iter("child")}
            for el in src:
                if el.tag == "link":
                    el.set("name", prefix + el.get("name"))
                elif el.tag == "joint":
                    el.set("name", prefix + el.get("name"))
                    for tag in ("parent", "child"):
                        e = el.find(tag)
                        e.set("link", prefix + e.get("link"))
                else:
                    continue
                robot.append(el)
            base = ET.SubElement(robot, "joint", name=prefix + "base_joint", type="fixed")
            ET.SubElement(base, "parent", link="world")
            ET.SubElement(base, "child", link=prefix + sorted(roots)[0])
            ET.SubElement(base, "origin", xyz=" ".join(map(str, a["base_xyz"])),
                          rpy=" ".join(str(float(v)) for v in np.radians(a["base_rpy_deg"])))
        ET.indent(robot)
        return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def load_cell(path=None) -> tuple[Cell, dict]:
    """The cell and the validated controller parameters of a (partial) parameter file layered
    over config/default.yaml (None: the defaults)."""
    from orbital_manipulation.core.parameters import load_shared

    shared = load_shared(path)
    return Cell.from_config(shared["cell"]), shared["controller"]
