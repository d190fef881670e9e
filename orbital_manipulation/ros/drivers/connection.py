"""What every real-arm driver connection shares: the state subscription, the command publisher and
the sender that publishes the guard's set-point once per driver period.

The sender is ``send(now)``. In the composed layout the control host's loop thread calls it every
cycle, after the cycle's command (``start(sender=False)``), as a ros2_control controller manager
calls its hardware interfaces' ``write()``: the set-point leaves in the cycle that planned it, on
the loop's period grid, at the loop's priority. A thread of its own (the distributed layout's
arm_interface, ``start()``) shared the interpreter lock with the host's real-time threads and,
at normal priority beside their SCHED_FIFO, made 110-330 set-points/s at any period
(docs/notebook/drivers_measured.md).

The state, likewise: a hosted connection (``hosted=True``) subscribes on a node of its own that no
executor spins, and the loop thread takes the newest state at the start of each cycle
(``poll``, the raw message decoded by the Jazzy typestore, as the hosted haptic bridge takes its
device samples), as ``read()`` would; the host's executor then never competes with the loop for
the interpreter lock at the driver's rate.

A connection feeds a ``devices.arm_backend.GuardedBackend`` (whose ``DriverGuard`` does every
check) and is the only rclpy part of a real arm: the distributed layout's arm_interface and the
composed control host both create one per arm with ``make_connection``. Times are
``time.monotonic()`` everywhere (the guard compares state, plan and send times).

Start-up errors: ``error`` becomes (exit code, message) and ``on_error`` is called once: exit 2 for
a configuration that does not match the driver (a joint missing from the state, narrower driver
limits), exit 1 for a state that never comes within ``connect_timeout`` (0 = wait for ever).
"""

from __future__ import annotations

import threading
import time

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from orbital_manipulation.bags.io import decode_cdr
from orbital_manipulation.ros.realtime import request_cpu_latency

EXIT_NO_STATE, EXIT_MISMATCH = 1, 2
STATE_TYPE = "sensor_msgs/msg/JointState"

#: commands: reliable, the newest only (a JointGroupPositionController subscribes with the system
#: default QoS, reliable; sas_robot_driver with depth 1: docs/notebook/drivers.md)
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: states: best effort matches both a reliable and a best-effort publisher; a late state is no use
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)


class DriverConnection:
    """State in -> ``guard.on_state``; ``guard.due`` -> command out, from a thread at the driver period."""

    kind = "driver"

    def __init__(self, node, backend, state_topic: str, command_topic: str, connect_timeout: float = 0.0,
                 on_error=None, hosted: bool = False):
        self.node, self.backend, self.guard = node, backend, backend.guard
        self.state_topic, self.command_topic = state_topic, command_topic
        self.connect_timeout = float(connect_timeout)
        self.on_error = on_error
        self.error = None
        self.states = 0
        self.sent_log = None         # a list: every set-point sent, (time, values) (tests, measurements)
        self.pub = node.create_publisher(Float64MultiArray, command_topic, COMMAND_QOS)
        self.hosted = hosted
        self._input = None
        if hosted:      # taken by the host's loop (poll); no executor spins this node
            self._input = Node(f"{backend.guard.name}_driver_input", namespace=node.get_namespace(),
                               context=node.context, start_parameter_services=False)
            self.sub = self._input.create_subscription(JointState, state_topic, lambda msg: None, STATE_QOS)
        else:
            self.sub = node.create_subscription(JointState, state_topic, self._on_state, STATE_QOS)
        # relative names resolve in the node's namespace (/needle_arm/joint_states): name them so
        self.state_topic, self.command_topic = self.sub.topic_name, self.pub.topic_name
        self.guard.source = self.state_topic
        self._stop = threading.Event()
        self._thread = None
        self._started = None

    # ------------------------------------------------------------ state
    def positions(self, msg):
        """The arm's joint positions in our order from a driver state, or None (``fail`` says why)."""
        raise NotImplementedError

    def _on_state(self, msg, now: float | None = None) -> None:
        if self.error is not None:
            return
        q = self.positions(msg)
        if q is not None:
            self.states += 1
            self.guard.on_state(time.monotonic() if now is None else now, q)

    def poll(self, now: float) -> bool:
        """(Hosted; the host's loop thread.) The newest state that arrived since the last call, if
        any, to the guard, stamped with its arrival (the middleware's ``received_timestamp``, on the
        system clock, moved onto ``time.monotonic()``; at most ``now``): the guard's state timeout
        counts from when the state came, not from the cycle that took it. Older ones are dropped, as
        a depth-1 queue would."""
        handle, taken = self.sub.handle, None
        while True:
            with handle:         # what rclpy's executors do to take a message
                newer = handle.take_message(JointState, True)
            if newer is None:
                break
            taken = newer
        if taken is None:
            return False
        raw, info = taken
        received = info.get("received_timestamp") if isinstance(info, dict) else None
        t = now if not received else min(now, now - 1e-9 * (time.time_ns() - int(received)))
        self._on_state(decode_cdr(raw, STATE_TYPE), t)
        return True

    def fail(self, code: int, message: str) -> None:
        """A start-up error: the guard holds for good, the node is told once."""
        if self.error is not None:
            return
        self.error = (code, message)
        self.guard.fault(time.monotonic(), message)
        if self.on_error is not None:
            self.on_error(code, message)

    @property
    def connected(self) -> bool:
        return self.guard.reference is not None

    # ------------------------------------------------------------ the sender
    def start(self, sender: bool = True) -> None:
        """Begin: the connect timeout counts from here; ``sender``: a thread of its own calls
        ``send`` (else the caller does, at least once per driver period)."""
        self._started = time.monotonic()
        if not sender:
            return
        # the sender sleeps a period between set-points: on an idle VM a sleeping CPU wakes so late
        # (hundreds of ms, seen on this kind of machine) that the state goes stale and the driver
        # starves; a PM QoS request keeps the CPUs awake while the connection runs (as the composed
        # host's loop does: docs/reference/control_host.md); refused without root: one warning
        self._cpu_latency = request_cpu_latency(0, self.node.get_logger())
        self._thread = threading.Thread(target=self._run, name=f"{self.guard.name} {self.kind} sender", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if getattr(self, "_cpu_latency", None) is not None:
            self._cpu_latency.close()
            self._cpu_latency = None
        if self._input is not None:
            self._input.destroy_node()
            self._input = None

    def _run(self) -> None:
        period = self.guard.period
        while not self._stop.is_set():
            # the guard keeps the period grid (a late send is caught up once, not skipped)
            due = self.guard.next_due
            delay = (due if due > -1e300 else time.monotonic() + period) - time.monotonic()
            if delay > 0.0:
                self._stop.wait(min(delay, period))
            self.send(time.monotonic(), 0.5 * period)

    def send(self, now: float, slack: float) -> bool:
        """The guard's set-point, if one is due at ``now`` (``slack``: how early a call may take the
        next one; half the caller's own period); True if one was published."""
        self.check_connected(now)
        sp = self.guard.due(now, slack)
        if sp is None:
            return False
        msg = Float64MultiArray()
        msg.data = sp.tolist()
        self.pub.publish(msg)
        if self.sent_log is not None:
            self.sent_log.append((now, msg.data))
        return True

    def check_connected(self, now: float) -> None:
        if self.connect_timeout > 0.0 and not self.connected and self.error is None and \
                now - self._started > self.connect_timeout:
            self.fail(EXIT_NO_STATE, f"{self.guard.name}: no joint state on {self.state_topic} within "
                                     f"{self.connect_timeout:g} s (is the {self.kind} driver running?)")
