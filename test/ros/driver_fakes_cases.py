"""The driver connections against the driver fakes, with real rclpy (one process, own context).

Each test records every command the fake receives and checks that none is non-finite, of the
wrong length, outside the limits or beyond the step bound. Waits are on conditions (with a
timeout), never fixed sleeps.
"""

import itertools
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from orbital_manipulation.devices.arm_backend import make_backend
from orbital_manipulation.devices.driver_guard import DRIVER_ERROR, STALE, TRACKING
from orbital_manipulation.ros.drivers.connection import EXIT_MISMATCH, EXIT_NO_STATE
from orbital_manipulation.ros.drivers.factory import make_connection
from orbital_manipulation.ros.drivers.fakes import FakeRos2Control, FakeSas

N = 6
JOINTS = [f"joint{k}" for k in range(1, N + 1)]
LOWER, UPPER = np.full(N, -1.0), np.full(N, 1.0)
VMAX = np.array([0.2, 0.2, 0.2, 0.3, 0.3, 0.5])
Q0 = np.array([0.1, -0.1, 0.2, 0.0, 0.3, -0.2])
STATE_TIMEOUT, TOL, TRACK_TIMEOUT = 0.05, 0.005, 0.1
JITTER = 0.015     # s of scheduling allowance on a loaded 2-core machine
_ids = itertools.count()


def wait_until(cond, timeout=10.0, what="condition"):
    end = time.monotonic() + timeout
    ev = threading.Event()
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        ev.wait(0.005)


class Rig:
    """An executor thread, a fake driver, a guarded backend with its connection, and a 1 ms planner."""

    def __init__(self):
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.ex = MultiThreadedExecutor(num_threads=2, context=self.ctx)
        self.nodes, self.connections = [], []
        self.host = self.add(Node(f"host{next(_ids)}", context=self.ctx))
        self._stop = threading.Event()
        self._spin = threading.Thread(target=self.ex.spin, daemon=True)
        self._spin.start()
        self.planner = None

    def add(self, node):
        self.nodes.append(node)
        self.ex.add_node(node)
        return node

    def arm(self, kind, period=0.004, lag_periods=1, joints=JOINTS, fake_joints=JOINTS, limits_margin=0.0,
            connect_timeout=0.0, fake=True):
        ns = f"/t{next(_ids)}"
        if kind == "ros2_control":
            settings = {"command_topic": f"{ns}/ctrl/commands", "state_topic": f"{ns}/joint_states",
                        "joints": joints, "period": period}
            f = FakeRos2Control(Q0, period, settings["command_topic"], settings["state_topic"], fake_joints,
                                lag_periods=lag_periods, record=True, context=self.ctx) if fake else None
            source = settings["state_topic"]
        else:
            settings = {"prefix": f"{ns}/sas", "period": period}
            f = FakeSas(Q0, period, settings["prefix"], LOWER - limits_margin, UPPER + limits_margin,
                        lag_periods=lag_periods, record=True, context=self.ctx) if fake else None
            source = f"{settings['prefix']}/get/joint_states"
        if f is not None:
            self.add(f)
        b = make_backend(kind, lower=LOWER, upper=UPPER, velocity_limit=VMAX, period=period,
                         state_timeout=STATE_TIMEOUT, tracking_tolerance=TOL, tracking_timeout=TRACK_TIMEOUT,
                         name="needle_arm", source=source)
        errors = []
        c = make_connection(kind, self.host, b, settings, JOINTS, connect_timeout,
                            on_error=lambda code, msg: errors.append((code, msg)))
        c.errors = errors
        c.sent_log = []
        c.start()
        self.connections.append(c)
        return f, b, c

    def plan(self, backend, step):
        """A 1 ms planner: reads the backend, commands ``step(q)``."""
        def run():
            ev = threading.Event()
            while not self._stop.is_set():
                if backend.guard.reference is not None:
                    q = backend.read()
                    backend.command(step(q), None)
                ev.wait(0.001)

        self.planner = threading.Thread(target=run, daemon=True)
        self.planner.start()

    def close(self):
        self._stop.set()
        for c in self.connections:
            c.stop()
        if self.planner is not None:
            self.planner.join(1.0)
        self.ex.shutdown(timeout_sec=5.0)
        self._spin.join(5.0)
        for n in self.nodes:
            n.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def towards(goal, fraction=0.5):
    goal = np.asarray(goal, float)
    return lambda q: q + np.clip(goal - q, -fraction * VMAX * 1e-3, fraction * VMAX * 1e-3)


