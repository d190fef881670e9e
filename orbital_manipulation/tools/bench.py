"""`orbital_manipulation bench`: how long one control step takes, and how the node graph keeps time.

    orbital_manipulation bench [--quick] [--json FILE] [--steps N] [--graph/--no-graph]
        [--graph-seconds S] [--no-scaling] [--layout composed|distributed|both] [--rates 250,1000]
        [--fifo PRIORITY] [--normal] [--loaded]

Control step: one complete ``Controller.step`` (kinematics of both arms, every
constraint row, QP set-up and the warm-started ProxSuite solve) timed from Python over a
closed-loop run along a scripted needle-target circle, after a warm-up, for three stacks:

* ``fixed_full``      the conventional fixed-RCM stack (docs/math.md section 5),
* ``orbital_full``    the orbital-manipulation stack,
* ``orbital_minimal`` the D_OM band and the two tips-inside-the-eye rows (C'_tr) only: the
  constraints the authors' public example code solves,
* ``orbital_full_measured`` the orbital stack with q perturbed each step (MEASUREMENT_NOISE), as a
  real arm's measurement would be: the step cannot reuse the step check's evaluation.

``compile_s``: first use of the compiled kernels (numba) with an empty cache, in a fresh
process; ``compile_cached_s``: the same with the on-disk cache (every later start).

For each: median / p90 / p99 / max of the step, the QP size, the breakdown (kinematics,
constraints, QP set-up, QP solve, other = the rest of ``step``) and the **floor**: the same run's
Pinocchio calls alone (those ``Cell.state`` makes: computeJointJacobians and updateFramePlacements
per arm) plus ProxSuite's update and solve alone (as timed inside the step).
``overhead_ratio = (median - floor) / floor``; the printout also gives median / floor.

Scaling: the full orbital step against the number of constraint rows (more arm collision
points) and against arm DOF (a 7-DOF needle arm from example-robot-data).

Graph: the full node graph (``orbital_manipulation launch``) per layout (``--layout``: the
composed control host and the distributed processes) at 250 Hz and 1 kHz for ``--graph-seconds``
each. The composed runs use the configuration's ``control_host.sched_priority`` (default 50:
SCHED_FIFO; ``--fifo N`` overrides it, 0 = normal scheduling); ``--normal`` adds a composed 1 kHz
run with normal scheduling (``composed_normal``), ``--loaded`` composed 1 kHz runs while two busy
loops of the bench's own load both cores, with SCHED_FIFO (``composed_loaded``) and without
(``composed_loaded_normal``). From the recorded bag, per run
(``graph.<variant>.<rate>``; ``graph.<rate>`` = the default layout's, composed, figures):
``achieved_rate_hz`` and ``period_ms`` (median, p99, p999, max) from the send stamps of the
commands, ``on_time_fraction`` (periods <= 1.5 T), ``latency_ms_median`` / ``latency_ms_p99``
(device sample stamp -> stamp of the first arm command planned with it, from the controller's
``target_uses``), ``chord_spread_um`` (max - min of the RCM chord |p1 - p2|, the RCMs computed
from both arms' ``measured_cp`` poses: where each shaft crosses the eye sphere), ``max_step_us``
(the longest Controller.step, from the status), ``cpu_percent`` (all nodes, % of one core) and
CPU / RSS of every node (from /proc), with the load average before and after.
``graph.floor.1000``: the machine's floor for those figures, measured in the same bench: a bare
Python loop (no ROS) of the same period on the control host's loop CPUs and priority, with the
hypervisor's steal time meanwhile (``machine_floor``).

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
MEASURED = "orbital_full_measured"     # orbital_full with a measured q each step (no reuse of the check's state)
MINIMAL = ("D_OM.", "C'_tr.")     # name prefixes of the minimal orbital stack
OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")


def add_arguments(parser) -> None:
    from orbital_manipulation.core.config import Num, cli_number

    parser.add_argument("--quick", action="store_true", help="shortened run (whole bench under a minute)")
    parser.add_argument("--json", metavar="FILE", default=None, help="write every figure to FILE")
    parser.add_argument("--steps", type=cli_number(Num(integer=True, min=10, max=10**7)), default=None, metavar="N",
                        help="timed control steps per stack (default 5000, --quick 1500)")
    parser.add_argument("--graph", dest="graph", action="store_true", default=True,
                        help="also benchmark the ROS 2 node graph (default)")
    parser.add_argument("--no-graph", dest="graph", action="store_false", help="skip the node graph")
    parser.add_argument("--graph-seconds", type=cli_number(Num(gt=0.0, max=3600.0), " (seconds)"), default=None, metavar="S",
                        help="seconds of graph run per rate once connected (default 30, --quick 3)")
    parser.add_argument("--no-scaling", action="store_true", help="skip the rows / DOF scaling runs")
    parser.add_argument("--layout", choices=("composed", "distributed", "both"), default="both",
                        help="graph layouts to run (default both)")
    rate = cli_number(Num(gt=0.0, max=10000.0), " (Hz)")

    def rates(text: str) -> list:
        return [rate(r) for r in text.split(",") if r.strip()] or [rate("")]

    parser.add_argument("--rates", type=rates, default=[250.0, 1000.0], metavar="HZ,HZ",
                        help="graph control rates (default 250,1000)")
    parser.add_argument("--fifo", type=cli_number(Num(integer=True, min=0, max=99)), default=None, metavar="PRIORITY",
                        help="SCHED_FIFO priority of the composed host's loop thread (default: the configuration's, "
                             "50; 0 = normal scheduling)")
    parser.add_argument("--normal", action="store_true",
                        help="also run the composed graph at 1 kHz with normal scheduling")
    parser.add_argument("--loaded", action="store_true",
                        help="also run the composed graph at 1 kHz with two busy loops of the bench loading both cores, "
                             "with and without SCHED_FIFO")


# ---------------------------------------------------------------- statistics
def summary_us(samples_s) -> dict:
    x = np.asarray(samples_s, float) * 1e6
    if x.size == 0:
        return {"median": float("nan"), "p90": float("nan"), "p99": float("nan"), "max": float("nan"),
                "mean": float("nan")}
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"median": float(p50), "p90": float(p90), "p99": float(p99), "max": float(x.max()),
            "mean": float(x.mean())}


def speed_index() -> dict:
    """Two fixed micro-benchmarks (best of 5), to compare runs made under different load: a pure
    Python loop and one small numpy product, in us."""
    import timeit

    a, J = np.ones(3), np.ones((3, 12))
    py = min(timeit.repeat("x = 0.0\nfor i in range(100): x += i * 0.5", number=2000, repeat=5)) / 2000
    nc = min(timeit.repeat(lambda: a @ J, number=20000, repeat=5)) / 20000
    return {"python_loop_100_us": py * 1e6, "numpy_small_matmul_us": nc * 1e6}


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
            "load_average": list(os.getloadavg()), "speed_index": speed_index(),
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


# ---------------------------------------------------------------- graph
def _proc_sample(pid: int):
    """(cpu seconds user+system, RSS bytes, command line) of a process from /proc, or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        fields = stat[stat.rindex(")") + 2:].split()
        tick = os.sysconf("SC_CLK_TCK")
        cpu = (int(fields[11]) + int(fields[12])) / tick
        rss = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        return cpu, rss, cmd
    except (OSError, ValueError, IndexError):
        return None


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            kids = []
        for k in map(int, kids):
            out.append(k)
            todo.append(k)
    return out


