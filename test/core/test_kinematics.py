"""Per-arm kinematics (docs/reference/math.md section 1): the URDF against the VS050 DH table, J_t and J_l
against central finite differences, the IK helper, and another arm (UR3) through configuration.
"""

import copy
import importlib.metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from fd_helpers import random_inside_configs

from orbital_manipulation.core.cell import Cell
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.kinematics import ArmModel, rpy_placement
from orbital_manipulation.core.parameters import load_shared
from orbital_manipulation.core.resources import share_path

# docs/reference/cell.md: standard DH Rz(theta + q) Tz(d) Tx(a) Rx(alpha): (theta offset, d, a, alpha)
VS050_DH = [(-np.pi, 0.345, 0.0, np.pi / 2), (np.pi / 2, 0.0, 0.250, 0.0), (-np.pi / 2, 0.0, 0.010, -np.pi / 2),
            (0.0, 0.255, 0.0, np.pi / 2), (np.pi, 0.0, 0.0, np.pi / 2), (0.0, 0.070, 0.0, 0.0)]
H = 1e-7          # finite-difference step (rad): truncation ~1e-8 relative
FD_RTOL = 1e-6    # relative error allowed between an analytic Jacobian and central differences


def dh_forward(q):
    M = np.eye(4)
    for (theta, d, a, alpha), qi in zip(VS050_DH, q):
        ct, st = np.cos(theta + qi), np.sin(theta + qi)
        ca, sa = np.cos(alpha), np.sin(alpha)
        M = M @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                          [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])
    return M


def rel_err(J, J_fd):
    return float(np.max(np.abs(J - J_fd)) / max(np.max(np.abs(J_fd)), 1e-300))


def central_difference(f, q):
    cols = []
    for e in np.eye(len(q)):
        cols.append((np.asarray(f(q + H * e)) - np.asarray(f(q - H * e))) / (2 * H))
    return np.stack(cols, axis=-1)


def ur3_urdf() -> Path:
    dist = importlib.metadata.distribution("example-robot-data")
    return Path(dist.locate_file(
        "cmeel.prefix/share/example-robot-data/robots/ur_description/urdf/ur3_robot.urdf"))


# ------------------------------------------------------------------ URDF vs DH
def test_urdf_flange_equals_vs050_dh_end_frame(rng):
    arm = ArmModel(share_path("urdf", "vs050_instrument.urdf"), "flange", pin.SE3.Identity())
    lo, hi = arm.model.lowerPositionLimit, arm.model.upperPositionLimit
    for _ in range(200):
        q = rng.uniform(lo, hi)
        M = dh_forward(q)
        p, R = arm.tip_pose(q)
        assert np.allclose(p, M[:3, 3], atol=1e-12, rtol=0)
        assert np.allclose(R, M[:3, :3], atol=1e-12, rtol=0)
    p0, R0 = arm.tip_pose(np.zeros(6))
    assert np.allclose(p0, [-0.010, 0.0, 0.920], atol=1e-12)  # docs/reference/cell.md: flange at q = 0
    assert np.allclose(R0, np.eye(3), atol=1e-12)


def test_instrument_tip_is_shaft_length_along_flange_z(rng):
    urdf = share_path("urdf", "vs050_instrument.urdf")
    flange = ArmModel(urdf, "flange", pin.SE3.Identity())
    tip = ArmModel(urdf, "instrument_tip", pin.SE3.Identity(), tip_offset=0.02)
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, 6)
        pf, Rf = flange.tip_pose(q)
        pt, Rt = tip.tip_pose(q)
        assert np.allclose(pt, pf + (0.10 + 0.02) * Rf[:, 2], atol=1e-12)
        assert np.allclose(Rt, Rf, atol=1e-12)


# ------------------------------------------------------------------ Jacobians
def test_tip_and_shaft_jacobians_match_finite_differences(cell, rng):
    worst = 0.0
    for q in random_inside_configs(cell, rng, 8):
        for arm, sl in zip(cell.arms, cell.slices):
            qi = q[sl]
            k = arm.kinematics(qi)
            J_t_fd = central_difference(lambda x: arm.kinematics(x).tip, qi)
            J_l_fd = central_difference(lambda x: arm.kinematics(x).shaft, qi)
            worst = max(worst, rel_err(k.J_tip, J_t_fd), rel_err(k.J_shaft, J_l_fd))
            assert np.isclose(np.linalg.norm(k.shaft), 1.0, atol=1e-12)
            assert np.allclose(k.shaft, k.rotation[:, 2])
            for name, (x, J_x) in k.points.items():
                J_fd = central_difference(lambda v, n=name: arm.kinematics(v).points[n][0], qi)
                worst = max(worst, rel_err(J_x, J_fd))
    assert worst < FD_RTOL, worst


def test_cell_state_jacobians_are_full_width_and_zero_padded(cell):
    st = cell.state(cell.q0)
    for i, a in enumerate(st.arms):
        other = cell.slices[1 - i]
        for J in (a.J_t, a.J_l, a.J_p, a.J_d.reshape(1, -1)):
            assert J.shape[-1] == cell.n
            assert np.all(J[..., other] == 0.0)
        for _, J in a.points.values():
            assert np.all(J[:, other] == 0.0)


