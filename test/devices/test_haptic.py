"""The haptic bridge core: clutch, scaling, rotation, tremor filter, speed limit, clamp, input checks."""

import math

import numpy as np
import pytest

from orbital_manipulation.devices.haptic import HapticBridge, HapticParams, rpy_matrix

C = np.array([0.0, 0.0, 0.3])
TIP0 = C + np.array([0.003, -0.002, -0.007])


def bridge(**kw):
    p = dict(scale=0.1, cutoff_hz=1e6, max_speed=1e3, center=tuple(C), radius=0.010, timeout=0.1,
             max_jump=0.02, max_age=0.5)
    p.update(kw)
    b = HapticBridge(HapticParams(**p))
    b.set_tip(TIP0)
    return b


def engage(b, dev, t=0.0):
    b.set_buttons([1], t)
    out = b.device(dev, t)
    assert out.engaged and out.status == "engaged"
    return out


def test_engage_anchors_at_the_measured_tip_without_a_jump():
    b = bridge()
    out = b.device([0.05, 0.02, -0.01], 0.0)          # released: hold at the tip
    assert not out.engaged and np.allclose(out.target, TIP0)
    out = engage(b, [0.05, 0.02, -0.01], 0.001)        # device far from any "origin": no jump
    assert np.allclose(out.target, TIP0, atol=1e-12)


def test_scaling_maps_device_motion_relative_to_the_engage_instant():
    b = bridge()
    engage(b, [0.1, 0.1, 0.1])
    out = b.device([0.1 + 0.012, 0.1 - 0.01, 0.1 + 0.005], 0.01)
    assert np.allclose(out.target - TIP0, [0.0012, -0.001, 0.0005], atol=1e-12)


def test_rotation_device_to_world():
    b = bridge(rotation_rpy_deg=(90.0, 0.0, 0.0))      # device y up -> world z up
    engage(b, [0.0, 0.0, 0.0])
    out = b.device([0.0, 0.01, 0.0], 0.01)
    assert np.allclose(out.target - TIP0, [0.0, 0.0, 0.001], atol=1e-12)
    R = rpy_matrix([10.0, 20.0, 30.0])
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_released_clutch_holds_while_the_device_moves_and_reengage_does_not_jump():
    b = bridge()
    engage(b, [0.0, 0.0, 0.0])
    out = b.device([0.01, 0.0, 0.0], 0.01)
    moved = out.target.copy()
    assert np.allclose(moved - TIP0, [0.001, 0, 0])
    b.set_tip(moved)                                   # the needle arrived
    b.set_buttons([0], 0.02)
    for k in range(10):                                # device repositioned while released
        out = b.device([0.01 - 0.003 * k, 0.002 * k, 0.0], 0.02 + 0.01 * k)
        assert not out.engaged and np.allclose(out.target, moved)
    b.set_buttons([1], 0.2)
    out = b.device([-0.02, 0.018, 0.0], 0.21)
    assert out.engaged and np.allclose(out.target, moved)          # no jump on engage
    out = b.device([-0.02, 0.018 + 0.01, 0.0], 0.22)
    assert np.allclose(out.target - moved, [0, 0.001, 0])


def test_release_holds_the_measured_tip_not_the_lagging_target():
    b = bridge()
    engage(b, [0.0, 0.0, 0.0])
    b.device([0.01, 0.0, 0.0], 0.01)
    lagging_tip = TIP0 + [0.0006, 0, 0]
    b.set_tip(lagging_tip)
    b.set_buttons([0], 0.02)
    assert np.allclose(b.device([0.02, 0, 0], 0.03).target, lagging_tip)


def test_tremor_low_pass_is_first_order_with_the_cut_off():
    fc, dt = 5.0, 0.001
    b = bridge(cutoff_hz=fc)
    engage(b, [0.0, 0.0, 0.0])
    t = 0.0
    for _ in range(int(1.0 / (2 * math.pi * fc) / dt)):   # one time constant after a step
        t += dt
        out = b.device([0.01, 0.0, 0.0], t)
    frac = (out.target[0] - TIP0[0]) / 0.001
    assert abs(frac - (1 - math.exp(-1))) < 0.01
    # a 10 Hz tremor of 1 mm (device) is attenuated to |H| = 1/sqrt(1 + (f/fc)^2) ~ 0.45
    b = bridge(cutoff_hz=fc)
    engage(b, [0.0, 0.0, 0.0])
    amp = []
    for k in range(1, 3001):
        out = b.device([0.001 * math.sin(2 * math.pi * 10 * k * dt), 0, 0], k * dt)
        if k > 1000:
            amp.append(out.target[0] - TIP0[0])
    gain = (max(amp) - min(amp)) / 2 / 1e-4
    assert abs(gain - 1 / math.sqrt(1 + 4)) < 0.05


def test_speed_limit():
    vmax, dt = 0.005, 0.001
    b = bridge(max_speed=vmax)
    engage(b, [0.0, 0.0, 0.0])
    prev = TIP0.copy()
    for k in range(1, 200):
        out = b.device([0.019, 0.0, 0.0], k * dt)           # a 1.9 mm step of the target
        assert np.linalg.norm(out.target - prev) <= vmax * dt * (1 + 1e-9)
        prev = out.target
    assert np.isclose(out.target[0] - TIP0[0], vmax * 199 * dt)


