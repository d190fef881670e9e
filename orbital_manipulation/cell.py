"""The surgical cell: two arms with instruments, the eye, the microscope, the insertion points.

``Cell.from_config`` turns the validated ``cell`` parameters (config/default.yaml) and the
URDFs (urdf/) into Pinocchio arm models; ``Cell.state(q)`` evaluates one step's geometry for
the controller (every vector relative to the eye centre c, Jacobians full width).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from .config import ConfigError
from .eye import InstrumentState, instrument_state
from .kinematics import ArmModel, rpy_placement
from .resources import resolve

ARM_KEYS = ("needle_arm", "light_guide_arm")


def sphere_point(radius, polar_deg, azimuth_deg) -> np.ndarray:
    """Point on the eye sphere (relative to c): polar angle from the top, azimuth from +x."""
    th, ph = np.radians(polar_deg), np.radians(azimuth_deg)
    return radius * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


@dataclass
class CellState:
    """Both instruments at one configuration q = [q_1; q_2]."""

    q: np.ndarray
    arms: tuple[InstrumentState, InstrumentState]

    @property
    def needle(self) -> InstrumentState:
        return self.arms[0]

    @property
    def light_guide(self) -> InstrumentState:
        return self.arms[1]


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
        """Everything the constraints need at q, relative to c, with full-width Jacobians."""
        arms = []
        for arm, sl in zip(self.arms, self.slices):
            k = arm.kinematics(q[sl])
            J_t = np.zeros((3, self.n))
            J_l = np.zeros((3, self.n))
            J_t[:, sl] = k.J_tip
            J_l[:, sl] = k.J_shaft
            points = {}
            for name, (x, J_x) in k.points.items():
                J = np.zeros((3, self.n))
                J[:, sl] = J_x
                points[name] = (x - self.center, J)
            arms.append(instrument_state(k.tip - self.center, k.shaft, J_t, J_l, self.radius, points))
        return CellState(q=np.asarray(q, float), arms=tuple(arms))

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
