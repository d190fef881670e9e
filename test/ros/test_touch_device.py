"""The scripted touch_device as a real process over DDS: its pattern clock waits for the nodes
named in ``wait_for`` (the launcher names its recorder and the bridge, so a bag holds the pattern
from t = 0). Every wait is on received messages, with a timeout."""

from __future__ import annotations

import time

from geometry_msgs.msg import PoseStamped
from node_helpers import NodeProcess, Probe, write_params
from sensor_msgs.msg import Joy


def spin_until(probes, cond, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        for p in probes:
            p.spin_batch(10)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def test_the_pattern_clock_waits_for_every_named_subscriber(tmp_path):
    # clutch held from t = 0: the first engaged buttons message marks the clock's start
    extra = write_params(tmp_path / "device.yaml", {"/**/touch_device": {
        "clutch_schedule": [0.0, 1.0e9], "rate_hz": 100.0, "sched_priority": 0,
        "wait_for": {"measured_cp": ["late_listener"], "buttons": ["late_listener"]}}})
    first = Probe("first_listener")
    late = None
    device = NodeProcess("touch_device", tmp_path, extra)
    try:
        first.record(PoseStamped, "/touch/measured_cp")
        first.record(Joy, "/touch/buttons")
        # 50 samples (0.5 s of the device's clock) with only the first listener: without the wait,
        # the clock would have started at the first match and the clutch would be engaged
        spin_until([first], lambda: len(first.msgs["/touch/measured_cp"]) >= 50 and first.msgs["/touch/buttons"],
                   60.0, "50 device samples and a buttons message")
        assert not any(m.buttons[0] for m in first.msgs["/touch/buttons"]), "the clock started before late_listener"
        home = first.msgs["/touch/measured_cp"][0].pose.position
        assert all(m.pose.position == home for m in first.msgs["/touch/measured_cp"]), "moved before its clock"
        before_late = time.time_ns()      # the device stamps with the same (system) clock
        late = Probe("late_listener")
        late.record(PoseStamped, "/touch/measured_cp")
        late.record(Joy, "/touch/buttons")

        def engaged(p):
            return [m for m in p.msgs["/touch/buttons"] if m.buttons[0]]

        spin_until([first, late], lambda: engaged(late) and engaged(first), 60.0, "the clutch engaged")
        start = stamp(engaged(first)[0])
        # the clock started only after late_listener existed (by causality, whatever the machine's
        # load: its subscriptions had to be matched first), and not before, as the 50 samples show
        assert start > before_late, (start, before_late)
        assert "pattern clock started" in device.output()
    finally:
        assert device.stop() == 0, device.output()
        first.close()
        if late is not None:
            late.close()