def test_clamp_to_the_ball_inside_the_eye():
    b = bridge(radius=0.010)
    engage(b, [0.0, 0.0, 0.0])
    t = 0.0
    for k in range(1, 400):                                  # walk the target 20 mm down
        t += 0.001
        out = b.device([0.0, 0.0, -0.0005 * k], t)
        assert np.linalg.norm(out.target - C) <= 0.010 + 1e-12
    assert np.isclose(np.linalg.norm(out.target - C), 0.010)


@pytest.mark.parametrize("bad", [[math.nan, 0, 0], [0, math.inf, 0], [0, 0], [0, 0, 0, 0]])
def test_nan_inf_and_wrong_length_are_rejected_with_a_hold(bad):
    b = bridge()
    engage(b, [0.0, 0.0, 0.0])
    held = b.device([0.005, 0, 0], 0.01).target
    b.set_tip(held)
    out = b.device(bad, 0.02)
    assert not out.engaged and out.status == "rejected" and np.allclose(out.target, held)
    assert out.messages and "rejected device position" in out.messages[0]
    out = b.device([0.005, 0, 0], 0.03)                      # good again: re-anchor, no jump
    assert out.engaged and np.allclose(out.target, held)


def test_jump_is_rejected_and_motion_resumes_from_a_new_anchor():
    b = bridge(max_jump=0.02)
    engage(b, [0.0, 0.0, 0.0])
    b.set_tip(b.device([0.001, 0, 0], 0.01).target)
    held = b.tip.copy()
    out = b.device([0.051, 0, 0], 0.02)                      # 5 cm spike
    assert out.status == "rejected" and "jump of 50.0 mm" in out.messages[0]
    assert np.allclose(out.target, held)
    out = b.device([0.001, 0, 0], 0.03)                      # back from the spike: also a jump
    assert out.status == "rejected"
    out = b.device([0.001, 0, 0], 0.04)                      # consistent again: re-anchor
    assert out.engaged and np.allclose(out.target, held)
    out = b.device([0.011, 0, 0], 0.05)
    assert np.allclose(out.target - held, [0.001, 0, 0])


def test_stale_stamp_is_rejected():
    b = bridge(max_age=0.5)
    engage(b, [0.0, 0.0, 0.0], t=10.0)
    out = b.device([0.001, 0, 0], 10.01, stamp=9.0)
    assert out.status == "rejected" and "stale" in out.messages[0]
    out = b.device([0.001, 0, 0], 10.02, stamp=10.019)
    assert out.engaged


def test_silent_device_holds_then_resumes_without_a_jump():
    b = bridge(timeout=0.1)
    engage(b, [0.0, 0.0, 0.0])
    tgt = b.device([0.004, 0, 0], 0.01).target
    assert b.check(0.05).engaged                              # not yet silent
    b.set_tip(tgt + [0.0001, 0, 0])
    out = b.check(0.2)
    assert out.status == "silent" and not out.engaged and "device silent" in out.messages[0]
    assert np.allclose(out.target, tgt + [0.0001, 0, 0])
    assert b.check(0.3).messages == []                        # said once
    out = b.device([0.030, 0.01, 0], 0.4)                     # device moved meanwhile (< max_jump)
    assert out.engaged and np.allclose(out.target, tgt + [0.0001, 0, 0])
    assert "re-anchored" in out.messages[0]


def test_no_target_before_the_needle_tip_is_known_and_bad_tips_are_rejected():
    b = HapticBridge(HapticParams(center=tuple(C)))
    b.set_buttons([1], 0.0)
    out = b.device([0.0, 0.0, 0.0], 0.0)
    assert out.target is None and not out.engaged
    assert "rejected needle measured tip" in b.set_tip([math.nan, 0, 0])
    assert b.set_tip(TIP0) is None
    out = b.device([0.0, 0.0, 0.0], 0.01)
    assert out.engaged and np.allclose(out.target, TIP0)


def test_missing_clutch_button_counts_as_released():
    b = bridge()
    engage(b, [0.0, 0.0, 0.0])
    msgs = b.set_buttons([], 0.01)
    assert any("no button 0" in m for m in msgs) and "clutch released" in msgs
    assert not b.device([0.01, 0, 0], 0.02).engaged


def test_a_live_scale_change_rescales_motion_from_now_on_without_a_jump():
    b = bridge()
    engage(b, [0.1, 0.1, 0.1])
    out = b.device([0.11, 0.1, 0.1], 0.01)                  # 10 mm of device -> 1 mm of needle
    assert np.allclose(out.target - TIP0, [0.001, 0, 0], atol=1e-12)
    b.set_live(scale=0.2)
    out = b.device([0.11, 0.1, 0.1], 0.02)                  # same device position: the target stays
    assert np.allclose(out.target - TIP0, [0.001, 0, 0], atol=1e-12)
    out = b.device([0.12, 0.1, 0.1], 0.03)                  # the next 10 mm: 2 mm
    assert np.allclose(out.target - TIP0, [0.003, 0, 0], atol=1e-12)
    b.set_live(max_speed=0.5, cutoff_hz=3.0)
    assert (b.p.max_speed, b.p.cutoff_hz) == (0.5, 3.0)
    with pytest.raises(ValueError, match="not live"):
        b.set_live(timeout=1.0)
