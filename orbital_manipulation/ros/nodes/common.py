"""What every node of the graph shares: start-up, parameters, QoS, message conversions.

Start-up (``run_node``)
    Each node is a console script started as
    ``<node> --ros-args --params-file FILE [-r __ns:=/needle_arm] [-r old:=new]``
    (what ``ros2 run orbital_manipulation <node> --ros-args ...`` does). ``run_node`` sets
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the user set it, pre-checks every
    ``--params-file`` (readable YAML, homogeneous arrays: rcl refuses ``[0, 1.5]``), calls
    ``rclpy.init`` (without rclpy's signal handlers), builds the node, spins it on rclpy's
    ``EventsExecutor`` (``OM_EXECUTOR=single`` or ``multi`` for the classic ones), and on SIGINT or
    SIGTERM (its own handlers end the spin loop between callbacks, the context still valid;
    a second signal raises KeyboardInterrupt at once)
    calls the node's ``cleanup()``, destroys it and calls ``rclpy.try_shutdown()``.
    A ``ConfigError`` (bad parameter) or ``StartupError`` (start outside the safe set) is
    logged as one ``error`` line naming the key or constraint and the process exits non-zero:

        0 clean shutdown, 2 bad parameter / parameter file, 3 start-up check failed,
        1 anything else (a bug: the traceback is printed).

Parameters (``OMNode``)
    rclpy delivers a parameter file's nested keys as dotted names (``cell.eye.radius``) and
    merges the ``/**`` section with every section that addresses the node (``/**/name``,
    ``/ns/name``). An empty list (``[]``) arrives as PARAMETER_NOT_SET (rcl cannot type it),
    so nodes are NOT created with ``automatically_declare_parameters_from_overrides`` (which
    raises on such a value): ``OMNode`` reads the overrides, turns NOT_SET into ``[]``, declares
    every parameter (the NOT_SET ones dynamically typed), un-flattens them
    (``config.from_ros_overrides``) and validates them against ``NODE_SCHEMAS[name]``
    (``config.validate_node``). ``self.params`` is the validated nested dict.

QoS
    ``STREAM_PUB``: reliable, keep last 10 (every subscriber matches it, ``ros2 topic echo`` too).
    ``STREAM_SUB``: best effort, keep last 1: control loops want the newest sample only and
    also match a best-effort publisher (e.g. a device driver). ``LATCHED``: reliable,
    transient local, keep last 10 (a late subscriber gets the recent history) (``/robot_description``, ``/controller/mode``,
    ``/controller/margin_names``, ``<arm>/status``). ``RECORD``: reliable, keep last 1000.

Conversions
    numpy <-> PoseStamped / JointState / Point, rotation matrix <-> quaternion (x, y, z, w).
"""

from __future__ import annotations

import array

import os
import signal
import sys
import traceback

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from orbital_manipulation.core.config import ConfigError, from_ros_overrides, validate_node
from orbital_manipulation.core.parameters import NODE_SCHEMAS, SHARED, spec_of
from orbital_manipulation.ros.interfaces import absolute, qos_profile
# quaternions: one home, core/geometry.py; stamps: one home, ros/bag.py (the bag layer)
from orbital_manipulation.core.geometry import matrix_from_quat, quat_from_matrix  # noqa: F401
from orbital_manipulation.bags.io import stamp_ns  # noqa: F401

LOCALHOST_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"

# exit codes
EXIT_OK, EXIT_BUG, EXIT_CONFIG, EXIT_STARTUP = 0, 1, 2, 3


def safe_environment() -> None:
    """Never discover beyond this machine unless the user opted in (before rclpy.init)."""
    os.environ.setdefault(LOCALHOST_ENV, "LOCALHOST")


# ------------------------------------------------------------------ params file pre-check
def params_files(argv) -> list[str]:
    """Every ``--params-file FILE`` of a ROS argument list."""
    out, argv = [], list(argv)
    for i, a in enumerate(argv):
        if a == "--params-file" and i + 1 < len(argv):
            out.append(argv[i + 1])
    return out


