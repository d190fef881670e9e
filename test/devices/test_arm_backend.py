"""The sim arm backend (ROS-free): set-points within the limits, velocity commands, timeout, rejection."""

import numpy as np
import pytest

from orbital_manipulation.devices.arm_backend import Backend, SimBackend, make_backend

N = 3
LOWER, UPPER = np.full(N, -1.0), np.full(N, 1.0)
VMAX = np.array([0.2, 0.4, 0.5])


def sim(q0=None, timeout=0.01):
    return SimBackend(np.zeros(N) if q0 is None else q0, LOWER, UPPER, VMAX, command_timeout=timeout)


def test_holds_still_before_any_command():
    b = sim()
    assert b.holding
    for _ in range(10):
        b.step(0.001)
    np.testing.assert_array_equal(b.read(), np.zeros(N))


def test_a_set_point_step_is_made_at_once_and_kept():
    """servo_jp from the controller: position = q + T qdot (T = 1 ms), velocity = qdot."""
    b = sim()
    qdot = np.array([0.1, -0.2, 0.05])
    target = 1e-3 * qdot
    assert b.command(target, qdot) is None
    np.testing.assert_array_equal(b.read(), target)      # exactly the planned step
    np.testing.assert_array_equal(b.qdot, qdot)
    for _ in range(5):                                   # never past the set-point
        b.step(0.001)
    np.testing.assert_array_equal(b.read(), target)
    np.testing.assert_array_equal(b.qdot, np.zeros(N))


def test_far_set_point_is_approached_at_the_velocity_limit_keeping_the_direction():
    b = sim(timeout=0.01)
    target = np.array([0.5, 0.1, 0.0])
    b.command(target, None)
    # at once: what joint 0 (0.2 rad/s) allows in the 10 ms timeout; joint 1 scaled alike
    np.testing.assert_allclose(b.read(), [0.002, 0.0004, 0.0], atol=1e-12)
    assert b.limited
    b.step(0.005)
    np.testing.assert_allclose(b.read(), [0.003, 0.0006, 0.0], atol=1e-12)
    assert np.all(np.abs(b.qdot) <= VMAX + 1e-12)


def test_velocity_only_command_is_integrated_then_held_after_the_timeout():
    b = sim(timeout=0.0105)
    v = np.array([0.1, -0.1, 0.05])
    assert b.command(None, v) is None
    for _ in range(5):
        b.step(0.001)
    np.testing.assert_allclose(b.read(), 5e-3 * v, atol=1e-12)
    assert not b.holding
    for _ in range(20):
        b.step(0.001)
    q_hold = b.read()
    assert b.holding
    for _ in range(10):
        b.step(0.001)
    np.testing.assert_array_equal(b.read(), q_hold)
    np.testing.assert_allclose(q_hold, 0.011 * v, atol=1e-12)   # 11 steps began within the timeout


def test_position_limits_clamp():
    b = sim(q0=np.array([0.9995, 0.0, 0.0]))
    b.command(None, np.array([0.2, 0.0, 0.0]))
    for _ in range(10):
        b.step(0.001)
    assert b.read()[0] == pytest.approx(1.0)
    assert b.limited


@pytest.mark.parametrize("q_des, qdot, words", [
    ([0.0, np.nan, 0.0], None, "position is not finite"),
    (None, [0.0, 0.0, np.inf], "velocity is not finite"),
    ([0.0, 0.0], None, "position has 2 values, expected 3"),
    (None, [0.0] * 4, "velocity has 4 values, expected 3"),
    ([], [], "neither position nor velocity"),
])
def test_bad_commands_are_rejected_with_a_reason_and_change_nothing(q_des, qdot, words):
    b = sim()
    b.command([1e-4, 1e-4, 1e-4], None)
    b.step(0.001)
    before = b.read()
    reason = b.command(q_des, qdot)
    assert reason is not None and words in reason
    b.step(0.001)
    np.testing.assert_array_equal(b.read(), before)   # the last good set-point is kept (already reached)


def test_backend_seam():
    assert isinstance(make_backend("sim", q0=np.zeros(N), lower=LOWER, upper=UPPER, velocity_limit=VMAX), Backend)
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("denso")
    with pytest.raises(ValueError, match="velocity_limit"):
        SimBackend(np.zeros(N), LOWER, UPPER, VMAX[:2])
