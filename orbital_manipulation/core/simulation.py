"""Closed-loop kinematic simulation: q <- q + T u along a needle-target trajectory.

Used by the tests, the studies and the benchmark. The target is a function of time and the
eye model, so eye-fixed targets (the manipulability study) can follow the rotating eye.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from orbital_manipulation.core.controller import Controller


@dataclass
class Trajectory:
    """What a closed-loop run produced, one row per control step."""

    time: np.ndarray
    q: np.ndarray                 # (steps + 1, n): q[0] is the start
    needle_tip: np.ndarray        # world, (steps + 1, 3)
    light_guide_tip: np.ndarray
    target: np.ndarray            # needle target given at each step (steps, 3)
    rcm: np.ndarray               # (steps + 1, 2, 3) RCM points relative to c
    eye_angle: np.ndarray         # (steps + 1,) rad
    eye_tilt: np.ndarray
    margins: dict = field(default_factory=dict)   # name -> (steps,) margin at each step's start
    status: list = field(default_factory=list)    # solver status per step
    mode: list = field(default_factory=list)

    @property
    def failures(self) -> int:
        return sum(s != "solved" for s in self.status)

    def worst_margins(self) -> dict:
        return {k: float(np.min(v)) for k, v in self.margins.items()}


def constant(point) -> Callable:
    point = np.asarray(point, float)
    return lambda t, eye: point


def eye_fixed(point_eye) -> Callable:
    """A target fixed in the eye (relative to c, eye frame at start): follows the eye rotation."""
    return lambda t, eye: eye.to_world(point_eye)


def circle(center, radius, period, normal_axis=2) -> Callable:
    """Needle target on a horizontal circle (parallel to the microscope image plane)."""
    center = np.asarray(center, float)

    def f(t, eye):
        a = 2 * np.pi * t / period
        return center + radius * np.array([np.cos(a), np.sin(a), 0.0])

    return f


def simulate(controller: Controller, target: Callable, duration: float, q0=None,
             events: dict | None = None) -> Trajectory:
    """Run the controller in closed loop for ``duration`` s at its period T.

    ``events`` maps a step index to a callable ``f(controller, q)`` (e.g. a mode switch).
    The eye model follows the RCMs in orbital mode and stays put in fixed mode.
    """
    cell = controller.cell
    T = controller.period
    steps = int(round(duration / T))
    q = cell.q0.copy() if q0 is None else np.asarray(q0, float).copy()
    n = cell.n
    Q = np.empty((steps + 1, n))
    tips = np.empty((steps + 1, 2, 3))
    rcm = np.empty((steps + 1, 2, 3))
    angle = np.empty(steps + 1)
    tilt = np.empty(steps + 1)
    targets = np.empty((steps, 3))
    margins: dict[str, list] = {}
    status, modes = [], []
    eye = controller.eye

    def record(k, q, st):
        """Sample k: q, both tips, the RCMs and the eye rotation they give."""
        Q[k] = q
        for i in range(2):
            tips[k, i] = st.arms[i].t + cell.center
            rcm[k, i] = st.arms[i].p
        eye.update([st.arms[0].p, st.arms[1].p], orbital=controller.mode == "orbital")
        angle[k], tilt[k] = eye.angle, eye.tilt

    for k in range(steps):
        if events and k in events:
            events[k](controller, q)
        tgt = target(k * T, eye)
        res = controller.step(q, tgt)
        record(k, q, res.state if res.state is not None else cell.state(q))
        targets[k] = tgt
        for name, m in res.margins.items():
            margins.setdefault(name, []).append(m)
        status.append(res.status)
        modes.append(res.mode)
        q = q + T * res.qdot
    record(steps, q, cell.state(q))
    return Trajectory(time=np.arange(steps + 1) * T, q=Q, needle_tip=tips[:, 0], light_guide_tip=tips[:, 1],
                      target=targets, rcm=rcm, eye_angle=angle, eye_tilt=tilt,
                      margins={k: np.asarray(v) for k, v in margins.items()}, status=status, mode=modes)
