"""`orbital_manipulation launch`: run the whole ROS 2 node graph from one parameter file.

    orbital_manipulation launch [--mode orbital|fixed] [--pattern circle|raster|csv]
        [--csv FILE] [--config FILE] [--bag DIR] [--duration S] [--input scripted|topic]
        [--rate-hz HZ] [--layout composed|distributed] [--connect-timeout S] [--quiet]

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
   ``vfi_controller`` (distributed), ``eye_model``, ``haptic_bridge`` and ``touch_device`` (not with ``--input topic``: then it
   waits for a real device on /touch/measured_cp). Each node's output goes to
   ``<bag>/logs/<node>.log``; warnings and errors are echoed here.
4. Waits until the graph is connected (a small rclpy node in this process: every node in the
   graph, first joint states of both arms, first controller command and status, first needle
   target, the recorder subscribed); on timeout it names what is missing.
5. Runs for ``--duration`` s or until Ctrl-C, with a progress line; a node that dies is named
   and the rest are stopped.
6. Stops every node (SIGINT; SIGTERM then SIGKILL after a timeout), the recorder last so that
   the bag is complete, then prints a summary computed from the recorded bag: duration,
   control rate achieved, worst margin per constraint (``ros.bag.check_bag``: the joint
   states replayed through an independent kinematic check), eye rotation range, tracking error,
   device-to-command latency, bag size.

Exit code: 0 all good; 1 a node died or failed to connect; 2 bad configuration; 4 a safety
margin was crossed in the recorded run.
"""

from __future__ import annotations

import collections
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import yaml

from orbital_manipulation.core.units import format_margin
from orbital_manipulation.ros.interfaces import BRIDGE_INPUT_NAME, BRIDGE_INPUT_NAMESPACE, absolute

EXIT_OK, EXIT_NODE, EXIT_CONFIG, EXIT_SAFETY = 0, 1, 2, 4


@dataclass
class NodeSpec:
    label: str            # what the user reads (needle_arm/arm_interface)
    executable: str       # console script / node module name
    name: str             # ROS node name (schema key)
    namespace: str = ""
    hosted: tuple = ()    # the rclpy nodes a composed process holds (interfaces.NodeEntry)

    def ros_args(self, params_file: str) -> list[str]:
        args = ["--ros-args", "--params-file", params_file]
        if self.namespace:
            args += ["-r", f"__ns:={self.namespace}"]
        return args


def graph_nodes(input_mode: str = "scripted", layout: str = "composed", view: bool = False,
                hosted_bridge: bool = True) -> list[NodeSpec]:
    """The processes in start order (the recorder first, so it records from the start); ``view``
    adds the browser view (the viewer node, last); ``hosted_bridge``: the control host holds the
    haptic bridge (composed layout)."""
    from orbital_manipulation.ros.interfaces import layout_nodes

    return [NodeSpec(p.label, p.executable, p.name, p.namespace, hosted)
            for p, hosted in layout_nodes(layout, input_mode, view, hosted_bridge)]


def hosted_bridge(data: dict) -> bool:
    """``control_host.hosted_bridge`` of a merged parameter file (the schema's default: True)."""
    from orbital_manipulation.core.config import node_parameters
    from orbital_manipulation.ros.interfaces import HOST

    return bool(node_parameters(data, HOST, "").get("hosted_bridge", True))


def node_specs(specs: list[NodeSpec]) -> list[NodeSpec]:
    """Every rclpy node of the processes (a composed host's own node and the nodes it holds)."""
    out = []
    for s in specs:
        out.append(s)
        out += [NodeSpec(n.label, n.executable, n.name, n.namespace) for n in s.hosted]
    return out


