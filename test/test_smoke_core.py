"""Smoke test of the default cell and both modes (the detailed tests live in the other files)."""

import numpy as np

from orbital_manipulation.controller import Controller


def test_default_cell_starts_inside_every_constraint(cell, params):
    for mode in ("fixed", "orbital"):
        ctl = Controller(cell, params, mode=mode)
        res = ctl.step(cell.q0, cell.state(cell.q0).arms[0].t + cell.center)
        assert res.ok, res.status
        assert min(res.margins.values()) > 0
        assert np.allclose(res.qdot, 0.0, atol=1e-6)
