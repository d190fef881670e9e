"""The QP's compiled kernels (docs/reference/compiled_stack.md): H, g of paper eq. 4, C_j in the box, the
independent check of ProxSuite's solution and the state-reuse test."""

from __future__ import annotations

import math

import numpy as np

from orbital_manipulation.core.compiled import kernel


@kernel
def joint_limit_box_into(q, limits, scale, gain, lb, ub_neg_lb):
    """C_j in the QP box (docs/reference/math.md sec. 2), joint velocity limits times ``scale``:
    lb = max(-qdot_max, eta_j (q_min - q)), ub = min(qdot_max, eta_j (q_max - q)), lb <= ub, with
    ``limits`` = (q_min, q_max, qdot_max); writes lb and [ub, -lb] (the box rows of the solution check)."""
    n = q.shape[0]
    for i in range(n):
        vmax = scale * limits[2, i]
        u = min(gain * (limits[1, i] - q[i]), vmax)
        lo = min(max(gain * (limits[0, i] - q[i]), -vmax), u)
        lb[i], ub_neg_lb[i], ub_neg_lb[n + i] = lo, u, -lo


def joint_limit_box(q, lower, upper, velocity_limit, gain):
    """C_j in the QP box: lb = max(-qdot_max, eta_j (q_min - q)), ub = min(qdot_max, eta_j (q_max - q))."""
    q = np.asarray(q, float)
    lb, out = np.empty_like(q), np.empty(2 * q.size)
    joint_limit_box_into(q, np.array([lower, upper, velocity_limit], float), 1.0, float(gain), lb, out)
    return lb, out[:q.size]


@kernel
def same_vector(a, b):
    """a == b entry by entry (the step check's q + T qdot against the next q)."""
    if a.shape[0] != b.shape[0]:
        return False
    for i in range(a.shape[0]):
        if a[i] != b[i]:
            return False
    return True


@kernel
def max_violation(A, x, b):
    """max_k (A x - b)_k: how far a QP solution is outside W x <= w and the box (NaN propagates)."""
    worst = -math.inf
    for k in range(A.shape[0]):
        acc = 0.0
        for j in range(A.shape[1]):
            acc += A[k, j] * x[j]
        v = acc - b[k]
        if v > worst or v != v:
            worst = v
    return worst


@kernel
def objective_into(G, x, target, t2d, hold, rcm_cost, consts, index, out):
    """H, g of 1/2 x'Hx + g'x for paper eq. 4 from the tip rows of G (docs/reference/math.md sec. 2):
    with A = diag(sqrt w) [J_t1; J_t2] (w = beta x3, 1 - beta x3; full-width, zero-padded):
    H = 2 (A'A + blkdiag(beta lambda I, (1 - beta) lambda I)) [+ 2 c_rcm (J_p1'J_p1 + J_p2'J_p2)],
    g = A' (2 eta sqrt(w) e), e = [t_1 - t_1d; t_2 - t_2d] (t_1d ``target`` in the world; the
    light-guide error is 0 unless ``hold``: then t_2d = ``t2d``, relative to c).
    consts = (c, sqrt w, 2 eta sqrt w, damping); index = (rows of J_t1, J_t2 in G, rows of J_p1,
    J_p2); out = (H row by row, g, e)."""
    n = G.shape[1]
    H, g, e = out[:n * n].reshape((n, n)), out[n * n:n * n + n], out[n * n + n:]
    center, sqrt_weight, g_scale, damping = consts[0:3], consts[3:9], consts[9:15], consts[15:]
    rows, rcm_rows = index[0:6], index[6:12]
    for r in range(3):
        e[r] = x[rows[r]] - target[r] + center[r]
        e[3 + r] = x[rows[3 + r]] - t2d[r] if hold else 0.0
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for r in range(6):
                acc += (G[rows[r], i] * sqrt_weight[r]) * (G[rows[r], j] * sqrt_weight[r])
            if rcm_cost > 0.0:
                for r in range(6):
                    acc += rcm_cost * G[rcm_rows[r], i] * G[rcm_rows[r], j]
            if i == j:
                acc += damping[i]
            H[i, j] = 2.0 * acc
            H[j, i] = 2.0 * acc
        acc = 0.0
        for r in range(6):
            acc += (G[rows[r], i] * sqrt_weight[r]) * (e[r] * g_scale[r])
        g[i] = acc