def _node_label(cmd: str) -> str | None:
    from orbital_manipulation.ros.interfaces import EXECUTABLES

    for name in EXECUTABLES:
        if name in cmd:
            if name == "arm_interface":
                return "light_guide_arm/arm_interface" if "light_guide_arm" in cmd else "needle_arm/arm_interface"
            return name
    return None


def _stamp_ns(msg) -> int:
    """A message's header stamp (ns), through the bag layer's one conversion."""
    from orbital_manipulation.ros.bag import stamp_ns

    return stamp_ns(msg.header.stamp)


def rcm_chords(cell, needle_poses, light_poses) -> np.ndarray:
    """|p1 - p2| (m) of pose pairs: each RCM where the shaft (the pose's z axis through the tip)
    crosses the eye sphere, the root s > 0 of |t - s l - c|^2 = r^2."""
    from orbital_manipulation.core.geometry import matrix_from_quat

    def rcm(pose):
        p, o = pose
        t = p - cell.center
        lz = matrix_from_quat(o)[:, 2]
        b = float(t @ lz)
        disc = b * b - (float(t @ t) - cell.radius ** 2)
        if disc < 0:
            return None
        return t - (b + math.sqrt(disc)) * lz

    out = []
    for a, b in zip(needle_poses, light_poses):
        p1, p2 = rcm(a), rcm(b)
        if p1 is not None and p2 is not None:
            out.append(float(np.linalg.norm(p1 - p2)))
    return np.asarray(out)


