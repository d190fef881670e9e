"""Record the pre-compiled implementation's rows, margins and closed-loop trajectories (test/data/reference_stack.npz).

Run once at commit 9fd3770 (before the compiled stack: it calls the removed Controller.constraint_rows);
kept to document what the file holds. test/core/test_compiled_stack.py compares against it.
"""
import numpy as np

from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import circle, simulate

cell, params = load_cell()
rng = np.random.default_rng(11)
out = {}
for mode in ("fixed", "orbital"):
    ctl = Controller(cell, params, mode=mode)
    Qs, Ws, ws, Ms = [], [], [], []
    for k in range(8):
        q = cell.q0 + rng.normal(scale=0.004, size=cell.n)
        st = cell.state(q)
        W, w, m = ctl.constraint_rows(st)
        Qs.append(q)
        Ws.append(W)
        ws.append(w)
        Ms.append(list(m.values()))
    out[f"{mode}_names"] = np.array(list(m.keys()))
    out[f"{mode}_q"], out[f"{mode}_W"] = np.array(Qs), np.array(Ws)
    out[f"{mode}_w"], out[f"{mode}_margins"] = np.array(ws), np.array(Ms)
    # closed loop: the needle target on a 2 mm circle below the start tip, 1.5 s
    ctl = Controller(cell, params, mode=mode)
    tip = cell.state(cell.q0).arms[0].t + cell.center
    duration = 1.5 if mode == "fixed" else 0.6   # orbital: see the note in test_compiled_stack.py
    run = simulate(ctl, circle(tip + [0.0, 0.0, -0.001], 0.002, 1.0), duration)
    assert run.failures == 0, set(run.status)
    out[f"{mode}_loop_q"] = run.q[::10].copy()
    out[f"{mode}_loop_q_end"] = run.q[-1].copy()
    print(mode, len(run.status), run.q.shape, np.ptp(run.q, axis=0).max())
np.savez_compressed("test/data/reference_stack.npz", **out)

