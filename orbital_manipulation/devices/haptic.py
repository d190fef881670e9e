"""Haptic teleoperation core (ROS-free): device pose + clutch -> desired needle tip in the world.

The haptic bridge node feeds this class with what arrives on ``/touch/measured_cp``,
``/touch/buttons`` and ``/needle_arm/measured_cp`` and publishes what it returns on
``/needle_arm/servo_cp``. Everything here is plain numpy so it is tested directly.

Per device sample, with the clutch held (button 0 pressed = engaged):

    x_raw  = t_anchor + s R_wd (p_dev - p_dev,anchor)          relative motion, scaling s, rotation R_wd
    x_f   <- x_f + a (x_raw - x_f),  a = 1 - exp(-2 pi f_c dt)  first-order tremor low-pass (cut-off f_c)
    x_out <- x_out + clip(x_f - x_out, v_max dt)               speed limit |dx/dt| <= v_max
    x_out  = c + min(|x_out - c|, rho) (x_out - c)/|x_out - c|  clamp to the ball (c, rho = r - margin)

``t_anchor`` is the needle's measured tip at the engage instant and ``p_dev,anchor`` the device
position then, so engaging the clutch never makes the needle jump. Released clutch, a silent
device (no good sample for ``timeout`` s) or rejected input (NaN/Inf, a jump larger than
``max_jump`` from a sample less than ``timeout`` s old, a stamp older than ``max_age``) hold the needle where it is (the measured tip at that instant);
when good input returns the motion restarts from a fresh anchor, again without a jump.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

HOLD_REASONS = ("waiting", "released", "silent", "rejected")


def rpy_matrix(rpy_deg) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll) from roll/pitch/yaw in degrees (ROS convention)."""
    r, p, y = np.radians(np.asarray(rpy_deg, float))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


@dataclass
class HapticParams:
    """Bridge parameters (SI units). ``center``/``radius`` of the clamp ball are world coordinates."""

    scale: float = 0.1                 # device ~100 mm -> eye ~10 mm
    rotation_rpy_deg: tuple = (0.0, 0.0, 0.0)   # device frame -> world (microscope) frame
    cutoff_hz: float = 6.0             # physiological tremor is 8-12 Hz
    max_speed: float = 0.01            # m/s of the needle target
    center: tuple = (0.0, 0.0, 0.3)    # clamp ball centre (the eye centre c)
    radius: float = 0.010              # clamp ball radius (r - margin)
    timeout: float = 0.1               # s without a good device sample -> hold
    max_jump: float = 0.02             # m of device motion between two samples -> reject
    max_age: float = 0.5               # s: a sample whose stamp is older is stale -> reject
    clutch_button: int = 0

    @classmethod
    def from_config(cls, p: dict, eye_center, eye_radius) -> "HapticParams":
        """From the validated ``haptic`` parameter section (see node_config.HAPTIC_BRIDGE)."""
        return cls(scale=p["scale"], rotation_rpy_deg=tuple(p["rotation_rpy_deg"]),
                   cutoff_hz=p["cutoff_hz"], max_speed=p["max_speed"],
                   center=tuple(eye_center), radius=eye_radius - p["clamp_margin"],
                   timeout=p["timeout"], max_jump=p["max_jump"], max_age=p["max_age"],
                   clutch_button=int(p["clutch_button"]))


@dataclass
class Output:
    """What the bridge commands now: ``target`` (world, or None before the needle tip is known),
    whether it follows the device (``engaged``), and why not (``status``)."""

    target: np.ndarray | None
    engaged: bool
    status: str
    messages: list = field(default_factory=list)   # log lines (rejections, state changes)


