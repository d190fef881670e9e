"""Seeded randomized operator sessions in closed loop on the core, judged by the independent check.

One *session* is a random operator (device) motion of ``duration`` s made of segments - still,
slow and fast moves, jumps, fast circles (tremor-like), clutch released, a silent device, NaN
samples, pushes towards device positions that map to needle targets far beyond the eye wall -
with an optional mode switch in the middle and either light-guide task. ``run_session`` sends
it through the real haptic-bridge core (``devices.haptic.HapticBridge``: clutch, scaling, filter,
speed limit, clamp, input rejection; device samples at 200 Hz) into the real controller
(Pinocchio + ProxSuite) at its period T, integrating q <- q + T qdot; ``judge`` then checks the
joint trajectory with the **independent** ``core.safety_check.check_trajectory`` (every
constraint distance recomputed by separate code), never with the controller's own margins.

A session is a pure function of ``(seed, mode, duration)`` (``random_session``: numpy's PCG64
seeded with ``seed``; the mode only overrides the drawn starting mode, so the rest of a seed's
session is the same in both modes), and its result is a pure function of the session and the
parameter file, so a campaign row can be replayed anywhere (``orbital_manipulation simulate
--seed S --mode M --duration D``). Used by ``test/devices/test_randomized.py`` (hypothesis draws the
seeds), ``orbital_manipulation campaign`` and ``simulate --seed``.

Lives in ``devices`` (not ``core``) because it drives the haptic bridge: devices import core only.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from orbital_manipulation.core import safety_check as sc
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.devices.haptic import HapticBridge, HapticParams

DEVICE_EVERY = 5            # device samples every 5 control steps (200 Hz at T = 1 ms)
KINDS = ("still", "move", "move", "push", "jump", "circle", "release", "silent", "nan")
MODES = ("fixed", "orbital")
LIGHT_GUIDE_TASKS = ("damp", "hold")
MAX_SEGMENTS = 8
DEFAULT_DURATION = 2.0      # s per session (a campaign default)


@dataclass(frozen=True)
class Segment:
    kind: str            # still | move | push | jump | circle | release | silent | nan
    duration: float      # s
    point: tuple         # device offset (m, device frame) for move/push/jump; circle radius in point[0]
    speed: float         # m/s device speed (move/push) or Hz (circle)


@dataclass(frozen=True)
class Session:
    """A reproducible operator session (``random_session`` draws one from a seed)."""

    mode: str                           # starting mode
    duration: float                     # s
    segments: tuple                     # of Segment
    switch_at: float | None = None      # s: switch to the other mode then (None: no switch)
    light_guide_task: str = "damp"
    seed: int | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["segments"] = [asdict(s) for s in self.segments]
        return d


def random_segment(rng: np.random.Generator) -> Segment:
    kind = KINDS[int(rng.integers(len(KINDS)))]
    # push: a long move towards a point far beyond the eye wall, held there (the bridge clamps
    # the target to the ball inside the eye; the needle cannot reach most of it)
    duration = float(rng.uniform(0.5, 2.0) if kind == "push" else rng.uniform(0.02, 0.8))
    # device offsets up to 0.4 m: x 0.1 scale -> needle targets up to 40 mm away, far beyond the eye
    reach = 0.4 if kind == "push" else (0.02, 0.1, 0.4)[int(rng.integers(3))]
    point = tuple(float(x) for x in rng.uniform(-reach, reach, 3))
    speed = float(rng.uniform(0.005, 2.0))
    return Segment(kind, duration, point, speed)


def random_session(seed: int, mode: str | None = None, duration: float = DEFAULT_DURATION) -> Session:
    """The session of ``seed`` (a non-negative integer): the same seed gives the same session."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a finite number of seconds > 0, got {duration!r}")
    if mode is not None and mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    rng = np.random.default_rng(int(seed))
    drawn_mode = MODES[int(rng.integers(2))]
    switch = bool(rng.integers(2)) and duration > 0.2
    switch_at = float(rng.uniform(0.1, duration - 0.1)) if switch else None
    task = LIGHT_GUIDE_TASKS[int(rng.integers(2))]
    segments = tuple(random_segment(rng) for _ in range(int(rng.integers(1, MAX_SEGMENTS + 1))))
    return Session(mode=mode or drawn_mode, duration=float(duration), segments=segments, switch_at=switch_at,
                   light_guide_task=task, seed=int(seed))


def device_motion(segs, steps, T):
    """Device position, sample present, NaN sample and clutch per control step."""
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


