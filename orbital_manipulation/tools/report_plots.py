"""The report's figures (matplotlib, Agg): trajectories, margins, orbital distance and eye, timing.

Each ``plot_*`` takes the ``bags.analysis.analyse`` arrays and/or the ``bags.data.BagData``.
"""

from __future__ import annotations

import math

import numpy as np

from orbital_manipulation.core.eye import rotation_angle
from orbital_manipulation.core.units import margin_unit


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