class HapticBridge:
    """Clutch, scaling, rotation, tremor filter, speed limit, clamp and input checks."""

    def __init__(self, params: HapticParams):
        self.p = params
        self.R = rpy_matrix(params.rotation_rpy_deg)
        self.c = np.asarray(params.center, float)
        self.clutch = False
        self.tip: np.ndarray | None = None         # latest measured needle tip (world)
        self.target: np.ndarray | None = None      # latest output
        self.status = "waiting"
        self.engaged = False
        self._anchor_dev = None
        self._anchor_tip = None
        self._filtered = None
        self._last_t = None            # time of the last output update
        self._last_good_t = None       # arrival time of the last accepted device sample
        self._last_raw = None          # last finite device position (accepted or not) ...
        self._last_raw_t = None        # ... and when it came (a jump is checked only against a recent one)
        self._need_anchor = True
        self.rejected = 0

    #: parameters that may change while the bridge runs (``set_live``)
    LIVE = ("scale", "cutoff_hz", "max_speed")

    def set_live(self, **changes) -> None:
        """Change ``scale``, ``cutoff_hz`` or ``max_speed`` while running (already validated).

        A new scale while engaged re-anchors the device motion where the unfiltered target is
        now, so the target does not jump: only the motion from now on is scaled by the new value.
        """
        unknown = set(changes) - set(self.LIVE)
        if unknown:
            raise ValueError(f"not live parameters: {sorted(unknown)} (live: {list(self.LIVE)})")
        if "scale" in changes and not self._need_anchor and self._anchor_dev is not None and self._last_raw is not None:
            self._anchor_tip = self._anchor_tip + self.p.scale * (self.R @ (self._last_raw - self._anchor_dev))
            self._anchor_dev = self._last_raw.copy()
        self.p = replace(self.p, **{k: float(v) for k, v in changes.items()})

    # ------------------------------------------------------------------ inputs
    def set_tip(self, position) -> str | None:
        """Measured needle tip (world). Returns a rejection message or None."""
        p = np.asarray(position, float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            return f"rejected needle measured tip {p.tolist()}: not a finite 3-vector"
        self.tip = p
        if self.target is None:
            self.target = self.clamp(p.copy())       # hold the needle where it starts
        return None

    def set_buttons(self, buttons, t: float) -> list:
        """Joy buttons; returns log messages. A missing clutch button counts as released."""
        msgs = []
        b = self.p.clutch_button
        pressed = bool(len(buttons) > b and buttons[b])
        if len(buttons) <= b:
            msgs.append(f"rejected buttons {list(buttons)}: no button {b} (clutch); treated as released")
        if pressed != self.clutch:
            self.clutch = pressed
            msgs.append("clutch engaged" if pressed else "clutch released")
            if pressed:
                self._need_anchor = True
            else:
                self._hold("released")
        return msgs

    def device(self, position, t: float, stamp: float | None = None) -> Output:
        """A device pose sample (device frame, metres) arriving at time ``t`` with header stamp
        ``stamp`` (None/0 = unstamped). Returns the new output."""
        msgs = []
        p = np.asarray(position, float).reshape(-1)
        reason = None
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            reason = f"rejected device position {p.tolist()}: NaN/Inf or not a 3-vector"
        elif stamp and t - stamp > self.p.max_age:
            reason = f"rejected device sample: stale, stamp {t - stamp:.3f} s old (max_age {self.p.max_age} s)"
            self._last_raw, self._last_raw_t = p, t
        elif (self._last_raw is not None and t - self._last_raw_t <= self.p.timeout
              and np.linalg.norm(p - self._last_raw) > self.p.max_jump):
            reason = (f"rejected device position {np.round(p, 4).tolist()}: jump of "
                      f"{np.linalg.norm(p - self._last_raw) * 1e3:.1f} mm since the last sample "
                      f"(max_jump {self.p.max_jump * 1e3:.1f} mm)")
            self._last_raw, self._last_raw_t = p, t
        if reason is not None:
            self.rejected += 1
            msgs.append(reason)
            self._hold("rejected")
            return Output(self._copy_target(), False, self.status, msgs)
        self._last_raw, self._last_raw_t = p, t
        self._last_good_t = t
        return self._advance(p, t, msgs)

    def check(self, t: float) -> Output:
        """Watchdog (call periodically): hold if the device has gone silent."""
        msgs = []
        silent = self._last_good_t is None or t - self._last_good_t > self.p.timeout
        if silent and self.status not in ("silent", "waiting") and self.clutch:
            age = "never" if self._last_good_t is None else f"{t - self._last_good_t:.3f} s ago"
            msgs.append(f"device silent (last good sample {age}, timeout {self.p.timeout} s): holding")
            self._hold("silent")
        return Output(self._copy_target(), self.engaged, self.status, msgs)

    # ---------------------------------------------------------------- internals
    def _copy_target(self):
        return None if self.target is None else self.target.copy()

    def _hold(self, status: str):
        """Stop following the device: hold the needle where it is now, re-anchor later."""
        self.engaged = False
        self.status = status
        self._need_anchor = True
        if self.tip is not None:
            self.target = self.clamp(self.tip.copy())

    def _advance(self, p_dev, t, msgs) -> Output:
        if self.tip is None:
            self.status = "waiting"
            return Output(None, False, "waiting for the needle's measured tip", msgs)
        if not self.clutch:
            if self.status != "released":
                self._hold("released")
            return Output(self._copy_target(), False, self.status, msgs)
        if self._need_anchor:
            # Engage (or resume after silence/rejection): relative motion from here, no jump.
            self._anchor_dev = p_dev.copy()
            self._anchor_tip = self.clamp(self.tip.copy())
            self._filtered = self._anchor_tip.copy()
            self.target = self._anchor_tip.copy()
            self._last_t = t
            self._need_anchor = False
            if self.status in ("silent", "rejected"):
                msgs.append(f"good device input again after '{self.status}': re-anchored at the needle tip")
            self.engaged = True
            self.status = "engaged"
            return Output(self._copy_target(), True, self.status, msgs)
        dt = min(max(t - self._last_t, 0.0), self.p.timeout)
        self._last_t = t
        raw = self._anchor_tip + self.p.scale * (self.R @ (p_dev - self._anchor_dev))
        a = 1.0 - math.exp(-2.0 * math.pi * self.p.cutoff_hz * dt)
        self._filtered = self._filtered + a * (raw - self._filtered)
        step = self._filtered - self.target
        n = np.linalg.norm(step)
        vmax = self.p.max_speed * dt
        if n > vmax:
            step *= vmax / n
        self.target = self.clamp(self.target + step)
        self.engaged = True
        self.status = "engaged"
        return Output(self._copy_target(), True, self.status, msgs)

    def clamp(self, x: np.ndarray) -> np.ndarray:
        """Project onto the ball of radius rho about c (the reachable region inside the eye)."""
        v = x - self.c
        n = np.linalg.norm(v)
        if n > self.p.radius:
            return self.c + v * (self.p.radius / n)
        return x
