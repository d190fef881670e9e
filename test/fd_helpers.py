"""Shared helpers of the finite-difference tests of the core."""

import numpy as np


def random_inside_configs(cell, rng, count, scale=0.01):
    """Configurations near q0 where the RCM geometry exists and both tips are inside the eye."""
    out = []
    while len(out) < count:
        q = cell.q0 + rng.normal(0.0, scale, cell.n)
        try:
            st = cell.state(q)
        except ValueError:
            continue
        if all(np.linalg.norm(a.t) < cell.radius for a in st.arms):
            out.append(q)
    return out
