"""The control host's publisher thread: each cycle's record, published in the loop's slack.

``RecordBatch`` packs a full-rate stream into ``trajectory_msgs/JointTrajectory`` batches;
``HostPublisher`` (a part of ``ControlHost``, ros/control_host.py) is the publisher thread's
work: it takes the loop's records from a deque and publishes the topic contract through the
hosted nodes, one unit (a message or two) at a time, so the loop thread never waits for it
(docs/reference/control_host.md).
"""

from __future__ import annotations

import os
import time

import numpy as np
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from orbital_manipulation.ros.msgs import float_array, joint_state_msg, set_stamp, time_msg
from orbital_manipulation.ros.realtime import apply_realtime, publisher_cpus

#: s: a full-rate batch is published at the latest this long after its first sample
BATCH_MAX_AGE = 0.05
#: s: the publisher starts a unit of a record (a message or two) only this long or longer before
#: the loop's GIL reserve begins (a unit costs 20-150 us; the reserve absorbs an overlong one)
PUBLISH_SLOT = 150e-6
#: records: with this many waiting, the publisher works without waiting for the loop's slack (a
#: slow machine leaves too little of it; the record must not be lost: the loop then waits instead)
PUBLISH_BACKLOG = 20


class RecordBatch:
    """The host's full-rate record of one stream in ``trajectory_msgs/JointTrajectory`` batches:
    ``joint_names`` both arms' joints, one point per cycle (``positions``, ``velocities``; a hold
    has no positions), ``header.stamp`` the first sample's stamp and each point's
    ``time_from_start`` its own stamp minus that one (ns exact). One message per ``size`` cycles
    instead of one per cycle: a publish is the expensive part of the publisher thread (and of the
    recorder's), and the batches keep every sample (``bags/io.py`` ``joint_points`` unpacks
    them)."""

    def __init__(self, publisher, names, size: int, first: int | None = None):
        self.publisher, self.names, self.size = publisher, list(names), int(size)
        self.samples: list = []     # (stamp ns, JointTrajectoryPoint): each point built as it comes
        self.started = 0.0          # monotonic time the first sample of the batch was added
        self._limit = max(1, int(first)) if first else self.size   # the first batch may be shorter

    def add(self, stamp_ns: int, position, velocity) -> bool:
        """Adds one sample; publishes the batch when it is full (then returns True)."""
        if not self.samples:
            self.started = time.monotonic()
        pt = JointTrajectoryPoint()
        pt.positions = float_array(position)
        pt.velocities = float_array(velocity)
        self.samples.append((int(stamp_ns), pt))
        if len(self.samples) >= self._limit:
            self._limit = self.size
            self.publish()
            return True
        return False

    def publish(self) -> None:
        samples, self.samples = self.samples, []
        msg = JointTrajectory()
        msg.joint_names = self.names
        t0 = samples[0][0]
        set_stamp(msg.header.stamp, t0)
        for stamp, pt in samples:
            pt.time_from_start.sec, pt.time_from_start.nanosec = divmod(stamp - t0, 1_000_000_000)
        msg.points = [pt for _, pt in samples]
        self.publisher.publish(msg)