def bag_figures(bag: Path, rate_hz: float, window=None) -> dict:
    """The graph figures of one recorded run (see the module docstring); ``window``: (start, end)
    wall-clock ns, the stretch measured (the launcher's "graph connected" to the end of the run:
    start-up, the controller's first solves and the shutdown are left out)."""
    from orbital_manipulation.ros.bag import bag_parameters, read_bag, sample_stamps
    from orbital_manipulation.ros.interfaces import PACKED_COMMAND_TOPIC

    topics = [PACKED_COMMAND_TOPIC, "/needle_arm/servo_jp", "/needle_arm/measured_cp", "/light_guide_arm/measured_cp",
              "/controller/status", "/touch/measured_cp"]
    data = read_bag(bag, topics)
    cmd_topic = PACKED_COMMAND_TOPIC if data.get(PACKED_COMMAND_TOPIC) and data[PACKED_COMMAND_TOPIC].messages \
        else "/needle_arm/servo_jp"
    out = {"command_topic": cmd_topic}
    # the period: send stamps of every command (the recorder's receive times add its own scheduling)
    times = sample_stamps(data[cmd_topic]) \
        if cmd_topic in data else np.zeros(0, np.int64)
    lo, hi = window if window and None not in window else (-1, 2 ** 62)
    times = times[(times >= lo) & (times <= hi)]
    T = 1.0 / rate_hz
    if times.size > 2:
        dt = np.diff(times) * 1e-9
        out["achieved_rate_hz"] = float((times.size - 1) / ((times[-1] - times[0]) * 1e-9))
        out["on_time_fraction"] = float(np.mean(dt <= 1.5 * T))
        out["period_ms"] = {"median": float(np.median(dt) * 1e3), "p99": float(np.percentile(dt, 99) * 1e3),
                            "p999": float(np.percentile(dt, 99.9) * 1e3), "max": float(dt.max() * 1e3)}
        out["cycles"] = int(dt.size)
    # device -> arm command: the controller reports each target's first command (same clock)
    device = {_stamp_ns(m) for m in data.get("/touch/measured_cp", _Empty()).messages}
    lat, max_step, status = [], math.nan, {}
    for m in data.get("/controller/status", _Empty()).messages:
        status = json.loads(m.data)
        for st, ct in status.get("target_uses", []):
            if st in device and lo <= ct <= hi:
                lat.append((ct - st) * 1e-6)
    if status:
        max_step = float(status.get("max_step_us", math.nan))
        out["final_status"] = status
    out["latency_ms_median"] = float(np.median(lat)) if lat else math.nan
    out["latency_ms_p99"] = float(np.percentile(lat, 99)) if lat else math.nan
    out["latency_samples"] = len(lat)
    out["max_step_us"] = max_step
    # RCM chord from both arms' measured_cp, paired by stamp (the host stamps both alike; the
    # distributed arms publish on their own timers: nearest stamp within 5 ms)
    cell, _, _ = bag_parameters(bag)

    def poses(topic):
        ms = [m for m in data.get(topic, _Empty()).messages if lo <= _stamp_ns(m) <= hi]
        st = np.array([_stamp_ns(m) for m in ms], dtype=np.int64)
        ps = [(np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z]),
               np.array([m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]))
              for m in ms]
        order = np.argsort(st, kind="stable")
        return st[order], [ps[k] for k in order]

    (ta, pa), (tb, pb) = poses("/needle_arm/measured_cp"), poses("/light_guide_arm/measured_cp")
    if ta.size and tb.size:
        k = np.clip(np.searchsorted(tb, ta), 0, tb.size - 1)
        k = np.where((k > 0) & (np.abs(tb[np.maximum(k - 1, 0)] - ta) < np.abs(tb[k] - ta)), k - 1, k)
        near = np.abs(tb[k] - ta) <= 5_000_000
        chords = rcm_chords(cell, [pa[j] for j in np.flatnonzero(near)], [pb[j] for j in k[near]])
        if chords.size:
            out["chord_spread_um"] = float((chords.max() - chords.min()) * 1e6)
            out["chord_um"] = {"min": float(chords.min() * 1e6), "max": float(chords.max() * 1e6),
                               "pairs": int(chords.size), "exact_stamp_pairs": int(np.sum(tb[k[near]] == ta[near]))}
    out.setdefault("chord_spread_um", math.nan)
    return out


