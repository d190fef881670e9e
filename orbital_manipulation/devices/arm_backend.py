"""Arm backends (ROS-free): what the arm_interface node drives.

``Backend`` is the seam where a real robot driver plugs in: ``read() -> q``,
``command(q_des, qdot) -> reason or None``, ``step(dt)``. The node calls ``step`` at its own
rate, publishes ``read()`` as ``measured_js`` and forwards every accepted ``servo_jp``
through ``command``. ``GuardedBackend`` is the same seam for a real arm behind its own ROS 2 driver
(``ros/drivers/``: ros2_control, the SmartArm Stack): every check lives in its
``driver_guard.DriverGuard``, and the connection sends the guard's set-points once per driver period.

``SimBackend`` is a kinematic simulation: it integrates the commanded joint velocity with the
arm's velocity limits (the direction is kept, the whole vector scaled down) and position
limits (clamped), and holds still when no command arrived for ``command_timeout`` seconds.
``servo_jp`` semantics: the position is the set-point of this control step. The sim arm makes
the step at once when the command arrives (a kinematic simulation: the controller's period T
is its time step; a real arm executes the step over T), limited to what the velocity limits
allow in ``command_timeout`` (the rest follows at the velocity limits in the next ticks), and
then stands still until the next command. So every executed step is exactly the one the QP
planned (position = q + T qdot), both arms' halves of a coordinated step complete in full,
and a controller slower than its nominal rate makes the arms slower, never further than
planned. A velocity without position is integrated at the node's rate until the timeout.

Both moves (``step``, and the set-point move of ``command``) are one compiled kernel each
(``core/compiled.py``): the control host calls them twice per cycle in its 1 kHz loop, where
the ~20 small numpy calls they replace cost far more there (docs/reference/compiled_stack.md).
"""

from __future__ import annotations

import math
import time

import numpy as np

from orbital_manipulation.core.compiled import kernel
from orbital_manipulation.devices.driver_guard import DriverGuard


@kernel
def integrate(q, v, lower, upper, velocity_limit, dt):
    """One tick of the sim arm: ``v`` scaled down to the velocity limits (direction kept), q + dt v
    clamped to [lower, upper]. Returns (new q, the velocity applied, limited)."""
    n = q.shape[0]
    ratio = 0.0
    for j in range(n):
        r = abs(v[j]) / velocity_limit[j]
        if r > ratio:
            ratio = r
    limited = ratio > 1.0 + 1e-6
    q_new, qdot = np.empty(n), np.empty(n)
    for j in range(n):
        vj = v[j] / ratio if ratio > 1.0 else v[j]
        x = q[j] + vj * dt
        c = min(max(x, lower[j]), upper[j])
        if c != x:
            limited = True
        q_new[j] = c
        qdot[j] = (c - q[j]) / dt
    return q_new, qdot, limited


@kernel
def move_towards(q, q_des, lower, upper, velocity_limit, horizon):
    """q moved to ``q_des`` as far as the velocity limits allow in ``horizon`` (direction kept),
    clamped to [lower, upper]. Returns (new q, limited)."""
    n = q.shape[0]
    ratio = 0.0
    for j in range(n):
        r = abs(q_des[j] - q[j]) / (velocity_limit[j] * horizon)
        if r > ratio:
            ratio = r
    limited = ratio > 1.0 + 1e-9
    q_new = np.empty(n)
    for j in range(n):
        e = q_des[j] - q[j]
        if ratio > 1.0:
            e = e / ratio
        x = q[j] + e
        c = min(max(x, lower[j]), upper[j])
        if c != x:
            limited = True
        q_new[j] = c
    return q_new, limited


