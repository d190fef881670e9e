"""The surgical cell: two arms with instruments, the eye, the microscope, the insertion points.

``Cell.from_config`` turns the validated ``cell`` parameters (config/default.yaml) and the
URDFs (urdf/) into Pinocchio arm models; ``Cell.state(q)`` evaluates one step's geometry for
the controller (every vector relative to the eye centre c, Jacobians full width).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from orbital_manipulation.core.config import ConfigError
from orbital_manipulation.core.eye import InstrumentState, tip_to_rcm_distance_gradient
from orbital_manipulation.core.kinematics import ArmModel, rpy_placement
from orbital_manipulation.core.resources import resolve

ARM_KEYS = ("needle_arm", "light_guide_arm")


def sphere_point(radius, polar_deg, azimuth_deg) -> np.ndarray:
    """Point on the eye sphere (relative to c): polar angle from the top, azimuth from +x."""
    th, ph = np.radians(polar_deg), np.radians(azimuth_deg)
    return radius * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


# rows of one arm's block in the geometry Jacobian stack ``CellState.G``: J_t, J_l, J_p, J_d
GEOMETRY_ROWS = {"t": (0, 3), "l": (3, 3), "p": (6, 3), "d": (9, 1)}
ARM_BLOCK = 10


@dataclass
class CellState:
    """Both instruments at one configuration q = [q_1; q_2].

    ``cell.state(q)`` keeps every Jacobian of the step in one full-width stack ``G``, the
    geometry Jacobian: per arm the rows of J_t, J_l, J_p and J_d (``GEOMETRY_ROWS``, 10 rows
    per arm), then the linear Jacobian of every collision point (3 rows each). A constraint
    states the gradient of its distance with respect to this geometry (``gradients``: tips t_i,
    shafts l_i, RCM points p_i, tip-to-RCM distances d_i, collision points) and its Jacobian row
    is J_D = sum_X (dD/dX)' J_X, a product with G (``jacobian``; the controller forms every
    row of the stack in one product). ``slots`` maps ``(arm, X)`` to ``(first row in G, size)``;
    ``points`` holds the collision points' positions (relative to c) in G's point order.
    """

    q: np.ndarray
    arms: tuple[InstrumentState, InstrumentState]
    G: np.ndarray | None = None
    slots: dict | None = None
    points: np.ndarray | None = None

    @property
    def needle(self) -> InstrumentState:
        return self.arms[0]

    @property
    def light_guide(self) -> InstrumentState:
        return self.arms[1]

    def coefficients(self, gradients: dict) -> list:
        """The gradients as one coefficient row on G."""
        coef = [0.0] * self.G.shape[0]
        slots = self.slots
        for key, g in gradients.items():
            o, size = slots[key]
            if size == 1:
                coef[o] += g
            else:
                coef[o] += g[0]
                coef[o + 1] += g[1]
                coef[o + 2] += g[2]
        return coef

    def jacobian(self, gradients: dict) -> np.ndarray:
        """Full-width Jacobian row J_D = sum_X (dD/dX)' J_X of a distance with these gradients."""
        if self.G is None:   # a state assembled by hand from instrument_state(): explicit sum
            J = 0.0
            for (i, key), g in gradients.items():
                s = self.arms[i]
                if key == "d":
                    J = J + g * s.J_d
                else:
                    J_X = {"t": s.J_t, "l": s.J_l, "p": s.J_p}.get(key)
                    J = J + np.asarray(g) @ (J_X if J_X is not None else s.points[key][1])
            return J
        return np.asarray(self.coefficients(gradients)) @ self.G


class ArmState(InstrumentState):
    """``InstrumentState`` of ``cell.state``: the geometry in plain floats, Jacobians as views of G.

    ``tv, lv, pv`` (t, l, p as float tuples), ``d`` and the gradient of d (``a_t``, ``a_l``,
    eye.tip_to_rcm_distance_gradient) are evaluated at once; the numpy fields of
    ``InstrumentState`` (t, l, p, J_t, J_l, J_d, J_p, points) are made on first access.
    """

    tv = lv = pv = point_positions = None   # plain instance attributes here (properties in InstrumentState)

    def __init__(self, index, t, l, d, a_t, a_l, G, point_rows, point_positions):
        self.index = index
        self.tv, self.lv, self.d, self.a_t, self.a_l = t, l, d, a_t, a_l
        self.pv = (t[0] - d * l[0], t[1] - d * l[1], t[2] - d * l[2])   # p = t - d l (paper eq. 10)
        self.point_rows = point_rows                # name -> first row in G
        self.point_positions = point_positions      # name -> position (float tuple, rel. c)
        self._G, self._o = G, ARM_BLOCK * index

    @cached_property
    def t(self):
        return np.array(self.tv)

    @cached_property
    def l(self):
        return np.array(self.lv)

    @cached_property
    def p(self):
        return np.array(self.pv)

    @cached_property
    def J_t(self):
        return self._G[self._o:self._o + 3]

    @cached_property
    def J_l(self):
        return self._G[self._o + 3:self._o + 6]

    @cached_property
    def J_p(self):
        return self._G[self._o + 6:self._o + 9]

    @cached_property
    def J_d(self):
        return self._G[self._o + 9]

    @cached_property
    def points(self):
        return {name: (np.array(self.point_positions[name]), self._G[r:r + 3])
                for name, r in self.point_rows.items()}


