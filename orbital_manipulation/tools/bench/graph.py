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

import numpy as np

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


# ---------------------------------------------------------------- figures of a recorded bag
# bag_figures and rcm_chords (the run's figures from the bag) are kept apart: the one run summary
# (bags/summary.py) is to replace them.
def _stamp_ns(msg) -> int:
    """A message's header stamp (ns), through the bag layer's one conversion."""
    from orbital_manipulation.ros.bag import stamp_ns

    return stamp_ns(msg.header.stamp)


def rcm_chords(cell, needle_poses, light_poses) -> np.ndarray:
    """|p1 - p2| (m) of pose pairs: each RCM where the shaft (the pose's z axis through the tip)
    crosses the eye sphere, the root s > 0 of |t - s l - c|^2 = r^2."""
    from orbital_manipulation.ros.nodes.common import matrix_from_quat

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
    """The graph figures of one recorded run (see tools/bench/main.py); ``window``: (start, end)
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


