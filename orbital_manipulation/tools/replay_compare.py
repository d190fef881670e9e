"""Recorded vs replayed, side by side: ``figures(bag)``, the comparison table, ``comparison.md``, plots.

``figures(bag)`` gives the figures of one graph bag (recorded or replayed: the same definitions
on both sides). Those the run summary has come from it (for now the report's ``summary`` over
``analyse``); this module computes only the rest: the time within ``BAND`` (0.5 mm) of each
boundary, the opened fundus area (the FOV study's ``accumulate`` on the eye rotations), and the
force the operator would have felt (``devices.haptic.ForceFeedback`` fed with the bag's device
samples, needle tip, controller status and margins, as the haptic bridge is live).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

BAND = 0.5e-3                 # m: "within 0.5 mm of a boundary"
FUNDUS_GRID_M = 0.25e-3       # fundus grid spacing of the opened-area score
FORCE_FELT_N = 0.05           # N: a force above this counts as felt

NOT_REPRODUCED = (
    "live timing jitter: the replay steps at exactly T (the recorded control period is in the table)",
    "dropped or late device samples and the device-to-command latency: the replay applies every recorded "
    "sample at its header stamp, to the step of that stamp (the live bridge at its arrival)",
    "the device's own rate (100 Hz for the scripted device) is kept; the 1 kHz loop between samples runs at "
    "exact T",
    "the arms: ideal (each set-point reached within one period: no arm dynamics, lockstep waits or resends)",
    "wall-clock limits: the step budget's time limit and the step deadline are off (a live overrun or "
    "budget hold is not reproduced)",
    "the eye model's /eye/measured_cp: the eye rotation is Kabsch on the RCMs in both columns",
    "the bridge's inputs between device samples: its needle tip and silence watchdog every step (live: the "
    "100 Hz measured_cp and a 20 Hz watchdog)",
)


def _analysed(bag):
    """(BagData, analyse output, the one run summary) of a bag."""
    from orbital_manipulation.bags.analysis import analyse
    from orbital_manipulation.bags.data import load
    from orbital_manipulation.bags.summary import summarize

    data = load(bag)
    data.eye_R = []        # one eye-rotation source for both columns (Kabsch on the RCMs)
    a = analyse(data.cell, data.params, data.times, data.q, data.modes, data.target_times, data.targets)
    return data, a, summarize(bag, safety=False, analysis=a)


def figures(bag, series: dict | None = None) -> dict:
    """The comparison figures of one graph bag (flat ``{name: value}``, SI units but as named);
    ``series``, if given, receives the time series the plots draw. What the run summary defines
    (tracking error, holds, the control period, the recomputed margins) comes from it
    (bags/summary.py); only the comparison's own figures are computed here."""
    from orbital_manipulation.core.units import si_unit

    data, a, s = _analysed(bag)
    f = {"duration_s": s.duration_s}
    for k, v in s.tracking_mm.items():
        if isinstance(v, (int, float)):
            f[f"tracking_error_mm.{k}"] = v
    t = a["times"]
    dt = np.diff(t, append=t[-1] + (np.median(np.diff(t)) if len(t) > 1 else 0.0))
    for name, v in sorted(s.worst_recomputed.items()):
        f[f"worst_margin.{name}"] = v
        if si_unit(name) == "m":
            m = a["margins"][name]
            f[f"near_boundary_s.{name}"] = float(dt[np.isfinite(m) & (m < BAND)].sum())
    f["held_status"] = s.status_not_ok
    f["held_fraction"] = s.status_not_ok / s.status_messages if s.status_messages else math.nan
    # the eye from the joint states in both columns (a replayed bag has no eye model)
    f["eye_angle_max_deg"] = float(np.degrees(a["eye_angle"].max())) if len(a["eye_angle"]) else math.nan
    f["eye_tilt_max_deg"] = float(np.degrees(a["eye_tilt"].max())) if len(a["eye_tilt"]) else math.nan
    if s.D_OM_deviation_mm2:
        f["D_OM_deviation_mm2.min"] = s.D_OM_deviation_mm2["min"]
        f["D_OM_deviation_mm2.max"] = s.D_OM_deviation_mm2["max"]
    f["fundus_area_mm2"] = opened_fundus_area(data)
    f.update(felt_force(bag, data))
    step = [x["step_time_us"] for x in data.status if "step_time_us" in x]
    if step:
        f["step_time_us.median"], f["step_time_us.p99"] = map(float, np.percentile(step, [50, 99]))
    period = s.control.get("period_ms", {})
    if period:
        f["control_period_ms.median"], f["control_period_ms.p99"] = period["median"], period["p99"]
    if series is not None:
        series.update(t_ns=data.t0_ns + np.rint(1e9 * t).astype(np.int64), needle_tip=a["needle_tip"],
                      eye_angle=a["eye_angle"], tracking_error=a.get("tracking_error"),
                      worst=_worst_series(a["margins"]))
    return f


