"""What every real-arm driver connection shares: the state subscription, the command publisher and
the sender thread that publishes the guard's set-point once per driver period.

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

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from orbital_manipulation.ros.realtime import request_cpu_latency

EXIT_NO_STATE, EXIT_MISMATCH = 1, 2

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
                 on_error=None):
        self.node, self.backend, self.guard = node, backend, backend.guard
        self.state_topic, self.command_topic = state_topic, command_topic
        self.connect_timeout = float(connect_timeout)
        self.on_error = on_error
        self.error = None
        self.states = 0
        self.sent_log = None         # a list: every set-point sent, (time, values) (tests, measurements)
        self.pub = node.create_publisher(Float64MultiArray, command_topic, COMMAND_QOS)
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

    def _on_state(self, msg) -> None:
        if self.error is not None:
            return
        q = self.positions(msg)
        if q is not None:
            self.states += 1
            self.guard.on_state(time.monotonic(), q)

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
    def start(self) -> None:
        self._started = time.monotonic()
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

    def _run(self) -> None:
        period = self.guard.period
        while not self._stop.is_set():
            # the guard keeps the period grid (a late send is caught up once, not skipped)
            due = self.guard.next_due
            delay = (due if due > -1e300 else time.monotonic() + period) - time.monotonic()
            if delay > 0.0:
                self._stop.wait(min(delay, period))
            now = time.monotonic()
            self.check_connected(now)
            sp = self.guard.due(now)
            if sp is not None:
                msg = Float64MultiArray()
                msg.data = sp.tolist()
                self.pub.publish(msg)
                if self.sent_log is not None:
                    self.sent_log.append((now, msg.data))

    def check_connected(self, now: float) -> None:
        if self.connect_timeout > 0.0 and not self.connected and self.error is None and \
                now - self._started > self.connect_timeout:
            self.fail(EXIT_NO_STATE, f"{self.guard.name}: no joint state on {self.state_topic} within "
                                     f"{self.connect_timeout:g} s (is the {self.kind} driver running?)")
