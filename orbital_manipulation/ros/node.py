"""The node base class: a node configured only by its parameter file, and the file's pre-check.

Parameters (``OMNode``)
    rclpy delivers a parameter file's nested keys as dotted names (``cell.eye.radius``) and
    merges the ``/**`` section with every section that addresses the node (``/**/name``,
    ``/ns/name``). An empty list (``[]``) arrives as PARAMETER_NOT_SET (rcl cannot type it),
    so nodes are NOT created with ``automatically_declare_parameters_from_overrides`` (which
    raises on such a value): ``OMNode`` reads the overrides, turns NOT_SET into ``[]``, declares
    every parameter (the NOT_SET ones dynamically typed), un-flattens them
    (``config.from_ros_overrides``) and validates them against ``NODE_SCHEMAS[name]``
    (``parameters.validate_node``). ``self.params`` is the validated nested dict.

Pre-check (``check_params_file``)
    What rcl would refuse with an unreadable message (bad YAML, mixed-type arrays such as
    ``[0, 1.5]``), refused before ``rclpy.init`` with a ``ConfigError`` naming the key.
"""

from __future__ import annotations

import os

from rclpy.node import Node
from rclpy.parameter import Parameter

from orbital_manipulation.core.config import from_ros_overrides
from orbital_manipulation.core.parameters import NODE_SCHEMAS, SHARED, spec_of, validate_node
from orbital_manipulation.core.spec import ConfigError
from orbital_manipulation.ros.diagnostics import Throttle, log_at
from orbital_manipulation.ros.params import parameter_descriptor

LOCALHOST_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"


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