def _worst_series(margins: dict) -> np.ndarray:
    """The smallest distance margin (m) at each analysed sample, D_OM excluded (it sits at its band)."""
    from orbital_manipulation.core.units import si_unit

    cols = [v for n, v in margins.items() if si_unit(n) == "m" and not n.startswith("D_OM")]
    return np.nanmin(np.vstack(cols), axis=0) if cols else np.zeros(0)


def opened_fundus_area(data) -> float:
    """mm^2 of fundus the microscope saw at some instant (core.microscope.accumulate)."""
    from orbital_manipulation.bags.analysis import eye_rotations_from_bag
    from orbital_manipulation.core.microscope import FundusGrid, Microscope, accumulate, distinct_up_vectors

    rotations, _ = eye_rotations_from_bag(data, data.cell)
    microscope = Microscope.from_cell(data.cell)
    grid = FundusGrid(data.cell.radius, FUNDUS_GRID_M)
    return 1e6 * grid.area(accumulate(microscope, grid, distinct_up_vectors(rotations)))


def felt_force(bag, data) -> dict:
    """The force feedback over the bag: its device samples, buttons, needle tip, controller status
    and margins through HapticBridge + ForceFeedback in stamp order ({} without device samples)."""
    from orbital_manipulation.bags import io as B
    from orbital_manipulation.core import config as C
    from orbital_manipulation.core.parameters import NODE_SCHEMAS, validate_node
    from orbital_manipulation.devices.haptic import ForceFeedback, ForceParams, HapticBridge, HapticParams

    topics = B.bag_topics(bag)
    if "/touch/measured_cp" not in topics:
        return {}
    names = ("/touch/measured_cp", "/touch/buttons", "/needle_arm/measured_cp", "/controller/status",
             "/controller/margins", "/controller/margin_names")
    raw = B.read_bag(bag, [n for n in names if n in topics])
    recorded = C.read_parameter_file(Path(bag) / B.PARAMS_NAME)
    file = C.deep_merge(C.read_parameter_file(C.default_config_path()), recorded)
    p = validate_node(C.node_parameters(file, "haptic_bridge"), NODE_SCHEMAS["haptic_bridge"])
    c, r = data.cell.center, data.cell.radius
    bridge = HapticBridge(HapticParams.from_config(p, c, r))
    force = ForceFeedback(ForceParams.from_config(p["force"]), c, r - p["clamp_margin"])
    order = json.loads(raw["/controller/margin_names"].messages[-1].data) if "/controller/margin_names" in raw else []
    events = []
    for rank, topic in enumerate(names[:5]):
        d = raw.get(topic)
        for st, msg in zip(d.stamps if d else (), d.messages if d else ()):
            events.append((int(st), (rank + 2) % 5, topic, msg))   # tip, status, margins first at a stamp
    events.sort(key=lambda e: (e[0], e[1]))
    t0 = events[0][0] if events else 0
    mags = []
    for st, _, topic, msg in events:
        t = (st - t0) * 1e-9
        if topic == "/needle_arm/measured_cp":
            bridge.set_tip(B.position(msg))
            force.set_tip(B.position(msg), t)
        elif topic == "/controller/status":
            force.set_status(json.loads(msg.data), t)
        elif topic == "/controller/margins" and len(msg.data) == len(order):
            force.set_margins(dict(zip(order, map(float, msg.data))), t)
        elif topic == "/touch/buttons":
            bridge.set_buttons(list(msg.buttons), t)
        elif topic == "/touch/measured_cp":
            out = bridge.device(B.position(msg), t, stamp=t)
            mags.append(float(np.linalg.norm(force.update(bridge.hand, out.engaged, t))))
    if not mags:
        return {}
    mags = np.asarray(mags)
    return {"force_max_N": float(mags.max()), "force_p95_N": float(np.percentile(mags, 95)),
            "force_felt_fraction": float(np.mean(mags > FORCE_FELT_N))}


# ---------------------------------------------------------------- the comparison
def deviation(rec: dict, rep: dict) -> dict:
    """Replayed vs recorded trajectory on the recorded samples inside the replay's span:
    needle tip RMS / max deviation (mm), eye angle max deviation (deg)."""
    t, tr = rec["t_ns"].astype(float), rep["t_ns"].astype(float)
    inside = (t >= tr[0]) & (t <= tr[-1])
    if inside.sum() < 2:
        return {}
    tip = np.column_stack([np.interp(t[inside], tr, rep["needle_tip"][:, i]) for i in range(3)])
    d = np.linalg.norm(tip - rec["needle_tip"][inside], axis=1)
    ang = np.interp(t[inside], tr, rep["eye_angle"]) - rec["eye_angle"][inside]
    return {"needle_tip_rms_mm": 1e3 * float(np.sqrt(np.mean(d ** 2))), "needle_tip_max_mm": 1e3 * float(d.max()),
            "eye_angle_max_deg": float(np.degrees(np.abs(ang).max()))}


def compare(recorded: dict, replayed: dict) -> list:
    """[(figure, recorded, replayed, replayed - recorded)] over the union of both figure sets."""
    rows = []
    for k in sorted(set(recorded) | set(replayed), key=_sort_key):
        a, b = recorded.get(k), replayed.get(k)
        diff = b - a if isinstance(a, (int, float)) and isinstance(b, (int, float)) else None
        rows.append((k, a, b, diff))
    return rows


