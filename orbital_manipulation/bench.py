"""`orbital_manipulation bench`: how long one control step takes, and how the node graph keeps time.

    orbital_manipulation bench [--quick] [--json FILE] [--steps N] [--graph/--no-graph]
        [--graph-seconds S] [--no-scaling]

Control step (issue 6): one complete ``Controller.step`` (kinematics of both arms, every
constraint row, QP set-up and the warm-started ProxSuite solve) timed from Python over a
closed-loop run along a scripted needle-target circle, after a warm-up, for three stacks:

* ``fixed_full``      the conventional fixed-RCM stack (MATH.md section 5),
* ``orbital_full``    the orbital-manipulation stack,
* ``orbital_minimal`` the D_OM band and the two tips-inside-the-eye rows (C'_tr) only: the
  constraints the authors' public example code solves.

For each: median / p90 / p99 / max of the step, the QP size, the breakdown (kinematics,
constraints, QP set-up, QP solve, other = the rest of ``step``) and the **floor**: the same run's
Pinocchio calls alone (one Jacobian pass per arm plus the frame Jacobians) plus the ProxSuite
solve alone. ``overhead_ratio = (median - floor) / floor``.

Scaling: the full orbital step against the number of constraint rows (more arm collision
points) and against arm DOF (a 7-DOF needle arm from example-robot-data).

Graph: the full node graph (``orbital_manipulation launch``) at 250 Hz and 1 kHz for a few
seconds each; from the recorded bag: achieved rate, fraction of cycles on time, device-message
to arm-command latency, and CPU / RSS of every node (from /proc).

Timings are wall-clock on whatever else runs on the machine: the load average is recorded.
"""

from __future__ import annotations

import copy
import gc
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

STACKS = ("fixed_full", "orbital_full", "orbital_minimal")
MINIMAL = ("D_OM.", "C'_tr.")     # name prefixes of the minimal orbital stack
OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true", help="shortened run (whole bench under a minute)")
    parser.add_argument("--json", metavar="FILE", default=None, help="write every figure to FILE")
    parser.add_argument("--steps", type=int, default=None, metavar="N",
                        help="timed control steps per stack (default 5000, --quick 1500)")
    parser.add_argument("--graph", dest="graph", action="store_true", default=True,
                        help="also benchmark the ROS 2 node graph (default)")
    parser.add_argument("--no-graph", dest="graph", action="store_false", help="skip the node graph")
    parser.add_argument("--graph-seconds", type=float, default=None, metavar="S",
                        help="seconds of graph run per rate (default 20, --quick 5)")
    parser.add_argument("--no-scaling", action="store_true", help="skip the rows / DOF scaling runs")


# ---------------------------------------------------------------- statistics
def summary_us(samples_s) -> dict:
    x = np.asarray(samples_s, float) * 1e6
    if x.size == 0:
        return {"median": float("nan"), "p90": float("nan"), "p99": float("nan"), "max": float("nan"),
                "mean": float("nan")}
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"median": float(p50), "p90": float(p90), "p99": float(p99), "max": float(x.max()),
            "mean": float(x.mean())}


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy
    import pinocchio
    import proxsuite
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": numpy.__version__, "pinocchio": pinocchio.__version__, "proxsuite": proxsuite.__version__,
            "load_average": list(os.getloadavg()),
            "openblas_env": {k: os.environ[k] for k in OPENBLAS_VARS if k in os.environ}}
    try:
        from threadpoolctl import threadpool_info
        info["blas"] = [{k: d.get(k) for k in ("internal_api", "architecture", "num_threads", "version")}
                        for d in threadpool_info() if d.get("user_api") == "blas"]
    except ImportError:
        info["blas"] = "threadpoolctl not installed"
    return info


# ---------------------------------------------------------------- control step
def make_controller(cell, params, stack: str):
    from .controller import Controller

    mode = "fixed" if stack.startswith("fixed") else "orbital"
    ctl = Controller(cell, params, mode=mode)
    if stack == "orbital_minimal":
        ctl.stacks["orbital"] = [c for c in ctl.stacks["orbital"] if c.name.startswith(MINIMAL)]
    return ctl


def kinematics_floor(cell, q) -> float:
    """Time of the Pinocchio calls alone at q: one Jacobian pass per arm, the tip and point Jacobians."""
    import pinocchio as pin

    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    t0 = time.perf_counter()
    for arm, sl in zip(cell.arms, cell.slices):
        m, d = arm.model, arm.data
        pin.computeJointJacobians(m, d, q[sl])
        pin.updateFramePlacements(m, d)
        pin.getFrameJacobian(m, d, arm.tip_id, lwa)
        for fid in arm.point_ids.values():
            pin.getFrameJacobian(m, d, fid, lwa)
    return time.perf_counter() - t0


def target_circle(cell, radius=0.002, period=2.0):
    """Needle target: a horizontal circle through the initial tip (world coordinates)."""
    tip0 = cell.state(cell.q0).arms[0].t + cell.center

    def f(t):
        a = 2.0 * math.pi * t / period
        return tip0 + radius * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])

    return f


