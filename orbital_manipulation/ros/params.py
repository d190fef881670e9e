"""ROS 2 parameter descriptors from the parameter schema (core/config.py): read-only unless live,
with the schema's range where rclpy can express it."""

from __future__ import annotations

import sys

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter


def schema_spec(schema: dict, dotted: str):
    """The spec of a dotted parameter name in a nested schema (None if it has none)."""
    node = schema
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return None if isinstance(node, dict) else node


def parameter_descriptor(name: str, ptype, spec, live: bool = False) -> ParameterDescriptor:
    """Read-only (unless ``live``) descriptor with the schema's range where rclpy can express it:
    ``FloatingPointRange`` for a real, ``IntegerRange`` for an integer (an exclusive lower bound
    ``gt`` becomes the inclusive ``from_value``; the schema still refuses the bound itself)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange

    from orbital_manipulation.core.config import Num

    d = ParameterDescriptor(name=name, read_only=not live, dynamic_typing=ptype == Parameter.Type.NOT_SET,
                            description="live: takes effect while running" if live else "read-only: set at start-up")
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
