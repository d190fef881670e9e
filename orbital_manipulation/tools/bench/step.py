"""The bench's control step: one complete ``Controller.step`` timed in a closed loop per stack,
with its breakdown and floor, and its scaling against constraint rows and arm DOF."""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import numpy as np

from orbital_manipulation.tools.bench.machine import summary_us

STACKS = ("fixed_full", "orbital_full", "orbital_minimal")
MEASURED = "orbital_full_measured"     # orbital_full with a measured q each step (no reuse of the check's state)
MINIMAL = ("D_OM.", "C'_tr.")     # name prefixes of the minimal orbital stack


# ---------------------------------------------------------------- control step
def make_controller(cell, params, stack: str):
    from orbital_manipulation.core.controller import Controller

    mode = "fixed" if stack.startswith("fixed") else "orbital"
    ctl = Controller(cell, params, mode=mode)
    if stack == "orbital_minimal":
        ctl.stacks["orbital"] = [c for c in ctl.stacks["orbital"] if c.name.startswith(MINIMAL)]
    return ctl


def kinematics_floor(cell, q) -> float:
    """Time of the Pinocchio calls alone at q: the ones ``Cell.state`` makes, one Jacobian pass
    (computeJointJacobians) and the frame placements (updateFramePlacements) per arm."""
    import pinocchio as pin

    t0 = time.perf_counter()
    for arm, sl in zip(cell.arms, cell.slices):
        m, d = arm.model, arm.data
        pin.computeJointJacobians(m, d, q[sl])
        pin.updateFramePlacements(m, d)
    return time.perf_counter() - t0


def target_circle(cell, radius=0.002, period=2.0):
    """Needle target: a horizontal circle through the initial tip (world coordinates)."""
    tip0 = cell.state(cell.q0).arms[0].t + cell.center

    def f(t):
        a = 2.0 * math.pi * t / period
        return tip0 + radius * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])

    return f


MEASUREMENT_NOISE = 1e-7   # rad: the measured q of ``orbital_full_measured`` (an encoder count is ~1e-6)


def time_control(cell, params, stack: str, steps: int, warmup: int = 500, measured: bool = False) -> dict:
    """Closed loop q <- q + T qdot along the target circle; every step timed.

    ``measured``: the next q is q + T qdot plus a perturbation (Gaussian, MEASUREMENT_NOISE per
    joint), as a real arm's measured joints differ from the commanded set-point, so the step
    cannot reuse the step check's evaluation at q + T qdot."""
    ctl = make_controller(cell, params, stack)
    target = target_circle(cell)
    T = ctl.period
    q = cell.q0.copy()
    noise = np.random.default_rng(6).normal(scale=MEASUREMENT_NOISE, size=(warmup + steps, cell.n))
    total, cpu, kin_floor, solve, update = [], [], [], [], []
    parts = {"kinematics": [], "constraints": [], "setup": [], "solve": []}
    failures, rows, statuses = 0, 0, {}
    clock, cpu_clock = time.perf_counter, time.thread_time
    for k in range(warmup + steps):
        tgt = target(k * T)
        c0 = cpu_clock()
        t0 = clock()
        res = ctl.step(q, tgt)
        t1 = clock()
        c1 = cpu_clock()
        if k >= warmup:
            total.append(t1 - t0)
            cpu.append(c1 - c0)
            for key in parts:
                parts[key].append(res.timing.get(key, 0.0))
            solve.append(res.solve_time)
            update.append(res.timing.get("update", 0.0))
            kin_floor.append(kinematics_floor(cell, q))
            if not res.ok:
                failures += 1
                statuses[res.status] = statuses.get(res.status, 0) + 1
        rows = res.rows
        q = q + T * res.qdot
        if measured:
            q = q + noise[k]
    out = summary_us(total)
    out["cpu"] = summary_us(cpu)      # CPU time of the step's thread: what preemption by other load leaves out
    out.update(rows=int(rows), variables=int(cell.n), steps=steps, failures=failures, failure_status=statuses)
    out["controller_stats"] = ctl.stats.to_dict()    # retries, step overruns, the longest step (warm-up included)
    med = {k: float(np.median(v) * 1e6) for k, v in parts.items()}
    breakdown = {"kinematics": med["kinematics"], "constraints": med["constraints"], "qp_setup": med["setup"],
                 "qp_solve": med["solve"]}
    breakdown["other"] = max(0.0, out["median"] - sum(breakdown.values()))
    floor = {"kinematics": float(np.median(kin_floor) * 1e6), "qp_update": float(np.median(update) * 1e6),
             "qp_solve": float(np.median(solve) * 1e6)}
    floor["total"] = floor["kinematics"] + floor["qp_update"] + floor["qp_solve"]
    return {"step": out, "breakdown": breakdown, "floor": floor,
            "overhead_ratio": (out["median"] - floor["total"]) / floor["total"]}


