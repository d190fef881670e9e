"""What `launch` prints after a run: the one run summary of the recorded bag (bags/summary.py)
followed by what only the launcher knows (wall time, layout, CPU, the live latency)."""

from __future__ import annotations

import math
import os

import numpy as np

from orbital_manipulation.bags.summary import RunSummary, summarize


def run_lines(run, live_latency_ms: dict, cpu: dict) -> list[str]:
    """The launcher's own lines: measured while the graph ran, not recorded in the bag."""
    out = ["run (measured by the launcher)",
           f"  run time       {run.wall:.1f} s after the graph connected, {run.layout} layout"]
    if live_latency_ms:
        lat = live_latency_ms
        out.append(f"  latency (live) device sample -> arm command median {lat['median']:.2f} ms, p99 "
                   f"{lat['p99']:.2f} ms ({lat['samples']} samples; the controller's stamps, received live)")
    if cpu:
        cores = os.cpu_count() or 1
        load = f"{run.load:.1f}" if math.isfinite(run.load) else "?"
        out.append(f"  CPU            nodes used {100 * sum(cpu.values()):.0f}% of one core ("
                   + ", ".join(f"{k.replace('/arm_interface', ' arm')} {100 * v:.0f}%" for k, v in cpu.items())
                   + f"); load average {load} on {cores} cores")
    return out


def launch_summary(run, code: int) -> tuple[RunSummary, list[str], dict]:
    """(the bag's RunSummary, the printed lines, the summary.json content) of a finished run."""
    summary = summarize(run.bag)
    cpu = {k: v / run.cpu_wall for k, v in run.cpu.items() if v is not None and run.cpu_wall > 0}
    live = {}
    if run.monitor.latency_ns:
        lat = np.asarray(run.monitor.latency_ns) * 1e-6
        live = {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)), "samples": int(lat.size)}
    text = summary.lines() + run_lines(run, live, cpu)
    data = {**summary.as_dict(), "run": {"run_time_s": run.wall, "layout": run.layout, "cpu": cpu,
                                         "load": run.load, "live_latency_ms": live},
            "exit_code": code, "window_ns": run.window}
    return summary, text, data
