"""The VFIs hold along what a position driver executes: the controller keeps its T = 1 ms inside,
a DriverGuard sends one set-point per driver period, the driver moves linearly between them.

Each period-long segment is sampled finely and every constraint distance is recomputed by the
independent checker (core/safety_check.py), not only at the 1 ms steps.
"""

import numpy as np
import pytest

from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import circle
from orbital_manipulation.devices.arm_backend import GuardedBackend
from orbital_manipulation.devices.driver_guard import DriverGuard, check_segments, pair

PER_SEGMENT = 16


def closed_loop(cell, params, mode, period, duration, lag=1, target=None):
    """Controller at T on two guarded backends; each arm reaches a set-point ``lag`` periods after it
    was sent (moving linearly) and reports its state at every period. Returns the sent set-points
    (both arms, one row per period) and the guards."""
    ctl = Controller(cell, params, mode=mode)
    T = ctl.period
    clock = [0.0]
    guards = [DriverGuard(cell.lower[sl], cell.upper[sl], cell.velocity_limit[sl], period, 0.05, 0.005, 0.1,
                          name=name, plan_period=T) for name, sl in zip(cell.names, cell.slices)]
    pair(*guards)
    backends = [GuardedBackend(g, clock=lambda: clock[0]) for g in guards]
    for g, sl in zip(guards, cell.slices):
        g.on_state(0.0, cell.q0[sl])
    tip0 = cell.state(cell.q0).arms[0].t + cell.center
    if target is None:
        target = circle(tip0 + [0.0, 0.0, -0.001], 0.003, 0.6)
    elif not callable(target):
        point = tip0 + np.asarray(target, float)
        target = lambda t, eye: point  # noqa: E731
    sent, queues = [], [[], []]
    per = int(round(period / T))
    for k in range(int(round(duration / T))):
        t = clock[0] = k * T
        q = np.concatenate([b.read() for b in backends])
        res = ctl.step(q, target(t, ctl.eye))
        st = res.state if res.state is not None else cell.state(q)
        ctl.eye.update([st.arms[0].p, st.arms[1].p], orbital=ctl.mode == "orbital")
        q_next = q + T * res.qdot
        for b, sl in zip(backends, cell.slices):
            assert b.command(q_next[sl], res.qdot[sl]) is None
        if k % per == 0:
            row = []
            for i, (g, sl) in enumerate(zip(guards, cell.slices)):
                sp = g.due(t)
                assert sp is not None
                row.append(sp)
                queues[i].append(sp)
                g.on_state(t, queues[i][max(len(queues[i]) - 1 - lag, 0)])
            sent.append(np.concatenate(row))
    return np.array(sent), guards


# a circle in orbital mode (the D_OM band active), a target 30 mm aside in fixed mode (C_R active)
CASES = [("orbital", None, 0.6), ("fixed", [0.0, 0.03, 0.0], 1.5)]


@pytest.mark.parametrize("period", [0.008, 0.004])
@pytest.mark.parametrize("mode, target, duration", CASES)
def test_constraints_hold_along_the_driver_segments(cell, params, mode, target, duration, period):
    sent, guards = closed_loop(cell, params, mode, period, duration, target=target)
    assert all(not g.holds for g in guards), [g.holds for g in guards]
    assert all(g.limited == 0 for g in guards)
    np.testing.assert_array_equal(sent[0], cell.q0)     # the first set-point: the measured state
    # the arms moved: the circle target is tracked, not held
    assert np.abs(sent[-1] - sent[0]).max() > 1e-3
    rep = check_segments(cell, params, sent, mode, per_segment=PER_SEGMENT)
    assert rep.ok, rep.summary()
    active = min(rep.worst, key=rep.worst.get)
    assert rep.worst[active] < 1e-5, (active, rep.worst[active])   # a constraint was active
    # the set-points alone hold too, and the segment check saw PER_SEGMENT times more samples
    assert rep.samples == (len(sent) - 1) * PER_SEGMENT + 1
    # every sent step is within the velocity limits x period
    vmax = np.asarray(cell.velocity_limit) * period
    assert (np.abs(np.diff(sent, axis=0)) <= vmax * (1 + 1e-9)).all()
