"""Every constraint row of BOTH stacks (fixed RCM and orbital): its Jacobian against central
finite differences of its distance, and the row/margin conventions of paper eq. 2, 3."""

import numpy as np
import pytest
from fd_helpers import random_inside_configs

from orbital_manipulation.core.constraints import RESTRICTED, SAFE
from orbital_manipulation.core.controller import Controller

H = 1e-7          # central differences: truncation error ~1e-8 relative, rounding ~1e-10
FD_RTOL = 1e-6

FIXED = {"C_R.needle_arm", "C_R.light_guide_arm", "C_tr.needle_arm", "C_tr.light_guide_arm"}
ORBITAL = {"D_OM.lower", "D_OM.upper", "C'_tr.needle_arm", "C'_tr.light_guide_arm", "C_rot1.needle_arm",
           "C_rot1.light_guide_arm", "C_rot2.needle_arm", "C_rot2.light_guide_arm"}
COMMON = {"C_r", "C_w", "C_s", "C_t", "C_i", "C_i.forward"}   # C_w: the needle eye wall (extension)


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_stack_holds_the_papers_constraints(cell, params, mode):
    names = {c.name for c in Controller(cell, params, mode=mode).stack}
    mode_rows, other = (FIXED, ORBITAL) if mode == "fixed" else (ORBITAL, FIXED)
    assert mode_rows | COMMON <= names
    assert not names & other
    assert any(n.startswith("C_m.") for n in names) and any(n.startswith("C_ro.") for n in names)


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_every_row_jacobian_matches_finite_differences(cell, params, rng, mode):
    ctl = Controller(cell, params, mode=mode)
    worst = {}
    for q in random_inside_configs(cell, rng, 6):
        st = cell.state(q)
        states = [(cell.state(q + H * e), cell.state(q - H * e)) for e in np.eye(cell.n)]
        for c in ctl.stack:
            J = c.evaluate(st).J
            J_fd = np.array([(c.evaluate(sp).d - c.evaluate(sm).d) / (2 * H) for sp, sm in states])
            assert J.shape == (cell.n,)
            err = float(np.max(np.abs(J - J_fd)) / max(np.max(np.abs(J_fd)), 1e-300))
            worst[c.name] = max(worst.get(c.name, 0.0), err)
    assert len(worst) == len(ctl.stack)
    bad = {k: v for k, v in worst.items() if not v < FD_RTOL}
    assert not bad, bad


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_row_and_margin_conventions(cell, params, mode):
    """safe: J qdot <= eta (d_safe - d); restricted: -J qdot <= eta (d - d_safe); margin >= 0 iff it holds."""
    ctl = Controller(cell, params, mode=mode)
    st = cell.state(cell.q0)
    for c in ctl.stack:
        d, J, W, w, margin = c.evaluate(st)
        if c.zone == SAFE:
            assert np.array_equal(W, J) and np.isclose(w, c.gain * (c.safe_value - d))
        else:
            assert c.zone == RESTRICTED
            assert np.array_equal(W, -J) and np.isclose(w, c.gain * (d - c.safe_value))
        assert (margin >= 0) == (w >= 0)
        if c.squared:
            root = np.sqrt(max(d, 0.0))
            safe = np.sqrt(max(c.safe_value, 0.0))
            assert np.isclose(margin, safe - root if c.zone == SAFE else root - safe)
        elif c.name != "C_i":                       # plain distances: the margin is the error
            assert np.isclose(c.gain * margin, w, rtol=1e-12, atol=0)
        again = c.evaluate(st)                      # a read changes nothing
        assert again.d == d and again.margin == margin and np.array_equal(again.J, J)


def test_margins_in_metres_at_the_default_start(cell, params):
    """Margins read like docs/reference/cell.md: C_t 8 mm - 6 mm = 2 mm, C_r r - 1 mm - |t2|, C_i 14 deg
    (needle on the axis)."""
    ctl = Controller(cell, params, mode="fixed")
    m = ctl.margins(cell.state(cell.q0))
    st = cell.state(cell.q0)
    assert np.isclose(m["C_t"], 0.008 - np.linalg.norm(st.arms[0].t - st.arms[1].t))
    assert np.isclose(m["C_t"], 0.002, atol=2e-5)
    assert np.isclose(m["C_r"], cell.radius - 0.001 - np.linalg.norm(st.arms[1].t))
    assert np.isclose(m["C_i"], np.radians(14.0), atol=2e-3)
    assert abs(m["C_R.needle_arm"] - 0.0005) < 1e-12       # registered at the start: shaft through the point
