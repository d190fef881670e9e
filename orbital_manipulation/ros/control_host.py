"""control_host: the composed layout's real-time control host, the ros2_control way.

    ros2 run orbital_manipulation control_host --ros-args --params-file config/default.yaml

One process holds three rclpy nodes, each with its own name, namespace and parameter section
(as when they run alone): ``/vfi_controller`` (``nodes/vfi_controller.py``, ``hosted=True``),
``/needle_arm/arm_interface`` and ``/light_guide_arm/arm_interface`` (``nodes/arm_interface.py``,
``hosted=True``), plus ``/control_host`` for the host's own parameters. Like a ros2_control
controller manager calling its hardware interfaces, one **loop thread** runs every period T
(``controller.rate_hz``) against absolute deadlines (not an executor timer):

    read both arm backends (devices/arm_backend.py) -> ControlLoop.tick -> Controller.step
    -> command both backends                                      (same thread, same cycle)

so both arms execute every coordinated step in the same cycle, and nothing in that thread waits
on the network, a log line or a bag write. A cycle that finds itself more than one period late
(a stall) re-phases its deadlines instead of running a burst of catch-up cycles (counted in the
status as ``missed_periods``).

Threads:
    loop        the cycle above; optional SCHED_FIFO priority (``sched_priority`` > 0) and CPU
                affinity (``cpu_affinity``) applied to this thread only. Where the OS refuses
                (no root / CAP_SYS_NICE, a CPU not in the process's set) the host logs one
                warning and runs with normal scheduling.
    publisher   takes each cycle's record from a bounded queue (``publish_queue`` cycles; when
                full the newest record is dropped and counted, ``publish_dropped`` in the status:
                the loop never waits for it) and publishes the topic contract through the nodes
                (``HostPublisher``, ros/host_records.py).
    main        rclpy's executor: services (controller/set_orbital, hold, resume), the hosted
                haptic bridge's buttons and watchdog (or ``/needle_arm/servo_cp``); the loop thread
                itself takes the device samples (``HapticBridgeNode.process_device``), in its GIL
                reserve (``DEVICE_EARLY``) and at the cycle's start.

The GIL. The three threads share one interpreter lock, and a loop thread that wakes at its
deadline while another thread holds the lock waits for it; that wait, not the OS, was most of
the loop's lateness (docs/reference/control_host.md). So the loop **reserves the GIL**: it wakes
``gil_reserve_us`` before its deadline, takes the lock (waiting, if it must, for the holder's
current piece of work, inside the reserve), and sleeps out the rest of the reserve holding it
(``sleep_holding_gil``); the cycle then starts on time and runs to its end without a hand-over.
Python's cyclic garbage collector is off while the loop runs (``start``; reference counting
frees what the cycles allocate, and a collection would run inside whichever thread allocates).
The publisher works in the loop's slack: it starts a unit of a record only when at least
``PUBLISH_SLOT`` remains before the reserve begins, and otherwise waits (on a lock, not on the
GIL) for the end of the loop's next cycle.

What is published, and at which rate (the contract topics stay; what is decimated is said here):
    /controller/servo_jp       JointTrajectory, both arms (12 joints), one point per command of the
                               loop (full rate; positions empty for a hold), ``record_batch``
                               points per message: the record of what was commanded
    /controller/measured_js    JointTrajectory, both arms, one point per cycle as read by the loop
        (these two are what the safety replay, ``bags/samples.py`` ``check_bag``, reads:
        every coordinated step, both halves in one message; ``record_full_rate: false`` turns
        them off)
    /<arm>/measured_js         decimated to arm_interface ``rate_hz`` (default 100 Hz)
    /<arm>/measured_cp         arm_interface ``cp_rate_hz``
    /<arm>/servo_jp            decimated to arm_interface ``rate_hz``, plus every change between
                               step and hold (so a hold is never missing from the record)
    /<arm>/status              on change
    /controller/status, margins, rcm   vfi_controller ``publish_rate_hz`` and on every change
    /controller/mode, margin_names, registration, /robot_description   latched, on change
So the consumers that need 100 Hz (eye model, haptic bridge anchoring, status, the launcher's
monitor) never subscribe to a 1 kHz stream; at 1 kHz only the two packed streams (and their
recorder subscriptions) run at the control rate.

Faults: a backend ``read`` that raises, or returns NaN / wrong length / out-of-limit positions,
holds both arms in the same cycle naming the arm (ControlLoop reason ``rejected``); a backend
``command`` that raises or refuses holds both arms in the same cycle (``<arm> command failed``);
a step longer than ``vfi_controller.step_deadline`` x T holds (``step overrun``). The sim
backends' command timeout is inside this process: if the host dies, they die with it. A real
arm's driver must run its own watchdog (see docs/reference/control_host.md).

Real backends (``ros2_control`` | ``sas``, devices/driver_guard.py): the two guards are paired (both
arms hold together); a guard's hold is a rejected state for the loop, so /controller/status,
/diagnostics and ``/<arm>/status`` name the arm and the reason (``drivers`` in the status: each
guard's state). /controller/resume also resumes the guards (a refusal is in the response). Once no
guard holds, a restarted guard has the RCMs re-registered at the measured joints (published on
/controller/registration) and the step a hold interrupted is dropped. The loop thread itself sends
each driver's due set-point at the end of the cycle's command (``DriverConnection.send``), as a
controller manager writes to its hardware interfaces: on the loop's grid and at its priority. A
driver error of a hosted arm (a joint missing: 2, no state within ``connect_timeout``: 1) is the
host's exit code.
"""