class HostPublisher:
    """The publisher thread's methods of ``ControlHost`` (which owns the state they use: the
    ``records`` deque, ``batches``, the hosted nodes, the per-arm decimation state)."""

    def _run_publisher(self) -> None:
        """Publishes the records in the loop's slack, one unit of work at a time (``publish_units``:
        a message or two): a unit is started only when at least ``PUBLISH_SLOT`` remains before
        the loop's GIL reserve; otherwise (and when there is no record) this thread waits for the
        end of the loop's next cycle (``_wait_for_cycle_end``, on a lock, not on the GIL).
        With ``PUBLISH_BACKLOG`` records waiting it works at once: the record comes first."""
        if self.priority > 1:
            apply_realtime(self.priority - 1, [])     # refused: the loop thread says so once
        cpus = publisher_cpus(self.publisher_cpus, self.cpus)
        if cpus is not None:
            try:
                os.sched_setaffinity(0, cpus)
            except OSError:
                pass          # a CPU the machine lacks: the loop thread warns about its own request
        records = self.records
        units = None          # the record being published: its remaining units
        while self._running or records or units is not None:
            if self._running:
                live = self.loop_thread.is_alive()
                wait = self.next_deadline - self.gil_reserve - time.monotonic()
                if (units is None and not records) or (live and wait < PUBLISH_SLOT and len(records) < PUBLISH_BACKLOG):
                    if units is None:
                        # a stalled loop: what is batched goes out
                        self._flush_batches(time.monotonic() - BATCH_MAX_AGE)
                    if live:
                        self._wait_for_cycle_end()
                    else:
                        time.sleep(BATCH_MAX_AGE)
                    continue
            try:
                if units is None:
                    item = records.popleft()
                    units = self.publish_units(*item)
                if next(units, None) is None:
                    units = None
                    self._flush_batches(item[0] - BATCH_MAX_AGE)
            except Exception as exc:  # noqa: BLE001 - e.g. the context shut down under us
                units = None
                if not self._running:
                    return
                if self._pub_error != repr(exc):
                    self._pub_error = repr(exc)
                    import traceback

                    self.log.error("publishing failed:\n" + traceback.format_exc())

    def _wait_for_cycle_end(self) -> None:
        """Block (without the GIL) until the loop ends a cycle: ``_cycle_end`` is a lock the loop
        releases at the end of each cycle and this acquire takes again (a release from an earlier
        cycle lets it through at once; the caller then looks at the slack again). Waiting on the
        GIL instead would hand this thread the GIL whenever the loop releases it mid-cycle: numpy
        releases it in every BLAS call (``@``, ``dot``, ``linalg.norm``), even on 3-vectors."""
        self._cycle_end.acquire(timeout=BATCH_MAX_AGE)

    def _flush_batches(self, older_than: float | None = None) -> None:
        """Publish the partial full-rate batches whose first sample is older than ``older_than``
        (monotonic s; a full one went out when it filled); None: every non-empty batch."""
        if not self.record_full_rate:
            return
        for b in self.batches:
            if b.samples and (older_than is None or b.started < older_than):
                b.publish()

    def publish(self, now, read_stamp, q_read, v_read, ticks, changes) -> None:
        """Everything one cycle's record has to publish, at once."""
        for _ in self.publish_units(now, read_stamp, q_read, v_read, ticks, changes):
            pass

    def publish_units(self, now, read_stamp, q_read, v_read, ticks, changes):
        """``publish`` as a generator: it yields (True) after each unit of work that may take
        tens of microseconds (a message published), so the publisher thread can stop between them
        for the loop (``_run_publisher``)."""
        ctl = self.controller
        if self.record_full_rate and q_read[0] is not None and q_read[1] is not None:
            if self.batches[0].add(read_stamp, np.concatenate(q_read),
                                   () if v_read[0] is None or v_read[1] is None else np.concatenate(v_read)):
                yield True
        for t in ticks:
            # the status dict is built only when the controller publishes one (a change, or due)
            ctl.handle_tick(t, None if t.waited else (lambda t=t: self.status(t)), publish_command=False)
            yield True
            cmd = t.command
            if cmd is None:
                continue
            if self.record_full_rate:
                if self.batches[1].add(cmd.stamp_ns, () if cmd.q_des is None else np.concatenate(cmd.q_des),
                                       np.concatenate(cmd.qdot)):
                    yield True
            kind = "hold" if cmd.q_des is None else "step"
            if kind != self._last_kind or now - self._last_servo >= self.arms[0].period:
                self._last_kind, self._last_servo = kind, now
                ctl.publish_command(cmd)
                yield True
        for i, arm in enumerate(self.arms):
            q = q_read[i]
            if q is None:
                continue
            stamp = None
            if now - self._last_js[i] >= arm.period:
                self._last_js[i] = now
                stamp = time_msg(read_stamp)
                arm.pub_js.publish(joint_state_msg(arm.names, q, v_read[i], stamp=stamp))
                yield True
            if now - self._last_cp[i] >= arm.cp_period:
                self._last_cp[i] = now
                p, R = arm.publish_cp(q, stamp or time_msg(read_stamp))
                if i == 0 and self.hosted_bridge:
                    self.bridge.feed_tip(p, R)      # what /needle_arm/measured_cp carries
                yield True
        if self.hosted_bridge and self.bridge.publish_processed():
            yield True
        for i, state in changes:
            self.arms[i].set_state(*state)
