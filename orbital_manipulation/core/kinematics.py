"""Per-arm kinematics with Pinocchio: tip t, shaft direction l and their Jacobians (docs/reference/math.md sec. 1).

An ``ArmModel`` is any serial-arm URDF plus a tip frame whose z axis is the instrument shaft,
placed in the world by a base transform. ``ArmModel.geometry_pass(q)`` is the control step's
kinematics: two Pinocchio calls (computeJointJacobians, updateFramePlacements), after which the
world-frame joint Jacobian and the frame placements are read from live views and turned into
LOCAL_WORLD_ALIGNED frame Jacobians by a compiled kernel (``lwa_linear``, used by
``cell.fill_arm_geometry``). ``ArmModel.kinematics(q)`` is Pinocchio's own per-frame
evaluation (getFrameJacobian), used at start-up and as the tests' reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

from orbital_manipulation.core.compiled import kernel
from orbital_manipulation.core.geometry import skew

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
E_Z = np.array([0.0, 0.0, 1.0])


@kernel
def lwa_linear(J, k, p0, p1, p2, mask):
    """Column k of the linear LOCAL_WORLD_ALIGNED Jacobian of the point p: v + w x p, from the
    world-frame joint Jacobian J (6 x n_i, Pinocchio's data.J: v of the point at the world
    origin, then w); ``mask`` is 1 if joint k moves the point's frame, else 0."""
    w0, w1, w2 = J[3, k], J[4, k], J[5, k]
    return (mask * (J[0, k] + w1 * p2 - w2 * p1), mask * (J[1, k] + w2 * p0 - w0 * p2),
            mask * (J[2, k] + w0 * p1 - w1 * p0))


def rpy_placement(xyz, rpy) -> pin.SE3:
    """Base placement from a position and roll-pitch-yaw angles (rad, URDF convention)."""
    return pin.SE3(pin.rpy.rpyToMatrix(*rpy), np.asarray(xyz, dtype=float))


@dataclass
class ArmKinematics:
    """One arm at one configuration; positions in the world, Jacobians 3 x n_i."""

    q: np.ndarray
    tip: np.ndarray          # tip position (world)
    shaft: np.ndarray        # l, unit shaft direction = tip z axis
    J_tip: np.ndarray        # J_t, linear part of the tip Jacobian (LOCAL_WORLD_ALIGNED)
    J_shaft: np.ndarray      # J_l = -skew(l) J_w
    rotation: np.ndarray     # tip orientation (3x3)
    points: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


