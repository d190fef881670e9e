"""The vector-field inequality (paper eq. 2, 3): a distance, its Jacobian, a zone.

A constraint states its distance ``d`` and the gradient of d with respect to the geometry it
depends on (``gradient``: tips t_i, shafts l_i, RCM points p_i, tip-to-RCM distances d_i,
collision points); the chain rule through the arms' Jacobians gives ``J_d``
(``CellState.jacobian``; the controller does it for every row in one matrix product).
``row`` turns it into one inequality ``W_k qdot <= w_k`` of the QP:

* safe zone (stay inside, d <= d_safe):       J_d qdot <= eta (d_safe - d)
* restricted zone (stay outside, d >= d_safe): -J_d qdot <= eta (d - d_safe)

All workspace objects are static, so the residual zeta is zero. ``margin`` reports how far
the constraint is from its boundary (>= 0 when it holds) in plain metres: squared distances
are converted back with a square root so margins of different constraints compare.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orbital_manipulation.core.geometry import vec

SAFE = "safe"
RESTRICTED = "restricted"


@dataclass
class Registration:
    """What is registered at start-up or on a mode switch (shared by the constraints)."""

    insertion_points: list = field(default_factory=list)   # fixed-mode RCMs (relative to c)
    orbital_distance_init: float = 0.0                      # D_OM,init
    planes: dict = field(default_factory=dict)              # name -> (unit normal, offset), relative to c
    light_guide_hold: np.ndarray | None = None              # t2 to hold (light_guide_task = hold)


class VFI:
    """Base class: subclasses set name/zone/gain/squared and implement ``gradient``."""

    name: str = "VFI"
    zone: str = RESTRICTED
    squared: bool = False   # distance and safe value are squared distances (m^2)
    unit: str = "m"
    constant_gradient: bool = False   # the gradient does not depend on the state (plane rows)
    # ``distance(state)``: d alone (the step check needs no gradient); subclasses with a cheap d override it

    def __init__(self, gain: float, safe_value: float):
        self.gain = float(gain)
        self.safe_value = float(safe_value)

    def gradient(self, state):
        """Return ``(d, {(arm, X): dd/dX})`` at ``state``; X in t, l, p, d or a collision point."""
        raise NotImplementedError

    def distance(self, state) -> float:
        return self.gradient(state)[0]

    def evaluate(self, state):
        """Return ``(d, J_d)``: the distance (float) and its Jacobian (n,) at ``state``."""
        d, gradients = self.gradient(state)
        return d, state.jacobian(gradients)

    def error(self, d: float) -> float:
        """The signed error d~ of paper section III-C: >= 0 inside the allowed set."""
        return self.safe_value - d if self.zone == SAFE else d - self.safe_value

    def row(self, state):
        """``(W_k, w_k, d)`` of the inequality W_k qdot <= w_k."""
        d, J = self.evaluate(state)
        W = J if self.zone == SAFE else -J
        return W, self.gain * self.error(d), d

    def margin(self, d: float) -> float:
        """Distance to the boundary in metres (>= 0 when satisfied)."""
        if not self.squared:
            return self.error(d)
        root = math.sqrt(max(d, 0.0))
        safe = math.sqrt(max(self.safe_value, 0.0))
        return safe - root if self.zone == SAFE else root - safe

    def __repr__(self):
        return f"{type(self).__name__}({self.name}, {self.zone}, safe={self.safe_value:g}, eta={self.gain:g})"


class Registered:
    """A registered 3-vector (numpy, may be replaced on re-registration) as a float tuple, cached."""

    __slots__ = ("_source", "_value")

    def __init__(self):
        self._source, self._value = None, None

    def __call__(self, array) -> tuple:
        if array is not self._source:
            self._source, self._value = array, vec(array)
        return self._value
