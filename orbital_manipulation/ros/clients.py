"""Pip-only equivalents of the ``ros2`` commands an operator needs (a pip install has no ``ros2``):

    orbital_manipulation hold                      ros2 service call /controller/hold std_srvs/srv/Trigger
    orbital_manipulation resume                    ros2 service call /controller/resume std_srvs/srv/Trigger
    orbital_manipulation mode fixed|orbital        ros2 service call /controller/set_orbital std_srvs/srv/SetBool
    orbital_manipulation param get NODE KEY        ros2 param get NODE KEY
    orbital_manipulation param set NODE KEY VALUE  ros2 param set NODE KEY VALUE (VALUE read as YAML:
                                                   2.5, true, [0.1, 0.2], text)
    orbital_manipulation param describe NODE KEY   ros2 param describe NODE KEY

``OMClient`` is one short-lived rclpy node (its own context, DDS on this machine unless the user
opted in: ``safe_environment``) calling the services of the contract (ros/interfaces.py
``SERVICES``) and the nodes' parameter services (``rcl_interfaces`` Get/Set/DescribeParameters,
through rclpy's ``AsyncParameterClient``). Every wait is bounded by ``timeout``: the command
never hangs. Exit codes: 0 done, 1 not found or not answered within ``--timeout`` s or refused
(one line saying which), 2 a bad argument.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Callable

from orbital_manipulation.ros.node import safe_environment

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: s: an unanswered request is sent again this often (a request sent just after discovery can lose
#: its response: the server's response writer may not have matched this client yet)
RESEND = 1.0
MODES = ("fixed", "orbital")


class ClientError(Exception):
    """What went wrong, in one line (exit code 1)."""


class UsageError(Exception):
    """A bad argument, in one line (exit code 2)."""


class OMClient:
    """Calls into a running graph from a node of its own; ``timeout`` (s) bounds finding the
    server and, again, its answer."""

    def __init__(self, timeout: float = 5.0):
        safe_environment()
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.timeout = float(timeout)
        self.context = rclpy.Context()
        # no rclpy signal handlers: Ctrl-C is Python's KeyboardInterrupt
        rclpy.init(args=[], context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        # a hidden node ("_" prefix: not in `ros2 node list`), without parameter services of its own
        self.node = rclpy.create_node(f"_om_cli_{os.getpid()}", context=self.context, enable_rosout=False,
                                      start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ waiting, bounded
    def _wait_ready(self, ready: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + self.timeout
        while not ready():
            if time.monotonic() >= deadline:
                domain = os.environ.get("ROS_DOMAIN_ID", "0")
                raise ClientError(f"{what} not found within {self.timeout:g} s "
                                  f"(is it running, on this machine, with ROS_DOMAIN_ID={domain}?)")
            self.executor.spin_once(timeout_sec=0.05)

    def _call(self, send: Callable, what: str):
        """The response of ``send()`` (a future), sent again every ``RESEND`` s until answered."""
        deadline = time.monotonic() + self.timeout
        futures, sent = [send()], time.monotonic()
        while True:
            for future in futures:
                if future.done():
                    return future.result()
            now = time.monotonic()
            if now >= deadline:
                raise ClientError(f"{what} did not answer within {self.timeout:g} s "
                                  f"({len(futures)} request(s) sent)")
            if now - sent >= RESEND:
                futures.append(send())
                sent = now
            self.executor.spin_once(timeout_sec=0.05)

    # ------------------------------------------------------------ the contract's services
    def _service(self, srvtype, name: str, request):
        from orbital_manipulation.ros.interfaces import absolute

        client = self.node.create_client(srvtype, absolute(name))
        self._wait_ready(client.service_is_ready, f"service {name}")
        return self._call(lambda: client.call_async(request), f"service {name}")

    def trigger(self, name: str) -> str:
        """Call a std_srvs/Trigger service of the contract (``/controller/hold``, ``/controller/resume``)."""
        from std_srvs.srv import Trigger

        res = self._service(Trigger, name, Trigger.Request())
        if not res.success:
            raise ClientError(f"{name} refused: {res.message}")
        return res.message

    def set_mode(self, mode: str) -> str:
        """``fixed`` or ``orbital`` through ``/controller/set_orbital`` (from the next control step)."""
        from std_srvs.srv import SetBool

        if mode not in MODES:
            raise UsageError(f"unknown mode {mode!r} (expected one of {', '.join(MODES)})")
        res = self._service(SetBool, "/controller/set_orbital", SetBool.Request(data=mode == "orbital"))
        if not res.success:
            raise ClientError(f"mode {mode} refused: {res.message}")
        return res.message

    # ------------------------------------------------------------ parameters
    def _parameters(self, node: str):
        from rclpy.parameter_client import AsyncParameterClient

        client = AsyncParameterClient(self.node, node)
        self._wait_ready(client.services_are_ready, f"node {node}")
        return client

    def describe(self, node: str, key: str):
        """The ``rcl_interfaces/ParameterDescriptor`` of ``key`` on ``node``."""
        client = self._parameters(node)
        res = self._call(lambda: client.describe_parameters([key]), f"node {node}")
        if not res.descriptors:
            raise ClientError(f"node {node} has no parameter {key}")
        return res.descriptors[0]

    def get(self, node: str, key: str):
        """The value of ``key`` on ``node`` (a Python bool, int, float, str or list)."""
        from rcl_interfaces.msg import ParameterType
        from rclpy.parameter import parameter_value_to_python

        client = self._parameters(node)
        res = self._call(lambda: client.get_parameters([key]), f"node {node}")
        if not res.values or res.values[0].type == ParameterType.PARAMETER_NOT_SET:
            raise ClientError(f"node {node} has no parameter {key}")
        value = parameter_value_to_python(res.values[0])
        return list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value

    def set(self, node: str, key: str, value) -> None:
        """Set ``key`` on ``node`` to ``value``; raises ``ClientError`` with the node's reason when refused
        (a start-up parameter is read-only; a live one is checked by the node's schema)."""
        from rclpy.parameter import Parameter

        client = self._parameters(node)
        declared = self._call(lambda: client.describe_parameters([key]), f"node {node}").descriptors
        if not declared:
            raise ClientError(f"node {node} has no parameter {key}")
        ptype, value = typed(value, declared[0].type)
        msg = Parameter(key, ptype, value).to_parameter_msg()
        res = self._call(lambda: client.set_parameters([msg]), f"node {node}")
        result = res.results[0] if res.results else None
        if result is None or not result.successful:
            raise ClientError(f"{node} refused {key} = {format_value(value)}: "
                              + (result.reason if result is not None else "no result"))


def typed(value, declared: int):
    """(``rclpy.parameter.Parameter.Type``, value) for a YAML-read ``value``, an integer written
    for a real parameter read as that real (``1`` for a double is ``1.0``, as YAML would not)."""
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    if declared == ParameterType.PARAMETER_DOUBLE and number(value):
        value = float(value)
    elif declared == ParameterType.PARAMETER_DOUBLE_ARRAY and isinstance(value, list) and all(map(number, value)):
        value = [float(v) for v in value]
    elif isinstance(value, list) and value and all(map(number, value)) and any(isinstance(v, float) for v in value):
        value = [float(v) for v in value]      # [1, 2.5]: ROS 2 arrays hold one type
    if isinstance(value, list) and not value and declared != ParameterType.PARAMETER_NOT_SET:
        return Parameter.Type(declared), value
    if value is None:
        raise UsageError("VALUE is empty (YAML null)")
    try:
        return Parameter.Type.from_parameter_value(value), value
    except TypeError:
        raise UsageError(f"a parameter holds a bool, integer, real, text or a list of one of them, "
                         f"got {value!r}") from None


def parse_value(text: str):
    """``VALUE`` as YAML: ``2.5``, ``true``, ``[0.1, 0.2]``, ``text``."""
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise UsageError(f"VALUE {text!r} is not YAML ({str(exc).splitlines()[0]})") from None


def format_value(value) -> str:
    """A value as it is written in a parameter file (text as it is)."""
    return value if isinstance(value, str) else json.dumps(value)


def describe_text(node: str, key: str, d) -> str:
    from rclpy.parameter import Parameter

    lines = [f"{node} {key}", f"  type: {Parameter.Type(d.type).name.lower()}",
             f"  read_only: {str(d.read_only).lower()}", f"  description: {d.description}"]
    for r in list(d.floating_point_range) + list(d.integer_range):
        lines.append(f"  range: [{r.from_value:g}, {r.to_value:g}]" + (f" step {r.step:g}" if r.step else ""))
    if d.dynamic_typing:
        lines.append("  dynamic_typing: true")
    return "\n".join(lines)


# ------------------------------------------------------------------ the cli's subcommands
def _node_name(text: str) -> str:
    name = text if text.startswith("/") else "/" + text
    if name == "/" or name.endswith("/") or " " in name:
        raise UsageError(f"bad NODE {text!r} (e.g. /vfi_controller, /needle_arm/arm_interface)")
    return name


def _timeout(text: str) -> float:
    try:
        t = float(text)
    except ValueError:
        t = -1.0
    if not (t > 0 and math.isfinite(t)):     # inf would wait for ever
        raise argparse.ArgumentTypeError(f"expected finite seconds > 0, got {text!r}")
    return t


def _add_timeout(parser) -> None:
    parser.add_argument("--timeout", type=_timeout, default=5.0, metavar="S",
                        help="give up after S seconds without the server (and again without its answer); default 5")


def _run(args, work: Callable[[OMClient], str]) -> int:
    """``work(client)``'s text to stdout and 0; one line to stderr and 1 (or 2) when it fails."""
    try:
        with OMClient(args.timeout) as client:
            print(work(client), flush=True)
        return EXIT_OK
    except UsageError as exc:
        print(f"orbital_manipulation {args.command}: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    except ClientError as exc:
        print(f"orbital_manipulation {args.command}: {exc}", file=sys.stderr, flush=True)
        return EXIT_FAILED
    except KeyboardInterrupt:
        return 130


def _param(args) -> int:
    if args.action == "table":      # the spec itself, no graph needed (docs/reference/parameters.md)
        from orbital_manipulation.core.parameters import markdown_table

        print(markdown_table(), end="")
        return 0
    try:                    # the arguments first: a bad one never waits for the graph
        node = _node_name(args.node)
        value = parse_value(args.value) if args.action == "set" else None
        if args.action == "set":
            typed(value, 0)
    except UsageError as exc:
        print(f"orbital_manipulation param: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    if args.action == "get":
        return _run(args, lambda c: format_value(c.get(node, args.key)))
    if args.action == "describe":
        return _run(args, lambda c: describe_text(node, args.key, c.describe(node, args.key)))

    def set_(c):
        c.set(node, args.key, value)
        return f"{node} {args.key} = {format_value(c.get(node, args.key))}"
    return _run(args, set_)


def _add_param(parser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    for action, help_text in (("get", "print a parameter's value"), ("set", "set a live parameter"),
                              ("describe", "type, read-only or live, range")):
        p = sub.add_parser(action, help=help_text, description=help_text)
        p.add_argument("node", metavar="NODE", help="e.g. /vfi_controller, /needle_arm/arm_interface")
        p.add_argument("key", metavar="KEY", help="dotted parameter name, e.g. controller.rate_hz")
        if action == "set":
            p.add_argument("value", metavar="VALUE", help="YAML: 2.5, true, [0.1, 0.2], text")
        _add_timeout(p)
    sub.add_parser("table", help="every parameter of the spec: type, default, range, unit, description",
                   description="the parameter reference (docs/reference/parameters.md), offline")


def _add_mode(parser) -> None:
    parser.add_argument("mode", choices=MODES, help="fixed RCMs or orbital manipulation (from the next step)")
    _add_timeout(parser)


@dataclass(frozen=True)
class Command:
    """A subcommand of cli.py: ``add_arguments(parser)``, then ``main(args)`` -> exit code."""
    add_arguments: Callable
    main: Callable


hold = Command(_add_timeout, lambda args: _run(args, lambda c: c.trigger("/controller/hold")))
resume = Command(_add_timeout, lambda args: _run(args, lambda c: c.trigger("/controller/resume")))
mode = Command(_add_mode, lambda args: _run(args, lambda c: c.set_mode(args.mode)))
param = Command(_add_param, _param)