# ------------------------------------------------------------------ inverse kinematics
def test_place_instrument_recomputes_the_initial_configuration(cell):
    """From the docs/reference/cell.md tip and the insertion point, IK from a seed 0.1 rad away finds q0's pose."""
    for arm, sl, P in zip(cell.arms, cell.slices, cell.insertion_points):
        q0 = cell.q0[sl]
        tip0, R0 = arm.tip_pose(q0)
        seed = q0 + np.array([0.1, -0.1, 0.1, -0.1, 0.1, 0.0])
        q, residual = arm.place_instrument(tip0, cell.center + P, seed)
        tip, R = arm.tip_pose(q)
        assert residual < 1e-9
        assert np.linalg.norm(tip - tip0) < 1e-10
        miss = np.linalg.norm(np.cross(cell.center + P - tip, R[:, 2]))  # insertion point to shaft line
        assert miss < 1e-10
        assert np.all(q >= arm.lower) and np.all(q <= arm.upper)


def test_place_instrument_respects_joint_limits_and_margin(cell):
    arm, sl = cell.arms[0], cell.slices[0]
    tip0, _ = arm.tip_pose(cell.q0[sl])
    q, _ = arm.place_instrument(tip0, cell.center + cell.insertion_points[0], cell.q0[sl], margin=0.05)
    assert np.all(q >= arm.lower + 0.05 - 1e-12) and np.all(q <= arm.upper - 0.05 + 1e-12)


# ------------------------------------------------------------------ another arm: UR3
UR3_BASES = {"needle_arm": ([0.0, 0.30, 0.10], [0.0, 0.0, -90.0]),
             "light_guide_arm": ([0.0, -0.30, 0.10], [0.0, 0.0, 90.0])}
# IK seeds (deg) of an elbow configuration that keeps both UR3s clear of the microscope and each other
UR3_SEEDS = {"needle_arm": [-33.0, 0.0, -134.0, -344.0, -73.0, 149.0],
             "light_guide_arm": [209.0, -68.0, -122.0, -61.0, 80.0, -120.0]}
CELL_TIPS = {"needle_arm": np.array([3.0, -2.0, -7.0]) * 1e-3,               # docs/reference/cell.md, relative to c
             "light_guide_arm": np.array([2.965, -4.159, -1.402]) * 1e-3}


def test_ur3_kinematics_and_ik(cell, rng):
    xyz, rpy = UR3_BASES["needle_arm"]
    arm = ArmModel(ur3_urdf(), "tool0", rpy_placement(xyz, np.radians(rpy)), tip_offset=0.1)
    assert arm.n == 6
    tip = cell.center + CELL_TIPS["needle_arm"]
    P = cell.center + cell.insertion_points[0]
    q, residual = arm.place_instrument(tip, P, np.radians(UR3_SEEDS["needle_arm"]))
    assert residual < 1e-9
    p, R = arm.tip_pose(q)
    assert np.linalg.norm(p - tip) < 1e-10
    assert np.linalg.norm(np.cross(P - p, R[:, 2])) < 1e-10
    worst = 0.0
    for _ in range(5):
        qi = q + rng.normal(0.0, 0.01, 6)
        k = arm.kinematics(qi)
        worst = max(worst, rel_err(k.J_tip, central_difference(lambda x: arm.kinematics(x).tip, qi)),
                    rel_err(k.J_shaft, central_difference(lambda x: arm.kinematics(x).shaft, qi)))
    assert worst < FD_RTOL, worst


def ur3_cell_config(cell):
    """The default cell with both VS050s replaced by UR3s, through the configuration only."""
    cfg = copy.deepcopy(load_shared()["cell"])
    for i, key in enumerate(("needle_arm", "light_guide_arm")):
        xyz, rpy = UR3_BASES[key]
        a = cfg[key]
        a.update(urdf=str(ur3_urdf()), tip_frame="tool0", tip_offset=0.1, joint_prefix=f"{key}_ur3_",
                 base_xyz=xyz, base_rpy_deg=rpy, joint_lower_deg=[], joint_upper_deg=[],
                 velocity_limit=[0.2, 0.2, 0.2, 0.3, 0.3, 0.5],
                 microscope_points=["wrist_2_link", "tool0"],
                 robot_points=["forearm_link", "wrist_2_link", "tool0"])
        arm = ArmModel(ur3_urdf(), "tool0", rpy_placement(xyz, np.radians(rpy)), tip_offset=0.1)
        q, residual = arm.place_instrument(cell.center + CELL_TIPS[key], cell.center + cell.insertion_points[i],
                                           np.radians(UR3_SEEDS[key]))
        assert residual < 1e-9
        a["initial_joints_deg"] = [float(v) for v in np.degrees(q)]
    return cfg


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_two_ur3_cell_tracks_a_target_inside_every_constraint(cell, params, mode):
    from orbital_manipulation.core.simulation import constant, simulate

    ur3 = Cell.from_config(ur3_cell_config(cell))
    assert ur3.n == 12 and ur3.joint_names[0] == "needle_arm_ur3_shoulder_pan_joint"
    assert np.allclose(ur3.lower[:6], ur3.arms[0].model.lowerPositionLimit)   # [] = URDF limits
    st = ur3.state(ur3.q0)
    for a, key in zip(st.arms, ur3.names):
        assert np.linalg.norm(a.t - CELL_TIPS[key]) < 1e-9
    ctl = Controller(ur3, params, mode=mode)     # start-up check: every VFI holds
    target = ur3.center + np.array([0.0, 0.0, -0.008])    # 3.2 mm from the start, on the fundus side
    tr = simulate(ctl, constant(target), 1.0)
    assert min(tr.worst_margins().values()) >= -1e-6, tr.worst_margins()
    assert np.all(tr.q >= ur3.lower - 1e-9) and np.all(tr.q <= ur3.upper + 1e-9)
    assert np.linalg.norm(tr.needle_tip[-1] - target) < 1e-4