class ArmModel:
    """A serial arm holding a straight instrument; Pinocchio model with its base placement."""

    def __init__(self, urdf_path, tip_frame: str, base: pin.SE3, *, tip_offset: float = 0.0,
                 lower=None, upper=None, velocity_limit=None, point_frames=(), name="arm",
                 joint_prefix=""):
        self.name = name
        model = pin.buildModelFromUrdf(str(urdf_path))
        if not model.existFrame(tip_frame):
            raise ValueError(f"{name}: URDF {urdf_path} has no frame '{tip_frame}'")
        # Place the whole arm in the world: everything attached to the universe moves with the base.
        for j in range(1, model.njoints):
            if model.parents[j] == 0:
                model.jointPlacements[j] = base * model.jointPlacements[j]
        for f in model.frames:
            if f.parentJoint == 0 and f.name != "universe":
                f.placement = base * f.placement
        parent = model.frames[model.getFrameId(tip_frame)]
        tip = pin.Frame("om_tip", parent.parentJoint, model.getFrameId(tip_frame),
                        parent.placement * pin.SE3(np.eye(3), tip_offset * E_Z), pin.FrameType.OP_FRAME)
        self.tip_id = model.addFrame(tip)
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        self.joint_names = [joint_prefix + n for n in list(model.names)[1:]]
        self.lower = np.asarray(model.lowerPositionLimit if lower is None else lower, dtype=float)
        self.upper = np.asarray(model.upperPositionLimit if upper is None else upper, dtype=float)
        self.velocity_limit = np.asarray(
            model.velocityLimit if velocity_limit is None else velocity_limit, dtype=float)
        for label, arr in (("lower", self.lower), ("upper", self.upper), ("velocity_limit", self.velocity_limit)):
            if arr.shape != (self.n,):
                raise ValueError(f"{name}: {label} has {arr.size} values, the arm has {self.n} joints")
        self.point_ids = {}
        for p in point_frames:
            if not model.existFrame(p):
                raise ValueError(f"{name}: URDF has no frame '{p}' (collision point)")
            self.point_ids[p] = model.getFrameId(p)
        # Live numpy views of the frame placements and of the joint Jacobian in ``data`` (indexing
        # data.oMf costs ~1 us per call from Python; these views follow every Pinocchio pass)
        tip = self.data.oMf[self.tip_id]
        self._tip_rotation = tip.rotation
        self._frame_positions = [self.data.oMf[f].translation for f in [self.tip_id, *self.point_ids.values()]]
        self._J = self.data.J
        # support_masks[f, k] = 1 if joint column k moves frame f (tip, then the collision points)
        self.support_masks = np.zeros((1 + len(self.point_ids), self.n))
        for row, fid in enumerate([self.tip_id, *self.point_ids.values()]):
            for j in model.supports[model.frames[fid].parentJoint][1:]:
                jm = model.joints[j]
                self.support_masks[row, jm.idx_v:jm.idx_v + jm.nv] = 1.0

    def geometry_pass(self, q: np.ndarray):
        """One Pinocchio pass at q (computeJointJacobians + updateFramePlacements).

        Returns ``(J, positions, rotation)``: the world-frame joint Jacobian (6 x n_i, a live view
        of data.J: read it before the next pass), the world positions of the tip and of every
        collision point (``point_ids`` order) as one (1 + points) x 3 array, and the tip
        orientation (a live view; its z column is the shaft direction l).
        """
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        return self._J, np.array(self._frame_positions), self._tip_rotation

    def kinematics(self, q: np.ndarray) -> ArmKinematics:
        """Tip t, shaft l, J_t, J_l and every collision point with its linear Jacobian."""
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        J = pin.getFrameJacobian(m, d, self.tip_id, LWA)
        tip = d.oMf[self.tip_id]
        l = tip.rotation[:, 2].copy()
        points = {name: (d.oMf[fid].translation.copy(), pin.getFrameJacobian(m, d, fid, LWA)[:3])
                  for name, fid in self.point_ids.items()}
        return ArmKinematics(q=np.array(q, dtype=float), tip=tip.translation.copy(), shaft=l,
                             J_tip=J[:3].copy(), J_shaft=-skew(l) @ J[3:], rotation=tip.rotation.copy(),
                             points=points)

    def tip_pose(self, q):
        """(position, rotation) of the tip frame."""
        pin.framesForwardKinematics(self.model, self.data, q)
        oMt = self.data.oMf[self.tip_id]
        return oMt.translation.copy(), oMt.rotation.copy()

    def frame_placements(self, q) -> dict[str, pin.SE3]:
        """World placement of every body frame (for markers and the cell URDF)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return {f.name: self.data.oMf[i].copy() for i, f in enumerate(self.model.frames)}

    def place_instrument(self, tip_target, through_point, q_seed, margin=0.0):
        """Inverse kinematics: tip at ``tip_target`` with the shaft through ``through_point``.

        Solves the 5-DOF task (tip position, shaft direction (tip - through)/|tip - through|)
        by bounded nonlinear least squares from ``q_seed``; joint limits shrunk by ``margin``
        (rad). Returns ``(q, residual_norm)``; the caller decides whether the residual is good.
        """
        tip_target = np.asarray(tip_target, float)
        l_des = tip_target - np.asarray(through_point, float)
        l_des /= np.linalg.norm(l_des)
        lo, hi = self.lower + margin, self.upper - margin

        def residual(q):
            p, R = self.tip_pose(q)
            return np.concatenate([(p - tip_target) * 100.0, R[:, 2] - l_des])

        q0 = np.clip(np.asarray(q_seed, float), lo + 1e-9, hi - 1e-9)
        sol = least_squares(residual, q0, bounds=(lo, hi), xtol=1e-14, ftol=1e-14, gtol=1e-14)
        return sol.x, float(np.linalg.norm(residual(sol.x)))
