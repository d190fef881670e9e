"""`orbital_manipulation` command line: launch, simulate, study, report, replay, bag, bench, campaign,
fake-driver, hold, resume, mode, param.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``main(args)``
(or in an object of a module, ``module:object``, with the two), imported only when that
subcommand runs (so ``simulate`` never loads rclpy).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

SUBCOMMANDS = {
    "launch": ("orbital_manipulation.ros.launch.main",
               "start the full ROS 2 node graph (sim arms, scripted device, bag)"),
    "simulate": ("orbital_manipulation.tools.simulate_cli", "closed-loop kinematic simulation without ROS"),
    "study": ("orbital_manipulation.tools.studies.cli", "reproduce the paper's studies (manipulability, fov)"),
    "report": ("orbital_manipulation.tools.report", "plots and a summary from an experiment bag"),
    "bag": ("orbital_manipulation.tools.bag_info", "what a bag holds: bag info BAG (no ros2 CLI needed)"),
    "bench": ("orbital_manipulation.tools.bench.main", "benchmark the control step and the node graph"),
    "campaign": ("orbital_manipulation.tools.campaign", "randomized safety sessions at scale on Dask, with a report"),
    "replay": ("orbital_manipulation.tools.replay", "replay a bag's operator input under another configuration"),
    "fake-driver": ("orbital_manipulation.ros.drivers.fake_cli",
                    "a driver fake (ros2_control or sas) for one arm, for tests and a first try"),
    # what `ros2 service call` / `ros2 param` do, for a pip-only install (no `ros2` executable)
    "hold": ("orbital_manipulation.ros.clients:hold", "hold both arms still until resumed (/controller/hold)"),
    "resume": ("orbital_manipulation.ros.clients:resume", "release a hold (/controller/resume)"),
    "mode": ("orbital_manipulation.ros.clients:mode", "fixed RCMs or orbital manipulation (/controller/set_orbital)"),
    "param": ("orbital_manipulation.ros.clients:param", "get, set or describe a running node's parameter"),
}


def main(argv=None) -> int:
    # A surgical robot's DDS traffic stays on this machine unless the user opts in.
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = argparse.ArgumentParser(prog="orbital_manipulation", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    argv = sys.argv[1:] if argv is None else argv
    chosen = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    modules = {}
    for name, (spec, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module, _, attr = spec.partition(":")
            modules[name] = importlib.import_module(module)
            if attr:
                modules[name] = getattr(modules[name], attr)
            modules[name].add_arguments(p)
    args = parser.parse_args(argv)
    return int(modules[args.command].main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
