"""`orbital_manipulation launch`: run the whole ROS 2 node graph from one parameter file.

    orbital_manipulation launch [--mode orbital|fixed] [--pattern circle|raster|csv]
        [--csv FILE] [--config FILE] [--bag DIR] [--duration S]
        [--input scripted|topic|crtk|spacenav] [--device NS] [--rate-hz HZ]
        [--layout composed|distributed] [--connect-timeout S] [--quiet]
        [--arms sim|ros2_control|sas] [--fake-drivers]

Layouts (``--layout``; the processes are listed in ``ros/interfaces.py``, ``layout_nodes``):
``composed`` (default) runs the controller and both arm interfaces in one process, the control
host (``ros/control_host.py``: one loop thread reads both arm backends, steps and commands both
in the same cycle); ``distributed`` runs them as three processes in lockstep over topics (arms
driven from another machine, or an external arm speaking the same topics).

What it does, in order:

1. Layers the user's (partial) parameter file over config/default.yaml (``config.merge_files``),
   applies the command-line overrides, validates every node's parameters (an error names the
   key; nothing is started) and writes the merged file, which every node gets as
   ``--params-file`` and the recorder stores in the bag as ``params.yaml``.
2. Sets the safe ROS environment for the children: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
   unless the user set it, ``ROS_LOG_DIR`` if missing; the rest of the environment is passed
   through (the ROS wheels re-exec the interpreter with it).
3. Starts each process (the console scripts next to ``sys.executable``, or
   ``python -c 'from <module> import main; main()'``): the recorder first, then the control host
   (composed) or two ``arm_interface`` (namespaces /needle_arm, /light_guide_arm) and
   ``vfi_controller`` (distributed), ``eye_model``, ``haptic_bridge`` and ``touch_device`` (only with
   ``--input scripted``). Each node's output goes to ``<bag>/logs/<node>.log``; warnings and errors
   are echoed here. With an external device (``--input topic|crtk|spacenav``) nothing starts before
   the device's first sample (``inputs.wait_for_device``): the bag, ``--duration`` and the summary begin
   once it has spoken; none within ``--connect-timeout`` exits 1 naming the topic.
4. Waits until the graph is connected (a small rclpy node in this process: every node in the
   graph, first joint states of both arms, first controller command and status, first needle
   target, the recorder writing both arms' joint states and the commands: its readers can match
   seconds after the monitor's, and a short run then lost most of its record); on timeout it
   names what is missing.
5. Runs for ``--duration`` s or until Ctrl-C, with a progress line; a node that dies is named
   and the rest are stopped.
6. Stops every node (SIGINT; SIGTERM then SIGKILL after a timeout), the recorder last so that
   the bag is complete, then prints a summary computed from the recorded bag: duration,
   control rate achieved, worst margin per constraint (``bags.samples.check_bag``: the joint
   states replayed through an independent kinematic check), eye rotation range, tracking error,
   device-to-command latency, bag size.

Real arms (``--arms ros2_control|sas``: both arms' ``backend``, docs/notebook/drivers_measured.md): the arms
wait ``--connect-timeout`` s for their drivers' first state (0 = until Ctrl-C); ``--fake-drivers``
starts one ``fake-driver`` process per arm (ros/drivers/fake_cli.py) before the arms. A configured
joint missing from a driver's state ends the run with exit 2, no state within the timeout with
exit 1; both name the topic (the arm's error line is echoed).

Exit code: 0 all good; 1 a node died or failed to connect; 2 bad configuration (also a node that
exited 2: a driver that does not match the configuration); 4 a safety margin was crossed in the
recorded run.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import yaml

from orbital_manipulation.ros.launch.config import (
    NodeSpec,
    build_config,
    child_environment,
    driver_arms,
    fake_driver_commands,
    graph_nodes,
    hosted_bridge,
    node_command,
)
from orbital_manipulation.ros.launch.inputs import device_argument, device_input, wait_for_device, with_device
from orbital_manipulation.ros.launch.monitor import Monitor
from orbital_manipulation.ros.launch.processes import Child, stop_children
from orbital_manipulation.ros.launch.summary import launch_summary

EXIT_OK, EXIT_NODE, EXIT_CONFIG, EXIT_SAFETY = 0, 1, 2, 4
#: s for the processes to start and the graph to connect (plus --connect-timeout for real drivers)
GRAPH_CONNECT = 30.0


def add_arguments(parser) -> None:
    from orbital_manipulation.core.spec import Num, cli_number

    # numbers are checked by argparse (finite, in range): a bad value exits 2 before anything starts
    seconds0 = cli_number(Num(min=0.0, max=1e6), " (seconds; 0 = until Ctrl-C)")
    wait = cli_number(Num(min=0.0, max=3600.0), " (seconds; 0 = until Ctrl-C)")
    rate = cli_number(Num(gt=0.0, max=10000.0), " (Hz)")
    parser.add_argument("--mode", choices=("orbital", "fixed"), default=None,
                        help="controller mode (default: controller.mode of the configuration, orbital)")
    parser.add_argument("--pattern", choices=("circle", "raster", "csv"), default=None,
                        help="scripted device pattern (default: touch_device.pattern, circle)")
    parser.add_argument("--csv", metavar="FILE", default=None,
                        help="play device poses from a CSV file (t,x,y,z[,qx,qy,qz,qw][,clutch]; "
                             "implies --pattern csv)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="a (partial) ROS 2 parameter file layered over config/default.yaml")
    parser.add_argument("--bag", metavar="DIR", default=None,
                        help="bag folder to write (default: runs/<UTC date-time>); must not exist")
    parser.add_argument("--duration", type=seconds0, default=30.0, metavar="S",
                        help="seconds to run once the graph is connected (default 30; 0 = until Ctrl-C)")
    parser.add_argument("--input", choices=("scripted", "topic", "crtk", "spacenav"), default="scripted",
                        help="scripted: the scripted touch_device; topic: a device on /touch/*; crtk: a CRTK "
                             "device (sawSensablePhantom) under --device; spacenav: a SpaceMouse on /spacenav/joy, "
                             "rate control (docs/reference/drivers.md)")
    parser.add_argument("--device", type=device_argument, default="/arm", metavar="NS",
                        help="--input crtk: the device's namespace (default /arm: <NS>/measured_cp, "
                             "<NS>/button1 = clutch, <NS>/servo_cf)")
    parser.add_argument("--rate-hz", type=rate, default=None, metavar="HZ",
                        help="control rate (default: controller.rate_hz, 1000)")
    parser.add_argument("--layout", choices=("composed", "distributed"), default="composed",
                        help="composed (default): controller and both arm interfaces in one control host "
                             "process, one loop thread; distributed: three processes in lockstep over topics")
    parser.add_argument("--connect-timeout", type=wait, default=10.0, metavar="S",
                        help="seconds to wait for the first sample of the arms' drivers (--arms ros2_control|sas) "
                             "and the input device; past it the run ends with exit 1 naming the topic (default 10; "
                             f"0 = wait until Ctrl-C); the graph's own processes get at least {GRAPH_CONNECT:.0f} s")
    parser.add_argument("--arms", choices=("sim", "ros2_control", "sas"), default=None,
                        help="both arms' backend (default: arm_interface.backend of the configuration, sim); "
                             "ros2_control | sas: real arms behind their drivers (docs/reference/drivers.md)")
    parser.add_argument("--fake-drivers", action="store_true",
                        help="with --arms ros2_control|sas: also start a driver fake per arm (fake-driver)")
    parser.add_argument("--quiet", action="store_true", help="no progress line, no echoed node warnings")
    parser.add_argument("--view", action="store_true",
                        help="also start the browser view (viewer node; prints http://127.0.0.1:<viewer.port>)")

def connect_timeout(run) -> float:
    """s to wait for the graph: its processes' start (--connect-timeout, at least GRAPH_CONNECT), and
    with real arms their drivers' first state on top (0 = until Ctrl-C: the arms end the run
    themselves past theirs)."""
    wait = getattr(run.args, "connect_timeout", 10.0)
    if wait <= 0:
        return math.inf
    return max(GRAPH_CONNECT, wait) + (wait if driver_arms(run.data) else 0.0)


def default_bag() -> Path:
    return Path("runs") / datetime.now(timezone.utc).strftime("%Y%m%d_%H%M%S")


@dataclass
class Run:
    """One launch: what its steps share."""
    args: object
    bag: Path
    work: Path
    params_path: Path
    data: dict
    env: dict
    specs: list[NodeSpec] = field(default_factory=list)
    monitor: Monitor | None = None
    children: list[Child] = field(default_factory=list)
    died: list = field(default_factory=list)              # (child, exit code) of the nodes that died
    code: int = EXIT_OK
    interrupted: bool = False
    started: float | None = None                          # monotonic time the graph connected
    window: list = field(default_factory=lambda: [None, None])  # wall clock (ns) measured: the bench's window
    t_start: float = 0.0
    wall: float = 0.0
    cpu: dict = field(default_factory=dict)
    cpu_wall: float = 0.0
    load: float = math.nan

    @property
    def layout(self) -> str:
        return getattr(self.args, "layout", "composed")

    @property
    def shared(self) -> dict:
        return self.data["/**"]["ros__parameters"]["controller"]

    @property
    def logs(self) -> Path:
        return self.work / "logs"

    def check_children(self) -> list:
        for c in self.children:
            rc = c.poll()
            if rc is not None and c not in [d for d, _ in self.died]:
                self.died.append((c, rc))
        return self.died


def prepare(args) -> Run | int:
    """The bag folder (must not exist), the merged parameter file written for every node, and the
    children's environment; an exit code instead when the configuration is refused."""
    from orbital_manipulation.core.spec import ConfigError

    bag = Path(args.bag) if args.bag else default_bag()
    bag = bag.resolve()
    if bag.exists():
        print(f"error: bag folder {bag} exists; choose another --bag", file=sys.stderr)
        return EXIT_CONFIG
    bag.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="om_launch_"))
    params_path = work / "params.yaml"
    try:
        data = build_config(args, bag, params_path)
    except ConfigError as exc:
        print(f"error: bad configuration: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    params_path.write_text("# merged by `orbital_manipulation launch` (config/default.yaml"
                           + (f" + {args.config}" if args.config else "") + " + command line)\n"
                           + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    env = child_environment(work)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_LOG_DIR", env["ROS_LOG_DIR"])
    return Run(args, bag, work, params_path, data, env)


def announce(run: Run) -> None:
    args, data = run.args, run.data
    run.specs = with_device(graph_nodes(args.input, run.layout, getattr(args, "view", False), hosted_bridge(data)),
                            device_input(args))
    print(f"orbital_manipulation launch: {run.layout} layout, mode {run.shared['mode']}, "
          f"{run.shared['rate_hz']:.0f} Hz, input {args.input}"
          + (f" (pattern {data['/**/touch_device']['ros__parameters']['pattern']})" if args.input == "scripted" else "")
          + "".join(f", {arm} {kind}" for arm, kind in driver_arms(data).items())
          + (" (fake drivers)" if getattr(args, "fake_drivers", False) else "")
          + f", bag {run.bag}", flush=True)


def start_children(run: Run) -> None:
    """The recorder first, and the rest only once it subscribes to the joint states: the bag then
    holds the configuration the controller registers at (its first joint states)."""
    args = run.args

    def start(spec):
        run.children.append(Child(spec, node_command(spec, str(run.params_path)), run.env,
                                  run.logs / (spec.label.replace("/", "_") + ".log"), echo=not args.quiet))

    start(run.specs[0])
    deadline = time.monotonic() + connect_timeout(run)
    while not run.monitor.recorder_ready() and time.monotonic() < deadline and run.children[0].poll() is None:
        run.monitor.spin(0.1)
    if getattr(args, "fake_drivers", False):
        for arm, cmd in fake_driver_commands(run.data, str(run.params_path)):
            spec = NodeSpec(f"{arm}/fake_driver", "fake-driver", "fake_driver", f"/{arm}")
            run.children.append(Child(spec, cmd, run.env, run.logs / f"{arm}_fake_driver.log", echo=not args.quiet))
    for spec in run.specs[1:]:
        start(spec)


def wait_connected(run: Run) -> bool:
    """Until the graph is connected (True), a node died or the connect timeout passed (which
    sets EXIT_NODE and names what is missing)."""
    args, monitor = run.args, run.monitor
    t0 = time.monotonic()
    timeout = connect_timeout(run)
    while True:
        monitor.spin(0.1)
        if run.check_children():
            break
        missing = monitor.missing(run.specs)
        if not missing:
            break
        if time.monotonic() - t0 > timeout:
            print(f"error: the graph did not connect within {timeout:.0f} s:", file=sys.stderr)
            for m in missing:
                print(f"  missing: {m}", file=sys.stderr)
            run.code = EXIT_NODE
            break
    if run.died or run.code != EXIT_OK:
        return False
    print(f"graph connected in {time.monotonic() - t0:.1f} s; running "
          + (f"{args.duration:.0f} s" if args.duration > 0 else "until Ctrl-C"), flush=True)
    return True


def run_for_duration(run: Run) -> None:
    """``--duration`` s (0: until Ctrl-C) or until a node dies, with the progress line."""
    args, monitor = run.args, run.monitor
    tty = sys.stdout.isatty() and not args.quiet
    run.started = time.monotonic()
    run.window[0] = time.time_ns()
    monitor.measuring = True
    last_print = 0.0
    while args.duration <= 0 or time.monotonic() - run.started < args.duration:
        monitor.spin(0.1)
        if run.check_children():
            break
        now = time.monotonic()
        if not args.quiet and (now - last_print >= (0.5 if tty else 5.0)):
            last_print = now
            el = now - run.started
            head = f"t {el:5.1f}" + (f"/{args.duration:.0f} s" if args.duration > 0 else " s")
            line = f"{head}  {monitor.progress()}"
            if tty:
                sys.stdout.write("\r\033[K" + line)
                sys.stdout.flush()
            else:
                print(line, flush=True)
    if tty:
        print()


def stop(run: Run, old_int, old_term) -> None:
    """The run's CPU and load figures, the dead nodes named, every node stopped (the recorder
    last), the signal handlers restored and the node logs copied into the bag."""
    import rclpy

    run.window[1] = time.time_ns()
    run.wall = time.monotonic() - run.started if run.started else 0.0
    run.monitor.measuring = False
    run.cpu = {c.spec.label: c.cpu_seconds() for c in run.children}
    run.cpu_wall = time.monotonic() - run.t_start
    try:
        run.load = os.getloadavg()[0]
    except OSError:
        run.load = math.nan
    for c, rc in run.died:
        print(f"error: node {c.spec.label} exited with code {rc}; last output:", file=sys.stderr)
        for line in c.tail[-8:]:
            print(f"    {line}", file=sys.stderr)
    if run.died:
        # a node that refused its configuration (a driver that does not match it: exit 2) is one
        run.code = EXIT_CONFIG if any(rc == EXIT_CONFIG for _, rc in run.died) else EXIT_NODE
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # a second Ctrl-C must not orphan the nodes
    codes = stop_children(run.children)
    signal.signal(signal.SIGINT, old_int)
    signal.signal(signal.SIGTERM, old_term)
    run.monitor.close()
    rclpy.try_shutdown()
    dead = [c.spec.label for c, _ in run.died]
    bad_exit = {k: v for k, v in codes.items() if v not in (0, None) and k not in dead}
    for label, rc in bad_exit.items():
        if rc not in (-signal.SIGINT, 130):
            print(f"warning: node {label} exited with code {rc} on shutdown", file=sys.stderr)
    if run.bag.exists():
        shutil.copytree(run.logs, run.bag / "logs", dirs_exist_ok=True)
    else:
        print(f"node logs: {run.logs}", file=sys.stderr)


def summarise(run: Run) -> int:
    """The summary from the recorded bag (printed and written as ``<bag>/summary.json``) and the
    exit code."""
    code, bag = run.code, run.bag
    if run.started is None and code == EXIT_OK and not run.interrupted:
        code = EXIT_NODE
    if not (bag / "metadata.yaml").is_file():
        print(f"error: no complete bag at {bag} (metadata.yaml missing)", file=sys.stderr)
        return code or EXIT_NODE
    summary, text, data = launch_summary(run, code)
    (bag / "summary.json").write_text(json.dumps(data, indent=1, default=str))
    print("\n".join(text), flush=True)
    if code == EXIT_OK and not summary.safe:
        code = EXIT_SAFETY
    print("result: " + {EXIT_OK: "ok", EXIT_NODE: "a node died or did not connect",
                        EXIT_SAFETY: "SAFETY MARGIN CROSSED"}.get(code, str(code)), flush=True)
    return code


def main(args) -> int:
    run = prepare(args)
    if isinstance(run, int):
        return run

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    announce(run)

    signalled = []

    def on_signal(signum, frame):
        signalled.append(signum)
        raise KeyboardInterrupt

    # SIGINT (Ctrl-C) and SIGTERM stop the run; also when started in the background by a
    # non-interactive shell, which would leave SIGINT ignored.
    old_int = signal.signal(signal.SIGINT, on_signal)
    old_term = signal.signal(signal.SIGTERM, on_signal)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    run.monitor = Monitor(run.args.input, device_input(run.args))
    run.logs.mkdir()
    run.t_start = time.monotonic()
    try:
        if wait_for_device(run.monitor, device_input(run.args), run.args.connect_timeout):
            start_children(run)
            if wait_connected(run):
                run_for_duration(run)
    except (KeyboardInterrupt, RuntimeError):
        # a signal inside rclpy's C++ message conversion surfaces as a RuntimeError: a stop too
        if not signalled:
            raise
        run.interrupted = True
        print("\ninterrupted: stopping the graph", flush=True)
    finally:
        stop(run, old_int, old_term)
    if not run.children:               # the device never spoke: nothing ran, no bag
        return EXIT_NODE
    return summarise(run)
