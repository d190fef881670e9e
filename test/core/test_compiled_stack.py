"""The compiled constraint stack (docs/reference/compiled_stack.md) against what it replaced and against itself.

``test/data/reference_stack.npz`` holds the per-constraint Python implementation's rows
(W, w normalised, margins) at 8 states per mode and two closed-loop circles, recorded before
the rewrite (``test/data/record_reference.py``). The orbital circle is 0.6 s: that
implementation's own 1.5 s orbital circle differed by 3.5e-9 rad between two runs of the same
code (from step 647 on; BLAS/ProxSuite rounding that depends on buffer alignment, amplified by
the solver's tolerance in the light guide's flat cost directions), so it cannot be reproduced
to 1e-9 by anything; the 0.6 s circle and the fixed 1.5 s circle were reproducible to 4e-14.
"""

from pathlib import Path

import numpy as np
import pytest
from fd_helpers import random_inside_configs

from orbital_manipulation.core.constraints.stack import KERNELS, CompiledStack
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import circle, simulate

REFERENCE = np.load(Path(__file__).resolve().parents[1] / "data" / "reference_stack.npz")
H = 1e-7
FD_RTOL = 1e-6


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_rows_and_margins_equal_the_previous_implementation(cell, params, mode):
    """Every row the previous implementation had, compared by name: the stack has since gained
    the needle eye wall C_w (docs/reference/math.md sec. 5), which that implementation did not have."""
    ctl = Controller(cell, params, mode=mode)
    names = [c.name for c in ctl.stack]
    previous = REFERENCE[f"{mode}_names"].tolist()
    assert [n for n in names if n != "C_w"] == previous
    same = [names.index(n) for n in previous]
    for q, W, w, m in zip(*(REFERENCE[f"{mode}_{k}"] for k in ("q", "W", "w", "margins"))):
        rows = ctl.evaluate(cell.state(q))
        np.testing.assert_allclose(rows.W[same], W, rtol=0, atol=1e-14)
        np.testing.assert_allclose(rows.w[same], w, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(rows.margins[same], m, rtol=0, atol=1e-15)


@pytest.mark.parametrize("mode, duration", [("fixed", 1.5), ("orbital", 0.6)])
def test_closed_loop_reproduces_the_previous_trajectory(cell, params, mode, duration):
    """On the paper's stacks (the needle eye wall C_w off, as in the recorded implementation:
    with it the needle's approach to the wall is rate-limited and the trajectory differs), and
    with the solver settings the reference was recorded with (no inner/outer iteration cap on the
    main solve: a capped solve that is retried lands on another point of the light guide's flat
    cost directions, within the tolerance but not within 1e-9 rad of the recorded one; ProxSuite's
    automatic factorisation and eps_abs 1e-9, where another factorisation or tolerance ends each
    solve elsewhere within its tolerance: up to 4e-5 rad apart after 1.5 s)."""
    params["constraints"]["eye_wall"]["enabled"] = False
    params["qp"].update(max_iter=1000, max_iter_in=1500, backend="automatic", eps_abs=1e-9)
    ctl = Controller(cell, params, mode=mode)
    tip = cell.state(cell.q0).arms[0].t + cell.center
    run = simulate(ctl, circle(tip + [0.0, 0.0, -0.001], 0.002, 1.0), duration)
    assert run.failures == 0
    np.testing.assert_allclose(run.q[::10], REFERENCE[f"{mode}_loop_q"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(run.q[-1], REFERENCE[f"{mode}_loop_q_end"], rtol=0, atol=1e-9)


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_every_kernel_matches_central_differences_of_its_own_distance(cell, params, rng, mode):
    """Each kernel's gradient on the geometry vector x against central differences of the
    distance the same kernel returns, x perturbed entry by entry (the chain rule through G is
    test_constraints' finite differences in q)."""
    ctl = Controller(cell, params, mode=mode)
    seen = set()
    for q in random_inside_configs(cell, rng, 4):
        st = cell.state(q)
        for c in ctl.stack:
            ip, fp = c.parameters(st.slots)
            coef = np.zeros(st.x.size)
            c.kernel(st.x, ip, fp, coef)
            fd = np.zeros_like(coef)
            for r in range(st.x.size):
                xp, xm = st.x.copy(), st.x.copy()
                xp[r] += H
                xm[r] -= H
                scratch = np.zeros_like(coef)
                fd[r] = (c.kernel(xp, ip, fp, scratch)[0] - c.kernel(xm, ip, fp, scratch)[0]) / (2 * H)
            err = np.max(np.abs(coef - fd)) / max(np.max(np.abs(fd)), 1e-300)
            assert err < FD_RTOL, (c.name, err)
            seen.add(type(c).kernel)
    assert seen <= set(KERNELS)


def test_the_fused_evaluation_equals_each_vfis_own_evaluation(cell, params, rng):
    """One compiled call for the stack gives what each constraint's kernel gives alone."""
    for mode in ("fixed", "orbital"):
        ctl = Controller(cell, params, mode=mode)
        for q in random_inside_configs(cell, rng, 3):
            st = cell.state(q)
            rows = ctl.evaluate(st)
            for k, c in enumerate(ctl.stack):
                ev = c.evaluate(st)
                norm = np.linalg.norm(ev.W)
                assert np.allclose(rows.W[k] * norm, ev.W, rtol=0, atol=1e-15)
                assert np.isclose(rows.w[k] * norm, ev.w, rtol=1e-12, atol=1e-18)
                assert rows.margins[k] == ev.margin


def test_the_steps_own_rows_equal_each_vfis_own_evaluation(cell, params, rng):
    """What the control step loads into its QP (and the benchmark times) is the same stack: the
    step's rows (``Controller.step_rows``: into the QP's preallocated buffers, alternating with
    the step check's) equal every VFI's own kernel evaluation, normalised, margins included, and
    so do the margins of a step and of the step check (``stack_margins``), between steps too."""
    for mode in ("fixed", "orbital"):
        ctl = Controller(cell, params, mode=mode)
        target = cell.state(cell.q0).arms[0].t + cell.center
        for _ in range(5):
            q = cell.q0 + rng.normal(scale=0.003, size=cell.n)
            state = cell.state(q)
            rows = ctl.step_rows(state)
            m = rows.margin_dict()
            assert list(m) == [c.name for c in ctl.stack]
            for k, c in enumerate(ctl.stack):
                ev = c.evaluate(state)
                norm = np.linalg.norm(ev.W)
                assert np.allclose(rows.W[k], ev.W / norm, rtol=0, atol=1e-12)
                assert np.isclose(rows.w[k], ev.w / norm, rtol=1e-10, atol=1e-15)
                assert abs(m[c.name] - ev.margin) <= 1e-14
            assert np.array_equal(ctl.stack_margins(state), list(m.values()))
            res = ctl.step(q, target)             # a step in between: its buffers, its step check
            assert res.ok, res.status
            assert list(res.margins) == list(m)
            for c in ctl.stack:
                assert abs(res.margins[c.name] - c.evaluate(res.state).margin) <= 1e-14


def test_reads_change_no_state_and_parameters_follow_the_registration(cell, params):
    """Evaluating twice gives the same numbers and leaves every constraint as it was; a new
    registration (set_mode) or a changed safe value is packed again before the next evaluation."""
    ctl = Controller(cell, params, mode="orbital")
    st = cell.state(cell.q0 + 0.002)
    before = [dict(vars(c)) for c in ctl.stack]
    compiled = CompiledStack(ctl.stack, st.slots, cell.n, st.x.size)
    a, b = compiled.evaluate(st), compiled.evaluate(st)
    assert np.array_equal(a.W, b.W) and np.array_equal(a.margins, b.margins)
    assert [dict(vars(c)) for c in ctl.stack] == before
    lower = next(k for k, c in enumerate(ctl.stack) if c.name == "D_OM.lower")
    ctl.registration.orbital_distance_init += 1e-6           # D_OM's band follows the registration
    assert compiled.evaluate(st).err[lower] == pytest.approx(a.err[lower] - 1e-6, abs=1e-15)
    retina = next(k for k, c in enumerate(ctl.stack) if c.name == "C_r")
    ctl.stack[retina].safe_value = 0.0
    assert compiled.evaluate(st).err[retina] < 0


def test_kernel_registry_names_every_constraint_kernel(cell, params):
    from orbital_manipulation.core.constraints import VFI, RetinaConstraint

    class Unlisted(VFI):
        name, kernel = "unlisted", staticmethod(lambda x, ip, fp, coef: (0.0, 0.0))

        def slots(self, slots):
            return ()

    st = cell.state(cell.q0)
    with pytest.raises(ValueError, match="KERNELS"):
        CompiledStack([RetinaConstraint(cell.radius, 0.001, 1.0), Unlisted(1.0, 0.0)], st.slots, cell.n, st.x.size)
