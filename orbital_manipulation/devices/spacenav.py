"""SpaceMouse rate control (ROS-free): spacenav's Joy axes -> a virtual device position for the haptic bridge.

spacenav (joystick_drivers) publishes ``/spacenav/joy``: axes 0-2 the puck's translation, unitless
in about [-1, 1] (zeros once the puck is still, then silence), axes 3-5 its rotation (unused),
and the buttons. With the clutch button held (button ``clutch_button`` of the same message, 0 by
default: hold the left button to move), the needle target moves at

    v     = max_speed d(a),   d(a)_i = clip(a_i, -1, 1) if |a_i| > deadband else 0     (device frame)
    p_v  <- p_v + (v / s) min(t_k - t_{k-1}, max_dt)                                  virtual device position

and ``p_v`` goes to ``HapticBridge.device`` as if a Touch had moved there: the bridge scales it by
``s`` and rotates it into the world (so the world velocity is ``max_speed R_wd d(a)``), low-passes
it, limits its speed (its own ``max_speed`` bounds the norm) and clamps it to the eye ball. The
velocity of a sample holds until the next one, for at most ``max_dt`` (the bridge's silence
timeout): a silent puck is not extrapolated. The bridge's input rules apply unchanged: a non-finite
or short axes vector becomes a NaN position (rejected: hold), a stale stamp is rejected, silence
holds, and the clipped axes bound each step to ``max_speed max_dt / s`` (under ``max_jump``).
No force goes back: a SpaceMouse has no actuator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SpaceNavParams:
    """Rate-control parameters (SI; ``deadband`` in the axes' unitless range)."""

    max_speed: float = 0.005       # m/s of the needle target at full deflection of one axis
    deadband: float = 0.1          # |axis| at or below this reads as 0 (the puck's rest noise)
    max_dt: float = 0.1            # s: the longest a sample's velocity is integrated (bridge timeout)

    @classmethod
    def from_config(cls, p: dict) -> "SpaceNavParams":
        """From the validated haptic_bridge parameters (``spacenav`` section; ``timeout``)."""
        s = p["spacenav"]
        return cls(max_speed=s["max_speed"], deadband=s["deadband"], max_dt=p["timeout"])


class SpaceNavRate:
    """Integrates the puck's deflection into the virtual device position the bridge follows."""

    def __init__(self, params: SpaceNavParams):
        self.p = params
        self.position = np.zeros(3)    # virtual device position (device frame, m)
        self._v = np.zeros(3)          # device-frame needle velocity in force since the last sample
        self._t = None

    def velocity(self, axes) -> np.ndarray | None:
        """The needle velocity (device frame, m/s) that axes 0-2 ask for; None when they are
        missing or not finite."""
        a = np.asarray(list(axes)[:3], float)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            return None
        a = np.clip(a, -1.0, 1.0)
        a[np.abs(a) <= self.p.deadband] = 0.0
        return self.p.max_speed * a

    def sample(self, axes, t: float, scale: float) -> np.ndarray:
        """The virtual device position at time ``t`` (s) for a Joy sample with ``axes``; ``scale``
        is the bridge's (needle motion / device motion). NaN when the axes are bad."""
        if self._t is not None:
            dt = min(max(t - self._t, 0.0), self.p.max_dt)
            self.position = self.position + self._v * (dt / scale)
        self._t = t
        v = self.velocity(axes)
        if v is None:
            self._v = np.zeros(3)
            return np.full(3, np.nan)
        self._v = v
        return self.position.copy()