class _Empty:
    messages = ()


_FLOOR_LOOP = """
import json, os, struct, sys, time
rate, seconds, work, cpus, priority = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), \\
    json.loads(sys.argv[4]), int(sys.argv[5])
try:
    dma = open("/dev/cpu_dma_latency", "wb", buffering=0)
    dma.write(struct.pack("i", 0))
except OSError:
    dma = None
try:
    if cpus:
        os.sched_setaffinity(0, set(cpus))
    if priority > 0:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
except OSError:
    pass
T, n = 1.0 / rate, int(seconds * rate)
stamps = [0.0] * n
deadline = time.monotonic()
for k in range(n):
    deadline += T
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    now = time.monotonic()
    if now - deadline > T:
        deadline = now
    end = now + work
    while time.monotonic() < end:
        pass
    stamps[k] = time.monotonic()
print(json.dumps(stamps))
"""


def steal_ticks() -> int:
    """The machine's steal time so far (/proc/stat, USER_HZ ticks: time the hypervisor ran
    something else while a vCPU wanted to run); -1 where unknown."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return -1


def machine_floor(rate_hz: float, seconds: float, work_us: float = 300.0) -> dict:
    """What this machine gives any loop of the graph's period: a bare Python loop (no ROS, no
    GIL contention) of period 1/rate on the control host's loop CPUs and SCHED_FIFO priority,
    ``work_us`` of busy work per cycle, against absolute deadlines as the host's loop; its
    commands' figures as the graph's (``period_ms``, ``on_time_fraction``, ``achieved_rate_hz``),
    with the steal time the hypervisor took meanwhile. The graph's figures are then read against
    this floor, measured in the same bench, minutes apart."""
    from orbital_manipulation.core.config import default_config_path, node_parameters, read_parameter_file

    host = node_parameters(read_parameter_file(default_config_path()), "control_host")
    cpus = [int(c) for c in host.get("cpu_affinity", [])]
    cpus = [c for c in cpus if c < (os.cpu_count() or 1)]
    priority = int(host.get("sched_priority", 0))
    steal0, load0 = steal_ticks(), os.getloadavg()[0]
    proc = subprocess.run([sys.executable, "-c", _FLOOR_LOOP, str(rate_hz), str(seconds), str(work_us * 1e-6),
                           json.dumps(cpus), str(priority)], capture_output=True, text=True, timeout=seconds * 3 + 60)
    steal1 = steal_ticks()
    if proc.returncode != 0:
        raise RuntimeError(f"the floor loop failed: {proc.stderr.strip()[-300:]}")
    stamps = np.array(json.loads(proc.stdout))
    stamps = stamps[int(min(1.0, seconds / 10) * rate_hz):]          # the first second warms up
    dt = np.diff(stamps)
    T = 1.0 / rate_hz
    return {"achieved_rate_hz": float(dt.size / (stamps[-1] - stamps[0])),
            "on_time_fraction": float(np.mean(dt <= 1.5 * T)),
            "period_ms": {"median": float(np.median(dt) * 1e3), "p99": float(np.percentile(dt, 99) * 1e3),
                          "p999": float(np.percentile(dt, 99.9) * 1e3), "max": float(dt.max() * 1e3)},
            "cycles": int(dt.size), "work_us": work_us, "cpus": cpus, "sched_priority": priority,
            "steal_ms": None if steal0 < 0 else (steal1 - steal0) * 1e3 / os.sysconf("SC_CLK_TCK"),
            "load_average": [load0, os.getloadavg()[0]]}


def _busy_loops(n: int = 2) -> list:
    """``n`` busy loops of the bench's own (one per core), the load of the ``--loaded`` runs."""
    procs = []
    for k in range(n):
        code = (f"import os\ntry:\n    os.sched_setaffinity(0, {{{k % (os.cpu_count() or 1)}}})\nexcept OSError:\n"
                "    pass\nwhile True:\n    pass\n")
        procs.append(subprocess.Popen([sys.executable, "-c", code]))
    return procs


