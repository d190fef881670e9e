"""SpaceMouse rate control (devices/spacenav.py) through the haptic bridge's maths: the needle target
moves at axes x max_speed outside the deadband, stands still inside it, and the bridge's input rules
(NaN, stale stamps, silence) hold it."""

from __future__ import annotations

import numpy as np
import pytest

from orbital_manipulation.devices.haptic import HapticBridge, HapticParams
from orbital_manipulation.devices.spacenav import SpaceNavParams, SpaceNavRate

DT = 0.01
TIP = np.array([0.0, 0.0, 0.3])


def rig(max_speed=0.005, deadband=0.1, scale=0.1, cutoff_hz=1000.0):
    bridge = HapticBridge(HapticParams(scale=scale, cutoff_hz=cutoff_hz, max_speed=0.01, center=tuple(TIP),
                                       radius=0.01))
    bridge.set_tip(TIP)
    rate = SpaceNavRate(SpaceNavParams(max_speed=max_speed, deadband=deadband, max_dt=bridge.p.timeout))
    return bridge, rate


def drive(bridge, rate, axes, seconds, t0=0.0, clutch=True):
    """Joy samples at 100 Hz (buttons, then axes, as the bridge node does); the last output."""
    out = None
    for k in range(int(round(seconds / DT))):
        t = t0 + k * DT
        bridge.set_buttons([1 if clutch else 0], t)
        out = bridge.device(rate.sample(axes, t, bridge.p.scale), t)
    return out


@pytest.mark.parametrize("axes", [(0.5, 0.0, 0.0), (0.0, -1.0, 0.0), (0.3, 0.4, -0.2)])
def test_the_target_moves_at_axes_times_max_speed(axes):
    bridge, rate = rig()
    drive(bridge, rate, axes, 0.2)                     # engaged, past the first sample's delay
    a = drive(bridge, rate, axes, 0.01, t0=0.2).target
    b = drive(bridge, rate, axes, 0.5, t0=0.21).target
    v = (b - a) / 0.5
    np.testing.assert_allclose(v, 0.005 * np.asarray(axes), atol=1e-5)


def test_inside_the_deadband_the_target_stands_still_and_the_deadband_zeroes_each_axis():
    bridge, rate = rig()
    drive(bridge, rate, (0.09, -0.1, 0.05), 1.0)
    np.testing.assert_allclose(bridge.target, TIP, atol=1e-12)
    np.testing.assert_allclose(rate.velocity((0.09, 0.5, -0.1)), [0.0, 0.0025, 0.0])
    np.testing.assert_allclose(rate.velocity((7.0, -3.0, 0.0)), [0.005, -0.005, 0.0])   # clipped to +-1


def test_released_clutch_holds():
    bridge, rate = rig()
    out = drive(bridge, rate, (1.0, 0.0, 0.0), 0.5, clutch=False)
    assert not out.engaged and out.status == "released"
    np.testing.assert_allclose(out.target, TIP)


def test_nan_axes_hold_and_good_axes_resume_without_a_jump():
    bridge, rate = rig()
    drive(bridge, rate, (1.0, 0.0, 0.0), 0.3)
    bridge.set_tip(bridge.target)                      # the needle followed
    out = bridge.device(rate.sample([float("nan"), 0.0, 0.0], 0.3, bridge.p.scale), 0.3)
    assert out.status == "rejected" and not out.engaged
    held = out.target.copy()
    out = bridge.device(rate.sample([0.0, 0.0, 0.0], 0.31, bridge.p.scale), 0.31)
    assert out.engaged
    np.testing.assert_allclose(out.target, held, atol=1e-12)          # re-anchored where it held
    assert rate.velocity([0.5]) is None                                  # a short axes vector is bad too


def test_silence_holds_and_a_silent_puck_is_not_extrapolated():
    bridge, rate = rig()
    drive(bridge, rate, (1.0, 0.0, 0.0), 0.3)
    out = bridge.check(0.3 + 2 * bridge.p.timeout)
    assert out.status == "silent" and not out.engaged
    p0 = rate.position.copy()
    rate.sample((0.0, 0.0, 0.0), 10.0, bridge.p.scale)   # 10 s later: at most max_dt of the old velocity
    assert np.linalg.norm(rate.position - p0) <= 0.005 * rate.p.max_dt / bridge.p.scale + 1e-12


def test_a_stale_stamp_is_rejected():
    bridge, rate = rig()
    drive(bridge, rate, (1.0, 0.0, 0.0), 0.1)
    out = bridge.device(rate.sample((1.0, 0.0, 0.0), 0.1, bridge.p.scale), 2.0, stamp=0.1)
    assert out.status == "rejected"