def geometry_map(t, l, d, a_t, a_l) -> list:
    """The 10 x 6 matrix M with [J_t; J_l; J_p; J_d] = M [J_t; J_w] for one arm, row by row
    (MATH.md sec. 1, 4):

    J_l = -[l]x J_w,  J_d = a_t'J_t + a_l'J_l = a_t'J_t + b'J_w with b = l x a_l
    (eye.tip_to_rcm_distance_gradient), and J_p = J_t - l J_d - d J_l (corrected eq. 19)
    = (I - l a_t') J_t + (d [l]x - l b') J_w. Plain floats: this runs twice per control step.
    """
    l0, l1, l2 = l
    b0, b1, b2 = l1 * a_l[2] - l2 * a_l[1], l2 * a_l[0] - l0 * a_l[2], l0 * a_l[1] - l1 * a_l[0]
    at0, at1, at2 = a_t
    return [
        1.0, 0.0, 0.0, 0.0, 0.0, 0.0,                 # J_t
        0.0, 1.0, 0.0, 0.0, 0.0, 0.0,
        0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
        0.0, 0.0, 0.0, 0.0, l2, -l1,                  # J_l = -[l]x J_w
        0.0, 0.0, 0.0, -l2, 0.0, l0,
        0.0, 0.0, 0.0, l1, -l0, 0.0,
        1.0 - l0 * at0, -l0 * at1, -l0 * at2, -l0 * b0, -d * l2 - l0 * b1, d * l1 - l0 * b2,   # J_p
        -l1 * at0, 1.0 - l1 * at1, -l1 * at2, d * l2 - l1 * b0, -l1 * b1, -d * l0 - l1 * b2,
        -l2 * at0, -l2 * at1, 1.0 - l2 * at2, -d * l1 - l2 * b0, d * l0 - l2 * b1, -l2 * b2,
        at0, at1, at2, b0, b1, b2,                    # J_d
    ]


class Cell:
    def __init__(self, arms: list[ArmModel], center, radius, insertion_points, q0, objective_height,
                 pupil_radius=0.004, view_half_angle_deg=8.0, names=ARM_KEYS, configs=None):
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
        self._maps = [np.zeros((ARM_BLOCK, 6)) for _ in arms]     # geometry_map, per arm
        self._n_points = (r - ARM_BLOCK * len(arms)) // 3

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
        """Everything the constraints need at q, relative to c: one Pinocchio pass per arm.

        The geometry goes into plain floats (``ArmState``), the Jacobians straight into the
        state's geometry Jacobian stack ``G`` (``CellState``).
        """
        q = np.asarray(q, float)
        G = np.zeros((self._G_rows, self.n))
        c0, c1, c2 = self._center
        arms, points = [], []
        for i, (arm, sl) in enumerate(zip(self.arms, self.slices)):
            tip, l, J, pts = arm.jacobians(q[sl])
            t = (tip[0] - c0, tip[1] - c1, tip[2] - c2)
            d, a_t, a_l = tip_to_rcm_distance_gradient(t, l, self.radius)
            o = ARM_BLOCK * i
            M = self._maps[i]
            M.flat[:] = geometry_map(t, l, d, a_t, a_l)
            G[o:o + ARM_BLOCK, sl] = M.dot(J)
            rows, positions = self._point_rows[i], {}
            for (name, r), (x, J_x) in zip(rows.items(), pts):
                G[r:r + 3, sl] = J_x[:3]
                positions[name] = x = (x[0] - c0, x[1] - c1, x[2] - c2)
                points += x
            arms.append(ArmState(i, t, tuple(l), d, a_t, a_l, G, rows, positions))
        return CellState(q=q, arms=tuple(arms), G=G, slots=self._slots, points=np.array(points))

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
    from orbital_manipulation.core.config import load_shared

    shared = load_shared(path)
    return Cell.from_config(shared["cell"]), shared["controller"]
