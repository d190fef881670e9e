"""The bench's graph runs: the full node graph through `orbital_manipulation launch`, per layout
and rate, with every node's CPU and RSS from /proc, and the figures of each recorded bag."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from orbital_manipulation.tools.bench.machine import busy_loops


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
    busy = busy_loops() if loaded else []
    load_before = os.getloadavg()[0]
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    first, last, t_first, t_last = {}, {}, None, None
    t_start = time.monotonic()
    # the processes the launcher starts (the launcher itself is not a node): the default
    # configuration's layout (the composed host holds the haptic bridge unless configured otherwise)
    from orbital_manipulation.core.config import merge_files
    from orbital_manipulation.ros.interfaces import layout_nodes
    from orbital_manipulation.ros.launch.config import hosted_bridge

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
    out.update(bag_figures(bag, summary.get("window_ns")))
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


# ---------------------------------------------------------------- figures of a recorded bag
def bag_figures(bag: Path, window=None) -> dict:
    """The graph figures of one recorded run, from the one run summary (bags/summary.py) over
    ``window``: (start, end) wall-clock ns, the stretch measured (the launcher's "graph connected" to
    the end of the run: start-up, the controller's first solves and the shutdown are left out)."""
    from orbital_manipulation.bags.summary import summarize

    s = summarize(bag, safety=False, window=window if window and None not in window else None)
    c, lat, chord = s.control, s.latency_ms, s.chord_um
    out = {"command_topic": c.get("source"), "final_status": s.final_status,
           "latency_ms_median": lat.get("median", math.nan), "latency_ms_p99": lat.get("p99", math.nan),
           "latency_samples": lat.get("samples", 0), "max_step_us": s.final_status.get("max_step_us", math.nan),
           "latency_bridge_ms": {"median": s.transport_ms.get("median"), "p99": s.transport_ms.get("p99")},
           "chord_spread_um": chord.get("spread_um", math.nan), "missing": s.missing}
    for key in ("period_ms", "cycles", "on_time_fraction"):
        if key in c:
            out[key] = c[key]
    if "rate_hz" in c:
        out["achieved_rate_hz"] = c["rate_hz"]
    if chord:
        out["chord_um"] = {"min": chord["min_um"], "max": chord["max_um"], "pairs": chord["pairs"],
                           "exact_stamp_pairs": chord["exact_stamp_pairs"]}
    return out
