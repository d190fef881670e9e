"""The active constraint stack as one compiled evaluation (docs/reference/compiled_stack.md).

``evaluate_stack`` runs every row's kernel (the VFI objects' own, dispatched by ``KERNELS``)
and fills preallocated arrays: per row k the gradient on the geometry ``coef_k`` (C), the row
W_k = s_k (coef_k' G) / |coef_k' G| and w_k = eta_k e_k / |coef_k' G| of W qdot <= w (docs/reference/math.md
section 2: every row normalised), the signed error e_k = s_k (d_safe,k - d_k) (>= 0 inside),
the norm and the margin. ``CompiledStack`` packs the kernels' parameters once and again only
when a constraint or the registration changed (``parameter_epoch``).

Adding a VFI: write its kernel next to its class, set ``kernel =`` on the class, and add the
kernel to ``KERNELS`` and to the dispatch in ``_row`` (the same position).
"""

from __future__ import annotations

import math

import numpy as np

from orbital_manipulation.core.compiled import kernel
from orbital_manipulation.core.constraints.base import FP_WIDTH, GAIN, IP_WIDTH, SAFE_VALUE, ZONE, parameter_epoch
from orbital_manipulation.core.constraints.light_guide import forward_cone, illumination, tip_distance
from orbital_manipulation.core.constraints.orbital import orbital_distance, rotation_limit, tip_depth
from orbital_manipulation.core.constraints.safety import (
    point_plane_distance,
    point_to_fixed_point,
    rcm_distance,
    shaft_distance,
)

KERNELS = (rcm_distance, point_to_fixed_point, shaft_distance, point_plane_distance, tip_distance, illumination,
           forward_cone, orbital_distance, rotation_limit, tip_depth)
NORM_FLOOR = 1e-12     # a row with |J| below this is not normalised (its Jacobian vanishes)


@kernel
def _row(kind, x, ip, fp, coef):
    """The kernel ``KERNELS[kind]`` (same order)."""
    if kind == 0:
        return rcm_distance(x, ip, fp, coef)
    if kind == 1:
        return point_to_fixed_point(x, ip, fp, coef)
    if kind == 2:
        return shaft_distance(x, ip, fp, coef)
    if kind == 3:
        return point_plane_distance(x, ip, fp, coef)
    if kind == 4:
        return tip_distance(x, ip, fp, coef)
    if kind == 5:
        return illumination(x, ip, fp, coef)
    if kind == 6:
        return forward_cone(x, ip, fp, coef)
    if kind == 7:
        return orbital_distance(x, ip, fp, coef)
    if kind == 8:
        return rotation_limit(x, ip, fp, coef)
    if kind == 9:
        return tip_depth(x, ip, fp, coef)
    return math.nan, math.nan


@kernel
def evaluate_stack(kinds, ip, fp, x, G, C, W, vectors):
    """Every row of the stack at the state (x, G), into the preallocated C, W and ``vectors``
    (rows: w, err, norms, margins; one array, so that the call unboxes fewer arguments)."""
    w, err, norms, margins = vectors[0], vectors[1], vectors[2], vectors[3]
    n = G.shape[1]
    width = G.shape[0]
    for k in range(kinds.shape[0]):
        coef = C[k]
        coef[:] = 0.0
        d, mg = _row(kinds[k], x, ip[k], fp[k], coef)
        margins[k] = mg
        s = fp[k, ZONE]
        e = s * (fp[k, SAFE_VALUE] - d)
        err[k] = e
        Wk = W[k]
        Wk[:] = 0.0
        for r in range(width):
            c = coef[r]
            if c != 0.0:
                for j in range(n):
                    Wk[j] += c * G[r, j]
        sq = 0.0
        for j in range(n):
            sq += Wk[j] * Wk[j]
        norm = math.sqrt(sq)
        if norm <= NORM_FLOOR:
            norm = 1.0
        f = s / norm
        for j in range(n):
            Wk[j] *= f
        w[k] = fp[k, GAIN] * e / norm
        norms[k] = norm


class StackRows:
    """A stack evaluated at one state, in stack order: W qdot <= w (each row normalised by
    |J_k|), the signed errors (>= 0 inside), the norms, the margins and the gradients C."""

    __slots__ = ("state", "W", "w", "err", "norms", "margins", "C", "vectors", "names")

    def __init__(self, m, n, width, names):
        self.state = None
        self.W, self.C = np.zeros((m, n)), np.zeros((m, width))
        self.vectors = np.zeros((4, m))
        self.w, self.err, self.norms, self.margins = self.vectors
        self.names = names

    def stack_margins(self) -> np.ndarray:
        return self.margins.copy()

    def margin_dict(self) -> dict:
        return dict(zip(self.names, self.margins.tolist()))


class CompiledStack:
    """A list of VFIs packed for ``evaluate_stack``: kinds, integer and float parameters."""

    def __init__(self, stack, slots, n, width):
        self.stack, self.slots, self.n, self.width = list(stack), slots, n, width
        self.m = len(self.stack)
        self.names = [c.name for c in self.stack]
        kinds = []
        for c in self.stack:
            if c.kernel not in KERNELS:
                raise ValueError(f"{c.name}: its kernel {getattr(c.kernel, '__name__', c.kernel)!r} is not in "
                                 "constraints.stack.KERNELS (add it there and to the dispatch in _row)")
            kinds.append(KERNELS.index(c.kernel))
        self.kinds = np.array(kinds, dtype=np.int64)
        self.ip = np.zeros((self.m, IP_WIDTH), dtype=np.int64)
        self.fp = np.zeros((self.m, FP_WIDTH))
        self.epoch = None
        self.pack()

    def pack(self):
        """(Re)write every row's parameters (registration, safe values, gains)."""
        for k, c in enumerate(self.stack):
            self.ip[k], self.fp[k] = c.parameters(self.slots)
        self.epoch = parameter_epoch()

    def new_rows(self) -> StackRows:
        return StackRows(self.m, self.n, self.width, self.names)

    def evaluate(self, state, rows: StackRows | None = None) -> StackRows:
        """The stack at ``state`` into ``rows`` (new arrays if None)."""
        if self.epoch != parameter_epoch():
            self.pack()
        rows = self.new_rows() if rows is None else rows
        evaluate_stack(self.kinds, self.ip, self.fp, state.x, state.G, rows.C, rows.W, rows.vectors)
        rows.state = state
        return rows