# ---------------------------------------------------------------- scaling
ROW_POINT_SETS = ([], ["flange"], ["joint3", "joint5", "flange"], ["joint3", "joint4", "joint5", "joint6", "flange"],
                  ["joint2", "joint3", "joint4", "joint5", "joint6", "flange", "instrument_shaft"])


def scaling_rows(shared: dict, steps: int) -> list[dict]:
    """Full orbital step against the number of rows: more C_ro points per arm."""
    from orbital_manipulation.core.cell import Cell
    from orbital_manipulation.core.controller import StartupError

    out = []
    for pts in ROW_POINT_SETS:
        cfg = copy.deepcopy(shared)
        for key in ("needle_arm", "light_guide_arm"):
            cfg["cell"][key]["robot_points"] = list(pts)
        try:
            cell = Cell.from_config(cfg["cell"])
            r = time_control(cell, cfg["controller"], "orbital_full", steps, warmup=200)
        except (StartupError, ValueError) as exc:
            out.append({"robot_points_per_arm": len(pts), "error": str(exc)})
            continue
        out.append({"robot_points_per_arm": len(pts), "rows": r["step"]["rows"], "median": r["step"]["median"],
                    "p99": r["step"]["p99"], "floor": r["floor"]["total"], "failures": r["step"]["failures"]})
    return out


def scaling_dof(shared: dict, steps: int) -> dict:
    """Full orbital step with a 7-DOF needle arm (xArm7 from example-robot-data); see ``seven_dof_cell``."""
    try:
        cell, params, how = seven_dof_cell(shared)
    except Exception as exc:  # noqa: BLE001 - the scaling run is optional; say why it did not run
        return {"error": f"{type(exc).__name__}: {exc}"}
    r = time_control(cell, params, "orbital_full", steps, warmup=200)
    return {"arm": how, "variables": cell.n, "rows": r["step"]["rows"], "median": r["step"]["median"],
            "p99": r["step"]["p99"], "floor": r["floor"]["total"], "failures": r["step"]["failures"],
            "breakdown": r["breakdown"]}


def seven_dof_cell(shared: dict):
    """The default cell with the needle arm replaced by an xArm7 (7 DOF, example-robot-data)
    holding a 150 mm instrument on its flange; its initial joints put the tip where the VS050's
    is, with the shaft through the same insertion point (``ArmModel.place_instrument``)."""
    import importlib.metadata

    from orbital_manipulation.core.cell import Cell
    from orbital_manipulation.core.controller import Controller
    from orbital_manipulation.core.kinematics import ArmModel, rpy_placement

    dist = importlib.metadata.distribution("example-robot-data")
    urdf = Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots/xarm_description/urdf/xarm7.urdf"))
    if not urdf.is_file():
        raise FileNotFoundError(urdf)
    base_xyz, base_rpy_deg, offset = [0.0, 0.35, 0.1], [0.0, 0.0, -90.0], 0.15
    points = {"microscope_points": ["link5", "link7"], "robot_points": ["link3", "link5", "link7"]}
    cell0 = Cell.from_config(shared["cell"])
    tip = cell0.state(cell0.q0).arms[0].t + cell0.center
    through = cell0.insertion_points[0] + cell0.center
    arm = ArmModel(urdf, "link_eef", rpy_placement(base_xyz, np.radians(base_rpy_deg)), tip_offset=offset,
                   name="xarm7")
    rng = np.random.default_rng(0)
    best = (math.inf, None)
    for _ in range(20):
        seed = np.clip(rng.normal(scale=0.8, size=arm.n), arm.lower + 0.1, arm.upper - 0.1)
        q, res = arm.place_instrument(tip, through, seed, margin=0.1)
        if res < best[0]:
            best = (res, q)
        if res < 1e-9:
            break
    if best[0] > 1e-6:
        raise RuntimeError(f"no 7-DOF pose places the instrument (residual {best[0]:.2e})")
    cfg = copy.deepcopy(shared)
    a = cfg["cell"]["needle_arm"]
    a.update(urdf=str(urdf), tip_frame="link_eef", tip_offset=offset, base_xyz=base_xyz, base_rpy_deg=base_rpy_deg,
             initial_joints_deg=np.degrees(best[1]).tolist(), joint_lower_deg=[], joint_upper_deg=[],
             velocity_limit=[0.2] * arm.n, **points)
    cell = Cell.from_config(cfg["cell"])
    Controller(cell, cfg["controller"], mode="orbital")       # start-up check: every VFI holds
    return cell, cfg["controller"], f"xArm7 (7 DOF) needle arm + VS050 light-guide arm, {cell.n} joints"