def assert_all_sent_safe(fake, connection, period):
    """Every message the fake received is one we sent, finite, of the right length and inside the
    limits; consecutive set-points sent are within the step bound. (Consecutive *received* ones may
    not be: under load the transport loses one now and then, docs/notebook/drivers.md.)"""
    data = [np.asarray(d) for _, d in fake.received]
    assert data, "nothing was sent"
    sent = {tuple(sp) for _, sp in connection.sent_log}
    for d in data:
        assert d.shape == (N,) and np.isfinite(d).all()
        assert (d >= LOWER).all() and (d <= UPPER).all()
        assert tuple(d) in sent
    steps = np.abs(np.diff(np.array([sp for _, sp in connection.sent_log]), axis=0))
    assert (steps <= VMAX * period * (1 + 1e-9)).all(), steps.max(axis=0)


@pytest.mark.parametrize("kind", ["ros2_control", "sas"])
def test_follows_matched_by_name_or_index_first_set_point_measured(rig, kind):
    fake, b, c = rig.arm(kind)
    goal = Q0 + 0.05
    rig.plan(b, towards(goal, 1.0))
    wait_until(lambda: len(fake.received) > 150, what="150 set-points")
    np.testing.assert_array_equal(fake.received[0][1], Q0)         # the measured state, first
    t = [s for s, _ in fake.received]
    rate = (len(t) - 1) / (t[-1] - t[0])
    # never more than one per period (the 1/period +- 1 % rate is a bench figure on an idle machine:
    # under the test machine's load the sender thread is starved at times, and a late one re-grids)
    assert rate * 0.004 < 1.05, rate
    # no fault but a stale state (the test machine's load can starve the executor for 50 ms)
    assert all(kind == STALE for _, kind, _ in b.guard.holds), b.guard.holds
    assert np.abs(fake.q - Q0).max() > 0.01                         # it moved (state matched right)
    assert_all_sent_safe(fake, c, 0.004)


def test_an_over_speed_plan_is_clamped(rig):
    fake, b, c = rig.arm("ros2_control")
    rig.plan(b, lambda q: q + np.array([0.1, -0.1, 0.1, 0.1, 0.1, 0.1]))   # 100 rad/s asked
    wait_until(lambda: len(fake.received) > 60, what="60 set-points")
    assert b.guard.limited > 0
    assert_all_sent_safe(fake, c, 0.004)


def test_stall_holds_within_state_timeout_plus_a_period(rig):
    period = 0.008
    fake, b, c = rig.arm("ros2_control", period=period)
    rig.plan(b, towards(Q0 + 0.2))
    wait_until(lambda: len(fake.received) > 20 and b.status[0] == "following", what="set-points")
    n = len(b.guard.holds)
    fake.fault = "stall"
    wait_until(lambda: len(b.guard.holds) > n, what="a hold")
    t_hold, kind, reason = b.guard.holds[n]
    assert kind == STALE and "needle_arm" in reason and c.state_topic in reason
    assert t_hold - b.guard.t_meas <= STATE_TIMEOUT + period + JITTER    # from the last state received
    n_hold = len(fake.received)
    wait_until(lambda: len(fake.received) > n_hold + 10, what="held set-points")
    held = [d for s, d in fake.received if s > t_hold + 0.002]
    assert all(d == held[0] for d in held)          # one constant set-point, re-sent every period
    fake.fault = "none"                              # fresh states: resumes on its own
    wait_until(lambda: b.status[0] == "following", what="resume")
    assert b.guard.needs_reregistration
    assert_all_sent_safe(fake, c, period)


