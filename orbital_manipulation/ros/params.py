"""ROS 2 parameter descriptors from the one parameter spec (core/parameters.py): description, unit,
range and choices, read-only unless live."""

from __future__ import annotations

import sys

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter


def parameter_descriptor(name: str, ptype, spec, live: bool = False) -> ParameterDescriptor:
    """Read-only (unless ``live``) descriptor carrying the spec (core/parameters.py): its description
    and unit, its range where rclpy can express it (``FloatingPointRange`` for a real,
    ``IntegerRange`` for an integer; an exclusive lower bound ``gt`` becomes ``from_value`` and
    "> x" in the description: the spec still refuses the bound itself) and its choices
    (``additional_constraints``); ``ros2 param describe`` shows them."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange

    from orbital_manipulation.core.spec import Num, Str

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