def check_params_file(path: str) -> None:
    """What rcl would refuse with an unreadable message, refused here naming the key.

    Raises ``ConfigError`` for an unreadable file, bad YAML, a section without
    ``ros__parameters`` or an array mixing types (``[0, 1.5]``: write ``0.0``).
    """
    from orbital_manipulation.core.config import read_parameter_file

    data = read_parameter_file(path)

    def walk(value, key):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{key}.{k}" if key else str(k))
        elif isinstance(value, list):
            kinds = {_kind(v) for v in value}
            if len(kinds) > 1:
                raise ConfigError(key, f"ROS 2 parameter arrays must hold one type, got {value!r} "
                                       "(write 0.0, not 0, in a list of reals)")
            if kinds and kinds <= {"other"}:
                raise ConfigError(key, f"ROS 2 parameter arrays hold numbers, strings or booleans, got {value!r}")

    for section in data.values():
        walk(section["ros__parameters"], "")


def _kind(v):
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, int):
        return "int"
    if isinstance(v, float):
        return "float"
    if isinstance(v, str):
        return "str"
    return "other"


# ------------------------------------------------------------------ the node base class
class OMNode(Node):
    """A node configured only by its parameter file, validated against ``NODE_SCHEMAS[schema]``.

    Subclasses call ``super().__init__(name)`` first, then use ``self.params``. Override
    ``cleanup()`` for work that must happen on shutdown (the recorder closes its bag).
    Set ``self.exit_code`` to stop ``run_node``'s spin loop with that code.

    Every parameter is declared **read-only** (``ParameterDescriptor(read_only=True)``, with the
    schema's range as ``FloatingPointRange``/``IntegerRange`` where it has one): ``ros2 param
    set`` is refused instead of silently ignored. The few a subclass lists in ``LIVE`` take
    effect while running: a new value is checked by the schema, then handed to
    ``apply_live(name, value)`` (and ``self.params`` updated); a bad value is refused with the
    schema's reason.
    """

    #: dotted parameter names that may be set at run time (the rest are read-only)
    LIVE: tuple = ()

    def __init__(self, name: str, schema: str | None = None, **kwargs):
        super().__init__(name, automatically_declare_parameters_from_overrides=False, **kwargs)
        self.exit_code = None
        self.throttle = Throttle()
        flat, types = {}, {}
        for pname, p in self._parameter_overrides.items():
            if pname.startswith("qos_overrides.") or pname == "use_sim_time":
                continue
            types[pname] = p
            if p.type_ == Parameter.Type.NOT_SET:
                flat[pname] = []           # rcl cannot type an empty list
            else:
                value = p.value
                if isinstance(value, (list, tuple)):
                    value = list(value)
                elif hasattr(value, "tolist"):      # array.array / numpy
                    value = value.tolist()
                flat[pname] = value
        self._schema = {**SHARED, **NODE_SCHEMAS[schema or name]}
        # validate first: a bad value is refused with the schema's message naming the key
        self.params = validate_node(from_ros_overrides(flat), NODE_SCHEMAS[schema or name])
        for pname, p in types.items():
            self.declare_parameter(pname, None if p.type_ == Parameter.Type.NOT_SET else p.value,
                                   parameter_descriptor(pname, p.type_, spec_of(self._schema, pname),
                                                        live=pname in self.LIVE))
        if self.LIVE:
            self.add_on_set_parameters_callback(self._on_set_parameters)

    def apply_live(self, name: str, value) -> None:
        """Take a validated new value of a ``LIVE`` parameter into effect (subclasses)."""

    def _on_set_parameters(self, parameters):
        from rcl_interfaces.msg import SetParametersResult

        checked = []
        for p in parameters:
            if p.name not in self.LIVE:
                return SetParametersResult(successful=False, reason=f"parameter '{p.name}' is read-only "
                                           f"(set at start-up; live: {list(self.LIVE)})")
            try:
                checked.append((p.name, spec_of(self._schema, p.name).check(p.name, p.value)))
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        for pname, value in checked:
            self.apply_live(pname, value)
            node = self.params
            *path, last = pname.split(".")
            for part in path:
                node = node[part]
            node[last] = value
            self.get_logger().info(f"parameter {pname} = {value} (live)")
        return SetParametersResult(successful=True)

    def cleanup(self) -> None:
        """Called once on shutdown, before the node is destroyed."""

    def log_state(self, key, text, level="warn") -> None:
        """Log ``text`` when it differs from the last one for ``key`` (then at most every 2 s)."""
        if self.throttle(key, text):
            log_at(self.get_logger(), level, text)


