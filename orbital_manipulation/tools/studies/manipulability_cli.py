"""``orbital_manipulation study manipulability``: the study's CSV, JSON summary and plot
(docs/reference/reach.md section 4).

The protocol (targets, measures, positioning, the study, the summary) is ``manipulability``.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict

import numpy as np

from orbital_manipulation.tools import distributed
from orbital_manipulation.tools.studies.manipulability import (
    CSV_COLUMNS,
    TARGET_DISC_RADIUS_MM,
    Positioning,
    fundus_targets,
    initial_rcms_mm,
    run_study,
    select_targets,
    summarize,
)


def write_csv(results, path):
    with open(path, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(CSV_COLUMNS)
        for r in results:
            d = asdict(r)
            wr.writerow([d[c] if not isinstance(d[c], float) else f"{d[c]:.9g}" for c in CSV_COLUMNS])


def _short(name: str) -> str:
    """A constraint name for a plot label: C_R.needle_arm -> C_R.n, C_ro.needle_arm.flange -> C_ro.n.flange."""
    return name.replace("needle_arm", "n").replace("light_guide_arm", "lg")


def plot(results, cell, path):
    """Four panels: (a) orbital w over the disc, (b) fixed-mode tip error over the disc, both in
    mm with every miss marked and labelled with its binding constraint, (c) Yoshikawa's w and
    (d) the null-space manipulability per target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fixed = sorted((r for r in results if r.mode == "fixed"), key=lambda r: r.target_id)
    orb = sorted((r for r in results if r.mode == "orbital"), key=lambda r: r.target_id)
    fig, axes = plt.subplots(2, 2, figsize=(14, 12))
    scale = 1e6
    R = TARGET_DISC_RADIUS_MM

    def disc(ax, rs, values, label, title, **kw):
        if rs:
            sc = ax.scatter([r.x_mm for r in rs], [r.y_mm for r in rs], c=values, s=110, marker="s", **kw)
            fig.colorbar(sc, ax=ax, label=label, fraction=0.046)
            misses = [r for r in rs if not r.reached]
            ax.plot([r.x_mm for r in misses], [r.y_mm for r in misses], "rx", ms=9, mew=2,
                    label=f"missed ({len(misses)} of {len(rs)})")
            for r in misses:
                ax.annotate(_short(r.binding), (r.x_mm, r.y_mm), xytext=(3, 3), textcoords="offset points",
                            fontsize=6, color="darkred")
            ax.legend(loc="lower left", fontsize=8)
        ax.add_patch(plt.Circle((0, 0), R, fill=False, ls="--", color="grey"))
        for name, p in zip(("needle RCM", "light-guide RCM"), initial_rcms_mm(cell)):
            u = p[:2] / np.linalg.norm(p[:2])
            ax.annotate("", xy=(8.8 * u[0], 8.8 * u[1]), xytext=(0, 0), arrowprops=dict(arrowstyle="->", color="k"))
            ax.text(9.2 * u[0], 9.2 * u[1], name, ha="center", va="center", fontsize=8)
        ax.set_xlim(-11, 11)
        ax.set_ylim(-11, 11)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm, eye frame)")
        ax.set_ylabel("y (mm, eye frame)")
        ax.set_title(title, fontsize=10)

    disc(axes[0, 0], orb, [scale * r.w for r in orb], r"$w$ of $J_{with}$ ($\times 10^{-6}$, (m/rad)$^7$)",
         "(a) orbital manipulation: $w$ of $J_{with}$ over the disc\n"
         "(arrows: RCM directions; x: missed, labelled with the binding constraint)", cmap="viridis")
    disc(axes[0, 1], fixed, [max(r.tip_error_mm, 1e-3) for r in fixed], "final tip error (mm)",
         "(b) fixed RCMs: final tip error over the disc\n(x: missed, labelled with the binding constraint)",
         cmap="magma_r", norm=LogNorm(vmin=1e-3, vmax=max([r.tip_error_mm for r in fixed] + [1.0])))

    ax = axes[1, 0]
    if orb:
        ax.plot([r.target_id for r in orb], [scale * r.w for r in orb], "o-", ms=3, color="tab:blue",
                label=r"$w$ of $J_{with}$ (orbital), (m/rad)$^7$")
        miss = [r for r in orb if not r.reached]
        ax.plot([r.target_id for r in miss], [scale * r.w for r in miss], "rx", ms=8, label="orbital: missed")
    if fixed:
        ax.plot([r.target_id for r in fixed], [scale * r.w for r in fixed], "s-", ms=3, color="tab:red",
                label=r"$w$ of $J_{without}$ (fixed RCMs) = 0, (m/rad)$^{12}$")
    ax.set_xlabel("fundus target id (manipulability.csv target_id)")
    ax.set_ylabel(r"Yoshikawa $w$ ($10^{-6}$ (m/rad)$^k$, $k$ = rows of $J$: 7 with, 12 without)")
    ax.set_title("(c) manipulability at the targets")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)

    ax = axes[1, 1]
    if orb:
        ax.plot([r.target_id for r in orb], [1e3 ** 3 * r.w_nullspace for r in orb], "o-", ms=3, color="tab:blue",
                label="orbital (null space of $J'_{OM}$)")
    if fixed:
        ax.plot([r.target_id for r in fixed], [1e3 ** 3 * r.w_nullspace for r in fixed], "s-", ms=3, color="tab:red",
                label="fixed RCMs (null space of the $C_R$ rows)")
        miss = [r for r in fixed if not r.reached]
        ax.plot([r.target_id for r in miss], [1e3 ** 3 * r.w_nullspace for r in miss], "kx", ms=7,
                label="fixed: missed")
    if orb:
        ax.plot([r.target_id for r in orb], [1e3 ** 3 * r.w_nullspace_lg_still for r in orb], "--", lw=1,
                color="tab:cyan", label="orbital, light-guide tip also still")
    ax.set_xlabel("fundus target id (manipulability.csv target_id)")
    ax.set_ylabel(r"$w_{ns}=\sqrt{\det(J_{t1}NN^TJ_{t1}^T)}$  (mm$^3$/rad$^3$)")
    ax.set_yscale("log")
    ax.set_title("(d) needle-tip manipulability in the RCM null space")
    ax.legend(loc="center right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def read_csv(path):
    """Positioning rows back from manipulability.csv (for re-plotting)."""
    kinds = {f.name: f.type for f in Positioning.__dataclass_fields__.values()}
    out = []
    with open(path) as f:
        for row in csv.DictReader(f):
            kw = {}
            for k in CSV_COLUMNS:
                t = kinds[k]
                v = row[k]
                kw[k] = (v == "True") if t in ("bool", bool) else int(v) if t in ("int", int) else \
                    v if t in ("str", str) else float(v)
            out.append(Positioning(**kw))
    return out


def main(args) -> int:
    os.makedirs(args.out, exist_ok=True)
    from orbital_manipulation.core.cell import load_cell

    cell, _ = load_cell(args.config)
    n_total = len(fundus_targets(cell.radius)[1])
    count = args.targets if args.targets is not None else (7 if args.quick else None)
    ids = select_targets(n_total, count)
    options = {"max_time": args.max_time, "reached_tol": args.reached_tol_mm * 1e-3, "approach": args.approach,
               "tol": args.stop_tol_mm * 1e-3,
               "speed": args.speed_mm_s * 1e-3, "stall_window": args.stall_window}
    where = args.scheduler or f"{args.workers or distributed.default_workers()} local Dask worker process(es)"
    print(f"manipulability study: {len(ids)} targets x 2 modes on {where}, "
          f"approach {args.approach}" + (f" at {args.speed_mm_s:g} mm/s" if args.approach == "path" else "") +
          f", at most {args.max_time:.1f} s simulated per positioning, stall window {args.stall_window:g} s",
          flush=True)
    results, wall = run_study(args.config, ids, workers=args.workers, options=options, scheduler=args.scheduler)
    summary = summarize(results, wall, cell, options)
    write_csv(results, os.path.join(args.out, "manipulability.csv"))
    with open(os.path.join(args.out, "manipulability.json"), "w") as f:
        json.dump(summary, f, indent=2)
    plot(results, cell, os.path.join(args.out, "manipulability.png"))
    for mode, s in summary["modes"].items():
        w = {k: s["w"].get(k, math.nan) for k in ("median", "min", "max")}     # over the reached targets
        print(f"{mode:7s}: reached {s['reached']}/{s['runs']}, w (reached) median {w['median']:.3e} "
              f"(min {w['min']:.3e}, max {w['max']:.3e}) (m/rad)^k, "
              f"w_ns median {1e9 * s['w_nullspace']['median']:.3e} mm^3/rad^3, "
              f"max eye angle {s['eye_angle_deg']['max']:.1f} deg, worst margin {s['worst_margin_mm']:.3g} mm "
              f"({s['worst_constraint']}; {s['violated_runs']} runs below zero, {s['round_off_runs']} within the "
              f"round-off slack), stops {s['stops']}, retries {s['retries']}, overruns {s['overruns']}")
        for m in s["misses"]:
            print(f"    missed ({m['i_mm']:+d},{m['j_mm']:+d}) mm: {m['tip_error_mm']:.3f} mm short, {m['stop']}, "
                  f"binding {m['binding']} ({m['binding_margin_mm']:.2g} mm), active {m['active'] or '-'}")
    print(f"wrote {args.out}/manipulability.csv, .json, .png in {wall:.0f} s")
    return 0