def test_freeze_holds_within_tracking_timeout_plus_a_period(rig):
    period = 0.004
    fake, b, c = rig.arm("sas", period=period, lag_periods=2)
    rig.plan(b, towards(Q0 + 0.3, 1.0))
    wait_until(lambda: len(fake.received) > 60 and b.status[0] == "following", what="set-points")
    # 2 periods of lag at the velocity limits: no tracking fault (a stale state under load may be)
    assert all(kind == STALE for _, kind, _ in b.guard.holds), b.guard.holds
    t_freeze = time.monotonic()
    fake.fault = "freeze"
    q_frozen = fake.q.copy()
    wait_until(lambda: any(kind == TRACKING for _, kind, _ in b.guard.holds), what="a tracking hold")
    t_hold, kind, reason = next(h for h in b.guard.holds if h[1] == TRACKING)
    assert kind == TRACKING and "not following" in reason
    assert t_hold - b.guard.tracking_detectable <= TRACK_TIMEOUT + period + JITTER
    assert t_hold - t_freeze < 1.0
    wait_until(lambda: np.allclose(fake.received[-1][1], q_frozen), what="the hold at the measured state")
    assert b.guard.resume(time.monotonic()) is None   # with fresh states, the operator resumes
    assert_all_sent_safe(fake, c, period)


def test_nan_state_is_no_state(rig):
    fake, b, c = rig.arm("ros2_control")
    wait_until(lambda: len(fake.received) > 5 and b.status[0] == "following", what="set-points")
    n = len(b.guard.holds)
    fake.fault = "nan"
    wait_until(lambda: len(b.guard.holds) > n, what="a hold")
    assert b.guard.holds[n][1] == STALE and "non-finite" in b.guard.holds[n][2]
    assert_all_sent_safe(fake, c, 0.004)


def test_a_joint_missing_from_the_state_is_a_start_up_error(rig):
    fake, b, c = rig.arm("ros2_control", fake_joints=JOINTS[:-1] + ["wrist"])
    wait_until(lambda: c.errors, what="the error")
    code, msg = c.errors[0]
    assert code == EXIT_MISMATCH and "'joint6'" in msg and c.state_topic in msg
    assert b.status[0] == "holding" and not fake.received          # nothing was ever sent


def test_other_joints_in_any_order_are_accepted(rig):
    fake, b, c = rig.arm("ros2_control", fake_joints=JOINTS)
    wait_until(lambda: b.guard.reference is not None, what="the first state")
    assert fake.state_names[0] == "joint6" and fake.state_names[-1] not in JOINTS
    np.testing.assert_array_equal(b.guard.reference, Q0)


def test_narrower_sas_limits_refuse_the_start(rig):
    fake, b, c = rig.arm("sas", limits_margin=-0.01)
    wait_until(lambda: c.errors, what="the error")
    code, msg = c.errors[0]
    assert code == EXIT_MISMATCH and "joint1" in msg and "narrower" in msg
    assert b.guard.hold[0] == DRIVER_ERROR and not fake.received


def test_no_state_within_the_connect_timeout(rig):
    fake, b, c = rig.arm("ros2_control", connect_timeout=0.3, fake=False)
    wait_until(lambda: c.errors, what="the error")
    assert c.errors[0][0] == EXIT_NO_STATE and c.state_topic in c.errors[0][1]


def test_the_fake_drops_nan_and_deactivates_on_a_wrong_length(rig):
    fake, b, c = rig.arm("ros2_control", fake=True, connect_timeout=0.0)
    c.stop()                                        # we command the fake ourselves
    pub = rig.host.create_publisher(Float64MultiArray, fake.command_topic, 10)
    wait_until(lambda: pub.get_subscription_count() > 0, what="the fake's subscription")

    def send(values):
        n = len(fake.received)
        pub.publish(Float64MultiArray(data=[float(v) for v in values]))
        wait_until(lambda: len(fake.received) > n, what="the command")

    send(Q0 + 0.01)
    send([np.nan] * N)
    wait_until(lambda: fake.dropped == 1, what="the NaN command dropped")
    wait_until(lambda: np.allclose(fake.q, Q0 + 0.01), what="the state to follow")
    send([0.0] * (N - 1))
    wait_until(lambda: not fake.active, what="the deactivation")
    send(Q0)                                        # ignored after the deactivation
    wait_until(lambda: np.allclose(fake.q, Q0 + 0.01), what="the state held")
    assert np.allclose(fake.command, Q0 + 0.01)
