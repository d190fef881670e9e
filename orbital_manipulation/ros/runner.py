"""Running a node: ``run_node`` and the console scripts' ``main``.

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
"""

from __future__ import annotations

import os
import signal
import sys
import traceback

from orbital_manipulation.core.spec import ConfigError
from orbital_manipulation.ros.node import check_params_file, params_files, safe_environment

# exit codes
EXIT_OK, EXIT_BUG, EXIT_CONFIG, EXIT_STARTUP = 0, 1, 2, 3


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
        # a record into its MCAP chunk (a corrupt bag); a second one raises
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
        # rclpy's EventsExecutor (C++ event queue) by default: the SingleThreadedExecutor's
        # wait-set rebuild per callback dominates a node's CPU (docs/notebook/node_toolkit.md).
        # OM_EXECUTOR=single|multi switches back.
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