def time_control(cell, params, stack: str, steps: int, warmup: int = 500) -> dict:
    """Closed loop q <- q + T qdot along the target circle; every step timed."""
    ctl = make_controller(cell, params, stack)
    target = target_circle(cell)
    T = ctl.period
    q = cell.q0.copy()
    total, kin_floor, solve = [], [], []
    parts = {"kinematics": [], "constraints": [], "setup": [], "solve": []}
    failures, rows, statuses = 0, 0, {}
    clock = time.perf_counter
    for k in range(warmup + steps):
        tgt = target(k * T)
        t0 = clock()
        res = ctl.step(q, tgt)
        t1 = clock()
        if k >= warmup:
            total.append(t1 - t0)
            for key in parts:
                parts[key].append(res.timing.get(key, 0.0))
            solve.append(res.solve_time)
            kin_floor.append(kinematics_floor(cell, q))
            if not res.ok:
                failures += 1
                statuses[res.status] = statuses.get(res.status, 0) + 1
        rows = res.rows
        q = q + T * res.qdot
    out = summary_us(total)
    out.update(rows=int(rows), variables=int(cell.n), steps=steps, failures=failures, failure_status=statuses)
    med = {k: float(np.median(v) * 1e6) for k, v in parts.items()}
    breakdown = {"kinematics": med["kinematics"], "constraints": med["constraints"], "qp_setup": med["setup"],
                 "qp_solve": med["solve"]}
    breakdown["other"] = max(0.0, out["median"] - sum(breakdown.values()))
    floor = {"kinematics": float(np.median(kin_floor) * 1e6), "qp_solve": float(np.median(solve) * 1e6)}
    floor["total"] = floor["kinematics"] + floor["qp_solve"]
    return {"step": out, "breakdown": breakdown, "floor": floor,
            "overhead_ratio": (out["median"] - floor["total"]) / floor["total"]}


# ---------------------------------------------------------------- scaling
ROW_POINT_SETS = ([], ["flange"], ["joint3", "joint5", "flange"], ["joint3", "joint4", "joint5", "joint6", "flange"],
                  ["joint2", "joint3", "joint4", "joint5", "joint6", "flange", "instrument_shaft"])


def scaling_rows(shared: dict, steps: int) -> list[dict]:
    """Full orbital step against the number of rows: more C_ro points per arm."""
    from .cell import Cell
    from .controller import StartupError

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
    raise NotImplementedError("7-DOF cell not built yet")


# ---------------------------------------------------------------- graph
def graph_bench(rate_hz: float, seconds: float) -> dict:
    raise NotImplementedError("graph benchmark not written yet")


# ---------------------------------------------------------------- main
def print_control(name, r):
    s, b, f = r["step"], r["breakdown"], r["floor"]
    print(f"  {name:16s} {s['variables']:2d} vars {s['rows']:2d} rows | median {s['median']:7.1f}  p90 {s['p90']:7.1f}  "
          f"p99 {s['p99']:7.1f}  max {s['max']:8.1f} us | failures {s['failures']}")
    print(f"  {'':16s} breakdown: kinematics {b['kinematics']:.1f}, constraints {b['constraints']:.1f}, "
          f"QP set-up {b['qp_setup']:.1f}, QP solve {b['qp_solve']:.1f}, other {b['other']:.1f} us")
    print(f"  {'':16s} floor {f['total']:.1f} us (kinematics alone {f['kinematics']:.1f} + QP solve alone "
          f"{f['qp_solve']:.1f}); overhead above the floor {r['overhead_ratio']:.2f}x the floor")


def run(args) -> dict:
    from .config import load_shared

    steps = args.steps or (1500 if args.quick else 5000)
    shared = load_shared()
    from .cell import Cell

    cell = Cell.from_config(shared["cell"])
    result = {"machine": machine_info(), "steps": steps, "quick": bool(args.quick),
              "control_step_us": {}, "floor_us": {}, "breakdown": {}, "overhead_ratio": {}}
    print(f"control step (closed loop, {steps} steps after warm-up; load average "
          f"{result['machine']['load_average'][0]:.2f} on {result['machine']['cores']} cores):")
    gc_was = gc.isenabled()
    for stack in STACKS:
        r = time_control(cell, copy.deepcopy(shared["controller"]), stack, steps)
        result["control_step_us"][stack] = r["step"]
        result["floor_us"][stack] = r["floor"]
        result["breakdown"][stack] = r["breakdown"]
        result["overhead_ratio"][stack] = r["overhead_ratio"]
        print_control(stack, r)
    assert gc.isenabled() == gc_was
    if not args.no_scaling:
        n = 600 if args.quick else 2000
        result["scaling"] = {"rows": scaling_rows(shared, n), "dof": scaling_dof(shared, n)}
        print("scaling (orbital_full):")
        for s in result["scaling"]["rows"]:
            if "error" in s:
                print(f"  {s['robot_points_per_arm']} C_ro points per arm: not run ({s['error']})")
            else:
                print(f"  {s['robot_points_per_arm']} C_ro points per arm: {s['rows']:2d} rows, median "
                      f"{s['median']:.1f} us, p99 {s['p99']:.1f} us (floor {s['floor']:.1f})")
        d = result["scaling"]["dof"]
        if "error" in d:
            print(f"  7-DOF needle arm: not run ({d['error']})")
        else:
            print(f"  7-DOF needle arm ({d['arm']}): {d['variables']} vars, {d['rows']} rows, median "
                  f"{d['median']:.1f} us, p99 {d['p99']:.1f} us (floor {d['floor']:.1f})")
    result["graph"] = {}
    if args.graph:
        seconds = args.graph_seconds or (5.0 if args.quick else 20.0)
        for rate in (250, 1000):
            try:
                result["graph"][str(rate)] = graph_bench(rate, seconds)
            except Exception as exc:  # noqa: BLE001 - report, keep the control-step figures
                result["graph"][str(rate)] = {"error": f"{type(exc).__name__}: {exc}"}
                print(f"graph at {rate} Hz: not run ({exc})")
    result["machine"]["load_average_end"] = list(os.getloadavg())
    return result


def main(args) -> int:
    result = run(args)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=float) + "\n")
        print(f"figures written to {args.json}")
    return 0
