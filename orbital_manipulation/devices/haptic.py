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
``max_jump`` from a sample less than ``timeout`` s old, a stamp older than ``max_age``) hold the
needle where it is (the measured tip at that instant);
when good input returns the motion restarts from a fresh anchor, again without a jump.

``ForceFeedback`` computes the force command of ``/touch/servo_cf``: the hand is pushed back when
a constraint or the eye wall holds the needle (see its docstring for the law).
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
        """From the validated ``haptic`` parameter section (see core/parameters.py)."""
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

    @property
    def hand(self) -> np.ndarray | None:
        """Where the operator's hand asks the needle to be (world): the filtered device target
        before the speed limit and the eye-wall clamp; None while not following the device."""
        if not self.engaged or self._filtered is None:
            return None
        return self._filtered.copy()

    def clamp(self, x: np.ndarray) -> np.ndarray:
        """Project onto the ball of radius rho about c (the reachable region inside the eye)."""
        v = x - self.c
        n = np.linalg.norm(v)
        if n > self.p.radius:
            return self.c + v * (self.p.radius / n)
        return x


# ---------------------------------------------------------------- force feedback (/touch/servo_cf)
#: constraints whose margin is an angle (rad); every other margin is in metres (constraints.base)
ANGULAR_CONSTRAINTS = ("C_i",)
#: s: the longest time one force update integrates (rate limit and low-pass): inputs come at 100 Hz
MAX_FORCE_DT = 0.02


@dataclass
class ForceParams:
    """Force feedback parameters (SI). See :class:`ForceFeedback`."""

    max_force: float = 3.3             # N: saturation (a Geomagic Touch's peak force)
    rate_limit: float = 50.0           # N/s: largest change of the force vector per second
    onset: float = 0.002               # m: margin of the binding constraint where the force begins
    onset_rad: float = 0.05            # rad: the same for angular margins (C_i)
    deadband: float = 0.0005           # m: hand-to-needle error ignored (free-motion lag)
    full: float = 0.003                # m: hand-to-needle error of full force
    cutoff_hz: float = 4.0             # first-order low-pass of the force (the QP's active-set chatter
                                       # near a boundary would buzz in the hand)
    timeout: float = 0.2               # s: controller status / margins / needle tip older -> zero force
    ignore: tuple = ("D_OM",)          # margin name prefixes that never bind the needle (the D_OM band
                                       # sits at its boundary by design: it binds the RCMs together)
    enabled: bool = True

    @classmethod
    def from_config(cls, f: dict) -> "ForceParams":
        """From the validated ``force`` section of the haptic_bridge parameters."""
        return cls(max_force=f["max_force"], rate_limit=f["rate_limit"], onset=f["onset"], onset_rad=f["onset_rad"],
                   deadband=f["deadband"], full=f["full"], cutoff_hz=f["cutoff_hz"], timeout=f["timeout"],
                   ignore=tuple(f["ignore"]),
                   enabled=f["enabled"])