def add_arguments(parser) -> None:
    from orbital_manipulation.core.config import Num, cli_number

    # numbers are checked by argparse (finite, in range): a bad value exits 2 before anything starts
    seconds0 = cli_number(Num(min=0.0, max=1e6), " (seconds; 0 = until Ctrl-C)")
    seconds = cli_number(Num(gt=0.0, max=3600.0), " (seconds)")
    rate = cli_number(Num(gt=0.0, max=10000.0), " (Hz)")
    parser.add_argument("--mode", choices=("orbital", "fixed"), default=None,
                        help="controller mode (default: controller.mode of the configuration, orbital)")
    parser.add_argument("--pattern", choices=("circle", "raster", "csv"), default=None,
                        help="scripted device pattern (default: touch_device.pattern, circle)")
    parser.add_argument("--csv", metavar="FILE", default=None,
                        help="play device poses from a CSV file (t,x,y,z[,qx,qy,qz,qw][,clutch]; implies --pattern csv)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="a (partial) ROS 2 parameter file layered over config/default.yaml")
    parser.add_argument("--bag", metavar="DIR", default=None,
                        help="bag folder to write (default: runs/<UTC date-time>); must not exist")
    parser.add_argument("--duration", type=seconds0, default=30.0, metavar="S",
                        help="seconds to run once the graph is connected (default 30; 0 = until Ctrl-C)")
    parser.add_argument("--input", choices=("scripted", "topic"), default="scripted",
                        help="scripted: the scripted touch_device; topic: wait for a real device on /touch/*")
    parser.add_argument("--rate-hz", type=rate, default=None, metavar="HZ",
                        help="control rate (default: controller.rate_hz, 1000)")
    parser.add_argument("--layout", choices=("composed", "distributed"), default="composed",
                        help="composed (default): controller and both arm interfaces in one control host "
                             "process, one loop thread; distributed: three processes in lockstep over topics")
    parser.add_argument("--connect-timeout", type=seconds, default=30.0, metavar="S",
                        help="seconds to wait for the graph to connect (default 30)")
    parser.add_argument("--quiet", action="store_true", help="no progress line, no echoed node warnings")
    parser.add_argument("--view", action="store_true",
                        help="also start the browser view (viewer node; prints http://127.0.0.1:<viewer.port>)")


# ------------------------------------------------------------------ configuration
def build_config(args, bag: Path, params_path: Path) -> dict:
    """Merged parameter data with the command-line overrides; validated per node."""
    from orbital_manipulation.core.config import ConfigError, deep_merge, merge_files, node_parameters, validate_node
    from orbital_manipulation.ros.node_config import NODE_SCHEMAS, check_vfi_controller

    data = merge_files(args.config)
    over = {"/**": {"ros__parameters": {"controller": {}}}}
    if args.mode:
        over["/**"]["ros__parameters"]["controller"]["mode"] = args.mode
    if args.rate_hz is not None:
        over["/**"]["ros__parameters"]["controller"]["rate_hz"] = float(args.rate_hz)
    # the scripted device's clock starts once the recorder and the bridge listen: the bag holds the
    # pattern from t = 0, and the bridge sees the first clutch engage
    bridge_input = BRIDGE_INPUT_NAME if getattr(args, "layout", "composed") == "composed" and hosted_bridge(data) \
        else "haptic_bridge"
    over["/**/touch_device"] = {"ros__parameters": {"wait_for": {
        "measured_cp": ["recorder", bridge_input], "buttons": ["recorder", "haptic_bridge"]}}}
    if args.pattern or args.csv:
        over["/**/touch_device"]["ros__parameters"]["pattern"] = "csv" if args.csv else args.pattern
    if args.csv:
        over["/**/touch_device"]["ros__parameters"]["csv"] = {"file": str(Path(args.csv).resolve())}
    over["/**/recorder"] = {"ros__parameters": {"bag_path": str(bag), "config_path": str(params_path)}}
    data = deep_merge(data, over)
    check_shared_section(data)
    for spec in node_specs(graph_nodes(args.input, getattr(args, "layout", "composed"), getattr(args, "view", False),
                                       hosted_bridge(data))):
        if spec.name not in NODE_SCHEMAS:
            continue
        try:
            p = validate_node(node_parameters(data, spec.name, spec.namespace), NODE_SCHEMAS[spec.name])
            if spec.name == "vfi_controller":
                check_vfi_controller(p)
            if spec.name == "touch_device":
                from orbital_manipulation.devices.patterns import PatternError, make_pattern

                try:
                    make_pattern(p["pattern"], p)
                except PatternError as exc:
                    raise ConfigError(exc.key, str(exc).split(": ", 1)[1]) from exc
        except ConfigError as exc:
            raise ConfigError(exc.key, f"{str(exc).split(': ', 1)[1]} (node {spec.label})") from exc
    return data


def check_shared_section(data: dict) -> None:
    """The ``/**`` section holds the keys every node shares (``cell``, ``controller``): an unknown
    key there is named as a shared key, with the closest valid one, and, when it is a node's
    own key, the section it belongs in (``/**/<node>``)."""
    from orbital_manipulation.core.config import SHARED, ConfigError, node_parameters, schema_keys, suggestion, validate
    from orbital_manipulation.ros.node_config import NODE_SCHEMAS

    shared = node_parameters(data, None)
    try:
        validate(shared, SHARED)
    except ConfigError as exc:
        reason = str(exc).split(": ", 1)[1]
        if reason.startswith("unknown parameter"):
            owners = [n for n, schema in NODE_SCHEMAS.items() if exc.key in schema_keys(schema)]
            if owners:
                reason = (f"unknown shared key: '{exc.key}' is a parameter of node(s) {owners}, "
                          f"not shared; put it in the section of the node it is meant for ('/**/{owners[0]}')")
            else:
                reason = "unknown shared key" + (suggestion(exc.key, SHARED) or reason[len("unknown parameter"):])
        raise ConfigError(exc.key, f"{reason} (section '/**', shared by every node)") from exc


def child_environment(log_dir: Path) -> dict:
    env = os.environ.copy()
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_LOG_DIR", str(log_dir / "ros"))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def node_command(spec: NodeSpec, params_file: str) -> list[str]:
    from orbital_manipulation.ros.interfaces import HOST

    script = Path(sys.executable).parent / spec.executable
    if script.is_file() and os.access(script, os.X_OK):
        cmd = [str(script)]
    else:
        module = "orbital_manipulation.ros." + (HOST if spec.executable == HOST else f"nodes.{spec.executable}")
        cmd = [sys.executable, "-c", f"import sys; from {module} import main; sys.exit(main())", spec.executable]
    return cmd + spec.ros_args(params_file)


def tracking_errors(target_stamps, target_positions, tip_stamps, tip_positions) -> np.ndarray:
    """|tip - target| (m) of each measured tip against the latest target stamped at or before it
    (header stamps, ns; the target in force when the tip was measured), for the tips that have one:
    the bag summary's tracking error and the launcher's live tip error."""
    ts = np.asarray(target_stamps, dtype=np.int64)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    targets = np.asarray(target_positions, float).reshape(-1, 3)[order]
    k = np.searchsorted(ts, np.asarray(tip_stamps, dtype=np.int64), side="right") - 1
    ok = k >= 0
    tips = np.asarray(tip_positions, float).reshape(-1, 3)
    return np.linalg.norm(tips[ok] - targets[k[ok]], axis=1)


# ------------------------------------------------------------------ child processes
class Child:
    """One node process; its merged stdout/stderr goes to a log file and WARN/ERROR lines to us."""

    def __init__(self, spec: NodeSpec, cmd, env, log_path: Path, echo: bool):
        self.spec = spec
        self.log_path = log_path
        self.log = log_path.open("w")
        self.tail: list[str] = []
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True, bufsize=1,
                                     start_new_session=True)   # Ctrl-C reaches only the launcher
        self.echo = echo
        self.stopping = False
        self.thread = threading.Thread(target=self._pump, daemon=True)
        self.thread.start()

    def _pump(self):
        for line in self.proc.stdout:
            self.log.write(line)
            self.tail = (self.tail + [line.rstrip()])[-20:]
            if line.startswith("viewer: open "):       # the browser view's URL (launch --view)
                sys.stdout.write(f"\r\033[K{line.strip()}\n")
                sys.stdout.flush()
            elif self.echo and not self.stopping and ("[ERROR]" in line or "[WARN]" in line or "Traceback" in line):
                sys.stderr.write(f"\r\033[K[{self.spec.label}] {line.strip()}\n")
        self.log.flush()

    def poll(self):
        return self.proc.poll()

    def cpu_seconds(self) -> float | None:
        """User + system CPU time of the node so far (Linux /proc), None if unknown."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return None

    def signal(self, sig):
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout):
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def close(self):
        self.thread.join(timeout=2.0)
        try:
            self.log.close()
        except Exception:
            pass


def stop_children(children: list[Child], timeout: float = 8.0) -> dict:
    """SIGINT, then SIGTERM, then SIGKILL; every node before the recorder. Returns {label: code}."""
    codes = {}
    groups = [[c for c in children if c.spec.name != "recorder"], [c for c in children if c.spec.name == "recorder"]]
    for c in children:
        c.stopping = True                 # shutdown tracebacks of half-started nodes are noise
    for group in groups:
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            alive = [c for c in group if c.poll() is None]
            if not alive:
                break
            for c in alive:
                c.signal(sig)
            deadline = time.monotonic() + wait
            for c in alive:
                c.wait(max(0.0, deadline - time.monotonic()))
            if sig != signal.SIGINT:
                for c in alive:
                    if c.poll() is not None:
                        print(f"  {c.spec.label} needed {signal.Signals(sig).name}", file=sys.stderr)
        for c in group:
            codes[c.spec.label] = c.poll()
            c.close()
    return codes


# ------------------------------------------------------------------ the monitor node
#: the control-rate streams the monitor takes only the first message of, and that the recorder
#: must subscribe before the other nodes start
FIRST_ONLY = (absolute("/needle_arm/measured_js"), absolute("/light_guide_arm/measured_js"),
              absolute("/needle_arm/servo_jp"))


class Monitor:
    """A small rclpy node in the launcher: connection conditions and live progress."""

    def __init__(self, input_mode: str):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        from orbital_manipulation.ros.bag import stamp_ns
        from orbital_manipulation.ros.msgs import LATCHED, STREAM_SUB

        self.rclpy = rclpy
        self.node = rclpy.create_node("om_launcher")
        self.count = {}
        self.last = {}
        self.input_mode = input_mode
        self._once = {}
        self._done = []

        def counter(topic, keep=False, once=False):
            def cb(msg):
                self.count[topic] = self.count.get(topic, 0) + 1
                if keep:
                    self.last[topic] = msg
                if once and topic in self._once:      # only the first message matters: stop
                    self._done.append(self._once.pop(topic))
            return cb

        def sub(msgtype, topic, qos=STREAM_SUB, keep=False, once=False, raw=False):
            s = self.node.create_subscription(msgtype, topic, counter(topic, keep, once), qos, raw=raw)
            if once:
                self._once[topic] = s

        # high-rate streams: only their first message (the monitor must not load the machine)
        for topic in FIRST_ONLY:
            sub(JointState, topic, once=True, raw=True)
        # live latency: device sample stamp -> its servo_cp arriving here (the bridge stamps
        # servo_cp with the device sample's stamp); the controller uses it at its next tick
        self.touch_stamps = collections.deque(maxlen=4000)
        self.touch_set = set()
        self.latency_ns: list[int] = []

        def on_touch(msg):
            st = stamp_ns(msg.header.stamp)
            if len(self.touch_stamps) == self.touch_stamps.maxlen:
                self.touch_set.discard(self.touch_stamps[0])
            self.touch_stamps.append(st)
            self.touch_set.add(st)
            self.count["/touch/measured_cp"] = self.count.get("/touch/measured_cp", 0) + 1

        def on_target(msg):
            now = self.node.get_clock().now().nanoseconds
            st = stamp_ns(msg.header.stamp)
            if st in self.touch_set and self.measuring:
                self.latency_ns.append(now - st)
            self.count["/needle_arm/servo_cp"] = self.count.get("/needle_arm/servo_cp", 0) + 1
            self.last["/needle_arm/servo_cp"] = msg
            p = msg.pose.position
            self.targets.append((st, (p.x, p.y, p.z)))

        self.measuring = False
        # the recent targets (stamp, position): the live tip error pairs the newest tip with the
        # target in force at its stamp, not with the newest target (10 s of them at 100 Hz)
        self.targets = collections.deque(maxlen=1000)
        self.node.create_subscription(PoseStamped, absolute("/touch/measured_cp"), on_touch, STREAM_SUB)
        self.node.create_subscription(PoseStamped, absolute("/needle_arm/servo_cp"), on_target, STREAM_SUB)
        sub(PoseStamped, absolute("/needle_arm/measured_cp"), keep=True)
        sub(PoseStamped, absolute("/eye/measured_cp"), keep=True)
        sub(String, absolute("/controller/status"), keep=True)
        sub(String, absolute("/haptic/status"), LATCHED, keep=True)
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)

    def spin(self, seconds: float):
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            self.executor.spin_once(timeout_sec=min(left, 0.05))
            while self._done:
                self.node.destroy_subscription(self._done.pop())

    def missing(self, specs: list[NodeSpec]) -> list[str]:
        """What the connected graph still lacks, each naming the node responsible."""
        out = []
        present = {(ns.rstrip("/") or "") + "/" + n for n, ns in self.node.get_node_names_and_namespaces()}
        for s in node_specs(specs):
            full = (s.namespace or "") + "/" + s.name
            if full not in present:
                out.append(f"{s.label}: not in the ROS graph")
        firsts = {
            "/needle_arm/measured_js": "needle_arm/arm_interface: no /needle_arm/measured_js",
            "/light_guide_arm/measured_js": "light_guide_arm/arm_interface: no /light_guide_arm/measured_js",
            "/needle_arm/servo_jp": "vfi_controller: no /needle_arm/servo_jp",
            "/controller/status": "vfi_controller: no /controller/status",
            "/needle_arm/servo_cp": "haptic_bridge: no /needle_arm/servo_cp (needs /needle_arm/measured_cp)",
            "/eye/measured_cp": "eye_model: no /eye/measured_cp",
        }
        if self.input_mode == "scripted":
            firsts["/touch/measured_cp"] = "touch_device: no /touch/measured_cp"
        for topic, text in firsts.items():
            if not self.count.get(topic):
                out.append(text)
        subs = {i.node_name for i in self.node.get_subscriptions_info_by_topic("/needle_arm/servo_jp")}
        if "recorder" not in subs:
            out.append("recorder: not subscribed to /needle_arm/servo_jp")
        subs = {(i.node_namespace, i.node_name) for i in self.node.get_subscriptions_info_by_topic("/touch/measured_cp")}
        if ("/", "haptic_bridge") not in subs and (BRIDGE_INPUT_NAMESPACE, BRIDGE_INPUT_NAME) not in subs:
            out.append("haptic_bridge: not subscribed to /touch/measured_cp")
        return out

    def recorder_ready(self) -> bool:
        """The recorder subscribes to both arms' joint states and the needle commands."""
        return all("recorder" in {i.node_name for i in self.node.get_subscriptions_info_by_topic(t)}
                   for t in FIRST_ONLY)

    def device_present(self) -> bool:
        return self.node.count_publishers("/touch/measured_cp") > 0

    def tracking_error(self) -> float | None:
        """The newest measured needle tip against the target in force when it was measured (the
        bag summary's pairing, ``tracking_errors``), in m; None before both arrived."""
        tip = self.last.get("/needle_arm/measured_cp")
        if tip is None or not self.targets:
            return None
        stamps, positions = zip(*self.targets)
        from orbital_manipulation.ros.bag import stamp_ns

        err = tracking_errors(stamps, positions, [stamp_ns(tip.header.stamp)],
                              [[tip.pose.position.x, tip.pose.position.y, tip.pose.position.z]])
        return float(err[0]) if err.size else None

    def progress(self) -> str:
        parts = []
        st = self.last.get("/controller/status")
        status = {}
        if st is not None:
            try:
                status = json.loads(st.data)
            except ValueError:
                pass
        if "rate_hz" in status:
            parts.append(f"control {float(status['rate_hz']):6.0f} Hz")
        err = self.tracking_error()
        if err is not None:
            parts.append(f"tip error {1e3 * err:5.2f} mm")
        eye = self.last.get("/eye/measured_cp")
        if eye is not None:
            w = min(1.0, abs(eye.pose.orientation.w))
            parts.append(f"eye {math.degrees(2 * math.acos(w)):5.1f} deg")
        if status:
            parts.append(f"{status.get('mode', '?')} {status.get('held') or status.get('status', '')}"[:40])
        hs = self.last.get("/haptic/status")
        if hs is not None:
            try:
                parts.append("clutch " + json.loads(hs.data).get("state", "?"))
            except ValueError:
                pass
        return "  ".join(parts)

    def close(self):
        try:
            self.executor.remove_node(self.node)
            self.node.destroy_node()
        except Exception:
            pass


