"""`orbital_manipulation study {manipulability, fov}`: the paper's section VI studies."""

from __future__ import annotations

from orbital_manipulation.tools import distributed


def add_arguments(p):
    from orbital_manipulation.core.spec import Num, cli_number

    count = cli_number(Num(integer=True, min=1, max=100000))
    seconds = cli_number(Num(gt=0.0, max=3600.0), " (seconds)")
    mm = cli_number(Num(gt=0.0, max=100.0), " (mm)")
    mm_s = cli_number(Num(gt=0.0, max=1000.0), " (mm/s)")
    sub = p.add_subparsers(dest="study", metavar="STUDY")
    sub.required = True
    m = sub.add_parser("manipulability", help="paper Fig. 7: Yoshikawa's measure at the 149 fundus targets")
    m.add_argument("--out", required=True, help="output folder (manipulability.csv/.json/.png)")
    m.add_argument("--config", help="a (partial) ROS 2 parameter file layered over config/default.yaml")
    g = m.add_mutually_exclusive_group()
    g.add_argument("--targets", type=count, help="run only N targets spread over the disc (default: all 149)")
    g.add_argument("--quick", action="store_true", help="7 targets spread over the disc")
    m.add_argument("--max-time", type=seconds, default=10.0,
                   help="simulated seconds per positioning at most (default 10)")
    m.add_argument("--approach", choices=("path", "step"), default="path",
                   help="path: the commanded tip moves along the straight line to the target at --speed-mm-s "
                        "(default); step: the target is commanded at once")
    m.add_argument("--speed-mm-s", type=mm_s, default=5.0, help="approach speed along the path (default 5 mm/s)")
    m.add_argument("--stall-window", type=seconds, default=1.0,
                   help="s: a run whose error improved by less than 2 um over this window after the path "
                        "ended stops as stalled (default 1 s)")
    m.add_argument("--reached-tol-mm", type=mm, default=0.1, help="tip error counted as reached (default 0.1 mm)")
    m.add_argument("--stop-tol-mm", type=mm, default=0.05,
                   help="a run ends when the tip is this close to its target (default 0.05 mm, half the reached "
                        "tolerance: the last part of an approach to the retina closes at most exponentially)")
    distributed.add_arguments(m, "one per core; 1: in this process")
    f = sub.add_parser("fov", help="paper Fig. 8: fundus area seen through the pupil, fixed vs orbital")
    f.add_argument("--out", required=True, help="output folder (fov.json, fov.png)")
    f.add_argument("--config", help="a (partial) ROS 2 parameter file layered over config/default.yaml")
    f.add_argument("--bag", help="score a recorded experiment bag instead of the scripted simulation")
    f.add_argument("--quick", action="store_true", help="a short raster and a coarser grid")
    f.add_argument("--grid-mm", type=mm, default=None, help="fundus grid spacing (default 0.1 mm, quick 0.2)")
    f.add_argument("--speed-mm-s", type=mm_s, default=5.0, help="scripted tip speed (default 5 mm/s)")
    f.add_argument("--raster-half-mm", type=mm, default=None, help="raster half-width (default 5 mm, quick 3)")
    f.add_argument("--line-spacing-mm", type=mm, default=None, help="raster line spacing (default 2.5 mm, quick 3)")
    distributed.add_arguments(f, "one per core, at most 2 (one per mode); 1: in this process")


def main(args) -> int:
    try:
        distributed.check_arguments(args)
    except ValueError as exc:
        print(f"study: {exc}")
        return 2
    try:
        if args.study == "manipulability":
            from orbital_manipulation.tools.studies import manipulability_cli

            return manipulability_cli.main(args)
        from orbital_manipulation.tools.studies import field_of_view

        return field_of_view.main(args)
    except ConnectionError as exc:       # --scheduler unreachable
        print(f"study: {exc}")
        return 2