class ForceFeedback:
    """The force that pushes the operator's hand back when a constraint or the eye wall holds the needle.

    Inputs (all at 100 Hz or less): the bridge's hand position ``h`` (the filtered device target
    in the world before the speed limit and the eye-wall clamp, ``HapticBridge.hand``), the
    measured needle tip ``t``, the smallest margin ``m_c`` of the controller's constraints
    (``controller/margins``, except the ``ignore`` prefixes: D_OM) and the bridge's clamp ball
    (c, rho). With the error e = h - t:

        m   = min(m_c / onset_c, (rho - |h - c|) / onset)      normalised margin of the binding
                                                               constraint (onset_c: onset, or
                                                               onset_rad for an angular margin)
        g   = clip(1 - m, 0, 1)                                0 far from every boundary, 1 at it
        s   = clip((|e| - deadband) / (full - deadband), 0, 1) 0 while the needle follows the hand
        F*  = -max_force g s e / |e|                           world frame, pushes the hand back
        F_f <- F_f + a (F* - F_f),  a = 1 - exp(-2 pi f_c dt)  low-pass (cutoff_hz): no buzz from
                                                               the QP's active-set chatter
        F  <- F + clip(F_f - F, rate_limit dt)                 rate limit (vector norm), dt <= 20 ms
                                                               (MAX_FORCE_DT: no jump after a stall)

    so |F| <= max_force, F = 0 in free motion (margin above onset, or the needle following
    within ``deadband``), and |F| grows as the margin goes to zero and the hand pushes on.
    Zero at once (no rate limit): feedback disabled, the bridge not engaged (clutch released,
    device silent or rejected), controller status, margins or needle tip older than ``timeout`` or never
    received, the controller holding (any reason: a fault or a hold request), or non-finite
    input. ``device_force(R)`` rotates the force into the device frame (R: device -> world).
    """

    def __init__(self, params: ForceParams, center, radius):
        self.p = params
        self.c = np.asarray(center, float)
        self.rho = float(radius)
        self.force = np.zeros(3)           # world frame, the last output
        self._filtered = np.zeros(3)       # the low-passed force target
        self.reason = "no input yet"       # why the force is zero ("" while it may act)
        self.margin = math.inf             # the normalised margin m of the last update
        self.binding = None                # which constraint gave it ("eye wall" for the clamp)
        self._tip = None
        self._tip_t = None
        self._status = None
        self._status_t = None
        self._margins = None
        self._margins_t = None
        self._last_t = None

    def set_tip(self, position, t: float) -> None:
        p = np.asarray(position, float).reshape(-1)
        if p.shape == (3,) and np.all(np.isfinite(p)):
            self._tip, self._tip_t = p, t

    def set_status(self, status: dict, t: float) -> None:
        """A ``controller/status`` dict; its ``held`` (reason or None) is what is used."""
        self._status, self._status_t = status, t

    def set_margins(self, margins: dict, t: float) -> None:
        """``controller/margins`` by name (m, rad for C_i; NaN = not in the active stack)."""
        self._margins, self._margins_t = dict(margins), t

    def zero(self, reason: str) -> np.ndarray:
        """Drop the force to zero at once (clutch released, fault)."""
        self.force = np.zeros(3)
        self._filtered = np.zeros(3)
        self.reason = reason
        self._last_t = None
        return self.force.copy()

    def binding_margin(self):
        """(normalised margin, constraint) of the constraint closest to its boundary, over the
        controller's margins except the ``ignore`` prefixes (inf, None when there is none)."""
        best, name = math.inf, None
        for k, m in (self._margins or {}).items():
            if m is None or (isinstance(m, float) and math.isnan(m)) or k.startswith(self.p.ignore):
                continue
            m = float(m)
            if not math.isfinite(m):
                return math.nan, k
            v = m / (self.p.onset_rad if k in ANGULAR_CONSTRAINTS else self.p.onset)
            if v < best:
                best, name = v, k
        return best, name

    def update(self, hand, engaged: bool, t: float) -> np.ndarray:
        """The force (world frame, N) at time t for the hand position ``hand`` (None when unknown)."""
        p = self.p
        if not p.enabled:
            return self.zero("disabled")
        if not engaged or hand is None:
            return self.zero("not engaged")
        if self._tip is None or t - self._tip_t > p.timeout:
            return self.zero("needle tip stale" if self._tip is not None else "no needle tip")
        if self._status is None or t - self._status_t > p.timeout:
            return self.zero("controller status stale" if self._status is not None else "no controller status")
        if self._status.get("held"):
            return self.zero(f"controller holding: {self._status['held']}")
        if self._margins is None or t - self._margins_t > p.timeout:
            return self.zero("controller margins stale" if self._margins is not None else "no controller margins")
        h = np.asarray(hand, float)
        m_c, name = self.binding_margin()
        if not (np.all(np.isfinite(h)) and not math.isnan(m_c)):
            return self.zero("non-finite input")
        m_w = (self.rho - float(np.linalg.norm(h - self.c))) / p.onset
        self.margin, self.binding = (m_w, "eye wall") if m_w < m_c else (m_c, name)
        e = h - self._tip
        n = float(np.linalg.norm(e))
        g = min(1.0, max(0.0, 1.0 - self.margin))
        s = min(1.0, max(0.0, (n - p.deadband) / max(p.full - p.deadband, 1e-12)))
        target = -p.max_force * g * s * e / n if n > 0.0 else np.zeros(3)
        # the first update after a zero starts from zero (dt 0): the force only ramps up; a gap in
        # the inputs counts as at most MAX_FORCE_DT (no jump after a stall)
        dt = 0.0 if self._last_t is None else min(max(t - self._last_t, 0.0), MAX_FORCE_DT)
        self._last_t = t
        alpha = 1.0 - math.exp(-2.0 * math.pi * p.cutoff_hz * dt)
        self._filtered = self._filtered + alpha * (target - self._filtered)
        step = self._filtered - self.force
        k = float(np.linalg.norm(step))
        if k > p.rate_limit * dt:
            step *= p.rate_limit * dt / k
        self.force = self.force + step
        mag = float(np.linalg.norm(self.force))
        if mag > p.max_force:              # (cannot happen: both ends are within the ball)
            self.force *= p.max_force / mag
        self.reason = ""
        return self.force.copy()

    @staticmethod
    def device_force(force_world, R_device_to_world) -> np.ndarray:
        """The force in the device frame: R' F."""
        return np.asarray(R_device_to_world, float).T @ np.asarray(force_world, float)