from __future__ import annotations

import collections
import gc
import os
import sys
import threading
import time

import numpy as np
from trajectory_msgs.msg import JointTrajectory

from orbital_manipulation.core.controller import StartupError
from orbital_manipulation.core.spec import ConfigError
from orbital_manipulation.ros.host_drivers import HostDrivers
from orbital_manipulation.ros.host_records import HostPublisher, RecordBatch
from orbital_manipulation.ros.interfaces import ARMS, PACKED_COMMAND_TOPIC, PACKED_JOINT_TOPIC, qos_profile, relative
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.nodes.arm_interface import ArmInterface
from orbital_manipulation.ros.nodes.vfi_controller import VFIController
from orbital_manipulation.ros.realtime import (
    apply_realtime,
    request_cpu_latency,
    sleep_holding_gil,
    threads,
)
from orbital_manipulation.ros.runner import EXIT_STARTUP, run_node

#: Python's GIL hand-over interval while the host runs (default 5 ms): a loop thread waking at its
#: deadline waits at most this long for the publisher or executor thread to let go of the GIL;
#: shorter intervals make the loop hand it over more often while it computes (docs/reference/control_host.md)
GIL_SWITCH_INTERVAL = 1e-3
#: cycles over which the status reports the loop thread's CPU time per cycle (median, p99)
CPU_WINDOW = 1000
#: s: the loop takes the device samples that came before its cycle already in its GIL reserve
#: when at least this long remains of it (their maths is then off the path from a sample to its
#: command), and again at the cycle's start (those that came since)
DEVICE_EARLY = 100e-6


class HostNode(OMNode):
    """/control_host: the host's own parameters (validated; see core/parameters.py)."""

    def __init__(self):
        super().__init__("control_host")
        cpus = self.params["cpu_affinity"]
        for k, c in enumerate(cpus):
            if not float(c).is_integer():
                raise ConfigError(f"cpu_affinity[{k}]", f"expected a CPU number, got {c!r}")
        self.params["cpu_affinity"] = [int(c) for c in cpus]


