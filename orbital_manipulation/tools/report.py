"""`orbital_manipulation report BAG --out DIR`: the plots a researcher looks at first.

Reads a rosbag2 bag of the node graph through the bag layer (``bags/``: every series on one
time base, header stamps; the ``params.yaml`` the recorder stores next to it rebuilds the cell)
and writes

* ``trajectories.png``  needle tip vs its target (/needle_arm/servo_cp) and the light-guide tip,
  per axis over time, in the image plane, and the tracking error;
* ``margins.png``       every constraint margin over time (mm, rad for C_i) with its safe
  boundary (margin 0): recomputed from the joint states through the core
  (``bags/analysis.py``), and the controller's own /controller/margins where recorded;
* ``orbital.png``       D_OM = |p_1 - p_2|^2 against its band D_OM,init +- D_safe, and the eye
  rotation angle and tilt;
* ``timing.png``        the QP solve time (/controller/status) and the control period;
* ``summary.md`` / ``summary.json``  the run summary (``bags/summary.py``: the same figures the
  launcher prints), and when and why a node left OK (``/diagnostics``).

BAG may be a folder of bags: the newest is taken (and named).
"""

from __future__ import annotations

import json
import os

from orbital_manipulation.bags.analysis import analyse
from orbital_manipulation.bags.data import load
from orbital_manipulation.bags.io import find_bag
from orbital_manipulation.bags.summary import summarize
from orbital_manipulation.core.units import format_margin
from orbital_manipulation.tools.report_plots import plot_margins, plot_orbital, plot_timing, plot_trajectories

FIGURES = ("trajectories.png", "margins.png", "orbital.png", "timing.png")


def make_report(bag, out, max_samples=4000) -> dict:
    """Every figure and the summary of ``bag`` (a bag folder) into ``out``; the summary's dict."""
    data = load(bag)
    a = analyse(data.cell, data.params, data.times, data.q, data.modes, data.target_times, data.targets,
                max_samples=max_samples)
    os.makedirs(out, exist_ok=True)
    plot_trajectories(a, os.path.join(out, "trajectories.png"))
    plot_margins(a, data, os.path.join(out, "margins.png"))
    plot_orbital(a, data, os.path.join(out, "orbital.png"))
    plot_timing(data, os.path.join(out, "timing.png"))
    s = summarize(bag, analysis=a)
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(s.markdown())
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(s.as_dict(), f, indent=2, default=float)
    return s.as_dict()


def add_arguments(p):
    from orbital_manipulation.core.spec import Num, cli_number

    p.add_argument("bag", metavar="BAG_DIR",
                   help="rosbag2 folder recorded by the node graph (with params.yaml), or a folder of bags "
                        "(the newest)")
    p.add_argument("--out", help="output folder for the PNGs and summary.md (required unless --view)")
    p.add_argument("--max-samples", type=cli_number(Num(integer=True, min=2, max=10**7)), default=4000,
                   help="joint samples evaluated at most (default 4000)")
    p.add_argument("--view", action="store_true",
                   help="replay the bag in the browser view (view/replay.py) with a time slider instead")
    p.add_argument("--port", type=cli_number(Num(integer=True, min=1, max=65535)), default=8080,
                   help="--view: port on 127.0.0.1 (default 8080)")


def main(args) -> int:
    try:
        bag, note = find_bag(args.bag)
    except FileNotFoundError as exc:
        print(f"report: {exc}")
        return 2
    if note:
        print(f"report: {note}")
    if getattr(args, "view", False):
        from orbital_manipulation.view.replay import serve_bag

        try:
            serve_bag(bag, port=args.port)
        except (FileNotFoundError, ValueError) as exc:
            print(f"report: {exc}")
            return 2
        return 0
    if not args.out:
        print("report: --out DIR is required (or --view)")
        return 2
    try:
        s = make_report(bag, args.out, args.max_samples)
    except (FileNotFoundError, ValueError) as exc:
        print(f"report: {exc}")
        return 2
    worst = s["worst_recomputed"]
    name = min(worst, key=worst.get) if worst else None
    print(f"bag {bag}: {s['duration_s']:.2f} s, modes {s['modes']}, max eye angle {s['eye_angle_deg'][1]:.2f} deg"
          + (f", tightest {name} {format_margin(name, worst[name])}" if name else ""))
    if s["missing"]:
        print("not in the bag (left out): " + "; ".join(s["missing"]))
    print(f"wrote {', '.join(FIGURES)} and summary.md to {args.out}")
    return 0
