"""The launcher's configuration: which processes the graph has, their merged and validated
parameter file, and each child's command line and environment (docs/reference/interfaces.md, the launcher)."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

from orbital_manipulation.ros.interfaces import ARMS, BRIDGE_INPUT_NAME


@dataclass
class NodeSpec:
    label: str            # what the user reads (needle_arm/arm_interface)
    executable: str       # console script / node module name
    name: str             # ROS node name (schema key)
    namespace: str = ""
    hosted: tuple = ()    # the rclpy nodes a composed process holds (interfaces.NodeEntry)
    remaps: tuple = ()    # "from:=to" remap rules of the whole process (a CRTK device's topics)

    def ros_args(self, params_file: str) -> list[str]:
        args = ["--ros-args", "--params-file", params_file]
        if self.namespace:
            args += ["-r", f"__ns:={self.namespace}"]
        for rule in self.remaps:
            args += ["-r", rule]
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

# ------------------------------------------------------------------ configuration
def build_config(args, bag: Path, params_path: Path) -> dict:
    """Merged parameter data with the command-line overrides; validated per node."""
    from orbital_manipulation.core.config import deep_merge, merge_files, node_parameters
    from orbital_manipulation.core.parameters import NODE_SCHEMAS, check_vfi_controller, validate_node
    from orbital_manipulation.core.spec import ConfigError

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
    # the bridge reads what --input names (a config file cannot contradict it)
    over["/**/haptic_bridge"] = {"ros__parameters": {"input": "spacenav" if args.input == "spacenav" else "pose"}}
    for arm in ARMS:      # --arms: both arms' backend; --connect-timeout: their drivers' first state
        section = over.setdefault(f"/{arm}/arm_interface", {"ros__parameters": {}})["ros__parameters"]
        if getattr(args, "arms", None):
            section["backend"] = args.arms
        if getattr(args, "connect_timeout", None) is not None:
            section["connect_timeout"] = float(args.connect_timeout)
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
    from orbital_manipulation.core.config import node_parameters
    from orbital_manipulation.core.parameters import NODE_SCHEMAS, SHARED
    from orbital_manipulation.core.spec import ConfigError, schema_keys, suggestion, validate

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


def driver_arms(data: dict) -> dict:
    """{arm: backend} of the arms with a real backend (ros2_control | sas) in a merged parameter file."""
    from orbital_manipulation.core.config import node_parameters

    kinds = {a: node_parameters(data, "arm_interface", f"/{a}").get("backend", "sim") for a in ARMS}
    return {a: k for a, k in kinds.items() if k != "sim"}


def fake_driver_commands(data: dict, params_file: str) -> list[tuple[str, list[str]]]:
    """(arm, command line) of one ``fake-driver`` per arm with a real backend, reading the merged file."""
    return [(arm, [sys.executable, "-m", "orbital_manipulation.cli", "fake-driver", kind, "--arm", arm,
                   "--config", params_file]) for arm, kind in driver_arms(data).items()]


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

