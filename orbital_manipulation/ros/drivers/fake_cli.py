"""``orbital_manipulation fake-driver ros2_control|sas --arm needle_arm``: one arm's driver fake.

It reads the arm's section of the parameter file (``/<arm>/arm_interface``: the ``ros2_control`` or
``sas`` topics, joints and period; the cell's start joints and limits) so that the graph started
with the same file finds it. ``--fault`` starts with a fault; change it while running with
``ros2 param set /<arm>/fake_<kind> fault stall|freeze|nan|none``.

A fake runs as the driver it stands for does: at SCHED_FIFO priority (``--sched-priority``, default
45: ros2_control's controller manager runs its update thread at FIFO 50; ours stays below the control
host's loop), falling back to normal scheduling with one warning, and on rclpy's EventsExecutor. At
normal priority beside the host's real-time threads, on two saturated cores, a fake received 90-180
of 1000 set-points/s and its states came late (docs/notebook/drivers_measured.md): the fault was
the fake's, not the host's.
"""

from __future__ import annotations

import math
import os

from orbital_manipulation.core.cell import Cell
from orbital_manipulation.core.config import merge_files, node_parameters
from orbital_manipulation.core.parameters import validate_node
from orbital_manipulation.core.spec import ConfigError

DEFAULT_ARM = {"ros2_control": "needle_arm", "sas": "light_guide_arm"}
FAKE_PRIORITY = 45


def realtime_fake(priority: int) -> list[str]:
    """SCHED_FIFO for this process's thread before rclpy starts (its threads inherit it); the warnings."""
    from orbital_manipulation.ros.realtime import apply_realtime

    return [w.replace("the loop", "the fake driver") for w in apply_realtime(priority, [])]


def spin_fake(node, done) -> None:
    """Spin ``node`` on rclpy's EventsExecutor until ``done()`` (rclpy's shutdown ends it too)."""
    import rclpy
    from rclpy.experimental import EventsExecutor

    ex = EventsExecutor()
    ex.add_node(node)
    try:
        while rclpy.ok() and not done():
            ex.spin_once(timeout_sec=0.05)
    finally:
        ex.shutdown()


def add_arguments(p) -> None:
    p.add_argument("kind", choices=("ros2_control", "sas"), help="which driver to fake")
    p.add_argument("--arm", choices=("needle_arm", "light_guide_arm"), help="the arm (default: needle_arm for "
                   "ros2_control, light_guide_arm for sas)")
    p.add_argument("--config", help="parameter file layered over config/default.yaml")
    p.add_argument("--period", type=float, help="s per update (default: the arm's configured period)")
    p.add_argument("--lag-periods", type=int, default=1, help="the state is the command of this many periods ago")
    p.add_argument("--fault", choices=("none", "stall", "freeze", "nan"), default="none")
    p.add_argument("--sched-priority", type=int, default=FAKE_PRIORITY,
                   help="SCHED_FIFO priority of the fake (0: normal scheduling; needs root or CAP_SYS_NICE)")
    p.add_argument("--limits-margin-deg", type=float, default=0.0,
                   help="sas: publish limits this much wider (< 0: narrower) than the configured ones")


def fake_for(kind: str, arm: str, config=None, period=None, lag_periods: int = 1, fault: str = "none",
             limits_margin_deg: float = 0.0, record: bool = False):
    """The fake driver node for ``arm`` as the parameter file configures its backend (rclpy initialised)."""
    from orbital_manipulation.core.parameters import NODE_SCHEMAS
    from orbital_manipulation.ros.drivers.fakes import FakeRos2Control, FakeSas

    data = merge_files(config)
    params = validate_node(node_parameters(data, "arm_interface", f"/{arm}"), NODE_SCHEMAS["arm_interface"])
    cell = Cell.from_config(params["cell"])
    i = cell.names.index(arm)
    sl = cell.slices[i]
    section = params[kind]
    period = section["period"] if period is None else period
    common = dict(q0=cell.q0[sl], period=period, lag_periods=lag_periods, fault=fault, record=record,
                  namespace=f"/{arm}")
    if kind == "ros2_control":
        return FakeRos2Control(command_topic=section["command_topic"], state_topic=section["state_topic"],
                               joints=section["joints"], **common)
    margin = math.radians(limits_margin_deg)
    return FakeSas(prefix=section["prefix"], lower=cell.lower[sl] - margin, upper=cell.upper[sl] + margin, **common)


def main(args) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import ExternalShutdownException

    arm = args.arm or DEFAULT_ARM[args.kind]
    if args.period is not None and not (math.isfinite(args.period) and args.period > 0):
        print(f"fake-driver: --period must be a positive number of seconds, got {args.period!r}")
        return 2
    warnings = realtime_fake(args.sched_priority)
    rclpy.init()
    try:
        node = fake_for(args.kind, arm, args.config, args.period, args.lag_periods, args.fault,
                        args.limits_margin_deg)
    except ConfigError as exc:
        print(f"fake-driver: bad configuration: {exc}")
        rclpy.try_shutdown()
        return 2
    node.get_logger().info(f"fake {args.kind} driver for {arm}: command {node.command_topic}, state "
                           f"{node.state_topic}, {1e3 * node.period:g} ms, fault {args.fault}")
    for w in warnings:
        node.get_logger().warning(w)
    try:
        spin_fake(node, lambda: False)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