def graph_bench(rate_hz: float, seconds: float, workdir: Path | None = None, layout: str = "composed",
                fifo: int | None = None, loaded: bool = False) -> dict:
    """The full node graph (``orbital_manipulation launch --layout LAYOUT``) at ``rate_hz`` for
    ``seconds``; ``fifo``: the host's SCHED_FIFO priority (None: as configured; 0: normal); ``loaded``:
    two busy loops of our own on both cores meanwhile. Figures: ``bag_figures`` plus CPU use
    (% of one core) and RSS at start and end of every node (from /proc)."""
    import tempfile

    workdir = Path(workdir or tempfile.mkdtemp(prefix="om_bench_graph_"))
    tag = f"{layout}{'' if fifo is None else f'_prio{fifo}'}{'_loaded' if loaded else ''}_{int(rate_hz)}hz"
    bag = workdir / f"bag_{tag}"
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    cmd = [sys.executable, "-m", "orbital_manipulation.cli", "launch", "--rate-hz", str(rate_hz),
           "--duration", str(seconds), "--bag", str(bag), "--quiet", "--layout", layout]
    if fifo is not None:
        cfg = workdir / f"fifo_{tag}.yaml"
        cfg.write_text(f"/**/control_host:\n  ros__parameters:\n    sched_priority: {int(fifo)}\n")
        cmd += ["--config", str(cfg)]
    log = (workdir / f"launch_{tag}.log").open("w")
    busy = _busy_loops() if loaded else []
    load_before = os.getloadavg()[0]
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    first, last, t_first, t_last = {}, {}, None, None
    t_start = time.monotonic()
    # the processes the launcher starts (the launcher itself is not a node): the default
    # configuration's layout (the composed host holds the haptic bridge unless configured otherwise)
    from orbital_manipulation.core.config import merge_files
    from orbital_manipulation.ros.interfaces import layout_nodes
    from orbital_manipulation.ros.launcher import hosted_bridge

    expected = len(layout_nodes(layout, "scripted", False, hosted_bridge(merge_files(None)))) + 1
    try:
        while proc.poll() is None:
            time.sleep(0.25)   # a sampling interval of the /proc monitor, not synchronisation
            samples = {}
            for pid in _descendants(proc.pid):
                smp = _proc_sample(pid)
                label = _node_label(smp[2]) if smp else None
                if label and label not in samples:
                    samples[label] = smp[:2]
            if len(samples) >= expected - 1 and not (bag / "metadata.yaml").exists():
                now = time.monotonic()
                if t_first is None and "graph connected" in Path(log.name).read_text():
                    first, t_first = samples, now                # every node up, first commands out
                elif t_first is not None:
                    last, t_last = samples, now
            if time.monotonic() - t_start > seconds + 120:
                proc.terminate()
    finally:
        for b in busy:
            b.kill()
            b.wait()
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        log.close()
    out = {"layout": layout, "rate_hz": rate_hz, "seconds": seconds,
           "sched_fifo_priority": "configured" if fifo is None else int(fifo),
           "loaded": loaded, "exit_code": proc.returncode, "log": str(log.name),
           "load_average": [load_before, os.getloadavg()[0]]}
    summary_path = bag / "summary.json"
    if not summary_path.is_file():
        out["error"] = f"no bag summary (launcher exit code {proc.returncode}; see {log.name})"
        return out
    summary = json.loads(summary_path.read_text())
    out.update(bag_figures(bag, rate_hz, summary.get("window_ns")))
    lat = summary.get("latency_ms") or {}
    out["latency_bridge_ms"] = {"median": lat.get("bridge_median"), "p99": lat.get("bridge_p99")}
    out["safety_violations"] = len(summary.get("violations", []))
    out["safety_samples"] = summary.get("safety_samples")
    nodes = {}
    if t_first is not None and t_last is not None and t_last > t_first:
        for label, (cpu1, rss1) in last.items():
            if label in first:
                cpu0, rss0 = first[label]
                nodes[label] = {"cpu_percent": 100.0 * (cpu1 - cpu0) / (t_last - t_first),
                                "rss_start_mb": rss0 / 1e6, "rss_end_mb": rss1 / 1e6}
    out["nodes"] = nodes
    out["cpu_percent"] = float(sum(n["cpu_percent"] for n in nodes.values())) if nodes else math.nan
    return out


