"""`orbital_manipulation bench`: how long one control step takes, and how the node graph keeps time.

    orbital_manipulation bench [--quick] [--json FILE] [--steps N] [--graph/--no-graph]
        [--graph-seconds S] [--no-scaling] [--layout composed|distributed|both] [--rates 250,1000]
        [--fifo PRIORITY] [--normal] [--loaded]

Control step: one complete ``Controller.step`` (kinematics of both arms, every
constraint row, QP set-up and the warm-started ProxSuite solve) timed from Python over a
closed-loop run along a scripted needle-target circle, after a warm-up, for three stacks:

* ``fixed_full``      the conventional fixed-RCM stack (docs/reference/math.md section 5),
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
import os
from pathlib import Path

from orbital_manipulation.tools.bench.graph import graph_bench, graph_runs
from orbital_manipulation.tools.bench.machine import (
    OPENBLAS_VARS,
    compile_seconds,
    machine_floor,
    machine_info,
    openblas_unset_run,
    speed_index,
)
from orbital_manipulation.tools.bench.step import MEASURED, STACKS, scaling_dof, scaling_rows, time_control


def add_arguments(parser) -> None:
    from orbital_manipulation.core.spec import Num, cli_number

    parser.add_argument("--quick", action="store_true", help="shortened run (whole bench under a minute)")
    parser.add_argument("--json", metavar="FILE", default=None, help="write every figure to FILE")
    parser.add_argument("--steps", type=cli_number(Num(integer=True, min=10, max=10**7)), default=None, metavar="N",
                        help="timed control steps per stack (default 5000, --quick 1500)")
    parser.add_argument("--graph", dest="graph", action="store_true", default=True,
                        help="also benchmark the ROS 2 node graph (default)")
    parser.add_argument("--no-graph", dest="graph", action="store_false", help="skip the node graph")
    parser.add_argument("--graph-seconds", type=cli_number(Num(gt=0.0, max=3600.0), " (seconds)"), default=None,
                        metavar="S",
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
                        help="also run the composed graph at 1 kHz with two busy loops of the bench loading both "
                             "cores, with and without SCHED_FIFO")
    parser.add_argument("--drivers", action="store_true",
                        help="only the real backends (ros2_control, sas) against their fakes, composed layout: "
                             "set-point rate, latency, tracking, fault -> hold (tools/bench/drivers.py)")
    parser.add_argument("--driver-periods", type=rates, default=[1.0, 2.0, 4.0, 8.0], metavar="MS,MS",
                        help="driver periods for --drivers (ms; default 1,2,4,8)")


def print_control(name, r):
    s, b, f = r["step"], r["breakdown"], r["floor"]
    print(f"  {name:16s} {s['variables']:2d} vars {s['rows']:2d} rows | median {s['median']:7.1f}  "
          f"p90 {s['p90']:7.1f}  p99 {s['p99']:7.1f}  max {s['max']:8.1f} us | failures {s['failures']}")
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
        print(f"         {label:32s} CPU {n['cpu_percent']:5.1f} %  "
              f"RSS {n['rss_start_mb']:.1f} -> {n['rss_end_mb']:.1f} MB")


def print_floor(f) -> None:
    head = f"  {'machine floor':22s}  1000 Hz"
    if "error" in f:
        print(f"{head}: not run ({f['error']})")
        return
    pm = f["period_ms"]
    steal = "unknown" if f["steal_ms"] is None else f"{f['steal_ms']:.0f} ms"
    print(f"{head}: a bare Python loop, {f['work_us']:.0f} us of work per cycle, CPUs {f['cpus']}, FIFO "
          f"{f['sched_priority']}: achieved {f['achieved_rate_hz']:.1f} Hz, "
          f"on time {100 * f['on_time_fraction']:.2f} % "
          f"(period p99 {pm['p99']:.2f} ms, p99.9 {pm['p999']:.2f} ms, max {pm['max']:.2f} ms); the hypervisor's "
          f"steal time meanwhile {steal}; load {f['load_average'][0]:.2f} -> {f['load_average'][1]:.2f}")


def run(args) -> dict:
    from orbital_manipulation.core.parameters import load_shared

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



def main(args) -> int:
    if getattr(args, "drivers", False):
        from orbital_manipulation.tools.bench.drivers import run as run_drivers

        result = run_drivers(periods_ms=args.driver_periods)
    else:
        result = run(args)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=float) + "\n")
        print(f"figures written to {args.json}")
    return 0
