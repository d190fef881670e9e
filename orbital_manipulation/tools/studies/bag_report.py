"""`orbital_manipulation report BAG_DIR --out DIR`: the plots a researcher looks at first.

Reads a rosbag2 bag of the node graph through the bag layer (``ros/bag.py``: every series on
one time base, header stamps; the parameter file the recorder stores next to it,
``params.yaml``, rebuilds the cell) and writes

* ``trajectories.png``  needle tip vs its target (/needle_arm/servo_cp) and the light-guide tip,
  per axis over time, in the image plane, and the tracking error;
* ``margins.png``       every constraint margin over time (mm, rad for C_i) with its safe
  boundary (margin 0): recomputed from the joint states through the core
  (``cell.state`` + the ``Controller`` stack of the active mode, re-registered at every mode
  switch), and the controller's own /controller/margins where recorded;
* ``orbital.png``       D_OM = |p_1 - p_2|^2 against its band D_OM,init +- D_safe, and the eye
  rotation angle and tilt (/eye/measured_cp when recorded, else Kabsch on the RCMs);
* ``timing.png``        the QP solve time (/controller/status) and the control period (stamps
  of /<arm>/servo_jp; else /<arm>/measured_js);
* ``summary.md``        the numbers, and when and why a node left OK (``/diagnostics``).

The analysis itself (:func:`analyse`) takes plain arrays (times, joint states, modes, targets),
so it also runs on a simulation.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.eye import eye_rotation, orbital_distance, rotation_angle, tilt_angle
from orbital_manipulation.core.geometry import matrix_from_quat
from orbital_manipulation.core.units import ROUND_OFF, format_margin, margin_unit, si_unit

ARMS = ("needle_arm", "light_guide_arm")


# ---------------------------------------------------------------- reading
@dataclass
class BagData:
    """What the report needs from a bag; every time in s since ``t0_ns`` (the bag layer's
    ``time_origin``: the first joint-state header stamp)."""

    path: str
    cell: object
    params: dict
    times: np.ndarray                 # (N,) paired joint samples
    q: np.ndarray                     # (N, 12)
    modes: list
    t0_ns: int
    target_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))     # world
    eye_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    eye_R: list = field(default_factory=list)
    status_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status: list = field(default_factory=list)                              # dicts
    margin_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margin_names: list = field(default_factory=list)
    margins: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    command_times: dict = field(default_factory=dict)                       # arm -> (K,) s
    topics: dict = field(default_factory=dict)                              # topic -> (type, count)
    duration_s: float = 0.0               # first to last joint-state stamp
    diagnostics: list = field(default_factory=list)   # (t s, status name, level, message) changes


def read_bag(path) -> BagData:
    """Joint samples (``ros.bag.read_joint_samples``), targets, eye, controller status/margins
    and command stamps, every series on the bag layer's one time base (header stamps, seconds
    since ``ros.bag.time_origin``: the first joint-state stamp)."""
    from orbital_manipulation.ros import bag as B

    path = Path(path)
    topics = B.bag_topics(path)
    wanted = {*B.SAMPLE_TOPICS, "/needle_arm/servo_cp", "/eye/measured_cp", "/controller/status",
              "/controller/margins", "/controller/margin_names", B.DIAGNOSTICS_TOPIC}
    raw = B.read_bag(path, [t for t in wanted if t in topics])
    js = B.read_joint_samples(path, data=raw)
    t0_ns = B.time_origin(raw)

    def rel(topic):
        return B.seconds(raw[topic].stamps, t0_ns)

    data = BagData(str(path), js.cell, js.params, js.times(t0_ns), np.asarray(js.q, float), list(js.modes), t0_ns,
                   topics=topics, duration_s=B.joint_state_span(raw))
    if "/needle_arm/servo_cp" in raw:
        d = raw["/needle_arm/servo_cp"]
        data.target_times = rel("/needle_arm/servo_cp")
        data.targets = np.array([B.position(m) for m in d.messages]).reshape(-1, 3)
    if "/eye/measured_cp" in raw:
        d = raw["/eye/measured_cp"]
        data.eye_times = rel("/eye/measured_cp")
        data.eye_R = [matrix_from_quat(B.quaternion(m)) for m in d.messages]
    if "/controller/status" in raw:
        data.status_times = rel("/controller/status")
        data.status = B.json_messages(raw["/controller/status"])
    if "/controller/margins" in raw and "/controller/margin_names" in raw:
        names = json.loads(raw["/controller/margin_names"].messages[-1].data)
        d = raw["/controller/margins"]
        keep = [k for k, m in enumerate(d.messages) if len(m.data) == len(names)]
        if keep:
            data.margin_names = names
            data.margin_times = rel("/controller/margins")[keep]
            data.margins = np.array([list(d.messages[k].data) for k in keep], float)
    if B.DIAGNOSTICS_TOPIC in raw:
        data.diagnostics = B.diagnostic_events(raw[B.DIAGNOSTICS_TOPIC], t0_ns)
    for arm in ARMS:
        topic = f"/{arm}/servo_jp" if f"/{arm}/servo_jp" in raw else f"/{arm}/measured_js"
        data.command_times[arm] = np.sort(rel(topic))
    return data


# ---------------------------------------------------------------- analysis (plain arrays)
def analyse(cell, params, times, q, modes, target_times=None, targets=None, max_samples=4000) -> dict:
    """Recompute the geometry and every margin from joint samples through the core.

    ``times`` (N,) s, ``q`` (N, n), ``modes`` (N,) "fixed"/"orbital"; the controller is
    registered at the first sample and re-registered at every mode switch (as the node does).
    At most ``max_samples`` evenly spaced samples (plus every mode switch) are evaluated.
    Returns arrays: times, needle/light-guide tips (world), target (interpolated, world),
    tracking error, margins {name: (M,) with NaN where not in the active stack}, D_OM, its band,
    eye rotation angle/tilt (Kabsch on the RCMs in orbital mode, identity in fixed mode).
    """
    times = np.asarray(times, float)
    q = np.asarray(q, float)
    N = len(times)
    switches = [k for k in range(1, N) if modes[k] != modes[k - 1]]
    idx = np.unique(np.concatenate([np.linspace(0, N - 1, min(N, max_samples)).round().astype(int),
                                    switches, [0, N - 1]]).astype(int))
    ctl = Controller(cell, params, mode=modes[0], q=q[0])
    dsafe = params["constraints"]["orbital"]["safe_squared_distance"]
    tips, lg, dom, dom_init, angle, tilt, ms = [], [], [], [], [], [], []
    names = []
    R = np.eye(3)
    for k in idx:
        if k in switches:
            ctl.set_mode(modes[k], q[k])
        st = cell.state(q[k])
        tips.append(st.arms[0].t + cell.center)
        lg.append(st.arms[1].t + cell.center)
        p1, p2 = st.arms[0].p, st.arms[1].p
        dom.append(orbital_distance(p1, p2))
        dom_init.append(ctl.registration.orbital_distance_init)
        if ctl.mode == "orbital":
            R = eye_rotation(ctl.eye.initial_rcms, [p1, p2])
        angle.append(rotation_angle(R))
        tilt.append(tilt_angle(R))
        m = ctl.margins(st)
        for n in m:
            if n not in names:
                names.append(n)
        ms.append(m)
    margins = {n: np.array([m.get(n, np.nan) for m in ms]) for n in names}
    t = times[idx]
    out = {"times": t, "needle_tip": np.array(tips), "light_guide_tip": np.array(lg), "margins": margins,
           "D_OM": np.array(dom), "D_OM_init": np.array(dom_init), "D_safe": dsafe,
           "eye_angle": np.array(angle), "eye_tilt": np.array(tilt), "modes": [modes[k] for k in idx],
           "light_guide_hold": ctl.registration.light_guide_hold + cell.center,
           "light_guide_task": params["light_guide_task"]}
    if targets is not None and len(targets):
        tt = np.asarray(target_times, float)
        tg = np.asarray(targets, float)
        j = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 1)   # zero-order hold
        tgt = tg[j]
        tgt[t < tt[0]] = np.nan
        out["target"] = tgt
        out["tracking_error"] = np.linalg.norm(out["needle_tip"] - tgt, axis=1)
    return out


def eye_rotations_from_bag(data: BagData, cell):
    """Eye rotations over the bag: /eye/measured_cp when recorded, else from the joint states."""
    if data.eye_R:
        return list(data.eye_R), "/eye/measured_cp"
    ctl = Controller(cell, data.params, mode=data.modes[0], q=data.q[0])
    rot = []
    for k in range(len(data.times)):
        if data.modes[k] != "orbital":
            rot.append(np.eye(3))
            continue
        st = cell.state(data.q[k])
        rot.append(eye_rotation(ctl.eye.initial_rcms, [st.arms[0].p, st.arms[1].p]))
    return rot, "joint states (Kabsch on the RCMs)"


# ---------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(a, path):
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    t = a["times"]
    c = None
    for i, lab in enumerate("xyz"):
        ax = axes[0, i]
        ax.plot(t, 1e3 * a["needle_tip"][:, i], label="needle tip")
        if "target" in a:
            ax.plot(t, 1e3 * a["target"][:, i], "--", label="needle target (servo_cp)")
        ax.plot(t, 1e3 * a["light_guide_tip"][:, i], label="light-guide tip")
        if a["light_guide_task"] == "hold":
            ax.axhline(1e3 * a["light_guide_hold"][i], color="tab:green", ls=":", label="light-guide hold target")
        ax.set_title(f"{lab} (world, mm)")
        ax.set_ylabel(f"{lab} (mm)")
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
        c = ax
    c.legend(fontsize=8)
    ax = axes[1, 0]
    ax.plot(1e3 * a["needle_tip"][:, 0], 1e3 * a["needle_tip"][:, 1], label="needle tip")
    if "target" in a:
        ax.plot(1e3 * a["target"][:, 0], 1e3 * a["target"][:, 1], "--", label="target")
    ax.plot(1e3 * a["light_guide_tip"][:, 0], 1e3 * a["light_guide_tip"][:, 1], label="light-guide tip")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm, world)")
    ax.set_ylabel("y (mm, world)")
    ax.set_title("image plane (world x-y, mm)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    if "tracking_error" in a:
        ax.plot(t, 1e3 * a["tracking_error"])
    ax.set_title("needle tracking error |tip - target| (mm)")
    ax.set_ylabel("mm")
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    ax = axes[1, 2]
    ax.plot(t, 1e3 * np.linalg.norm(a["needle_tip"] - a["light_guide_tip"], axis=1))
    ax.set_title("needle tip to light-guide tip (mm)")
    ax.set_ylabel("mm")
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_margins(a, data, path):
    plt = _plt()
    names = list(a["margins"])
    rec = {}
    if data is not None and len(data.margin_names):
        rec = {n: (data.margin_times, data.margins[:, j]) for j, n in enumerate(data.margin_names)}
    names += [n for n in rec if n not in names and np.any(np.isfinite(rec[n][1]))]
    cols = 5
    rows = max(1, math.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.3 * rows), squeeze=False)
    for ax, n in zip(axes.flat, names):
        scale, unit = margin_unit(n)
        if n in a["margins"]:
            ax.plot(a["times"], scale * a["margins"][n], lw=1, label="recomputed")
        if n in rec:
            ax.plot(rec[n][0], scale * rec[n][1], lw=0.8, ls="--", label="/controller/margins")
        ax.axhline(0.0, color="red", lw=1, label="safe boundary")
        ax.set_title(n, fontsize=8)
        ax.set_ylabel(f"margin ({unit})", fontsize=7)
        ax.set_xlabel("t (s)", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    if names:
        axes.flat[0].legend(fontsize=6)
    fig.suptitle("constraint margins (>= 0 holds; red: the safe boundary)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_orbital(a, data, path):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    ax = axes[0]
    t = a["times"]
    ax.plot(t, 1e6 * a["D_OM"], label=r"$D_{OM}=|p_1-p_2|^2$")
    ax.plot(t, 1e6 * (a["D_OM_init"] + a["D_safe"]), "r--", lw=1, label=r"band $D_{OM,init}\pm D_{safe}$")
    ax.plot(t, 1e6 * (a["D_OM_init"] - a["D_safe"]), "r--", lw=1)
    ax.set_ylabel(r"$D_{OM}$ (mm$^2$)")
    ax.set_xlabel("t (s)")
    ax.set_title("orbital-manipulation distance (binding in orbital mode)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    ax.plot(t, np.degrees(a["eye_angle"]), label="eye angle (recomputed)")
    ax.plot(t, np.degrees(a["eye_tilt"]), label="eye tilt (recomputed)")
    if data is not None and data.eye_R:
        ax.plot(data.eye_times, [math.degrees(rotation_angle(R)) for R in data.eye_R], "--", lw=0.8,
                label="eye angle (/eye/measured_cp)")
    ax.set_ylabel("angle (deg)")
    ax.set_xlabel("t (s)")
    ax.set_title("eye rotation")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_timing(data, path):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    ax = axes[0]
    st = [(t, s["solve_time_us"]) for t, s in zip(data.status_times, data.status) if "solve_time_us" in s]
    if st:
        ax.plot([x[0] for x in st], [x[1] for x in st], ".", ms=2)
    else:
        ax.text(0.5, 0.5, "no /controller/status solve times in this bag", ha="center", transform=ax.transAxes)
    ax.set_ylabel("solve time (us)")
    ax.set_xlabel("t (s)")
    ax.set_title("QP solve time (/controller/status)")
    ax.grid(alpha=0.3)
    ax = axes[1]
    for arm, tt in data.command_times.items():
        if len(tt) > 1:
            ax.plot(tt[1:], 1e3 * np.diff(tt), ".", ms=2, label=arm)
    ax.axhline(1e3 / data.params["rate_hz"], color="red", lw=1, label="T (rate_hz)")
    ax.set_ylabel("period (ms)")
    ax.set_xlabel("t (s)")
    ax.set_yscale("log")
    ax.set_title("control period (stamps of servo_jp)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------- summary
def _pct(v, p):
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return float(np.percentile(v, p)) if v.size else math.nan


def summary(a, data) -> dict:
    s = {"bag": data.path, "duration_s": float(data.duration_s),
         "joint_samples": int(len(data.times)), "modes": sorted(set(data.modes)),
         "topics": {k: v[1] for k, v in data.topics.items()}}
    if "tracking_error" in a:
        e = 1e3 * a["tracking_error"]
        s["tracking_error_mm"] = {"median": _pct(e, 50), "p95": _pct(e, 95), "max": float(np.nanmax(e))}
    s["worst_margin_recomputed"] = {n: float(np.nanmin(v)) for n, v in a["margins"].items() if np.any(np.isfinite(v))}
    s["worst_margin_unit"] = {n: si_unit(n) for n in s["worst_margin_recomputed"]}
    if len(data.margin_names):
        s["worst_margin_recorded"] = {n: float(np.nanmin(data.margins[:, j])) for j, n in enumerate(data.margin_names)
                                      if np.any(np.isfinite(data.margins[:, j]))}
        s["worst_margin_unit"].update({n: si_unit(n) for n in s["worst_margin_recorded"]})
    orb = np.array([m == "orbital" for m in a["modes"]])
    if orb.any():
        dev = 1e6 * (a["D_OM"] - a["D_OM_init"])[orb]
        s["D_OM_deviation_mm2"] = {"min": float(dev.min()), "max": float(dev.max()), "D_safe": 1e6 * a["D_safe"]}
    s["eye_angle_deg"] = {"max": float(np.degrees(a["eye_angle"].max()))}
    s["eye_tilt_deg"] = {"max": float(np.degrees(a["eye_tilt"].max()))}
    solve = [x["solve_time_us"] for x in data.status if "solve_time_us" in x]
    if solve:
        s["solve_time_us"] = {"median": _pct(solve, 50), "p99": _pct(solve, 99), "max": float(max(solve))}
    held = [x for x in data.status if not x.get("ok", True)]
    s["status_messages"] = len(data.status)
    s["status_not_ok"] = len(held)
    per = {}
    for arm, tt in data.command_times.items():
        if len(tt) > 1:
            d = 1e3 * np.diff(tt)
            per[arm] = {"median": _pct(d, 50), "p99": _pct(d, 99), "max": float(d.max()),
                        "rate_hz": float((len(tt) - 1) / (tt[-1] - tt[0])) if tt[-1] > tt[0] else math.nan}
    s["control_period_ms"] = per
    s["diagnostics"] = [{"t_s": t, "node": name, "level": level, "message": message}
                        for t, name, level, message in data.diagnostics]
    s["units"] = {"duration_s": "s", "tracking_error_mm": "mm", "worst_margin_recomputed": "worst_margin_unit (SI)",
                  "worst_margin_recorded": "worst_margin_unit (SI)", "D_OM_deviation_mm2": "mm^2",
                  "eye_angle_deg": "deg", "eye_tilt_deg": "deg", "solve_time_us": "us", "control_period_ms": "ms",
                  "rate_hz": "Hz", "diagnostics": "t in s since the first joint state"}
    return s


def summary_markdown(s: dict) -> str:
    L = [f"# Bag report: `{s['bag']}`", "",
         f"- duration **{s['duration_s']:.2f} s**, {s['joint_samples']} paired joint samples, modes: {', '.join(s['modes'])}"]
    if "tracking_error_mm" in s:
        e = s["tracking_error_mm"]
        L.append(f"- needle tracking error: median {e['median']:.3f} mm, p95 {e['p95']:.3f} mm, max {e['max']:.3f} mm")
    L.append(f"- eye rotation: max angle {s['eye_angle_deg']['max']:.2f} deg, max tilt {s['eye_tilt_deg']['max']:.2f} deg")
    if "D_OM_deviation_mm2" in s:
        d = s["D_OM_deviation_mm2"]
        L.append(f"- D_OM - D_OM,init in [{d['min']:.4f}, {d['max']:.4f}] mm^2 "
                 f"(band: +-D_safe = +-{d['D_safe']:.4f} mm^2)")
    if "solve_time_us" in s:
        t = s["solve_time_us"]
        L.append(f"- QP solve time: median {t['median']:.0f} us, p99 {t['p99']:.0f} us, max {t['max']:.0f} us")
    for arm, p in s["control_period_ms"].items():
        L.append(f"- control period ({arm}): median {p['median']:.3f} ms, p99 {p['p99']:.3f} ms, "
                 f"max {p['max']:.2f} ms ({p['rate_hz']:.0f} Hz)")
    L.append(f"- controller status messages: {s['status_messages']}, not ok: {s['status_not_ok']}")
    L += ["", "## Worst margin per constraint (>= 0 holds)", "",
          "| constraint | recomputed from joint states | recorded /controller/margins |", "|---|---|---|"]
    rec = s.get("worst_margin_recorded", {})
    for n in sorted(set(s["worst_margin_recomputed"]) | set(rec),
                    key=lambda n: s["worst_margin_recomputed"].get(n, rec.get(n, 0))):
        a = s["worst_margin_recomputed"].get(n)
        b = rec.get(n)
        f = lambda v: "" if v is None else (f"**{format_margin(n, v)}**" if v < -ROUND_OFF  # noqa: E731
                                            else format_margin(n, v))
        L.append(f"| {n} | {f(a)} | {f(b)} |")
    L += ["", "## Diagnostics: when and why a node left OK (/diagnostics)", ""]
    events = s.get("diagnostics", [])
    if not events:
        L.append("no /diagnostics in this bag" if "/diagnostics" not in s["topics"] else "every node stayed OK")
    else:
        L += ["| t (s) | node | level | message |", "|---|---|---|---|"]
        L += [f"| {e['t_s']:.3f} | {e['node']} | {e['level']} | {e['message']} |" for e in events[:200]]
        if len(events) > 200:
            L.append(f"| ... | {len(events) - 200} more in summary.json | | |")
    L += ["", "## Topics", "", "| topic | messages |", "|---|---|"]
    L += [f"| {k} | {v} |" for k, v in sorted(s["topics"].items())]
    L += ["", "Figures: trajectories.png, margins.png, orbital.png, timing.png", ""]
    return "\n".join(L)


FIGURES = ("trajectories.png", "margins.png", "orbital.png", "timing.png")


def make_report(bag, out, max_samples=4000) -> dict:
    os.makedirs(out, exist_ok=True)
    data = read_bag(bag)
    a = analyse(data.cell, data.params, data.times, data.q, data.modes, data.target_times, data.targets,
                max_samples=max_samples)
    plot_trajectories(a, os.path.join(out, "trajectories.png"))
    plot_margins(a, data, os.path.join(out, "margins.png"))
    plot_orbital(a, data, os.path.join(out, "orbital.png"))
    plot_timing(data, os.path.join(out, "timing.png"))
    s = summary(a, data)
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(summary_markdown(s))
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(s, f, indent=2)
    return s


def add_arguments(p):
    p.add_argument("bag", metavar="BAG_DIR", help="rosbag2 folder recorded by the node graph (with params.yaml)")
    p.add_argument("--out", help="output folder for the PNGs and summary.md (required unless --view)")
    from orbital_manipulation.core.config import Num, cli_number

    p.add_argument("--max-samples", type=cli_number(Num(integer=True, min=2, max=10**7)), default=4000,
                   help="joint samples evaluated at most (default 4000)")
    p.add_argument("--view", action="store_true",
                   help="replay the bag in the browser view (tools.view_scene) with a time slider instead")
    p.add_argument("--port", type=cli_number(Num(integer=True, min=1, max=65535)), default=8080,
                   help="--view: port on 127.0.0.1 (default 8080)")


def main(args) -> int:
    if getattr(args, "view", False):
        from orbital_manipulation.view.replay import serve_bag

        try:
            serve_bag(args.bag, port=args.port)
        except (FileNotFoundError, ValueError) as exc:
            print(f"report: {exc}")
            return 2
        return 0
    if not args.out:
        print("report: --out DIR is required (or --view)")
        return 2
    try:
        s = make_report(args.bag, args.out, args.max_samples)
    except (FileNotFoundError, ValueError) as exc:
        print(f"report: {exc}")
        return 2
    worst = s["worst_margin_recomputed"]
    name = min(worst, key=worst.get) if worst else None
    print(f"bag {args.bag}: {s['duration_s']:.2f} s, modes {s['modes']}, max eye angle {s['eye_angle_deg']['max']:.2f} deg"
          + (f", tightest {name} {format_margin(name, worst[name])}" if name else ""))
    print(f"wrote {', '.join(FIGURES)} and summary.md to {args.out}")
    return 0