def _sort_key(name: str):
    groups = ("duration", "tracking", "worst_margin", "near_boundary", "held", "eye", "D_OM", "fundus", "force",
              "step_time", "control_period")
    g = next((i for i, p in enumerate(groups) if name.startswith(p)), len(groups))
    return g, name


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def markdown(bag, replayed_bag, rows, dev: dict, notes: list) -> str:
    L = [f"# Replay of `{bag}`", "", f"Replayed bag: `{replayed_bag}` (`orbital_manipulation report` reads it).", "",
         "Units as named: mm, mm^2, deg, s, N, us; worst margins in SI (m, rad for C_i and C_j, rad/s); "
         f"near_boundary_s: time within {1e3 * BAND:g} mm of a distance boundary.", "",
         "| figure | recorded | replayed | replayed - recorded |", "|---|---|---|---|"]
    L += [f"| {k} | {_fmt(a)} | {_fmt(b)} | {_fmt(d)} |" for k, a, b, d in rows]
    if dev:
        L += ["", "## Replayed vs recorded trajectory", ""]
        L += [f"- {k}: {v:.6g}" for k, v in dev.items()]
    L += ["", "## What the replay does not reproduce", ""] + [f"- {n}" for n in notes]
    L += ["", "Figures: comparison_tracking.png, comparison_margins.png", ""]
    return "\n".join(L)


def text_table(rows) -> str:
    w = max(len(k) for k, *_ in rows)
    out = [f"{'figure':<{w}}  {'recorded':>14}  {'replayed':>14}  {'difference':>14}"]
    out += [f"{k:<{w}}  {_fmt(a):>14}  {_fmt(b):>14}  {_fmt(d):>14}" for k, a, b, d in rows]
    return "\n".join(out)


def plot(rec: dict, rep: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = rec["t_ns"][0]
    tr, tp = (rec["t_ns"] - t0) * 1e-9, (rep["t_ns"] - t0) * 1e-9
    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    for i, lab in enumerate("xyz"):
        ax = axes.flat[i]
        ax.plot(tr, 1e3 * rec["needle_tip"][:, i], label="recorded")
        ax.plot(tp, 1e3 * rep["needle_tip"][:, i], "--", label="replayed")
        ax.set(title=f"needle tip {lab} (world, mm)", xlabel="t (s)", ylabel="mm")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    ax = axes.flat[3]
    for s, lab, style in ((rec, "recorded", "-"), (rep, "replayed", "--")):
        if s.get("tracking_error") is not None:
            ax.plot((s["t_ns"] - t0) * 1e-9, 1e3 * s["tracking_error"], style, label=lab)
    ax.set(title="needle tracking error (mm)", xlabel="t (s)", ylabel="mm")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "comparison_tracking.png", dpi=90)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for s, lab, style, tt in ((rec, "recorded", "-", tr), (rep, "replayed", "--", tp)):
        if len(s["worst"]):
            axes[0].plot(tt, 1e3 * s["worst"], style, label=lab)
        axes[1].plot(tt, np.degrees(s["eye_angle"]), style, label=lab)
    axes[0].axhline(1e3 * BAND, color="gray", ls=":", label=f"{1e3 * BAND:g} mm")
    axes[0].set(title="smallest distance margin, D_OM excluded (mm)", xlabel="t (s)", ylabel="mm")
    axes[1].set(title="eye rotation angle (deg)", xlabel="t (s)", ylabel="deg")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "comparison_margins.png", dpi=90)
    plt.close(fig)


def replay_figures(res) -> dict:
    """What only the replay run knows: its step time (wall clock of each loop tick)."""
    st = 1e6 * np.asarray(res.run.step_times)
    return {"step_time_us.median": float(np.median(st)), "step_time_us.p99": float(np.percentile(st, 99))}


def write_comparison(bag, res, out, plots: bool = True) -> dict:
    """Compare ``bag`` with the replay ``res`` (tools.replay.ReplayResult): DIR/comparison.md,
    comparison.json and the plots; returns {"rows", "deviation", "recorded", "replayed", "text"}."""
    out = Path(out)
    rec_s, rep_s = {}, {}
    recorded = figures(bag, rec_s)
    replayed = {**figures(res.bag, rep_s), **replay_figures(res)}
    rows = compare(recorded, replayed)
    dev = deviation(rec_s, rep_s)
    notes = list(NOT_REPRODUCED)
    if res.run.skipped_switches:
        notes.append(f"the recorded mode switches ({res.run.skipped_switches}): --mode keeps one mode throughout")
    (out / "comparison.md").write_text(markdown(bag, res.bag, rows, dev, notes))
    (out / "comparison.json").write_text(json.dumps({"recorded": recorded, "replayed": replayed, "deviation": dev,
                                                     "not_reproduced": notes}, indent=2))
    if plots:
        plot(rec_s, rep_s, out)
    text = text_table(rows) + "".join(f"\n{k}: {v:.6g}" for k, v in dev.items())
    return {"rows": rows, "deviation": dev, "recorded": recorded, "replayed": replayed, "text": text}
