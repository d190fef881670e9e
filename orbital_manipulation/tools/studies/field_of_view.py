"""Field-of-view study (paper section VI-C, Fig. 8): how much fundus the microscope sees.

The microscope model (pupil, view cone, static visible cap) and the fundus grid are
``core.microscope``.

The study runs the same scripted operator motion (the needle tip moved parallel to the image
plane over the workspace, a horizontal raster) once with fixed RCMs and once with orbital
manipulation, and accumulates on a fine fundus grid (eye coordinates) every point visible at
some instant. ``--bag`` scores a recorded session the same way.
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from orbital_manipulation.core.eye import eye_rotation, rotation_angle, tilt_angle
from orbital_manipulation.core.microscope import FundusGrid, Microscope, accumulate, axis_on_fundus, distinct_up_vectors
from orbital_manipulation.tools import distributed


# ---------------------------------------------------------------- the scripted operator motion
def raster_waypoints(start, half_mm=5.0, spacing_mm=2.5):
    """A horizontal lawn-mower raster (relative to c, at the start tip's height) over the square
    |x|, |y| <= half about the optical axis, from and back to the start tip (paper: "moved the tip
    parallel to the image plane")."""
    start = np.asarray(start, float)
    z = start[2]
    h = half_mm * 1e-3
    ys = np.arange(-h, h + 1e-9, spacing_mm * 1e-3)
    pts = [start]
    for k, y in enumerate(ys):
        xs = (-h, h) if k % 2 == 0 else (h, -h)
        pts += [np.array([xs[0], y, z]), np.array([xs[1], y, z])]
    pts.append(start)
    return np.array(pts)


def path_target(waypoints_world, speed):
    """target(t, eye): constant-speed motion along the waypoints (world); returns (f, duration)."""
    P = np.asarray(waypoints_world, float)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1] / speed

    def f(t, eye):
        s = min(max(t, 0.0) * speed, cum[-1])
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        a = 0.0 if seg[k] == 0 else (s - cum[k]) / seg[k]
        return P[k] + a * (P[k + 1] - P[k])

    return f, total


def simulate_mode(config, mode, half_mm, spacing_mm, speed, settle=0.5):
    """The scripted raster in one mode; returns the eye rotations per step, worst margins, summary."""
    from orbital_manipulation.core.cell import load_cell
    from orbital_manipulation.core.controller import Controller
    from orbital_manipulation.core.simulation import simulate

    cell, params = load_cell(config)
    ctl = Controller(cell, params, mode=mode)
    t0 = cell.state(cell.q0).arms[0].t
    wp = raster_waypoints(t0, half_mm, spacing_mm) + cell.center
    target, duration = path_target(wp, speed)
    wall = time.perf_counter()
    traj = simulate(ctl, target, duration + settle)
    wall = time.perf_counter() - wall
    if mode == "orbital":
        init = [traj.rcm[0, 0], traj.rcm[0, 1]]
        rotations = [eye_rotation(init, [r[0], r[1]]) for r in traj.rcm]
    else:
        rotations = [np.eye(3)]
    err = np.linalg.norm(traj.needle_tip[1:] - traj.target, axis=1)
    return {
        "mode": mode, "rotations": rotations, "worst_margin": traj.worst_margins(),
        "max_eye_angle_deg": float(np.degrees(traj.eye_angle.max())),
        "max_eye_tilt_deg": float(np.degrees(traj.eye_tilt.max())),
        "sim_time_s": float(traj.time[-1]), "wall_time_s": wall, "held_steps": traj.failures,
        "tracking_error_mm": {"median": 1e3 * float(np.median(err)), "max": 1e3 * float(err.max())},
        "needle_tip_world": traj.needle_tip, "target_world": traj.target,
    }


def _simulate_mode_task(args):
    return simulate_mode(*args)


# ---------------------------------------------------------------- outputs
def score(microscope, grid, runs: dict) -> tuple[dict, dict]:
    """Seen masks per mode and the fov.json numbers."""
    masks = {m: accumulate(microscope, grid, distinct_up_vectors(r["rotations"])) for m, r in runs.items()}
    area = {m: 1e6 * grid.area(mask) for m, mask in masks.items()}
    out = {
        "area_mm2": area,
        "ratio": (area["orbital"] / area["fixed"]) if {"fixed", "orbital"} <= set(area) and area["fixed"] > 0 else None,
        "static_cap_area_mm2": 1e6 * microscope.static_cap_area,
        "static_cap_angle_deg": math.degrees(microscope.static_cap_angle),
        "microscope": {"pupil_radius_mm": 1e3 * microscope.pupil_radius,
                       "view_half_angle_deg": math.degrees(microscope.half_angle),
                       "pupil_height_mm": 1e3 * microscope.pupil_height},
        "grid_mm": 1e3 * grid.spacing,
        "seen_touches_grid_edge": {m: bool(np.any(mask & grid.edge)) for m, mask in masks.items()},
        "max_eye_angle_deg": {m: r.get("max_eye_angle_deg") for m, r in runs.items()},
        "max_eye_tilt_deg": {m: r.get("max_eye_tilt_deg") for m, r in runs.items()},
    }
    worst = {}
    for r in runs.values():
        for k, v in (r.get("worst_margin") or {}).items():
            worst[k] = min(worst.get(k, math.inf), float(v))
    out["worst_margin"] = worst
    out["worst_margin_by_mode"] = {m: r.get("worst_margin") for m, r in runs.items()}
    for key in ("sim_time_s", "wall_time_s", "held_steps", "tracking_error_mm", "orientations"):
        vals = {m: r[key] for m, r in runs.items() if key in r}
        if vals:
            out[key] = vals
    out["units"] = {"area_mm2": "mm^2 of fundus (sphere area)", "worst_margin": "m (rad for angles), >= 0 holds"}
    return masks, out


def plot(microscope, grid, masks, runs, path, title_suffix=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    fig, axes = plt.subplots(1, 2, figsize=(13, 7), gridspec_kw={"width_ratios": [1.15, 1]})
    ax = axes[0]
    ext = 1e3 * np.array([grid.axis[0], grid.axis[-1], grid.axis[0], grid.axis[-1]])
    img = np.zeros(grid.shape)
    img[grid.image(np.ones(len(grid.points), bool))] = 1
    if "orbital" in masks:
        img[grid.image(masks["orbital"])] = 3
    if "fixed" in masks:
        img[grid.image(masks["fixed"])] = 2
    cmap = ListedColormap(["white", "#f2efe9", "#d95f02", "#8ecae6"])
    ax.imshow(img, origin="lower", extent=ext, cmap=cmap, vmin=0, vmax=3, interpolation="nearest")
    th = np.linspace(0, 2 * np.pi, 200)
    rho = 1e3 * microscope.radius * microscope.static_cap_angle
    ax.plot(rho * np.cos(th), rho * np.sin(th), "k--", lw=0.8, label="static visible cap (analytic)")
    rho7 = 1e3 * microscope.radius * math.asin(7e-3 / microscope.radius)
    ax.plot(rho7 * np.cos(th), rho7 * np.sin(th), ":", color="grey", lw=0.8, label="14 mm target disc")
    eq = 1e3 * microscope.radius * math.pi / 2
    ax.plot(eq * np.cos(th), eq * np.sin(th), "-", color="grey", lw=0.5, label="equator")
    if "orbital" in runs and "rotations" in runs["orbital"]:
        ups = distinct_up_vectors(runs["orbital"]["rotations"])
        xy = 1e3 * grid.map_xy(axis_on_fundus(microscope, ups))
        ax.plot(xy[:, 0], xy[:, 1], "-", color="navy", lw=0.8, label="microscope axis on the fundus (orbital)")
    from matplotlib.patches import Patch

    handles = [Patch(color="#d95f02", label="seen with fixed RCMs"),
               Patch(color="#8ecae6", label="seen only with orbital manipulation")]
    lines, labels = ax.get_legend_handles_labels()
    ax.legend(handles=handles + lines, labels=[h.get_label() for h in handles] + labels, loc="upper center",
              bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=8)
    ax.set_xlabel("mm along the fundus from the bottom pole, towards eye x (seen from above)")
    ax.set_ylabel("mm along the fundus, towards eye y")
    ax.set_aspect("equal")
    ax.set_title("fundus seen through the pupil (eye coordinates)" + title_suffix)
    ax = axes[1]
    for m, color in (("fixed", "#d95f02"), ("orbital", "tab:blue")):
        r = runs.get(m)
        if r is None or "needle_tip_world" not in r:
            continue
        tip = 1e3 * (r["needle_tip_world"] - r.get("center", 0.0))
        ax.plot(tip[:, 0], tip[:, 1], color=color, lw=1, label=f"needle tip, {m}")
        tgt = 1e3 * (r["target_world"] - r.get("center", 0.0))
        ax.plot(tgt[:, 0], tgt[:, 1], "--", color=color, lw=0.6, alpha=0.7, label=f"target, {m}")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm, world, relative to c)")
    ax.set_ylabel("y (mm)")
    ax.set_title("operator motion (parallel to the image plane)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def run_simulated(config=None, half_mm=5.0, spacing_mm=2.5, speed=5e-3, grid_mm=0.1, workers=None, progress=print,
                  scheduler=None):
    """Both modes of the scripted raster (on Dask: ``tools.distributed``, in this process when
    ``workers == 1``), scored on the grid."""
    from orbital_manipulation.core.cell import load_cell

    cell, _ = load_cell(config)
    tasks = [(config, m, half_mm, spacing_mm, speed) for m in ("fixed", "orbital")]
    t0 = time.perf_counter()
    if scheduler or (workers or distributed.default_workers()) > 1:
        with distributed.cluster(workers=workers and min(workers, len(tasks)), scheduler=scheduler) as client:
            done = dict(distributed.run_unordered(client, _simulate_mode_task, tasks))
        results = [done[t] for t in tasks]
    else:
        results = [_simulate_mode_task(t) for t in tasks]
    runs = {r["mode"]: r for r in results}
    for r in results:
        r["center"] = cell.center
        r["orientations"] = len(distinct_up_vectors(r["rotations"]))
        if progress:
            progress(f"{r['mode']:7s}: {r['sim_time_s']:.1f} s simulated in {r['wall_time_s']:.0f} s, "
                     f"max eye angle {r['max_eye_angle_deg']:.1f} deg (tilt {r['max_eye_tilt_deg']:.1f}), "
                     f"{r['orientations']} distinct eye orientations", flush=True)
    microscope = Microscope.from_cell(cell)
    grid = FundusGrid(cell.radius, grid_mm * 1e-3)
    masks, out = score(microscope, grid, runs)
    out["run_time_s"] = time.perf_counter() - t0
    out["scripted_motion"] = {"raster_half_mm": half_mm, "line_spacing_mm": spacing_mm, "speed_mm_s": 1e3 * speed}
    return microscope, grid, masks, runs, out


def run_bag(bag, config=None, grid_mm=0.1, progress=print):
    """Score a recorded bag: eye rotations from /eye/measured_cp when recorded, else from the
    joint states (RCMs -> Kabsch, docs/reference/math.md section 7)."""
    from orbital_manipulation.bags.analysis import eye_rotations_from_bag
    from orbital_manipulation.bags.data import load
    from orbital_manipulation.core.cell import load_cell

    cell, params = load_cell(config)
    data = load(bag)
    cell = data.cell
    rotations, source = eye_rotations_from_bag(data, cell)
    mode = "/".join(sorted(set(data.modes)))
    angles = [math.degrees(rotation_angle(R)) for R in rotations]
    tilts = [math.degrees(tilt_angle(R)) for R in rotations]
    run = {"mode": mode, "rotations": rotations, "max_eye_angle_deg": max(angles, default=0.0),
           "max_eye_tilt_deg": max(tilts, default=0.0), "worst_margin": _bag_worst_margins(data),
           "orientations": len(distinct_up_vectors(rotations)), "source": source}
    static = {"mode": "fixed", "rotations": [np.eye(3)], "max_eye_angle_deg": 0.0, "max_eye_tilt_deg": 0.0}
    microscope = Microscope.from_cell(cell)
    grid = FundusGrid(cell.radius, grid_mm * 1e-3)
    runs = {"fixed": static, "orbital": run}
    masks, out = score(microscope, grid, runs)
    out["bag"] = str(bag)
    out["recorded_modes"] = mode
    out["rotation_source"] = source
    out["note"] = ("from a bag: 'fixed' is the static visible cap (what fixed RCMs see, R_e = I); "
                   "'orbital' is what the recorded session saw")
    if progress:
        progress(f"bag {bag}: {len(rotations)} eye samples ({source}), "
                 f"max eye angle {run['max_eye_angle_deg']:.1f} deg")
    return microscope, grid, masks, runs, out


def _bag_worst_margins(data) -> dict:
    """Worst recorded /controller/margins per constraint (m; rad for C_i), {} when not recorded."""
    if not len(data.margin_names):
        return {}
    out = {}
    for j, n in enumerate(data.margin_names):
        col = data.margins[:, j]
        if np.any(np.isfinite(col)):
            out[n] = float(np.nanmin(col))
    return out


def main(args) -> int:
    os.makedirs(args.out, exist_ok=True)
    grid_mm = args.grid_mm or (0.2 if args.quick else 0.1)
    if args.bag:
        microscope, grid, masks, runs, out = run_bag(args.bag, args.config, grid_mm)
        suffix = " (recorded bag)"
    else:
        half, spacing = (3.0, 3.0) if args.quick else (5.0, 2.5)
        half = args.raster_half_mm if getattr(args, "raster_half_mm", None) else half
        spacing = args.line_spacing_mm if getattr(args, "line_spacing_mm", None) else spacing
        print(f"field-of-view study: raster +-{half} mm, lines {spacing} mm apart, {args.speed_mm_s} mm/s, "
              f"both modes in parallel", flush=True)
        microscope, grid, masks, runs, out = run_simulated(args.config, half, spacing, args.speed_mm_s * 1e-3, grid_mm,
                                                           workers=args.workers, scheduler=args.scheduler)
        suffix = ""
    with open(os.path.join(args.out, "fov.json"), "w") as f:
        json.dump(out, f, indent=2)
    plot(microscope, grid, masks, runs, os.path.join(args.out, "fov.png"), suffix)
    a = out["area_mm2"]
    print(f"seen area: fixed {a['fixed']:.1f} mm^2 (static cap analytic {out['static_cap_area_mm2']:.1f}), "
          f"orbital {a['orbital']:.1f} mm^2, ratio {out['ratio']:.3f}; max eye angle "
          f"{out['max_eye_angle_deg']['orbital']:.1f} deg")
    print(f"wrote {args.out}/fov.json, fov.png")
    return 0
