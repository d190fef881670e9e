"""`orbital_manipulation simulate`: the closed-loop core on the embedded default, without ROS.

Without ``--seed``: the needle tip follows a horizontal circle. With ``--seed S``: the
randomized operator session S of a campaign (``devices.sessions``; replays one campaign row
exactly: give the campaign's ``--mode``, ``--duration`` and ``--config``), judged by the
independent safety check. ``--bag DIR`` writes the run as a rosbag2 bag of the node graph's
topics (``tools.sim_bag``) that ``orbital_manipulation report DIR`` and ``check_bag`` read.
Exit status: 0 no constraint crossed, 1 one was, 2 bad arguments or configuration.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.units import format_margin, margin_unit
from orbital_manipulation.tools.arguments import non_negative_int


def add_arguments(p):
    from orbital_manipulation.core.spec import Num, cli_number

    p.add_argument("--config", help="a (partial) ROS 2 parameter file layered over config/default.yaml "
                                    "(as `launch --config`)")
    p.add_argument("--mode", choices=("orbital", "fixed"), default=None,
                   help="(starting) mode (default: controller.mode of the configuration)")
    p.add_argument("--duration", type=cli_number(Num(gt=0.0, max=3600.0), " (seconds)"), default=None,
                   help="simulated seconds (default 4; with --seed the campaign's default, 2)")
    p.add_argument("--radius-mm", type=cli_number(Num(gt=0.0, max=100.0), " (mm)"), default=3.0,
                   help="radius of the needle-tip circle, mm (default 3)")
    p.add_argument("--seed", type=non_negative_int, default=None,
                   help="replay the randomized operator session of this campaign seed instead of the circle")
    p.add_argument("--bag", metavar="DIR", help="write the run as a rosbag2 bag here (must not exist)")
    p.add_argument("--json", help="write the summary here")


def main(args) -> int:
    from pathlib import Path

    from orbital_manipulation.core.spec import ConfigError

    if args.bag and Path(args.bag).exists():
        print(f"simulate: --bag {args.bag} exists (a bag is never overwritten); choose another folder",
              file=sys.stderr)
        return 2
    try:
        cell, params = load_cell(args.config)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"error: bad configuration: {exc}", file=sys.stderr)
        return 2
    if args.seed is not None:
        return _session(args, cell, params)
    from orbital_manipulation.core.controller import Controller, StartupError
    from orbital_manipulation.core.simulation import circle, simulate

    duration = 4.0 if args.duration is None else args.duration
    try:
        ctl = Controller(cell, params, mode=args.mode)
    except StartupError as exc:
        print(f"error: start-up check failed: {exc}", file=sys.stderr)
        return 3
    start = cell.state(cell.q0).arms[0].t + cell.center
    target = circle(start - np.array([args.radius_mm * 1e-3, 0, 0]), args.radius_mm * 1e-3, duration)
    traj = simulate(ctl, target, duration)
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
    if args.bag:
        from orbital_manipulation.tools.sim_bag import session_parameter_text, write_run_bag

        steps = len(traj.status)
        qdot = np.diff(traj.q, axis=0) / ctl.period
        margins = [{k: float(v[i]) for k, v in traj.margins.items()} for i in range(steps)]
        write_run_bag(args.bag, cell, ctl, session_parameter_text(_text(args.config), ctl.mode,
                                                                   params["light_guide_task"]),
                      traj.q, qdot, traj.mode, traj.status, traj.target, margins, [(0, ctl.mode)])
        print(f"wrote bag {args.bag}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
    return 0 if min(worst.values()) >= -1e-6 else 1


def _text(path):
    if path is None:
        return None
    with open(path) as f:
        return f.read()


def _session(args, cell, params) -> int:
    """Replay one campaign session (``--seed``), check it independently, optionally bag it."""
    from orbital_manipulation.core.qp_solver import import_proxsuite
    from orbital_manipulation.tools.campaign import REPRODUCIBLE_BUILD

    try:        # the campaign's ProxSuite build: the same numbers as its row, to the last bit
        import_proxsuite(REPRODUCIBLE_BUILD)
    except RuntimeError as exc:
        print(f"simulate: warning: {exc}; the replay may differ from the campaign row by round-off", file=sys.stderr)
    from orbital_manipulation.core.controller import Controller
    from orbital_manipulation.devices import sessions

    duration = sessions.DEFAULT_DURATION if args.duration is None else args.duration
    session = sessions.random_session(args.seed, args.mode or params["mode"], duration)
    run = sessions.run_session(session, cell, params)
    report = sessions.check_run(run, cell, params)
    worst = sessions.worst_by_constraint(report)
    print(f"session seed {session.seed}, mode {session.mode}, {duration:g} s: {len(session.segments)} segments, "
          f"switch {'none' if session.switch_at is None else f'at {session.switch_at:.3f} s'}, light guide "
          f"{session.light_guide_task}; {run.steps} steps, {run.held_steps} held")
    print(report.summary())
    if args.bag:
        from orbital_manipulation.tools.sim_bag import session_parameter_text, write_run_bag

        regs = [(0, session.mode)]
        if run.switch_step is not None:
            regs.append((run.switch_step, run.modes[run.switch_step]))
        ctl = Controller(cell, sessions.session_params(params, session), mode=session.mode)
        write_run_bag(args.bag, cell, ctl, session_parameter_text(_text(args.config), session.mode,
                                                                   session.light_guide_task),
                      run.q, run.qdot, run.modes, run.status, run.targets, run.margins, regs,
                      device=run.device, clutch=run.clutch)
        print(f"wrote bag {args.bag} (orbital_manipulation report {args.bag} --out DIR)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"session": session.to_dict(), "steps": run.steps, "held_steps": run.held_steps,
                       "violations": [vars(v) for v in report.violations], "worst": worst}, f, indent=2)
    return 0 if report.ok else 1