def graph_runs(args) -> list[tuple[str, float, dict]]:
    """(variant, rate, graph_bench keyword arguments) of the runs the options ask for."""
    rates = list(args.rates)
    layouts = ("composed", "distributed") if args.layout == "both" else (args.layout,)
    fifo = {"fifo": args.fifo} if args.fifo is not None else {}
    runs = [(layout, rate, {"layout": layout, **(fifo if layout == "composed" else {})})
            for layout in layouts for rate in rates]
    if args.normal:
        runs.append(("composed_normal", 1000.0, {"layout": "composed", "fifo": 0}))
    if args.loaded:
        runs.append(("composed_loaded", 1000.0, {"layout": "composed", "loaded": True, **fifo}))
        runs.append(("composed_loaded_normal", 1000.0, {"layout": "composed", "fifo": 0, "loaded": True}))
    return runs


# ---------------------------------------------------------------- main
def print_control(name, r):
    s, b, f = r["step"], r["breakdown"], r["floor"]
    print(f"  {name:16s} {s['variables']:2d} vars {s['rows']:2d} rows | median {s['median']:7.1f}  p90 {s['p90']:7.1f}  "
          f"p99 {s['p99']:7.1f}  max {s['max']:8.1f} us | failures {s['failures']}")
    print(f"  {'':16s} CPU time of the step: median {s['cpu']['median']:.1f}, p99 {s['cpu']['p99']:.1f} us")
    c = s.get("controller_stats", {})
    print(f"  {'':16s} retried solves {c.get('retries')}, step overruns {c.get('overruns')}, longest step "
          f"{c.get('max_step_us')} us, most extra solver iterations in a step {c.get('max_extra_iterations')}")
    print(f"  {'':16s} breakdown: kinematics {b['kinematics']:.1f}, constraints {b['constraints']:.1f}, "
          f"QP set-up {b['qp_setup']:.1f}, QP solve {b['qp_solve']:.1f}, other {b['other']:.1f} us")
    print(f"  {'':16s} floor {f['total']:.1f} us (Pinocchio calls alone {f['kinematics']:.1f} + ProxSuite update "
          f"{f['qp_update']:.1f} + solve {f['qp_solve']:.1f}); step / floor {s['median'] / f['total']:.2f}, "
          f"overhead above the floor {r['overhead_ratio']:.2f}x the floor")