def parameter_descriptor(name: str, ptype, spec, live: bool = False) -> ParameterDescriptor:
    """Read-only (unless ``live``) descriptor carrying the spec (core/parameters.py): its description
    and unit, its range where rclpy can express it (``FloatingPointRange`` for a real,
    ``IntegerRange`` for an integer; an exclusive lower bound ``gt`` becomes ``from_value`` and
    "> x" in the description: the spec still refuses the bound itself) and its choices
    (``additional_constraints``); ``ros2 param describe`` shows them."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange

    from orbital_manipulation.core.config import Num, Str

    access = "live: takes effect while running" if live else "read-only: set at start-up"
    text = [getattr(spec, "doc", "")]
    if getattr(spec, "unit", ""):
        text[0] += f" [{spec.unit}]"
    if getattr(spec, "constraint", ""):
        text.append(spec.constraint)
    d = ParameterDescriptor(name=name, read_only=not live, dynamic_typing=ptype == Parameter.Type.NOT_SET,
                            description="; ".join([t for t in text if t] + [access]))
    if isinstance(spec, Str) and spec.choices:
        d.additional_constraints = "one of: " + ", ".join(spec.choices)
    if isinstance(spec, Num):
        lo = spec.gt if spec.gt is not None else spec.min
        hi = spec.max
        if ptype == Parameter.Type.DOUBLE and not spec.integer:
            d.floating_point_range = [FloatingPointRange(from_value=-sys.float_info.max if lo is None else float(lo),
                                                         to_value=sys.float_info.max if hi is None else float(hi),
                                                         step=0.0)]
        elif ptype == Parameter.Type.INTEGER and spec.integer:
            lo = -(2 ** 63) if lo is None else int(lo) + (1 if spec.gt is not None else 0)
            d.integer_range = [IntegerRange(from_value=lo, to_value=2 ** 63 - 1 if hi is None else int(hi), step=1)]
    return d


def log_at(logger, level: str, text: str) -> None:
    """Log at a level chosen at run time. (rclpy refuses one call site logging at different
    severities - "Logger severity cannot be changed between calls" - so each level has its own.)"""
    if level == "debug":
        logger.debug(text)
    elif level == "info":
        logger.info(text)
    elif level == "warn":
        logger.warning(text)
    elif level == "error":
        logger.error(text)
    else:
        logger.fatal(text)


# ------------------------------------------------------------------ running a node
def apply_realtime(priority: int, cpus: list[int]) -> list[str]:
    """SCHED_FIFO ``priority`` (0: leave the scheduling alone) and CPU affinity ``cpus`` ([]: any)
    for the calling thread. Returns the warnings (what the OS refused; normal scheduling then)."""
    warnings = []
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except (OSError, ValueError) as exc:
            warnings.append(f"CPU affinity {cpus} refused ({exc}); the loop runs on any CPU")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"SCHED_FIFO priority {priority} refused ({exc}; it needs root or CAP_SYS_NICE); "
                            "the loop runs with normal scheduling")
    return warnings


def run_node(node_factory, name: str, args=None, multithreaded: bool = False) -> int:
    """Start rclpy, build ``node_factory(args)``, spin until shutdown; return the exit code.

    ``name`` is used in error lines printed before the node (and its logger) exists.
    """
    safe_environment()
    argv = sys.argv if args is None else list(args)
    try:
        for path in params_files(argv):
            check_params_file(path)
    except ConfigError as exc:
        print(f"[ERROR] [{name}]: {exc}", file=sys.stderr, flush=True)
        return EXIT_CONFIG

    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from orbital_manipulation.core.controller import StartupError

    try:
        # our own SIGINT/SIGTERM handlers: they stop the spin loop with the context still
        # valid, so cleanup() (closing the recorder's bag) can still log and publish
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # RCLError: bad ROS arguments or parameter file
        print(f"[ERROR] [{name}]: cannot initialise ROS: {exc}", file=sys.stderr, flush=True)
        return EXIT_CONFIG
    stopped = []

    def stop(signum, frame):
        # the first signal only asks the spin loop to end (within its 0.1 s spin timeout): raising
        # here would interrupt whatever callback runs, e.g. the recorder half-way through writing
        # a record into its MCAP chunk (a corrupt bag, seen once in CI); a second one raises
        stopped.append(signum)
        if len(stopped) > 1:
            raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    code = EXIT_OK
    try:
        try:
            node = node_factory()
        except ConfigError as exc:
            rclpy.logging.get_logger(name).error(f"bad configuration: {exc}")
            return EXIT_CONFIG
        except StartupError as exc:
            rclpy.logging.get_logger(name).error(f"start-up check failed: {exc}")
            return EXIT_STARTUP
        # rclpy's EventsExecutor (C++ event queue) by default: on 2 cores it lifts the graph's
        # achieved control rate about fivefold over the SingleThreadedExecutor, whose wait-set
        # rebuild per callback dominated every node's CPU. OM_EXECUTOR=single|multi switches back.
        kind = os.environ.get("OM_EXECUTOR", "multi" if multithreaded else "events")
        if kind == "events":
            from rclpy.experimental import EventsExecutor

            executor = EventsExecutor()
        elif kind == "multi":
            executor = MultiThreadedExecutor(num_threads=2)
        else:
            executor = SingleThreadedExecutor()
        hosted = getattr(node, "ros_nodes", (node,))   # a composed host holds several nodes
        for n in hosted:
            executor.add_node(n)
        try:
            while rclpy.ok() and node.exit_code is None and not stopped:
                executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        drain = getattr(node, "drain", None)
        if drain is not None and rclpy.ok():
            try:
                drain(executor)           # e.g. the recorder takes what is still queued
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
        if node.exit_code is not None:
            code = int(node.exit_code)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A signal that lands inside rclpy's C++ message conversion surfaces as a RuntimeError
        # ("Unable to convert call argument") instead of KeyboardInterrupt: that is a shutdown too.
        if rclpy.ok() and not stopped:  # a bug: say where
            traceback.print_exc()
            code = EXIT_BUG
        # else: a callback ran into the shutdown a signal started (context already invalid)
    finally:
        if node is not None:
            try:
                node.cleanup()
            except Exception:
                traceback.print_exc()
                code = code or EXIT_BUG
            for n in getattr(node, "ros_nodes", (node,)):
                try:
                    n.destroy_node()
                except Exception:
                    pass
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        rclpy.try_shutdown()
    return code


def main_for(node_factory, name: str):
    """A console-script ``main`` for a node: ``sys.exit(run_node(node_factory, name))``."""

    def main(args=None):
        sys.exit(run_node(node_factory, name, args))

    return main


# ------------------------------------------------------------------ QoS profiles
STREAM_PUB = qos_profile("stream_pub")     # the profiles are defined in ros/interfaces.py (QOS)
STREAM_SUB = qos_profile("stream_sub")
LATCHED = qos_profile("latched")
RECORD = qos_profile("record")


# ------------------------------------------------------------------ conversions
def pose_msg(position, rotation=None, stamp=None, frame_id: str = "world"):
    """geometry_msgs/PoseStamped from a position (3,) and a rotation matrix (identity if None)."""
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    p = msg.pose.position
    p.x, p.y, p.z = (float(v) for v in position)
    o = msg.pose.orientation
    if rotation is None:
        o.x, o.y, o.z, o.w = 0.0, 0.0, 0.0, 1.0
    else:
        o.x, o.y, o.z, o.w = (float(v) for v in quat_from_matrix(rotation))
    return msg


def pose_from_msg(msg):
    """(position (3,), rotation matrix) of a PoseStamped or Pose; raises ValueError if not finite."""
    pose = getattr(msg, "pose", msg)
    p = np.array([pose.position.x, pose.position.y, pose.position.z])
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("pose is not finite")
    n = np.linalg.norm(q)
    R = np.eye(3) if n < 1e-9 else matrix_from_quat(q / n)
    return p, R


def position_from_msg(msg) -> np.ndarray:
    """Position (3,) of a PoseStamped/Pose/PointStamped/Point (no finiteness check)."""
    obj = getattr(msg, "pose", None)
    obj = obj.position if obj is not None else getattr(msg, "point", msg)
    if hasattr(obj, "position"):
        obj = obj.position
    return np.array([obj.x, obj.y, obj.z])


def joint_state_msg(names, position, velocity=None, stamp=None, frame_id: str = ""):
    """sensor_msgs/JointState with ``position`` (and ``velocity``) filled."""
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = float_array(position)
    if velocity is not None:
        msg.velocity = float_array(velocity)
    return msg


def time_msg(ns: int):
    """builtin_interfaces/Time (rclpy's) of ``ns`` nanoseconds."""
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def set_stamp(stamp, ns: int) -> None:
    """Write ``ns`` (nanoseconds) into a builtin_interfaces/Time in place."""
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def float_array(values) -> array.array:
    """``values`` as array('d'): what a message's float64[] field takes without checking every
    element in Python (the generated setters' fast path)."""
    return array.array("d", np.ascontiguousarray(values, dtype=float).tobytes())


def joint_positions(msg, names) -> np.ndarray:
    """Positions of ``names`` from a JointState, reordered by name when the message names its joints.

    Raises ValueError with a reason (missing joint, wrong length, not finite).
    """
    pos = np.asarray(msg.position, float)
    if len(msg.name) == 0:
        if pos.shape != (len(names),):
            raise ValueError(f"expected {len(names)} positions, got {pos.size}")
        out = pos
    else:
        if len(msg.name) != pos.size:
            raise ValueError(f"{len(msg.name)} names but {pos.size} positions")
        index = {n: i for i, n in enumerate(msg.name)}
        missing = [n for n in names if n not in index]
        if missing:
            raise ValueError(f"missing joint(s) {missing}")
        out = pos if list(msg.name) == list(names) else pos[[index[n] for n in names]]
    if not np.all(np.isfinite(out)):
        raise ValueError("positions are not finite")
    return out


def point_msg(position, stamp=None, frame_id: str = "world"):
    from geometry_msgs.msg import PointStamped

    msg = PointStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in position)
    return msg