# ------------------------------------------------------------------ bag summary
@dataclass
class Summary:
    bag: str
    duration: float = 0.0
    run_time: float = 0.0
    control_rate: float = 0.0
    period_p99_ms: float = math.nan
    modes: list = field(default_factory=list)
    worst: dict = field(default_factory=dict)
    violations: list = field(default_factory=list)
    safety_samples: int = 0
    eye_angle_deg: tuple = (math.nan, math.nan)
    eye_tilt_deg: tuple = (math.nan, math.nan)
    tracking_mm: dict = field(default_factory=dict)
    latency_ms: dict = field(default_factory=dict)
    live_latency_ms: dict = field(default_factory=dict)
    cpu: dict = field(default_factory=dict)        # node -> share of one core over the run
    load: float = math.nan                         # 1-minute load average at the end
    configured_rate: float = 0.0
    command_topic: str = "/needle_arm/servo_jp"    # where the control rate was measured
    layout: str = ""
    bag_bytes: int = 0
    topics: dict = field(default_factory=dict)
    errors: list = field(default_factory=list)
    diagnostics: list = field(default_factory=list)   # "t ... s  node: LEVEL message" changes (/diagnostics)

    @property
    def safe(self) -> bool:
        return not self.violations and not self.errors

    def text(self) -> str:
        mb = self.bag_bytes / 1e6
        per_min = mb / self.duration * 60 if self.duration > 0 else math.nan
        lines = [
            "summary (from the recorded bag)",
            f"  bag            {self.bag}  ({mb:.1f} MB, {per_min:.1f} MB/min)",
            f"  duration       {self.duration:.2f} s recorded"
            + (f" ({self.run_time:.1f} s after the graph connected)" if self.run_time else ""),
            f"  control rate   {self.control_rate:.1f} Hz ({self.command_topic}; p99 period {self.period_p99_ms:.2f} ms)"
            + (f", {self.layout} layout" if self.layout else ""),
            f"  mode(s)        {', '.join(self.modes) or '?'}",
            f"  eye rotation   angle {self.eye_angle_deg[0]:.2f}..{self.eye_angle_deg[1]:.2f} deg, "
            f"tilt {self.eye_tilt_deg[0]:.2f}..{self.eye_tilt_deg[1]:.2f} deg",
        ]
        if self.tracking_mm:
            t = self.tracking_mm
            lines.append(f"  tracking error median {t['median']:.3f} mm, p95 {t['p95']:.3f} mm, max {t['max']:.3f} mm "
                         "(needle tip vs servo_cp)")
        if self.latency_ms:
            lat = self.latency_ms
            lines.append(f"  latency (bag)  device -> servo_cp median {lat['bridge_median']:.2f} ms, p99 {lat['bridge_p99']:.2f} ms "
                         f"(recorder receive times); device -> arm command median {lat['command_median']:.2f} ms, "
                         f"p99 {lat['command_p99']:.2f} ms ({lat.get('command_source', 'recorder receive times')})")
        if self.live_latency_ms:
            lat = self.live_latency_ms
            lines.append(f"  latency (live) device sample -> its servo_cp at a subscriber median {lat['median']:.2f} ms, "
                         f"p99 {lat['p99']:.2f} ms ({lat['samples']} samples; + up to one control period until "
                         "the controller's next command)")
        if self.configured_rate and self.control_rate < 0.9 * self.configured_rate:
            lines.append(f"  WARNING        control rate {self.control_rate:.0f} Hz is below the configured "
                         f"{self.configured_rate:.0f} Hz: the machine is overloaded (the margins below are what "
                         "this run achieved)")
        if self.cpu:
            cores = os.cpu_count() or 1
            lines.append(f"  CPU            nodes used {100 * sum(self.cpu.values()):.0f}% of one core ("
                         + ", ".join(f"{k.replace('/arm_interface', ' arm')} {100 * v:.0f}%" for k, v in self.cpu.items())
                         + f"); load average {self.load:.1f} on {cores} cores")
        lines.append(f"  safety         {self.safety_samples} joint samples replayed (safety_check): "
                     + ("no margin crossed" if not self.violations else f"{len(self.violations)} CROSSED"))
        for v in self.violations:
            lines.append(f"    CROSSED {v}")
        if self.worst:
            lines.append("  worst margin per constraint (>= 0 holds):")
            groups = {}
            for name, m in self.worst.items():
                group = name.split(".")[0] if name.startswith(("C_j.", "velocity.")) else name
                if group not in groups or m < groups[group][1]:
                    groups[group] = (name, m)
            for group, (name, m) in sorted(groups.items(), key=lambda kv: kv[1][1]):
                shown = name if group == name else f"{group} (worst: {name.split('.', 1)[1]})"
                lines.append(f"    {shown:44s} {format_margin(name, m):>14s}")
        if self.diagnostics:
            shown = self.diagnostics[:8]
            lines.append(f"  diagnostics    {len(self.diagnostics)} change(s) of a node's /diagnostics level or message "
                         "(the report lists all):")
            lines += [f"    {d}" for d in shown]
            if len(self.diagnostics) > len(shown):
                lines.append(f"    ... {len(self.diagnostics) - len(shown)} more")
        for e in self.errors:
            lines.append(f"  ERROR {e}")
        return "\n".join(lines)

    def to_dict(self):
        from orbital_manipulation.core.units import si_unit

        d = dict(vars(self))
        d["violations"] = [str(v) for v in self.violations]
        d["units"] = {"duration": "s", "run_time": "s", "control_rate": "Hz", "period_p99_ms": "ms",
                      "eye_angle_deg": "deg", "eye_tilt_deg": "deg", "tracking_mm": "mm", "latency_ms": "ms",
                      "live_latency_ms": "ms", "cpu": "share of one core", "bag_bytes": "bytes",
                      "worst": {n: si_unit(n) for n in self.worst}}
        return d