def print_graph(variant, rate, g):
    head = f"  {variant:22s} {int(rate):5d} Hz"
    if "error" in g:
        print(f"{head}: not run ({g['error']})")
        return
    nan = float("nan")
    pm = g.get("period_ms", {})
    print(f"{head}: achieved {g.get('achieved_rate_hz', nan):.1f} Hz, on time "
          f"{100 * g.get('on_time_fraction', nan):.2f} % of {g.get('cycles', 0)} cycles (period p99 "
          f"{pm.get('p99', nan):.2f} ms, p99.9 {pm.get('p999', nan):.2f} ms), device -> arm command latency median "
          f"{g['latency_ms_median']:.2f} ms, p99 {g['latency_ms_p99']:.2f} ms; chord spread "
          f"{g.get('chord_spread_um', nan):.1f} um; longest step {g.get('max_step_us', nan):.0f} us; CPU "
          f"{g.get('cpu_percent', nan):.0f} %; safety violations {g['safety_violations']}; load "
          f"{g['load_average'][0]:.2f} -> {g['load_average'][1]:.2f}")
    for label, n in g.get("nodes", {}).items():
        print(f"         {label:32s} CPU {n['cpu_percent']:5.1f} %  RSS {n['rss_start_mb']:.1f} -> {n['rss_end_mb']:.1f} MB")


def print_floor(f) -> None:
    head = f"  {'machine floor':22s}  1000 Hz"
    if "error" in f:
        print(f"{head}: not run ({f['error']})")
        return
    pm = f["period_ms"]
    steal = "unknown" if f["steal_ms"] is None else f"{f['steal_ms']:.0f} ms"
    print(f"{head}: a bare Python loop, {f['work_us']:.0f} us of work per cycle, CPUs {f['cpus']}, FIFO "
          f"{f['sched_priority']}: achieved {f['achieved_rate_hz']:.1f} Hz, on time {100 * f['on_time_fraction']:.2f} % "
          f"(period p99 {pm['p99']:.2f} ms, p99.9 {pm['p999']:.2f} ms, max {pm['max']:.2f} ms); the hypervisor's "
          f"steal time meanwhile {steal}; load {f['load_average'][0]:.2f} -> {f['load_average'][1]:.2f}")


def run(args) -> dict:
    from orbital_manipulation.core.config import load_shared

    steps = args.steps or (1500 if args.quick else 5000)
    shared = load_shared()
    from orbital_manipulation.core.cell import Cell

    cell = Cell.from_config(shared["cell"])
    result = {"machine": machine_info(), "steps": steps, "quick": bool(args.quick),
              "control_step_us": {}, "floor_us": {}, "breakdown": {}, "overhead_ratio": {}}
    si = result["machine"]["speed_index"]
    print(f"control step (closed loop, {steps} steps after warm-up; load average "
          f"{result['machine']['load_average'][0]:.2f} on {result['machine']['cores']} cores; speed index: "
          f"100-step Python loop {si['python_loop_100_us']:.1f} us, small numpy product "
          f"{si['numpy_small_matmul_us']:.2f} us):")
    result["compile_s"], result["compile_cached_s"] = compile_seconds()
    print(f"compiled kernels (numba): first use {result['compile_s']:.2f} s with an empty cache, "
          f"{result['compile_cached_s']:.2f} s loading the on-disk cache")
    gc_was = gc.isenabled()
    for stack in (*STACKS, MEASURED):
        r = time_control(cell, copy.deepcopy(shared["controller"]), "orbital_full" if stack == MEASURED else stack,
                         steps, measured=stack == MEASURED)
        result["control_step_us"][stack] = r["step"]
        result["floor_us"][stack] = r["floor"]
        result["breakdown"][stack] = r["breakdown"]
        result["overhead_ratio"][stack] = r["overhead_ratio"]
        print_control(stack, r)
    assert gc.isenabled() == gc_was
    result["notes"] = ("each step evaluates the kinematics and every constraint row once, in the discrete-time "
                       "step check at q + T qdot (step_check.py), and the next step reuses them when q is "
                       "exactly q + T qdot (as in this closed loop): 'kinematics' and 'constraints' count that "
                       "evaluation; 'other' holds the rest of the step (the check's comparison, the solution "
                       "check, the result)")
    print("  (" + result["notes"] + ")")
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
        seconds = args.graph_seconds or (3.0 if args.quick else 30.0)
        print(f"node graph (orbital_manipulation launch, {seconds:g} s per run; the machine's load is given per run):")
        for variant, rate, kw in graph_runs(args):
            try:
                g = graph_bench(rate, seconds, **kw)
            except Exception as exc:  # noqa: BLE001 - report, keep the control-step figures
                g = {"error": f"{type(exc).__name__}: {exc}"}
            result["graph"].setdefault(variant, {})[str(int(rate))] = g
            if variant == "composed":                 # graph.<rate>: the default layout's figures
                result["graph"][str(int(rate))] = g
            print_graph(variant, rate, g)
        if any(rate == 1000.0 for _, rate, _ in graph_runs(args)):
            try:
                f = machine_floor(1000.0, seconds)
            except Exception as exc:  # noqa: BLE001
                f = {"error": f"{type(exc).__name__}: {exc}"}
            result["graph"]["floor"] = {"1000": f}
            print_floor(f)
    blas_env = {k: os.environ[k] for k in OPENBLAS_VARS if k in os.environ}
    if blas_env and not args.no_scaling:
        result["control_step_us_openblas_unset"] = openblas_unset_run(steps)
        print(f"with {', '.join(blas_env)} unset (BLAS kernel "
              f"{result['control_step_us_openblas_unset'].get('blas', '?')}):")
        for stack, st in result["control_step_us_openblas_unset"].get("control_step_us", {}).items():
            print(f"  {stack:16s} median {st['median']:7.1f}  p90 {st['p90']:7.1f}  p99 {st['p99']:7.1f} us")
    result["machine"]["load_average_end"] = list(os.getloadavg())
    result["machine"]["speed_index_end"] = speed_index()
    return result


