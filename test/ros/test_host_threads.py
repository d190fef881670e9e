"""The control host's thread mechanics (ros/control_host.py, docs/reference/control_host.md "The GIL"):
the loop's GIL reserve, and the hosted haptic bridge whose device samples the loop reads itself.
Real rclpy nodes over real DDS; every wait is on a condition, bounded by a deadline."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np


def test_sleep_holding_gil_keeps_the_other_python_threads_out():
    """While the loop sleeps out its reserve no other Python thread of the process runs: the
    cycle then starts on time whatever they were doing. (``time.sleep`` lets them run.)"""
    from orbital_manipulation.ros.realtime import sleep_holding_gil

    counter, stop, running = [0], threading.Event(), threading.Event()

    def spin():
        while not stop.is_set():
            counter[0] += 1
            if counter[0] > 1000:
                running.set()

    old = sys.getswitchinterval()
    # a waiting thread forces the GIL over only after this long: longer than everything below
    sys.setswitchinterval(1.0)
    th = threading.Thread(target=spin, daemon=True)
    try:
        th.start()
        assert running.wait(30.0), "the spinning thread never ran"
        before = counter[0]
        sleep_holding_gil(time.monotonic() + 0.02)
        held = counter[0] - before
        deadline = time.monotonic() + 30.0
        while counter[0] - before - held == 0 and time.monotonic() < deadline:
            time.sleep(0.01)             # releases the GIL: the spinner runs again
        released = counter[0] - before - held
    finally:
        stop.set()
        sys.setswitchinterval(old)
        th.join(30.0)
    assert held == 0, f"another thread ran {held} increments during sleep_holding_gil"
    assert released > 0, "the spinner did not run during time.sleep (the check above proves nothing)"
    t0 = time.monotonic()
    sleep_holding_gil(t0 - 1.0)          # a deadline in the past returns at once
    assert time.monotonic() - t0 < 1.0


def test_hosted_bridge_takes_device_samples_in_the_callers_thread_only():
    """Hosted (``target_sink`` given), the bridge's executor never sees the device topic: the
    samples wait in the subscription of /haptic_bridge/device_input until the host's loop calls
    ``process_device``, which turns each into a target stamped as the sample. What they publish (servo_cp)
    goes out with ``publish_processed``."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from node_helpers import DEFAULT, Probe

    from orbital_manipulation.bags.io import stamp_ns
    from orbital_manipulation.ros.msgs import STREAM_PUB
    from orbital_manipulation.ros.nodes.haptic_bridge import HapticBridgeNode

    # the bridge's nodes take the default context (as in a node process), with the default parameters
    rclpy.init(args=["--ros-args", "--params-file", str(DEFAULT)])
    device = Probe("test_device")      # the device and the watcher, in a context of their own
    targets = []
    bridge = None
    try:
        bridge = HapticBridgeNode(target_sink=lambda p, s: targets.append((np.array(p), s)))
        # no callback of the bridge's own node takes the device topic (an executor would run it)
        assert "/touch/measured_cp" not in [sub.topic_name for sub in bridge.subscriptions]
        center = np.array(bridge.params["cell"]["eye"]["center"], float)
        bridge.feed_tip(center + np.array([0.0, 0.0, -0.005]), np.eye(3))   # the needle tip is known
        device.record(PoseStamped, "/touch/measured_cp")
        device.record(PoseStamped, "/needle_arm/servo_cp")
        seen, servo = device.msgs["/touch/measured_cp"], device.msgs["/needle_arm/servo_cp"]
        pub = device.node.create_publisher(PoseStamped, "/touch/measured_cp", STREAM_PUB)
        in_bridge = bridge._device_sub
        device.spin_until(lambda: pub.get_subscription_count() >= 2 and in_bridge.get_publisher_count() >= 1,
                          what="the bridge's device input and the watcher matching the device")
        stamps = []
        for k in range(5):     # one at a time: the input keeps the newest sample only (stream_sub QoS)
            m = PoseStamped()
            m.header.stamp = device.node.get_clock().now().to_msg()
            m.header.frame_id = "touch_base"
            m.pose.position.x = 0.001 * k
            m.pose.orientation.w = 1.0
            stamps.append(stamp_ns(m.header.stamp))
            pub.publish(m)
            device.spin_until(lambda: len(seen) == k + 1, what=f"the watcher's sample {k}")
            deadline = time.monotonic() + 30.0     # no executor spins the bridge: only this call reads it
            while len(targets) <= k and time.monotonic() < deadline:
                assert bridge.process_device(), "nothing else holds the bridge's lock here"
        assert [s for _, s in targets] == stamps, "targets not one per sample, in order, stamped as the samples"
        assert all(np.all(np.isfinite(p)) for p, _ in targets)

        assert bridge.publish_processed()
        assert not bridge.publish_processed(), "published twice"
        device.spin_until(lambda: len(servo) >= 5, what="servo_cp of the 5 samples")
        assert [stamp_ns(m.header.stamp) for m in servo] == stamps
    finally:
        if bridge is not None:
            bridge.cleanup()
            bridge.destroy_node()
        device.close()
        rclpy.try_shutdown()


def test_the_publisher_goes_on_the_loops_cpus_unless_configured_off_them():
    """publisher_cpus: "loop" puts the publisher thread on the loop's CPUs; "others" leaves it
    where it starts (off them, as the host's other threads); no loop CPUs: left alone."""
    from orbital_manipulation.ros.realtime import publisher_cpus

    assert publisher_cpus("loop", [1]) == {1}
    assert publisher_cpus("loop", [0, 1]) == {0, 1}
    assert publisher_cpus("others", [1]) is None
    assert publisher_cpus("loop", []) is None
