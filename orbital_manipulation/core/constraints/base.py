"""The vector-field inequality (paper eq. 2, 3): a distance, its gradient, a zone.

A constraint is one object that states its distance ``d`` as a compiled kernel
(``kernel(x, ip, fp, coef) -> (d, margin)``, see docs/reference/compiled_stack.md) over the step's geometry
vector x (``CellState.x``: tips t_i, shafts l_i, RCM points p_i, tip-to-RCM distances d_i,
collision points). The kernel adds the gradient dd/dx into ``coef``; the chain rule through the
arms' Jacobians is J_d = coef' G (``CellState.G``). The stack evaluates every row of the active
stack in one compiled call (``stack.evaluate_stack``); ``VFI.evaluate`` runs the same kernel
for one constraint. Each row is one inequality ``W_k qdot <= w_k`` of the QP:

* safe zone (stay inside, d <= d_safe):       J_d qdot <= eta (d_safe - d)
* restricted zone (stay outside, d >= d_safe): -J_d qdot <= eta (d - d_safe)

All workspace objects are static, so the residual zeta is zero. The margin reports how far
the constraint is from its boundary (>= 0 when it holds) in plain metres: squared distances
are converted back with a square root so margins of different constraints compare (C_i:
radians). A read changes no state: every evaluation is a function of the state, the
registration and the constraint's parameters.

Kernel parameters: ``ip`` (ints: indices in x, from ``slots``) and ``fp`` (floats: d_safe,
eta, the zone sign s = +1 safe / -1 restricted, then ``constants()``). ``parameter_epoch``
changes whenever a constraint's or the registration's attribute is set, so a packed stack
knows when to pack again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from orbital_manipulation.core.compiled import kernel

SAFE = "safe"
RESTRICTED = "restricted"
# layout of a kernel's float parameters fp
SAFE_VALUE, GAIN, ZONE, FIRST_CONSTANT = 0, 1, 2, 3
FP_WIDTH, IP_WIDTH = 8, 3
_EPOCH = [0]


def parameter_epoch() -> int:
    """Changes whenever a VFI's or a Registration's attribute is assigned."""
    return _EPOCH[0]


@kernel
def plain_margin(d, fp):
    """Margin of a plain (signed) distance: its error, s (d_safe - d)."""
    return fp[ZONE] * (fp[SAFE_VALUE] - d)


@kernel
def squared_margin(D, fp):
    """Margin of a squared distance in metres: s (sqrt(D_safe) - sqrt(D))."""
    return fp[ZONE] * (math.sqrt(max(fp[SAFE_VALUE], 0.0)) - math.sqrt(max(D, 0.0)))


@dataclass
class Registration:
    """What is registered at start-up or on a mode switch (shared by the constraints)."""

    insertion_points: list = field(default_factory=list)   # fixed-mode RCMs (relative to c)
    orbital_distance_init: float = 0.0                      # D_OM,init
    planes: dict = field(default_factory=dict)              # name -> (unit normal, offset), relative to c
    light_guide_hold: np.ndarray | None = None              # t2 to hold (light_guide_task = hold)

    def __setattr__(self, key, value):
        _EPOCH[0] += 1
        object.__setattr__(self, key, value)


class Evaluation(NamedTuple):
    """One constraint at one state: d, J_d (n,), its row W_k qdot <= w_k and its margin."""

    d: float
    J: np.ndarray
    W: np.ndarray
    w: float
    margin: float


class VFI:
    """Base class: subclasses set name/zone/gain/squared, ``kernel``, ``slots`` and ``constants``."""

    name: str = "VFI"
    zone: str = RESTRICTED
    squared: bool = False   # distance and safe value are squared distances (m^2)
    unit: str = "m"
    kernel = None           # compiled (x, ip, fp, coef) -> (d, margin); listed in stack.KERNELS

    def __init__(self, gain: float, safe_value: float):
        self.gain = float(gain)
        self._safe_value = float(safe_value)

    def __setattr__(self, key, value):
        _EPOCH[0] += 1
        object.__setattr__(self, key, value)

    @property
    def safe_value(self) -> float:
        return self._safe_value

    @safe_value.setter
    def safe_value(self, value):
        self._safe_value = float(value)

    def slots(self, slots: dict) -> tuple:
        """The kernel's integer parameters: indices in x (``CellState.slots``: (arm, X) -> (index, size))."""
        raise NotImplementedError

    def constants(self) -> tuple:
        """The kernel's float parameters after d_safe, eta and the zone sign (registered geometry)."""
        return ()

    def parameters(self, slots: dict):
        """``(ip, fp)`` of the kernel (IP_WIDTH ints, FP_WIDTH floats)."""
        ip = np.zeros(IP_WIDTH, dtype=np.int64)
        fp = np.zeros(FP_WIDTH)
        s = self.slots(slots)
        ip[:len(s)] = s
        c = (self.safe_value, self.gain, 1.0 if self.zone == SAFE else -1.0, *self.constants())
        fp[:len(c)] = c
        return ip, fp

    def evaluate(self, state) -> Evaluation:
        """d, J_d, the row (W_k, w_k) and the margin at ``state``, from the kernel alone."""
        ip, fp = self.parameters(state.slots)
        coef = np.zeros(state.x.size)
        d, margin = self.kernel(state.x, ip, fp, coef)
        J = coef @ state.G
        s = fp[ZONE]
        return Evaluation(float(d), J, s * J, self.gain * s * (fp[SAFE_VALUE] - d), float(margin))

    def __repr__(self):
        return f"{type(self).__name__}({self.name}, {self.zone}, safe={self.safe_value:g}, eta={self.gain:g})"
