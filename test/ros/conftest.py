"""Fixtures of the ROS tests (test/ros)."""

import threading

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor


@pytest.fixture
def ros():
    """A context of its own, spun by a 3-thread executor in the background: (context, add(node))."""
    ctx = Context()
    rclpy.init(context=ctx)
    ex = MultiThreadedExecutor(num_threads=3, context=ctx)
    nodes = []

    def add(node):
        nodes.append(node)
        ex.add_node(node)
        return node

    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    yield ctx, add
    ex.shutdown(timeout_sec=5.0)
    th.join(5.0)
    for n in nodes:
        n.destroy_node()
    rclpy.shutdown(context=ctx)
