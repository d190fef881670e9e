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

from .config import ConfigError
from .eye import InstrumentState, rcm_point_jacobian, tip_to_rcm_distance_gradient
from .geometry import scale, skew, sub
from .kinematics import ArmModel, rpy_placement
from .resources import resolve

ARM_KEYS = ("needle_arm", "light_guide_arm")


def sphere_point(radius, polar_deg, azimuth_deg) -> np.ndarray:
    """Point on the eye sphere (relative to c): polar angle from the top, azimuth from +x."""
    th, ph = np.radians(polar_deg), np.radians(azimuth_deg)
    return radius * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


@dataclass
class CellState:
    """Both instruments at one configuration q = [q_1; q_2].

    ``cell.state(q)`` also keeps every Jacobian of the step in two full-width stacks (the
    per-arm Jacobians ``arms[i].J_t`` ... are views or products of them): ``J_tw`` holds, per
    arm, the tip frame's linear J_t (3 rows) and angular J_w (3 rows); ``J_points`` holds the
    linear Jacobian of every collision point (3 rows each). A constraint states the gradient of
    its distance with respect to the geometry (``gradients``, see ``coefficients``) and the
    controller forms every row's Jacobian with one matrix product per stack.
    """

    q: np.ndarray
    arms: tuple[InstrumentState, InstrumentState]
    J_tw: np.ndarray | None = None
    J_points: np.ndarray | None = None

    @property
    def needle(self) -> InstrumentState:
        return self.arms[0]

    @property
    def light_guide(self) -> InstrumentState:
        return self.arms[1]

    def coefficients(self, gradients: dict, coef: list | None = None, offset: int = 0):
        """Chain rule from geometric gradients to coefficients on the rows of ``J_tw``.

        ``gradients`` maps ``(arm, X)`` to dD/dX for X = ``"t"`` (tip), ``"l"`` (shaft),
        ``"p"`` (RCM point), ``"d"`` (tip-to-RCM distance, a scalar) or a collision point name.
        With J_l = -skew(l) J_w, J_d = a_t'J_t + a_l'J_l and J_p = J_t - l J_d - d J_l (MATH.md
        sec. 1, 4): g'J_l = (l x g)'J_w and u'J_p = (u - (u.l) a_t)'J_t - ((u.l) a_l + d u)'J_l.
        Returns ``(coef, point_terms)``: 6 coefficients per arm (on J_t, then J_w; added into
        ``coef[offset:]`` when given) and a list of ``(row in J_points, gradient)``.
        (Written out in plain floats: this runs for every state-dependent row of every step.)
        """
        if coef is None:
            coef, offset = [0.0] * (6 * len(self.arms)), 0
        point_terms = []
        for (i, key), g in gradients.items():
            s = self.arms[i]
            o = offset + 6 * i
            if key == "t":
                coef[o] += g[0]
                coef[o + 1] += g[1]
                coef[o + 2] += g[2]
                continue
            if key == "l":
                c0, c1, c2 = g
            elif key == "p":
                l, a_t, a_l, d = s.lv, s.a_t, s.a_l, s.d
                ul = g[0] * l[0] + g[1] * l[1] + g[2] * l[2]
                coef[o] += g[0] - ul * a_t[0]
                coef[o + 1] += g[1] - ul * a_t[1]
                coef[o + 2] += g[2] - ul * a_t[2]
                c0, c1, c2 = -ul * a_l[0] - d * g[0], -ul * a_l[1] - d * g[1], -ul * a_l[2] - d * g[2]
            elif key == "d":
                a_t, a_l = s.a_t, s.a_l
                coef[o] += g * a_t[0]
                coef[o + 1] += g * a_t[1]
                coef[o + 2] += g * a_t[2]
                c0, c1, c2 = g * a_l[0], g * a_l[1], g * a_l[2]
            else:
                point_terms.append((s.point_rows[key], g))
                continue
            l = s.lv                      # coefficient on J_w: l x (coefficient on J_l)
            coef[o + 3] += l[1] * c2 - l[2] * c1
            coef[o + 4] += l[2] * c0 - l[0] * c2
            coef[o + 5] += l[0] * c1 - l[1] * c0
        return coef, point_terms

    def jacobian(self, gradients: dict) -> np.ndarray:
        """Full-width Jacobian row J_D = sum_X (dD/dX)' J_X of a distance with these gradients."""
        if self.J_tw is None:   # a state assembled by hand from instrument_state(): explicit sum
            J = 0.0
            for (i, key), g in gradients.items():
                s = self.arms[i]
                if key == "d":
                    J = J + g * s.J_d
                else:
                    J_X = {"t": s.J_t, "l": s.J_l, "p": s.J_p}.get(key)
                    J = J + np.asarray(g) @ (J_X if J_X is not None else s.points[key][1])
            return J
        coef, point_terms = self.coefficients(gradients)
        J = np.asarray(coef) @ self.J_tw
        for r, g in point_terms:
            J = J + np.asarray(g) @ self.J_points[r:r + 3]
        return J