class Diagnostics:
    """The node's typed status on ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, one
    DiagnosticStatus named after the node), as ROS 2 tools (rqt_runtime_monitor, Foxglove,
    diagnostic_aggregator) expect: ``level`` OK / WARN / ERROR, a ``message`` and key-values.

    ``update(level, message, values)`` is cheap (call it from any loop, even at 1 kHz):
    ``values`` is a callable returning ``{key: value}``, evaluated only when published. The
    status is published every ``period`` s and at once when level or message change (at most
    every ``min_interval`` s; a change inside it goes out with the next publication).
    """

    OK, WARN, ERROR = 0, 1, 2

    def __init__(self, node, hardware_id: str = "orbital_manipulation", period: float = 1.0,
                 min_interval: float = 0.1):
        import time

        from diagnostic_msgs.msg import DiagnosticArray

        self._clock = time.monotonic
        self.node = node
        self.name = node.get_fully_qualified_name().lstrip("/")
        self.hardware_id = hardware_id
        self.min_interval = min_interval
        self.pub = node.create_publisher(DiagnosticArray, absolute("/diagnostics"), STREAM_PUB)
        self.level, self.message, self.values = self.OK, "starting", None
        self._sent = None            # (level, message) last published
        self._sent_at = -1e9
        node.create_timer(period, self.publish)

    def update(self, level: int, message: str, values=None) -> None:
        self.level, self.message = level, message
        if values is not None:
            self.values = values
        if (level, message) != self._sent and self._clock() - self._sent_at >= self.min_interval:
            self.publish()

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        status = DiagnosticStatus(level=bytes([self.level]), name=self.name, message=self.message,
                                  hardware_id=self.hardware_id)
        try:
            values = self.values() if callable(self.values) else (self.values or {})
        except Exception as exc:  # noqa: BLE001 - a status must never take the node down
            values = {"values_error": f"{type(exc).__name__}: {exc}"}
        status.values = [KeyValue(key=str(k), value=_kv_text(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(msg)
        self._sent, self._sent_at = (self.level, self.message), self._clock()


def _kv_text(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class Throttle:
    """Log a message when it changes, and a repeated one at most every ``period`` seconds."""

    def __init__(self, period: float = 2.0):
        import time

        self._clock = time.monotonic
        self.period = period
        self._last = {}

    def __call__(self, key, text) -> bool:
        now = self._clock()
        last = self._last.get(key)
        if last is None or last[0] != text or now - last[1] >= self.period:
            self._last[key] = (text, now)
            return True
        return False

    def reset(self, key) -> None:
        self._last.pop(key, None)