@dataclass
class SessionRun:
    """What a closed-loop session produced: q[k] at t = k T, qdot[k] applied over step k."""

    session: Session
    period: float
    q: np.ndarray                     # (steps + 1, n)
    qdot: np.ndarray                  # (steps, n)
    modes: list                       # mode of each step
    status: list                      # solver status (or why the arms held) of each step
    targets: np.ndarray               # (steps, 3) needle target given to the controller (world)
    margins: list                     # controller's own margins per step ({name: margin})
    switch_step: int | None           # step at which the mode switched (re-registration at q[k])
    device: list = field(default_factory=list)    # (step, position (3,) or NaN) device samples sent
    clutch: list = field(default_factory=list)    # (step, engaged) clutch changes

    @property
    def steps(self) -> int:
        return len(self.status)

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.steps + 1) * self.period

    @property
    def held_steps(self) -> int:
        return sum(s != "solved" for s in self.status)


def session_params(params: dict, session: Session) -> dict:
    """The controller parameters of a session (its light-guide task)."""
    p = copy.deepcopy(params)
    p["light_guide_task"] = session.light_guide_task
    return p


def run_session(session: Session, cell, params: dict) -> SessionRun:
    """One closed-loop session on the core (the controller at its configured period T)."""
    ctl = Controller(cell, session_params(params, session), mode=session.mode)
    T = ctl.period
    steps = int(round(session.duration / T))
    pos, sample, nan, clutch = device_motion(session.segments, steps, T)
    bridge = HapticBridge(HapticParams(center=tuple(cell.center), radius=cell.radius - 0.002))
    switch = None if session.switch_at is None else int(round(session.switch_at / T))
    q = cell.q0.copy()
    Q = np.empty((steps + 1, cell.n))
    QD = np.empty((steps, cell.n))
    targets = np.empty((steps, 3))
    modes, status, margins, device, clutches = [], [], [], [], []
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
            clutches.append((k, bool(clutch[k])))
        if k % DEVICE_EVERY == 0 and sample[k]:
            p = np.full(3, np.nan) if nan[k] else pos[k]
            bridge.device(p, t, stamp=t)
            device.append((k, p.copy()))
        out = bridge.check(t)
        target = out.target if out.target is not None else tip
        res = ctl.step(q, target)
        if not np.all(np.isfinite(res.qdot)):
            raise RuntimeError(f"session {session.seed}: non-finite joint velocities at step {k} ({res.status})")
        Q[k] = q
        QD[k] = res.qdot
        targets[k] = target
        modes.append(res.mode)
        status.append(res.status)
        margins.append(res.margins)
        q = q + T * res.qdot
    Q[steps] = q
    return SessionRun(session, T, Q, QD, modes, status, targets, margins, switch, device, clutches)


def check_run(run: SessionRun, cell, params: dict) -> sc.SafetyReport:
    """The independent safety check of a session's joint trajectory."""
    return sc.check_trajectory(cell, session_params(params, run.session), run.q, run.modes, times=run.times)


# ------------------------------------------------------------------ campaign rows
def worst_by_constraint(report: sc.SafetyReport) -> dict:
    """Worst margin per constraint; joint limits and joint velocities folded into ``C_j`` (rad)
    and ``velocity`` (rad/s), the smallest over the joints."""
    out = {}
    for name, v in report.worst.items():
        key = "C_j" if name.startswith("C_j.") else "velocity" if name.startswith("velocity.") else name
        out[key] = min(v, out.get(key, math.inf))
    return out


def margin_unit(name: str) -> str:
    """SI unit of a ``worst_by_constraint`` margin (m unless the constraint is an angle or a rate)."""
    if name.startswith("velocity"):
        return "rad/s"
    if name == "C_i" or name.startswith("C_j"):
        return "rad"
    return "m"


def constraint_names(cell, params: dict) -> list:
    """Every ``worst_by_constraint`` name the independent check reports on this cell (both modes)."""
    names = set()
    q = np.vstack([cell.q0, cell.q0])
    for mode in MODES:
        names |= set(worst_by_constraint(sc.check_trajectory(cell, params, q, mode, times=[0.0, 1e-3])))
    return sorted(names)


def judge(session: Session, cell, params: dict) -> dict:
    """Run a session and judge it: one campaign row (plain values, margins in SI units)."""
    run = run_session(session, cell, params)
    report = check_run(run, cell, params)
    return {
        "seed": session.seed, "mode": session.mode, "duration_s": session.duration,
        "switch_at_s": session.switch_at, "light_guide_task": session.light_guide_task,
        "segments": len(session.segments), "steps": run.steps, "held_steps": run.held_steps,
        "violations": len(report.violations),
        "violated": ";".join(v.constraint for v in report.violations),
        "worst": worst_by_constraint(report),
    }