def _angle_tilt(q):
    """Eye rotation angle and tilt (angle between R e_z and e_z), degrees, of a quaternion (x, y, z, w)."""
    from orbital_manipulation.core.eye import rotation_angle, tilt_angle
    from orbital_manipulation.core.geometry import matrix_from_quat

    R = matrix_from_quat(q)
    return math.degrees(rotation_angle(R)), math.degrees(tilt_angle(R))


def summarize_bag(path, safety: bool = True) -> Summary:
    """Everything the launcher reports, computed from the bag (the truth of the record), on
    the bag layer's one time base (``ros.bag``: header stamps)."""
    from orbital_manipulation.ros import bag as B

    path = Path(path)
    s = Summary(bag=str(path))
    s.bag_bytes = B.bag_bytes(path)
    topics = B.bag_topics(path)
    s.topics = {t: v[0] for t, v in topics.items()}
    wanted = {"/needle_arm/servo_cp", "/touch/measured_cp", "/needle_arm/measured_cp", "/eye/measured_cp",
              "/eye/angle", "/eye/tilt", "/controller/status", B.DIAGNOSTICS_TOPIC, *B.SAMPLE_TOPICS}
    data = B.read_bag(path, [t for t in wanted if t in topics])
    s.duration = B.joint_state_span(data)
    if B.DIAGNOSTICS_TOPIC in data:
        s.diagnostics = [f"t {t:7.2f} s  {name}: {level} {message}"
                         for t, name, level, message in B.diagnostic_events(data[B.DIAGNOSTICS_TOPIC], B.time_origin(data))]
    empty = B.TopicData("")
    s.modes = list(dict.fromkeys(str(m.data) for m in data.get(B.MODE_TOPIC, empty).messages))
    # the control host records every command on the packed topic (the per-arm one is decimated)
    s.command_topic = B.PACKED_COMMAND_TOPIC if len(data.get(B.PACKED_COMMAND_TOPIC, empty)) else "/needle_arm/servo_jp"
    servo = data.get(s.command_topic, empty)
    sent = B.sample_stamps(servo)                 # when the controller sent each command
    if len(sent) > 1:
        span = (sent[-1] - sent[0]) * 1e-9
        s.control_rate = (len(sent) - 1) / span if span > 0 else 0.0
        s.period_p99_ms = float(np.percentile(np.diff(sent), 99) * 1e-6)
    else:
        s.errors.append(f"no {s.command_topic} in the bag: the controller never commanded the arm")
    angle, tilt = data.get("/eye/angle", empty), data.get("/eye/tilt", empty)
    eye = data.get("/eye/measured_cp", empty)
    if len(angle) and len(tilt):     # the eye model's own numbers
        a = np.degrees([float(m.data) for m in angle.messages])
        t = np.degrees([float(m.data) for m in tilt.messages])
        s.eye_angle_deg = (float(a.min()), float(a.max()))
        s.eye_tilt_deg = (float(t.min()), float(t.max()))
    elif len(eye):
        e = np.array([_angle_tilt(B.quaternion(m)) for m in eye.messages])
        s.eye_angle_deg = (float(e[:, 0].min()), float(e[:, 0].max()))
        s.eye_tilt_deg = (float(e[:, 1].min()), float(e[:, 1].max()))
    target, tip = data.get("/needle_arm/servo_cp", empty), data.get("/needle_arm/measured_cp", empty)
    if len(target) and len(tip):
        err = 1e3 * tracking_errors(target.stamps, [B.position(m) for m in target.messages],
                                    tip.stamps, [B.position(m) for m in tip.messages])
        if err.size:
            s.tracking_mm = {"median": float(np.median(err)), "p95": float(np.percentile(err, 95)),
                             "max": float(err.max())}
        # latency: the recorder's receive times against the device stamps (a latency, not a series)
        touch_stamps = set(data.get("/touch/measured_cp", empty).stamps.tolist())
        tc = target.stamps
        tl = np.asarray(target.times, dtype=np.int64)
        from_device = np.array([int(x) in touch_stamps for x in tc])
        if from_device.any():
            bridge = (tl - tc)[from_device] * 1e-6
            # device sample -> first arm command planned with it: the controller's own pairs
            # (status target_uses, one clock); without them, the recorder's receive times
            uses = [u for st in B.json_messages(data.get("/controller/status", empty)) if isinstance(st, dict)
                    for u in st.get("target_uses", ())]
            source = "the controller's stamps" if uses else "recorder receive times"
            if uses:
                cmd = np.array([(c - t) * 1e-6 for t, c in uses if int(t) in touch_stamps])
            else:
                servo_recv = np.sort(np.asarray(servo.times, dtype=np.int64))
                j = np.searchsorted(servo_recv, tl[from_device], side="left")
                good = j < len(servo_recv)
                cmd = (servo_recv[j[good]] - tc[from_device][good]) * 1e-6
            s.latency_ms = {"bridge_median": float(np.median(bridge)), "bridge_p99": float(np.percentile(bridge, 99)),
                            "command_median": float(np.median(cmd)) if cmd.size else math.nan,
                            "command_p99": float(np.percentile(cmd, 99)) if cmd.size else math.nan,
                            "samples": int(from_device.sum()), "command_source": source}
    if safety:
        try:
            report = B.check_bag(path, samples=B.read_joint_samples(path, data=data))
            s.worst = dict(report.worst)
            s.violations = list(report.violations)
            s.safety_samples = report.samples
        except Exception as exc:  # noqa: BLE001 - a summary must still be printed
            s.errors.append(f"safety replay failed: {type(exc).__name__}: {exc}")
    return s