_COMPILE_PROBE = """
import json, time
t0 = time.perf_counter()
from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
cell, params = load_cell()
t1 = time.perf_counter()
for mode in ("fixed", "orbital"):
    Controller(cell, params, mode=mode)
t2 = time.perf_counter()
for mode in ("fixed", "orbital"):
    Controller(cell, params, mode=mode)
t3 = time.perf_counter()
print(json.dumps((t2 - t1) - (t3 - t2)))
"""


def compile_seconds() -> tuple[float, float]:
    """First-use time of the compiled kernels, each in a fresh process: (with an empty numba
    cache, i.e. compiling; with the on-disk cache): the first construction of both modes'
    controllers minus a second one."""
    import tempfile

    out = []
    with tempfile.TemporaryDirectory(prefix="om_numba_cache_") as empty:
        for env_extra in ({"NUMBA_CACHE_DIR": empty}, {}):
            env = {**os.environ, **env_extra}
            proc = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], env=env, capture_output=True, text=True)
            try:
                out.append(float(json.loads(proc.stdout.strip().splitlines()[-1])))
            except (ValueError, IndexError):
                out.append(float("nan"))
    return out[0], out[1]


def openblas_unset_run(steps: int) -> dict:
    """The control-step figures again in a child process with OPENBLAS_CORETYPE and
    OPENBLAS_L2_SIZE both unset (for that command only), and which BLAS kernel it then runs."""
    import tempfile

    env = {k: v for k, v in os.environ.items() if k not in OPENBLAS_VARS}
    out = Path(tempfile.mkdtemp(prefix="om_bench_")) / "openblas_unset.json"
    cmd = [sys.executable, "-m", "orbital_manipulation.cli", "bench", "--no-graph", "--no-scaling",
           "--steps", str(steps), "--json", str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0 or not out.is_file():
        return {"error": proc.stderr[-500:]}
    data = json.loads(out.read_text())
    blas = data["machine"].get("blas")
    return {"control_step_us": data["control_step_us"],
            "blas": blas[0].get("architecture") if isinstance(blas, list) and blas else blas}


def main(args) -> int:
    result = run(args)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=float) + "\n")
        print(f"figures written to {args.json}")
    return 0
