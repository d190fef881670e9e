"""`orbital_manipulation simulate`: the closed-loop core on the embedded default, without ROS."""

from __future__ import annotations

import json
import sys

import numpy as np

from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import circle, simulate
from orbital_manipulation.core.units import format_margin, margin_unit


def add_arguments(p):
    from orbital_manipulation.core.config import Num, cli_number

    p.add_argument("--config", help="a (partial) ROS 2 parameter file layered over config/default.yaml "
                                    "(as `launch --config`)")
    p.add_argument("--mode", choices=("orbital", "fixed"), default=None)
    p.add_argument("--duration", type=cli_number(Num(gt=0.0, max=3600.0), " (seconds)"), default=4.0,
                   help="simulated seconds (default 4)")
    p.add_argument("--radius-mm", type=cli_number(Num(gt=0.0, max=100.0), " (mm)"), default=3.0,
                   help="radius of the needle-tip circle, mm (default 3)")
    p.add_argument("--json", help="write the summary here")


def main(args) -> int:
    from orbital_manipulation.core.config import ConfigError
    from orbital_manipulation.core.controller import StartupError

    try:
        cell, params = load_cell(args.config)
        ctl = Controller(cell, params, mode=args.mode)
    except ConfigError as exc:
        print(f"error: bad configuration: {exc}", file=sys.stderr)
        return 2
    except StartupError as exc:
        print(f"error: start-up check failed: {exc}", file=sys.stderr)
        return 3
    start = cell.state(cell.q0).arms[0].t + cell.center
    target = circle(start - np.array([args.radius_mm * 1e-3, 0, 0]), args.radius_mm * 1e-3, args.duration)
    traj = simulate(ctl, target, args.duration)
    err = np.linalg.norm(traj.needle_tip[1:] - traj.target, axis=1)
    worst = traj.worst_margins()
    summary = {
        "mode": ctl.mode, "steps": len(traj.status), "failed_steps": traj.failures,
        "tracking_error_mm": {"median": 1e3 * float(np.median(err)), "max": 1e3 * float(err.max())},
        "max_eye_angle_deg": float(np.degrees(traj.eye_angle.max())),
        "worst_margin": {k: {"value": margin_unit(k)[0] * v, "unit": margin_unit(k)[1]} for k, v in worst.items()},
    }
    print(f"mode {ctl.mode}: {summary['steps']} steps, {traj.failures} held, "
          f"tracking error median {summary['tracking_error_mm']['median']:.3f} mm, "
          f"max eye angle {summary['max_eye_angle_deg']:.2f} deg")
    name, value = min(worst.items(), key=lambda kv: kv[1])
    print(f"tightest constraint: {name} margin {format_margin(name, value)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
    return 0 if min(worst.values()) >= -1e-6 else 1