class Backend:
    """Interface of an arm backend. Positions in rad, velocities in rad/s, time in s."""

    n: int
    lower: np.ndarray
    upper: np.ndarray
    velocity_limit: np.ndarray

    def read(self) -> np.ndarray:
        """The measured joint positions."""
        raise NotImplementedError

    def command(self, q_des, qdot) -> str | None:
        """Accept a servo command (either may be None); return None, or why it was rejected."""
        raise NotImplementedError

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds (a real driver exchanges one cycle with the robot here)."""
        raise NotImplementedError

    @property
    def holding(self) -> bool:
        """True while the arm holds still (no valid recent command)."""
        raise NotImplementedError

    def validate(self, q_des, qdot):
        """(q_des, qdot) as float arrays of length n, or a reason string if they are unusable."""
        out = []
        for label, v in (("position", q_des), ("velocity", qdot)):
            if v is None or len(v) == 0:
                out.append(None)
                continue
            a = np.asarray(v, float)
            if a.shape != (self.n,):
                return f"{label} has {a.size} values, expected {self.n}"
            if not math.isfinite(a.sum()):       # NaN and inf propagate into the sum
                return f"{label} is not finite"
            out.append(a)
        if out[0] is None and out[1] is None:
            return "neither position nor velocity given"
        return tuple(out)


class SimBackend(Backend):
    """Kinematic integration of the commanded velocity inside the URDF/YAML limits."""

    def __init__(self, q0, lower, upper, velocity_limit, command_timeout: float = 0.01):
        self.q = np.array(q0, float)
        self.n = self.q.size
        self.lower = np.asarray(lower, float)
        self.upper = np.asarray(upper, float)
        self.velocity_limit = np.asarray(velocity_limit, float)
        for name, a in (("lower", self.lower), ("upper", self.upper), ("velocity_limit", self.velocity_limit)):
            if a.shape != (self.n,):
                raise ValueError(f"{name} has {a.size} values, expected {self.n}")
        self.command_timeout = float(command_timeout)
        self.qdot = np.zeros(self.n)       # the velocity applied in the last step
        self._zero = np.zeros(self.n)       # (never written: the kernels return new arrays)
        self._cmd_q = None
        self._cmd_qdot = None
        self._age = np.inf                 # time since the last accepted command
        self.limited = False               # last step scaled the velocity down or hit a position limit

    def read(self) -> np.ndarray:
        return self.q.copy()

    @property
    def holding(self) -> bool:
        return self._age > self.command_timeout

    def command(self, q_des, qdot) -> str | None:
        checked = self.validate(q_des, qdot)
        if isinstance(checked, str):
            return checked
        self._cmd_q, self._cmd_qdot = checked
        self._age = 0.0
        if self._cmd_q is not None:
            self._towards(self._cmd_q, self.command_timeout)
            self.qdot = self._cmd_qdot if self._cmd_qdot is not None else np.zeros(self.n)
        return None

    def _towards(self, q_des, horizon: float) -> None:
        """Move to ``q_des`` as far as the velocity limits allow in ``horizon`` (direction kept)."""
        self.q, self.limited = move_towards(self.q, q_des, self.lower, self.upper, self.velocity_limit, horizon)

    def desired_velocity(self, dt: float) -> np.ndarray:
        """The velocity of this tick: towards the set-point (if any), else the commanded one."""
        if self.holding:
            return self._zero
        if self._cmd_q is not None:
            return (self._cmd_q - self.q) / dt
        return self._cmd_qdot

    def step(self, dt: float) -> None:
        if not dt > 0.0:
            return
        self.q, self.qdot, self.limited = integrate(self.q, self.desired_velocity(dt), self.lower, self.upper,
                                                    self.velocity_limit, dt)
        self._age += dt


class GuardedBackend(Backend):
    """A real arm behind its driver: ``read()`` is the guard's joint reference (what the controller
    plans from; the measured state only supervises it, ``driver_guard``), ``command`` hands the
    planned set-point to the guard, and the driver connection sends ``due(t)`` once per period.
    A velocity-only command moves nothing (a position driver takes positions): the arm holds in place."""

    def __init__(self, guard: DriverGuard, clock=None):
        self.guard = guard
        self.n, self.lower, self.upper = guard.n, guard.lower, guard.upper
        self.velocity_limit = guard.velocity_limit
        self.clock = clock or time.monotonic
        self.qdot = np.zeros(self.n)
        self._read = None

    def read(self) -> np.ndarray:
        q = self.guard.reference
        if q is None:
            raise RuntimeError(self.guard.status[1])
        self._read = q
        return q.copy()

    def command(self, q_des, qdot) -> str | None:
        checked = self.validate(q_des, qdot)
        if isinstance(checked, str):
            return checked
        q, v = checked
        self.qdot = np.zeros(self.n) if v is None or self.guard.holding else v
        if q is None:
            return None
        return self.guard.on_plan(self.clock(), q, q_from=self._read)

    def step(self, dt: float) -> None:
        """Nothing: the driver connection's own timer sends the set-points at the driver period."""

    @property
    def holding(self) -> bool:
        return self.guard.holding

    @property
    def status(self) -> tuple[str, str]:
        return self.guard.status


def make_backend(kind: str, **kwargs) -> Backend:
    """The backend named by the arm_interface parameter ``backend``: ``sim`` (kwargs of
    ``SimBackend``), or ``ros2_control`` / ``sas`` (kwargs of ``DriverGuard``; the node connects it)."""
    if kind == "sim":
        return SimBackend(**kwargs)
    if kind in DRIVER_BACKENDS:
        return GuardedBackend(DriverGuard(**kwargs))
    raise ValueError(f"unknown backend {kind!r} (available: sim, {', '.join(DRIVER_BACKENDS)})")


DRIVER_BACKENDS = ("ros2_control", "sas")
