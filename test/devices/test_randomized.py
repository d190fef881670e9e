"""Randomized closed-loop sessions: random operator motions never break a constraint.

Each hypothesis example is one seeded session of SESSION_SECONDS from the package's generator
``orbital_manipulation.devices.sessions`` (the one ``orbital_manipulation campaign`` runs at
scale on Dask): a random operator (device) motion made of segments - still, slow and fast
moves, jumps, fast circles (tremor-like), clutch released / engaged, a silent device, NaN
samples, device positions that map to targets at and far beyond the eye - goes through the
real haptic-bridge core into the real controller (Pinocchio + ProxSuite), in fixed or orbital
mode, with an optional mode switch in the middle and either light-guide task. The joint
trajectory is then checked with the **independent** checker ``safety_check.check_trajectory``
(every constraint distance recomputed by separate code), never with the controller's own margins.

Sessions: the default profile ``ci`` runs ``OM_RANDOMIZED_SESSIONS`` sessions (default 10, plus the
@example regressions; derandomized so the suite is reproducible); ``HYPOTHESIS_PROFILE=full`` runs
200 random seeds. Thousands of sessions with a report: ``orbital_manipulation campaign`` (docs/reference/campaign.md).
A failing seed is replayed with ``orbital_manipulation simulate --seed S --mode M --duration 2 --bag DIR``.

``OM_RANDOMIZED_REPORT=file.json`` appends one line per session (seed, mode, worst margins).
Failing examples found are kept below as ``@example`` regressions.
"""

from __future__ import annotations

import json
import os

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.devices import sessions
from orbital_manipulation.devices.sessions import Segment, Session

SESSION_SECONDS = 2.0

settings.register_profile("ci", max_examples=int(os.environ.get("OM_RANDOMIZED_SESSIONS", "10")),
                          deadline=None, derandomize=True, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("full", max_examples=200, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

_CELL = None


def cell_and_params():
    global _CELL
    if _CELL is None:
        _CELL = load_cell()
    return _CELL


def seeded_sessions():
    """A campaign session: a seed and a starting mode (the rest is drawn from the seed)."""
    return st.builds(sessions.random_session, st.integers(0, 2 ** 32 - 1), st.sampled_from(sessions.MODES),
                     st.just(SESSION_SECONDS))


def _record(session, report, run):
    path = os.environ.get("OM_RANDOMIZED_REPORT")
    if not path:
        return
    line = {"seed": session.seed, "mode": session.mode, "switch": session.switch_at is not None,
            "light_guide_task": session.light_guide_task, "samples": report.samples,
            "held_steps": run.held_steps, "ok": report.ok, "worst": sessions.worst_by_constraint(report)}
    with open(path, "a") as fh:
        fh.write(json.dumps(line) + "\n")


# ------------------------------------------------------------------ the property
S = Segment


_EDGE = (-0.2468, 0.2667, 0.1672)    # 0.4 m along (-0.62, 0.67, 0.42): beyond the eye wall


@given(seeded_sessions())
# found with the step check disabled: C_R.light_guide_arm -1.24 mm, C_i -0.042 rad (fixed mode)
@example(Session("fixed", SESSION_SECONDS, (S("push", 2.0, _EDGE, 0.1),), None, "damp"))
@example(Session("fixed", SESSION_SECONDS,
                 (S("jump", 0.5, (0.0, 0.0, 0.4), 1.0), S("move", 1.0, (0.4, 0.4, -0.4), 2.0)), None, "damp"))
@example(Session("orbital", SESSION_SECONDS, (S("move", 0.7, (0.0, 0.0, -0.4), 2.0), S("release", 0.3, (0, 0, 0), 0.1),
                                              S("move", 1.0, (0.4, 0.0, 0.0), 2.0)), 1.0, "hold"))
def test_random_operator_sessions_never_violate_a_constraint(session):
    cell, params = cell_and_params()
    run = sessions.run_session(session, cell, params)
    report = sessions.check_run(run, cell, params)
    _record(session, report, run)
    assert report.ok, f"seed {session.seed}, {session.mode}:\n{report.summary()}"
