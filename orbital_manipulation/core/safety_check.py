"""Independent safety-invariant check of a joint trajectory.

Given the cell, the controller parameters (the safe distances), the mode at each sample and
the joint samples ``q`` (N x 12), this module recomputes the distance of every safety
constraint of docs/reference/math.md sections 3-6 **with its own code**: it uses Pinocchio forward kinematics
of the cell's arm models (tip pose and collision-point frames, with its own Pinocchio data),
but none of the controller's constraint objects, none of ``eye.py``'s RCM functions and none
of ``geometry.py``'s distances. It re-derives

* the RCM as the intersection of the shaft line with the eye sphere: the root s > 0 of
  ``|t - s l|^2 = r^2`` (numerically stable quadratic formula), RCM ``t - s l``;
* point-line distances by orthogonal projection (not the cross-product form);
* the illumination angle with ``atan2(|v x l|, v . l)`` (not ``acos``);
* the registrations: insertion points = the RCMs at the first sample and at every mode
  switch, ``D_OM,init`` likewise, the rotation planes pi_rot1/pi_rot2 from the RCMs of the
  first sample (docs/reference/math.md section 4), the C_ro plane normals from the base positions.

Margins use the controller's convention (metres, radians for ``C_i``; >= 0 holds; squared
distances converted back to plain distances), so on the same trajectory they must agree with
``StepResult.margins`` to round-off: ``test/core/test_safety_check.py`` checks 1e-9, which
validates both implementations. Extra invariants the controller has no row for:
``inside_eye.<arm>`` (r - |t_i|, the tip is inside the eye; the RCM is undefined otherwise),
``C_j.lower/upper.<joint>`` (rad) and, when sample times are given, ``velocity.<joint>``
(rad/s, velocity limit minus |finite-difference velocity|).

Public API (ROS-free, arrays in; reading a bag is the bag layer's: ``bags/``
``read_joint_samples`` and ``check_bag`` feed this module):

``check_trajectory(cell, params, q, modes, times=None, tolerance=TOLERANCE) -> SafetyReport``
    ``params`` is the validated ``controller`` section (``load_cell()[1]``); ``modes`` is one
    mode for all samples or a sequence of N (or N - 1, the last one is then repeated).
``check_simulation(controller_or_cell, params, trajectory)``
    the same for a ``simulation.Trajectory``.
``executed_steps``, ``pair_joint_samples``, ``finite_difference_velocities``
    how a bag's joint states become samples (per arm: stamps, positions, velocities).

``SafetyReport``: ``worst`` {constraint: worst margin}, ``worst_index`` {constraint: sample
index}, ``violations`` (list of ``Violation``: margin < -tolerance, one per constraint with
its first sample, its worst sample and the count), ``ok``, ``summary()``, ``to_dict()``.
Graph tests assert ``report.ok``; the launcher may print ``report.summary()``.

``TOLERANCE``: a violation is a margin below -1e-6 (one micrometre / microradian / 1e-6
rad/s); anything above is round-off of the discrete-time integration, and every worst margin
is reported unrounded anyway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

TOLERANCE = 1e-6
MODES = ("fixed", "orbital")


# ------------------------------------------------------------------ report
@dataclass
class Violation:
    constraint: str
    first_index: int
    worst_index: int
    worst_margin: float
    count: int
    time: float | None = None     # time of the worst sample (s), when times are known

    def __str__(self):
        when = f" at t = {self.time:.4f} s" if self.time is not None else ""
        return (f"{self.constraint}: margin {self.worst_margin:.3e} at sample {self.worst_index}{when} "
                f"({self.count} samples violate, first {self.first_index})")


@dataclass
class SafetyReport:
    samples: int
    tolerance: float
    worst: dict = field(default_factory=dict)         # constraint -> worst (smallest) margin
    worst_index: dict = field(default_factory=dict)   # constraint -> sample index of it
    violations: list = field(default_factory=list)    # Violation, margin < -tolerance
    margins: dict = field(default_factory=dict)       # constraint -> (N,) margins (nan = not active)
    times: np.ndarray | None = None
    modes: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.violations

    def worst_overall(self):
        """(constraint, margin) with the smallest margin."""
        name = min(self.worst, key=self.worst.get)
        return name, self.worst[name]

    def summary(self) -> str:
        lines = [f"safety check: {self.samples} samples, "
                 f"{'no violation' if self.ok else f'{len(self.violations)} VIOLATED'} "
                 f"(tolerance {self.tolerance:g})"]
        for v in self.violations:
            lines.append(f"  VIOLATION {v}")
        for name in sorted(self.worst, key=self.worst.get)[:5]:
            lines.append(f"  worst {name}: {self.worst[name]:.4g} at sample {self.worst_index[name]}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"samples": self.samples, "tolerance": self.tolerance, "ok": self.ok,
                "worst": dict(self.worst), "worst_index": dict(self.worst_index),
                "violations": [vars(v).copy() for v in self.violations]}


# ------------------------------------------------------------------ geometry (own code)
def _rcm_distance(t, l, r):
    """Positive root s of |t - s l|^2 = r^2, i.e. s^2 - 2 (t.l) s + (|t|^2 - r^2) = 0, per sample.

    Stable quadratic formula: with b = -2 t.l, c = |t|^2 - r^2, q = -(b + sign(b) sqrt(b^2 - 4c))/2,
    the roots are q and c/q; inside the eye c < 0, the roots have opposite signs, take the
    positive one. nan where the tip is not strictly inside the eye.
    """
    b = -2.0 * np.einsum("ij,ij->i", t, l)
    c = np.einsum("ij,ij->i", t, t) - r * r
    disc = b * b - 4.0 * c
    inside = (c < 0.0) & (disc > 0.0)
    sq = np.sqrt(np.where(inside, disc, 1.0))
    sign = np.where(b >= 0.0, 1.0, -1.0)
    qq = -0.5 * (b + sign * sq)
    with np.errstate(divide="ignore", invalid="ignore"):
        r1, r2 = qq, c / qq
    s = np.maximum(r1, r2)
    return np.where(inside, s, np.nan)


def _line_distance(point, origin, direction):
    """Distance from ``point`` to the line origin + s direction (unit), by projection."""
    u = point - origin
    along = np.einsum("ij,ij->i", u, direction)
    perp = u - along[:, None] * direction
    return np.sqrt(np.einsum("ij,ij->i", perp, perp))


def _norm(x):
    return np.sqrt(np.einsum("ij,ij->i", x, x))


def _forward_kinematics(cell, q):
    """Per arm: tips t (N,3) and shafts l (N,3) relative to c, collision points {name: (N,3)} rel. c."""
    c = cell.center
    out = []
    for i, arm in enumerate(cell.arms):
        model = arm.model
        data = model.createData()
        qi = q[:, cell.slices[i]]
        N = len(qi)
        cfg = cell.configs.get(cell.names[i], {}) if cell.configs else {}
        names = list(dict.fromkeys(list(cfg.get("microscope_points", [])) + list(cfg.get("robot_points", []))))
        fids = {n: model.getFrameId(n) for n in names}
        tip = np.empty((N, 3))
        shaft = np.empty((N, 3))
        pts = {n: np.empty((N, 3)) for n in names}
        for k in range(N):
            pin.forwardKinematics(model, data, qi[k])
            M = pin.updateFramePlacement(model, data, arm.tip_id)
            tip[k] = M.translation
            shaft[k] = M.rotation[:, 2]
            for n, fid in fids.items():
                pts[n][k] = pin.updateFramePlacement(model, data, fid).translation
        out.append((tip - c, shaft, {n: x - c for n, x in pts.items()}))
    return out


def _rotation_planes(p1, p2, radius, height_fraction):
    """pi_rot1 (vertical, through c, containing the chord p1 - p2, normal to the RCMs' side) and
    pi_rot2 (horizontal, height_fraction * r above c, normal up), as (normal, offset)."""
    h = np.array([p1[0] - p2[0], p1[1] - p2[1]])
    hn = math.hypot(*h)
    if hn < 1e-12:
        return None
    n1 = np.array([h[1], -h[0], 0.0]) / hn
    mid = 0.5 * (p1 + p2)
    if n1 @ mid < 0.0:
        n1 = -n1
    return {"C_rot1": (n1, 0.0), "C_rot2": (np.array([0.0, 0.0, 1.0]), height_fraction * radius)}


def _modes_array(modes, N):
    if isinstance(modes, str):
        modes = [modes] * N
    modes = list(modes)
    if len(modes) == N - 1:
        modes.append(modes[-1])
    if len(modes) != N:
        raise ValueError(f"need one mode per sample ({N}), got {len(modes)}")
    bad = {m for m in modes if m not in MODES}
    if bad:
        raise ValueError(f"unknown mode(s) {sorted(bad)}; expected {MODES}")
    return modes


# ------------------------------------------------------------------ the check
def check_trajectory(cell, params: dict, q, modes, times=None, tolerance: float = TOLERANCE,
                     registrations=None, velocities=None, start_q=None) -> SafetyReport:
    """Recompute every safety constraint along ``q`` (N x n) and report worst margins and violations.

    ``params``: the validated ``controller`` parameters. ``modes``: a mode or one per sample.
    ``times``: sample times (s), optional; with them the joint velocities are checked too
    (finite differences of consecutive samples), or ``velocities`` (N x n, rad/s) are checked
    when given (a bag: the velocity each arm reports it executed, since finite differences of
    header stamps carry the publishing jitter, not the motion).
    ``registrations``: sample indices at which the insertion points / D_OM,init are registered;
    default: sample 0 and every sample whose mode differs from the previous one (the controller
    registers at the configuration where the switch happens). A mode segment's own constraints
    (C_R/C_tr or the D_OM band/C'_tr/C_rot) are checked on its samples and on the first sample
    after it (the result of its last step). ``start_q``: the configuration the controller
    registered at when it started, if that is not the first sample (a recording started
    mid-run): the first registration and the rotation planes are then taken there.
    """
    q = np.asarray(q, float)
    if q.ndim != 2 or q.shape[1] != cell.n:
        raise ValueError(f"q must be N x {cell.n}, got {q.shape}")
    N = len(q)
    modes = _modes_array(modes, N)
    con = params["constraints"]
    r = cell.radius
    names = cell.names
    margins: dict[str, np.ndarray] = {}

    def put(name, values, index=None):
        arr = margins.setdefault(name, np.full(N, np.nan))
        if index is None:
            arr[:] = values
        else:
            arr[index] = values

    # --- joint limits and velocity limits (C_j and the QP box)
    for j, jn in enumerate(cell.joint_names):
        put(f"C_j.lower.{jn}", q[:, j] - cell.lower[j])
        put(f"C_j.upper.{jn}", cell.upper[j] - q[:, j])
    if times is not None:
        times = np.asarray(times, float)
        if times.shape != (N,):
            raise ValueError(f"times must have {N} values, got {times.shape}")
    vel = None
    if velocities is not None:
        vel = np.asarray(velocities, float)
        if vel.shape != q.shape:
            raise ValueError(f"velocities must be {q.shape}, got {vel.shape}")
    elif times is not None:
        dt = np.diff(times)
        ok_dt = dt > 0
        vel = np.full((N, cell.n), np.nan)
        vel[:-1][ok_dt] = np.diff(q, axis=0)[ok_dt] / dt[ok_dt, None]
    if vel is not None:
        for j, jn in enumerate(cell.joint_names):
            put(f"velocity.{jn}", cell.velocity_limit[j] - np.abs(vel[:, j]))

    fk = _forward_kinematics(cell, q)
    (t1, l1, pts1), (t2, l2, pts2) = fk
    tips = (t1, t2)
    shafts = (l1, l2)

    # --- the tips inside the eye and the RCMs (sphere / shaft-line intersection)
    rcm = []
    for i in range(2):
        put(f"inside_eye.{names[i]}", r - _norm(tips[i]))
        s = _rcm_distance(tips[i], shafts[i], r)
        rcm.append((s, tips[i] - s[:, None] * shafts[i]))

    # --- constraints common to both modes
    put("C_r", (r - con["retina"]["margin"]) - _norm(t2))
    if con["eye_wall"]["enabled"]:
        put("C_w", (r - con["eye_wall"]["margin"]) - _norm(t1))     # the needle's eye wall (extension)
    put("C_s", _line_distance(t2, t1, l1) - con["shaft"]["safe_distance"])
    put("C_t", con["tip"]["safe_distance"] - _norm(t1 - t2))
    v = t1 - t2
    vl = np.einsum("ij,ij->i", v, l2)
    cross = _norm(np.cross(v, l2))
    put("C_i", math.radians(con["illumination"]["half_angle_deg"]) - np.arctan2(cross, vl))
    put("C_i.forward", vl)
    h = cell.objective_height
    bases = [np.asarray(cell.configs[k]["base_xyz"], float) for k in names] if cell.configs else None
    for i, pts in enumerate((pts1, pts2)):
        cfg = cell.configs.get(names[i], {}) if cell.configs else {}
        for p in cfg.get("microscope_points", []):
            put(f"C_m.{names[i]}.{p}", (h - pts[p][:, 2]) - con["microscope"]["safe_distance"])
        if bases is not None:
            u = bases[i] - bases[1 - i]
            nrm = np.array([u[0], u[1], 0.0]) / math.hypot(u[0], u[1])
            for p in cfg.get("robot_points", []):
                put(f"C_ro.{names[i]}.{p}", pts[p] @ nrm - con["robots"]["safe_distance"])

    # --- registrations and the mode-specific constraints
    if registrations is None:
        registrations = [0] + [k for k in range(1, N) if modes[k] != modes[k - 1]]
    registrations = sorted(set(int(k) for k in registrations) | {0})
    start_rcm = [rcm[i][1][0] for i in range(2)]
    if start_q is not None:
        (s1, sh1, _), (s2, sh2, _) = _forward_kinematics(cell, np.asarray(start_q, float).reshape(1, -1))
        start_rcm = [(tt - _rcm_distance(tt, ll, r)[:, None] * ll)[0] for tt, ll in ((s1, sh1), (s2, sh2))]
    planes = _rotation_planes(start_rcm[0], start_rcm[1], r, con["rotation"]["height_fraction"])
    bounds = registrations + [N]
    for a, b in zip(bounds[:-1], bounds[1:]):
        seg = np.arange(a, min(b + 1, N))          # the segment plus the result of its last step
        mode = modes[a]
        P = [rcm[i][1][a] for i in range(2)] if a > 0 else start_rcm   # registered RCMs (insertion points)
        if mode == "fixed":
            for i in range(2):
                put(f"C_R.{names[i]}", con["rcm"]["safe_distance"] - _line_distance(
                    np.broadcast_to(P[i], (len(seg), 3)), tips[i][seg], shafts[i][seg]), seg)
                put(f"C_tr.{names[i]}", _norm(tips[i][seg] - P[i]) - con["trocar"]["safe_distance"], seg)
        else:
            chord = P[0] - P[1]
            D_init = float(chord @ chord)
            band = con["orbital"]["safe_squared_distance"]
            # a tip outside the eye has no RCM: the orbital constraints count as violated (-inf)
            undefined = lambda m: np.nan_to_num(m, nan=-np.inf)  # noqa: E731
            dist = _norm(rcm[0][1][seg] - rcm[1][1][seg])
            put("D_OM.lower", undefined(dist - math.sqrt(max(D_init - band, 0.0))), seg)
            put("D_OM.upper", undefined(math.sqrt(D_init + band) - dist), seg)
            for i in range(2):
                put(f"C'_tr.{names[i]}", undefined(
                    np.abs(rcm[i][0][seg]) - con["orbital_trocar"]["safe_distance"]), seg)
            if planes is None:
                put("C_rot1.undefined", np.full(len(seg), -np.inf), seg)
            else:
                for plane, (nrm, off) in planes.items():
                    for i in range(2):
                        put(f"{plane}.{names[i]}", undefined(rcm[i][1][seg] @ nrm - off), seg)

    return _report(margins, N, tolerance, times, modes)


def _report(margins, N, tolerance, times, modes) -> SafetyReport:
    rep = SafetyReport(samples=N, tolerance=tolerance, margins=margins, times=times, modes=modes)
    for name, m in margins.items():
        # nan = not active (or undefined: a tip outside the eye shows in inside_eye.*)
        active = ~np.isnan(m)
        if not active.any():
            continue
        filled = np.where(active, m, np.inf)
        k = int(np.argmin(filled))
        rep.worst[name] = float(m[k])
        rep.worst_index[name] = k
        bad = np.flatnonzero(active & (m < -tolerance))
        if bad.size:
            rep.violations.append(Violation(name, int(bad[0]), k, float(m[k]), int(bad.size),
                                            None if times is None else float(times[k])))
    rep.violations.sort(key=lambda v: v.worst_margin)
    return rep


def check_simulation(controller_or_cell, params, trajectory, tolerance: float = TOLERANCE) -> SafetyReport:
    """``check_trajectory`` on a ``simulation.Trajectory`` (its q, time and per-step modes)."""
    cell = getattr(controller_or_cell, "cell", controller_or_cell)
    return check_trajectory(cell, params, trajectory.q, trajectory.mode, times=trajectory.time,
                            tolerance=tolerance)


def common_margins(report: SafetyReport, controller_margins: dict) -> dict:
    """Largest |independent - controller| margin difference per constraint both have.

    ``controller_margins``: {name: (M,) array} over the first M samples (``Trajectory.margins``).
    """
    out = {}
    for name, theirs in controller_margins.items():
        if name not in report.margins:
            continue
        theirs = np.asarray(theirs, float)
        mine = report.margins[name][: len(theirs)]
        out[name] = float(np.max(np.abs(mine - theirs)))
    return out


# ------------------------------------------------------------------ joint samples of a recording
def executed_steps(series, commands):
    """The coordinated steps both arms executed, as measured.

    ``commands``: per arm ``{stamp: (set-point, velocity)}`` from ``servo_jp`` (holds excluded).
    A step k (one stamp, both arms) counts as executed when each arm's measured joint states
    show its set-point (to 1e-9 rad); its configuration is then a measured one. Returns
    (times, q, velocities, executed, planned). Why not every measured sample: the sim arms make
    each set-point step at once in two processes, so between two steps one arm may already
    stand at step k while the other is still at k - 1 for as long as its process lags (on a
    starved machine tens of ms); a real pair of arms moves both halves over the same T.
    """
    measured = []
    for ts, qs, _ in series:
        measured.append({tuple(np.round(x, 9)) for x in qs})
    stamps = sorted(set(commands[0]) & set(commands[1]))
    rows, vels, times = [], [], []
    for st in stamps:
        (qa, va), (qb, vb) = commands[0][st], commands[1][st]
        if tuple(np.round(qa, 9)) in measured[0] and tuple(np.round(qb, 9)) in measured[1]:
            rows.append(np.r_[qa, qb])
            vels.append(np.r_[va, vb])
            times.append(st)
    return (np.asarray(times, dtype=np.int64), np.asarray(rows, float), np.asarray(vels, float),
            len(rows), len(stamps))


def pair_joint_samples(series):
    """Pair the two arms' joint samples by time: for each needle sample, the light-guide sample
    nearest in time. ``series``: per arm (stamps ns, q, velocities). Returns (stamps, q,
    velocities, |time skew| ns)."""
    (ta, qa, va), (tb, qb, vb) = series
    idx = np.searchsorted(tb, ta)
    idx = np.clip(idx, 1, len(tb) - 1) if len(tb) > 1 else np.zeros_like(idx)
    if len(tb) > 1:
        left = idx - 1
        choose_left = np.abs(ta - tb[left]) <= np.abs(tb[idx] - ta)
        idx = np.where(choose_left, left, idx)
    q = np.hstack([qa, qb[idx]])
    return ta, q, np.hstack([va, vb[idx]]), np.abs(ta - tb[idx])


def finite_difference_velocities(stamps_ns, q):
    """Forward finite differences of joint samples (rad/s; nan at the last sample and where two
    stamps coincide)."""
    dt = np.diff(np.asarray(stamps_ns, dtype=np.int64)) * 1e-9
    fd = np.full_like(np.asarray(q, float), np.nan)
    good = dt > 0
    fd[:-1][good] = np.diff(q, axis=0)[good] / dt[good, None]
    return fd