class ControlHost(HostPublisher, HostDrivers):
    """The composed layout in one process (see the module docstring). ``run_node`` spins
    ``ros_nodes`` and calls ``cleanup()``; ``exit_code`` set by the loop stops it."""

    def __init__(self, start: bool = True):
        self._exit_code = None
        self.arms = []
        self.host = HostNode()
        hp = self.host.params
        self.hosted_bridge = bool(hp["hosted_bridge"])
        self.controller = VFIController(hosted=True, subscribe_target=not self.hosted_bridge)
        self.arms = [ArmInterface(namespace=f"/{a}", hosted=True) for a in ARMS]
        self.ros_nodes = (self.host, self.controller, *self.arms)
        self._guarded = [hasattr(a.backend, "guard") for a in self.arms]
        self.guards = [a.backend.guard for a, g in zip(self.arms, self._guarded) if g]
        self.drivers = [a.driver for a in self.arms if a.driver is not None]   # sent from the loop (cycle)
        if self.guards:
            self._connect_guards()
        if self.hosted_bridge:
            # the haptic bridge in this process: the loop thread takes its device samples and
            # hands each target to the step (cycle -> _read_device): device -> arm command is one
            # topic hop (the device's), not three
            from orbital_manipulation.ros.nodes.haptic_bridge import HapticBridgeNode

            self.bridge = HapticBridgeNode(target_sink=self.controller.loop.set_target)
            self.controller.report_sink = self.bridge.feed_controller
            self.ros_nodes += (self.bridge,)
        for k, (node, a) in enumerate(zip(self.arms, self.controller.cell.names)):
            if node.arm_name != a:
                raise ConfigError("arm", f"/{a}/arm_interface has arm: {node.arm_name} (expected {a})")
        self.loop = self.controller.loop
        self.cell = self.controller.cell
        self.period = self.loop.period
        self.priority = int(hp["sched_priority"])
        self.cpus = hp["cpu_affinity"]
        self.publisher_cpus = hp["publisher_cpus"]
        self.record_full_rate = bool(hp["record_full_rate"])
        self.log = self.host.get_logger()
        # the records of the cycles for the publisher: deque.append/popleft are atomic, so the
        # loop hands a record over without a queue's lock and condition (see _run_publisher)
        self.records: collections.deque = collections.deque()
        self.queue_size = int(hp["publish_queue"])
        self.gil_reserve = 1e-6 * float(hp["gil_reserve_us"])
        self.next_deadline = time.monotonic()   # the loop's next deadline (read by the publisher)
        self.dropped = 0
        self.missed_periods = 0
        self.max_late = 0.0                 # s: the latest a cycle started after its deadline
        self.cycles = 0
        self.cycle_cpu = np.zeros(CPU_WINDOW)   # s: CPU time of the last CPU_WINDOW cycles (loop thread)
        self.realtime = "normal"
        self.fault = [None, None]           # why arm i's backend failed this cycle (read / command)
        self.arm_state = [("holding", "no command yet")] * 2
        self._running = True                # False: the loop and then the publisher end
        self._cycle_end = threading.Lock()    # released by the loop at the end of each cycle
        self._cycle_end.acquire()
        self._zero = [np.zeros(len(n)) for n in self.loop.names]
        if self.record_full_rate:
            # the command stream's first batch is half a batch: the two streams then fill (and
            # publish, ~0.1 ms each) in different cycles
            size = int(hp["record_batch"])
            self.batches = [RecordBatch(self.controller.create_publisher(JointTrajectory, relative(topic),
                                                                         qos_profile("packed_pub")),
                                        self.cell.joint_names, size, first)
                            for topic, first in ((PACKED_JOINT_TOPIC, None), (PACKED_COMMAND_TOPIC, size // 2))]
        # per-arm decimation state (publisher thread)
        self._last_js = [0.0, 0.0]
        self._last_cp = [0.0, 0.0]
        self._last_servo = 0.0
        self._last_kind = None
        self._pub_error = None
        self._bridge_error = None
        self.loop_thread = threading.Thread(target=self._run_loop, name="om-control-loop", daemon=True)
        self.pub_thread = threading.Thread(target=self._run_publisher, name="om-publisher", daemon=True)
        self.log.info(f"control host: {1.0 / self.period:.0f} Hz loop thread, "
                      + (f"SCHED_FIFO {self.priority}" if self.priority else "normal scheduling")
                      + (f", CPUs {self.cpus}" if self.cpus else "")
                      + f"; GIL reserve {1e6 * self.gil_reserve:.0f} us; publisher queue {self.queue_size} cycles"
                      + ("" if self.record_full_rate else "; full-rate record OFF"))
        if start:
            self.start()

    @property
    def exit_code(self):
        """The loop's exit code, or a hosted arm's (a driver error: exit 2 mismatch, 1 no state)."""
        if self._exit_code is not None:
            return self._exit_code
        return next((a.exit_code for a in self.arms if a.exit_code is not None), None)

    @exit_code.setter
    def exit_code(self, code) -> None:
        self._exit_code = code

    def start(self) -> None:
        self._dma = request_cpu_latency(int(self.host.params["cpu_dma_latency_us"]), self.log)
        # the host's other threads stay off the loop's CPUs: this one (rclpy's executor), the ones
        # that exist already (Fast DDS's receive threads, made with the nodes) and, as they inherit
        # from this thread, the publisher (which then moves to the loop's CPUs: publisher_cpus);
        # with SCHED_FIFO, Fast DDS's threads run at priority - 2 (the device samples they receive
        # are on the latency path; measured: docs/reference/control_host.md)
        others = set(range(os.cpu_count() or 1)) - set(self.cpus) if self.cpus else set()
        for tid, name in threads():
            try:
                if others:
                    os.sched_setaffinity(tid, others)
                if self.priority > 2 and name.startswith("dds."):
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self.priority - 2))
            except OSError:
                pass          # refused: the loop thread warns about its own request
        sys.setswitchinterval(GIL_SWITCH_INTERVAL)
        gc.collect()
        gc.freeze()          # what start-up allocated is never scanned again by the collector
        # no cyclic collection while the loop runs: a collection runs in the thread whose
        # allocation triggers it, mostly the loop's (each a late cycle), and in steady state none
        # found garbage: reference counting frees what the loop and the publisher allocate
        # (measured: docs/reference/control_host.md)
        gc.disable()
        if self.priority > 1:
            # the host's Python threads share one GIL: a normal-priority thread preempted by other
            # load while it holds the GIL would stall the FIFO loop thread (priority inversion), so
            # the executor (this thread) and the publisher run at FIFO priority - 1
            for w in apply_realtime(self.priority - 1, []):
                self.log.warning(w.replace("the loop", "the executor thread"))
        self.pub_thread.start()
        self.loop_thread.start()

    # ------------------------------------------------------------ the loop thread
    def _run_loop(self) -> None:
        for w in apply_realtime(self.priority, self.cpus):
            self.log.warning(w)            # once, before the first cycle
        try:
            sched = os.sched_getscheduler(0)
            self.realtime = "SCHED_FIFO" if sched == os.SCHED_FIFO else "normal"
        except (OSError, AttributeError):
            pass
        T = self.period
        reserve = self.gil_reserve
        deadline = time.monotonic()
        last = deadline
        while self._running:
            deadline += T
            self.next_deadline = deadline
            delay = deadline - reserve - time.monotonic()
            if delay > 0:
                time.sleep(delay)          # releases the GIL
            if reserve > 0:
                if self.hosted_bridge and deadline - time.monotonic() > DEVICE_EARLY:
                    self._read_device()       # the samples that came: off the cycle's path (see cycle)
                sleep_holding_gil(deadline)   # the GIL is this thread's from here to the cycle's end
            now = time.monotonic()
            late = now - deadline
            if late > self.max_late:
                self.max_late = late
            if late > T:                   # a stall: re-phase, no burst of catch-up cycles
                self.missed_periods += int(late / T)
                deadline = now
            try:
                c0 = time.thread_time()
                self.cycle(now, now - last)
                self.cycle_cpu[self.cycles % CPU_WINDOW] = time.thread_time() - c0
            except StartupError as exc:
                self.log.error(f"start-up check failed at the measured joint states: {exc}")
                self.exit_code = EXIT_STARTUP
                return
            except Exception:              # a bug: stop the arms, say where, end the process
                import traceback

                self._hold_backends()
                self.log.error("control loop failed:\n" + traceback.format_exc())
                self.exit_code = 1
                return
            last = now

    def cycle(self, now: float, dt: float) -> None:
        """One cycle: read both backends (and the hosted bridge's device samples) -> tick ->
        command both; the record to the publisher."""
        loop = self.loop
        if self.hosted_bridge:
            self._read_device()
        for d in self.drivers:            # the drivers' newest states (as ros2_control's read())
            d.poll(now)
        q_read, v_read = [None, None], [None, None]
        for i, arm in enumerate(self.arms):
            b = arm.backend
            try:
                b.step(min(dt, arm.max_dt))
                q = b.read()
                v = getattr(b, "qdot", None)
            except Exception as exc:  # noqa: BLE001 - a failing driver is a hold, named
                self.fault[i] = f"backend read failed: {type(exc).__name__}: {exc}"
                loop.reject_state(i, self.fault[i])
                continue
            reason = loop.joint_state(i, q, time.time_ns(), now)
            if reason is None:
                q_read[i], v_read[i] = q, v
                if self.fault[i] and self.fault[i].startswith("backend read"):
                    self.fault[i] = None
            else:
                self.fault[i] = f"backend read: {reason}"
        read_stamp = time.time_ns()
        registration = self._supervise_drivers(q_read) if self.guards else None
        t = loop.tick(now)                 # the command is stamped when issued (system clock)
        if registration is not None and not t.registered:
            t.registered, t.registration_q, t.registration_stamp_ns = loop.mode, registration, read_stamp
        ticks = [t]
        if t.command is not None:
            failed = self._command(t.command)
            if failed is not None:
                t2 = loop.command_failed(failed[0], failed[1], now)
                self._hold_backends()
                ticks.append(t2)
        for d in self.drivers:            # the due set-points leave in the cycle that planned them
            d.send(now, 0.5 * self.period)
        changes = []
        for i, arm in enumerate(self.arms):
            if self._guarded[i] and arm.backend.status[0] != "following":
                state = ("holding", arm.backend.status[1])      # the guard's hold or wait, naming the arm
            elif self.fault[i]:
                state = ("holding", self.fault[i])
            elif self._guarded[i]:
                state = ("following", "")
            elif not arm.backend.holding:
                state = ("following", "")
            else:    # no command for command_timeout (e.g. a lockstep wait), or none yet
                state = ("holding", "no command yet" if self.arm_state[i][1] == "no command yet" else "command timeout")
            if state != self.arm_state[i]:
                self.arm_state[i] = state
                changes.append((i, state))
        self.cycles += 1
        if len(self.records) < self.queue_size:
            self.records.append((now, read_stamp, q_read, v_read, ticks, changes))
        else:
            self.dropped += 1
        if self._cycle_end.locked():
            self._cycle_end.release()       # the publisher, if it waits, goes on (see _wait_for_cycle_end)

    def _read_device(self) -> None:
        """The hosted haptic bridge's waiting device samples -> the loop's target (this cycle's).
        A bridge that raises is a bug: logged once per kind, the loop keeps the last target (and
        the bridge's own watchdog holds the needle once its samples stop counting)."""
        try:
            self.bridge.process_device()
        except Exception as exc:  # noqa: BLE001 - the loop must go on commanding (holding) the arms
            if self._bridge_error != repr(exc):
                self._bridge_error = repr(exc)
                import traceback

                self.log.error("haptic bridge failed on a device sample:\n" + traceback.format_exc())

    def _command(self, cmd):
        """Both backends get their half of ``cmd``; (arm, reason) of the first that fails, or None."""
        failed = None
        for i, arm in enumerate(self.arms):
            try:
                reason = arm.backend.command([] if cmd.q_des is None else cmd.q_des[i], cmd.qdot[i])
            except Exception as exc:  # noqa: BLE001
                reason = f"{type(exc).__name__}: {exc}"
            if reason is not None:
                self.fault[i] = f"command failed: {reason}"
                if failed is None:
                    failed = (i, reason)
            elif self.fault[i] and self.fault[i].startswith("command"):
                self.fault[i] = None
        return failed if cmd.kind != "hold" else None

    def _hold_backends(self) -> None:
        for i, arm in enumerate(self.arms):
            try:
                arm.backend.command([], self._zero[i])
            except Exception:  # noqa: BLE001 - the other arm must still get its hold
                pass

    # ------------------------------------------------------------ status
    def host_status(self) -> dict:
        n = min(self.cycles, CPU_WINDOW)
        cpu = (0.0, 0.0)
        if n:     # one sort, not np.percentile (much dearer, in the publisher thread)
            s = np.sort(self.cycle_cpu[:n])
            cpu = (1e6 * s[n // 2], 1e6 * s[min(n - 1, int(0.99 * n))])
        return {"layout": "composed", "scheduling": self.realtime, "cycles": self.cycles,
                "missed_periods": self.missed_periods, "max_late_us": round(1e6 * self.max_late, 1),
                "publish_dropped": self.dropped,
                "cycle_cpu_us": [round(float(cpu[0]), 1), round(float(cpu[1]), 1)],
                **({"drivers": {g.name: self.driver_status(g) for g in self.guards}} if self.guards else {})}

    def status(self, t) -> dict:
        st = self.loop.status(t)
        st.update(self.host_status())
        return st

    # ------------------------------------------------------------ shutdown
    def cleanup(self) -> None:
        """Stop the loop (the arms hold), let the publisher take what is queued, then stop it."""
        self._running = False
        if self.loop_thread.is_alive():
            self.loop_thread.join(timeout=2.0)
        gc.enable()
        self._hold_backends()
        if self.pub_thread.is_alive():
            self.pub_thread.join(timeout=2.0)
        if getattr(self, "_dma", None) is not None:
            self._dma.close()             # ends the CPU latency request
        try:
            self._flush_batches()           # the last partial batches of the record
        except Exception:  # noqa: BLE001 - the context may be shutting down already
            pass
        for n in self.ros_nodes:
            n.cleanup()


def main(args=None):
    sys.exit(run_node(ControlHost, "control_host", args))


if __name__ == "__main__":
    main()