class ArmState(InstrumentState):
    """``InstrumentState`` of ``cell.state``: the geometry in plain floats, Jacobians on demand.

    ``tv, lv, pv`` (t, l, p as float tuples), ``d`` and the gradient of d (``a_t``, ``a_l``,
    eye.tip_to_rcm_distance_gradient) are evaluated at once; the numpy fields of
    ``InstrumentState`` (t, l, p, J_t, J_l, J_d, J_p, points) are built on first access
    from the state's Jacobian stacks.
    """

    tv = lv = pv = point_positions = None   # plain instance attributes here (properties in InstrumentState)

    def __init__(self, index, t, l, radius, J_tw, J_points, point_rows, point_positions):
        self.index = index
        self.tv, self.lv = t, l
        self.d, self.a_t, self.a_l = tip_to_rcm_distance_gradient(t, l, radius)
        self.pv = sub(t, scale(self.d, l))          # p = t - d l (paper eq. 10)
        self.point_rows = point_rows                # name -> first row in J_points
        self.point_positions = point_positions      # name -> position (float tuple, rel. c)
        self._J_tw, self._J_points = J_tw, J_points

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
        return self._J_tw[6 * self.index:6 * self.index + 3]

    @cached_property
    def J_l(self):
        return -skew(self.l) @ self._J_tw[6 * self.index + 3:6 * self.index + 6]

    @cached_property
    def J_d(self):
        return np.asarray(self.a_t) @ self.J_t + np.asarray(self.a_l) @ self.J_l

    @cached_property
    def J_p(self):
        return rcm_point_jacobian(self.l, self.d, self.J_t, self.J_l, self.J_d)

    @cached_property
    def points(self):
        return {name: (np.array(self.point_positions[name]), self._J_points[r:r + 3])
                for name, r in self.point_rows.items()}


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
        self._point_rows, r = [], 0        # per arm: collision point name -> first row in J_points
        for a in arms:
            self._point_rows.append({name: r + 3 * k for k, name in enumerate(a.point_ids)})
            r += 3 * len(a.point_ids)
        self._n_points = r // 3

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

        The Jacobians go straight into the state's full-width stacks (``CellState.J_tw``,
        ``CellState.J_points``); the geometry is kept in plain floats (``ArmState``).
        """
        q = np.asarray(q, float)
        J_tw = np.zeros((6 * len(self.arms), self.n))
        J_points = np.zeros((3 * self._n_points, self.n))
        c0, c1, c2 = self._center
        arms = []
        for i, (arm, sl) in enumerate(zip(self.arms, self.slices)):
            tip, l, J, pts = arm.jacobians(q[sl])
            J_tw[6 * i:6 * i + 6, sl] = J
            rows, positions = self._point_rows[i], {}
            for (name, r), (x, J_x) in zip(rows.items(), pts):
                J_points[r:r + 3, sl] = J_x[:3]
                positions[name] = (x[0] - c0, x[1] - c1, x[2] - c2)
            arms.append(ArmState(i, (tip[0] - c0, tip[1] - c1, tip[2] - c2), tuple(l), self.radius,
                                 J_tw, J_points, rows, positions))
        return CellState(q=q, arms=tuple(arms), J_tw=J_tw, J_points=J_points)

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
    """The cell and the validated controller parameters of a complete parameter file."""
    from .config import load_shared

    shared = load_shared(path)
    return Cell.from_config(shared["cell"]), shared["controller"]
