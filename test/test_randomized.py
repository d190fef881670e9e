"""Randomized closed-loop sessions (issue 4): random operator motions never break a constraint.

Each hypothesis example is one session of SESSION_SECONDS simulated at the controller period
T = 1 ms: a random operator (device) motion made of segments - still, slow and fast moves,
jumps, fast circles (tremor-like), clutch released / engaged, a silent device, NaN samples,
device positions that map to targets at and far beyond the eye - goes through the real
haptic-bridge core (``haptic.HapticBridge``: clutch, scaling, filter, speed limit, clamp,
input rejection) into the real controller (Pinocchio + ProxSuite), in fixed or orbital mode,
with an optional mode switch in the middle and either light-guide task. The joint trajectory
is then checked with the **independent** checker ``safety_check.check_trajectory`` (every
constraint distance recomputed by separate code), never with the controller's own margins.

Sessions: the default profile ``ci`` runs ``OM_RANDOMIZED_SESSIONS`` sessions (default 10, plus the @example regressions;
derandomized so the suite is reproducible); ``HYPOTHESIS_PROFILE=full`` runs 200 random
sessions (~2.5 s of CPU each; 203 sessions, 406 s simulated, took 22 min on the loaded 2-core
test machine on 2026-12-13 with no violation, worst margins in the README):

    HYPOTHESIS_PROFILE=full .venv/bin/python -m pytest -q test/test_randomized.py

``OM_RANDOMIZED_REPORT=file.json`` appends one line per session (mode, worst margins) for the
figures in the README. Failing examples found are kept below as ``@example`` regressions.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from orbital_manipulation.core import safety_check as sc
from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.devices.haptic import HapticBridge, HapticParams

SESSION_SECONDS = 2.0
DEVICE_EVERY = 5            # device samples at 200 Hz, control at 1 kHz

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


# ------------------------------------------------------------------ operator motions
@dataclass(frozen=True)
class Segment:
    kind: str            # still | move | push | jump | circle | release | silent | nan
    duration: float      # s
    point: tuple         # device offset (m, device frame) for move/jump; circle radius in point[0]
    speed: float         # m/s device speed (move) or Hz (circle)


KINDS = ("still", "move", "move", "push", "jump", "circle", "release", "silent", "nan")


@st.composite
def segments(draw):
    kind = draw(st.sampled_from(KINDS))
    # push: a long move towards a point far beyond the eye wall, held there (the bridge clamps
    # the target to the ball inside the eye; the needle cannot reach most of it)
    duration = draw(st.floats(0.5, 2.0) if kind == "push" else st.floats(0.02, 0.8))
    # device offsets up to 0.4 m: x 0.1 scale -> needle targets up to 40 mm away, far beyond the eye
    reach = 0.4 if kind == "push" else draw(st.sampled_from((0.02, 0.1, 0.4)))
    point = tuple(draw(st.floats(-reach, reach)) for _ in range(3))
    speed = draw(st.floats(0.005, 2.0))
    return Segment(kind, duration, point, speed)


@st.composite
def sessions(draw):
    return {
        "mode": draw(st.sampled_from(("fixed", "orbital"))),
        "switch_at": draw(st.one_of(st.none(), st.floats(0.1, SESSION_SECONDS - 0.1))),
        "light_guide_task": draw(st.sampled_from(("damp", "hold"))),
        "segments": draw(st.lists(segments(), min_size=1, max_size=8)),
    }


def device_motion(segs, steps, T):
    """Device position (or None = no sample / NaN marker) and clutch per control step."""
    pos = np.zeros((steps, 3))
    sample = np.ones(steps, bool)
    nan = np.zeros(steps, bool)
    clutch = np.ones(steps, bool)
    p = np.zeros(3)
    k = 0
    for seg in segs:
        n = max(1, int(round(seg.duration / T)))
        end = min(steps, k + n)
        goal = np.asarray(seg.point, float)
        for j in range(k, end):
            if seg.kind in ("move", "push"):
                d = goal - p
                step = seg.speed * T
                p = goal.copy() if np.linalg.norm(d) <= step else p + d * (step / np.linalg.norm(d))
            elif seg.kind == "jump" and j == k:
                p = goal.copy()
            elif seg.kind == "circle":
                a = 2 * math.pi * min(seg.speed, 5.0) * (j - k) * T
                rad = abs(seg.point[0])
                p = np.array([rad * (math.cos(a) - 1.0), rad * math.sin(a), 0.0])
            elif seg.kind == "release":
                clutch[j] = False
            elif seg.kind == "silent":
                sample[j] = False
            elif seg.kind == "nan":
                nan[j] = True
            pos[j] = p
        k = end
        if k >= steps:
            break
    pos[k:] = p
    return pos, sample, nan, clutch


def run_session(session, cell=None, params=None):
    """One closed-loop session; returns (q samples, modes, times, statuses)."""
    if cell is None:
        cell, params = cell_and_params()
    params = json.loads(json.dumps(params))
    params["light_guide_task"] = session["light_guide_task"]
    ctl = Controller(cell, params, mode=session["mode"])
    T = ctl.period
    steps = int(round(SESSION_SECONDS / T))
    pos, sample, nan, clutch = device_motion(session["segments"], steps, T)
    bridge = HapticBridge(HapticParams(center=tuple(cell.center), radius=cell.radius - 0.002))
    switch = None if session["switch_at"] is None else int(round(session["switch_at"] / T))
    q = cell.q0.copy()
    Q = np.empty((steps + 1, cell.n))
    modes, status = [], []
    was_clutched = None
    for k in range(steps):
        t = k * T
        if k == switch:
            ctl.set_mode("orbital" if ctl.mode == "fixed" else "fixed", q)
        tip, _ = cell.arms[0].tip_pose(q[cell.slices[0]])
        bridge.set_tip(tip)
        if clutch[k] != was_clutched:
            bridge.set_buttons([1 if clutch[k] else 0], t)
            was_clutched = clutch[k]
        if k % DEVICE_EVERY == 0 and sample[k]:
            bridge.device(np.full(3, np.nan) if nan[k] else pos[k], t, stamp=t)
        out = bridge.check(t)
        target = out.target if out.target is not None else tip
        res = ctl.step(q, target)
        assert np.all(np.isfinite(res.qdot))
        Q[k] = q
        modes.append(res.mode)
        status.append(res.status)
        q = q + T * res.qdot
    Q[steps] = q
    return Q, modes, np.arange(steps + 1) * T, status


def _record(session, report, status):
    path = os.environ.get("OM_RANDOMIZED_REPORT")
    if not path:
        return
    line = {"mode": session["mode"], "switch": session["switch_at"] is not None,
            "light_guide_task": session["light_guide_task"], "samples": report.samples,
            "held_steps": sum(s != "solved" for s in status), "ok": report.ok,
            "worst": {k: v for k, v in report.worst.items() if not k.startswith(("C_j.", "velocity."))},
            "worst_joint": min(v for k, v in report.worst.items() if k.startswith("C_j.")),
            "worst_velocity": min(v for k, v in report.worst.items() if k.startswith("velocity."))}
    with open(path, "a") as fh:
        fh.write(json.dumps(line) + "\n")


# ------------------------------------------------------------------ the property
S = Segment


_EDGE = (-0.2468, 0.2667, 0.1672)    # 0.4 m along (-0.62, 0.67, 0.42): beyond the eye wall


@given(sessions())
# found with the step check disabled: C_R.light_guide_arm -1.24 mm, C_i -0.042 rad (fixed mode)
@example({"mode": "fixed", "switch_at": None, "light_guide_task": "damp",
          "segments": [S("push", 2.0, _EDGE, 0.1)]})
@example({"mode": "fixed", "switch_at": None, "light_guide_task": "damp",
          "segments": [S("jump", 0.5, (0.0, 0.0, 0.4), 1.0), S("move", 1.0, (0.4, 0.4, -0.4), 2.0)]})
@example({"mode": "orbital", "switch_at": 1.0, "light_guide_task": "hold",
          "segments": [S("move", 0.7, (0.0, 0.0, -0.4), 2.0), S("release", 0.3, (0, 0, 0), 0.1),
                       S("move", 1.0, (0.4, 0.0, 0.0), 2.0)]})
def test_random_operator_sessions_never_violate_a_constraint(session):
    cell, params = cell_and_params()
    Q, modes, times, status = run_session(session, cell, params)
    report = sc.check_trajectory(cell, params, Q, modes, times=times)
    _record(session, report, status)
    assert report.ok, report.summary()