# ------------------------------------------------------------------ main
def default_bag() -> Path:
    return Path("runs") / datetime.now(timezone.utc).strftime("%Y%m%d_%H%M%S")


def main(args) -> int:
    from orbital_manipulation.core.config import ConfigError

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

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    shared = data["/**"]["ros__parameters"]["controller"]
    layout = getattr(args, "layout", "composed")
    specs = graph_nodes(args.input, layout, getattr(args, "view", False), hosted_bridge(data))
    print(f"orbital_manipulation launch: {layout} layout, mode {shared['mode']}, {shared['rate_hz']:.0f} Hz, "
          f"input {args.input}"
          + (f" (pattern {data['/**/touch_device']['ros__parameters']['pattern']})" if args.input == "scripted" else "")
          + f", bag {bag}", flush=True)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    # SIGINT (Ctrl-C) and SIGTERM stop the run; also when started in the background by a
    # non-interactive shell, which would leave SIGINT ignored.
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    old_term = signal.signal(signal.SIGTERM, on_term)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    monitor = Monitor(args.input)
    children: list[Child] = []
    logs = work / "logs"
    logs.mkdir()
    code = EXIT_OK
    died = []
    interrupted = False
    tty = sys.stdout.isatty() and not args.quiet
    started = None
    window = [None, None]      # wall clock (ns) from "graph connected" to the end of the run: the bench's window
    t_start = time.monotonic()
    try:
        def start(spec):
            children.append(Child(spec, node_command(spec, str(params_path)), env,
                                  logs / (spec.label.replace("/", "_") + ".log"), echo=not args.quiet))

        # the recorder first, and the rest only once it subscribes to the joint states: the bag
        # then holds the configuration the controller registers at (its first joint states)
        start(specs[0])
        deadline = time.monotonic() + args.connect_timeout
        while not monitor.recorder_ready() and time.monotonic() < deadline and children[0].poll() is None:
            monitor.spin(0.1)
        for spec in specs[1:]:
            start(spec)

        def check_children():
            for c in children:
                rc = c.poll()
                if rc is not None and c not in [d for d, _ in died]:
                    died.append((c, rc))
            return died

        # ---- wait for the graph
        t0 = time.monotonic()
        device_wait_said = 0.0
        while True:
            monitor.spin(0.1)
            if check_children():
                break
            missing = monitor.missing(specs)
            if args.input == "topic" and not monitor.device_present():
                if time.monotonic() - device_wait_said > 5.0:
                    print("waiting for a haptic device publishing /touch/measured_cp (Ctrl-C to stop) ...", flush=True)
                    device_wait_said = time.monotonic()
                t0 = time.monotonic()          # the connect timeout starts once a device is there
                continue
            if not missing:
                break
            if time.monotonic() - t0 > args.connect_timeout:
                print(f"error: the graph did not connect within {args.connect_timeout:.0f} s:", file=sys.stderr)
                for m in missing:
                    print(f"  missing: {m}", file=sys.stderr)
                code = EXIT_NODE
                break
        if not died and code == EXIT_OK:
            print(f"graph connected in {time.monotonic() - t0:.1f} s; running "
                  + (f"{args.duration:.0f} s" if args.duration > 0 else "until Ctrl-C"), flush=True)
            started = time.monotonic()
            window[0] = time.time_ns()
            monitor.measuring = True
            last_print = 0.0
            while args.duration <= 0 or time.monotonic() - started < args.duration:
                monitor.spin(0.1)
                if check_children():
                    break
                now = time.monotonic()
                if not args.quiet and (now - last_print >= (0.5 if tty else 5.0)):
                    last_print = now
                    el = now - started
                    head = f"t {el:5.1f}" + (f"/{args.duration:.0f} s" if args.duration > 0 else " s")
                    line = f"{head}  {monitor.progress()}"
                    if tty:
                        sys.stdout.write("\r\033[K" + line)
                        sys.stdout.flush()
                    else:
                        print(line, flush=True)
            if tty:
                print()
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: stopping the graph", flush=True)
    finally:
        window[1] = time.time_ns()
        wall = time.monotonic() - started if started else 0.0
        monitor.measuring = False
        cpu = {c.spec.label: c.cpu_seconds() for c in children}
        cpu_wall = time.monotonic() - t_start
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = math.nan
        for c, rc in died:
            print(f"error: node {c.spec.label} exited with code {rc}; last output:", file=sys.stderr)
            for line in c.tail[-8:]:
                print(f"    {line}", file=sys.stderr)
        if died:
            code = EXIT_NODE
        signal.signal(signal.SIGINT, signal.SIG_IGN)      # a second Ctrl-C must not orphan the nodes
        codes = stop_children(children)
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        monitor.close()
        rclpy.try_shutdown()
        bad_exit = {k: v for k, v in codes.items() if v not in (0, None) and k not in [c.spec.label for c, _ in died]}
        for label, rc in bad_exit.items():
            if rc not in (-signal.SIGINT, 130):
                print(f"warning: node {label} exited with code {rc} on shutdown", file=sys.stderr)
        if bag.exists():
            shutil.copytree(logs, bag / "logs", dirs_exist_ok=True)
        else:
            print(f"node logs: {logs}", file=sys.stderr)
    if started is None and code == EXIT_OK and not interrupted:
        code = EXIT_NODE
    if not (bag / "metadata.yaml").is_file():
        print(f"error: no complete bag at {bag} (metadata.yaml missing)", file=sys.stderr)
        return code or EXIT_NODE
    summary = summarize_bag(bag)
    summary.run_time = wall
    summary.cpu = {k: v / cpu_wall for k, v in cpu.items() if v is not None and cpu_wall > 0}
    summary.load = load
    summary.configured_rate = float(shared["rate_hz"])
    summary.layout = layout
    if monitor.latency_ns:
        lat = np.asarray(monitor.latency_ns) * 1e-6
        summary.live_latency_ms = {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                                   "samples": int(lat.size)}
    (bag / "summary.json").write_text(json.dumps({**summary.to_dict(), "wall_duration": wall, "exit_code": code,
                                                 "window_ns": window}, indent=1,
                                                 default=str))
    print(summary.text(), flush=True)
    if code == EXIT_OK and not summary.safe:
        code = EXIT_SAFETY
    print("result: " + {EXIT_OK: "ok", EXIT_NODE: "a node died or did not connect",
                        EXIT_SAFETY: "SAFETY MARGIN CROSSED"}.get(code, str(code)), flush=True)
    return code
