"""Manipulability study (paper section VI-B, Fig. 7; docs/reference/math.md section 8).

From the same initial pose the real VFI controller (ProxSuite QP with the mode's whole
constraint stack) positions the needle tip on each of the 149 fundus targets, once with fixed
RCMs and once with orbital manipulation, the light-guide tip commanded to stay still
(``light_guide_task = hold``). In orbital mode the target is eye-fixed (it follows R_e).
At the final pose two measures are computed from ``cell.state(q)``:

* Yoshikawa's measure ``w = sqrt(det(J J'))`` of the paper's augmented Jacobians
  (computed as the product of the singular values, which is the same number without the
  round-off of a 12 x 12 determinant)::

      J_without = [[J_t1, 0], [0, J_t2], [J_p1, 0], [0, J_p2]]      (12 x 12, fixed RCMs)
      J_with    = [[J_t1, 0], [0, J_t2], J'_OM]                    (7 x 12, orbital)
      J'_OM     = (p_1 - p_2)' (J_p1 - J_p2) / |p_1 - p_2|          (d|p_1 - p_2|/dt)

  ``p_i' J_p_i = 0`` (the RCM slides on the sphere), so each 3-row J_p block has rank 2,
  J_without has rank <= 10 < 12 and ``w_without = 0`` at every pose, as the paper reports.

* the null-space tip manipulability ``w_ns`` (see :func:`nullspace_manipulability`), which is
  not trivially zero and compares the two modes on equal terms.

The CSV, the plot and ``study manipulability`` are ``manipulability_cli``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np

from orbital_manipulation.core.controller import Controller
from orbital_manipulation.tools import distributed

CSV_COLUMNS = ("target_id", "mode", "i_mm", "j_mm", "x_mm", "y_mm", "z_mm", "reached", "tip_error_mm",
               "eye_angle_deg", "eye_tilt_deg", "w", "w_nullspace", "w_nullspace_lg_still", "w_without", "w_with",
               "sigma_min_rel", "sim_time_s", "held_steps", "worst_constraint", "worst_margin_mm",
               "light_guide_drift_mm", "stop", "binding", "binding_margin_mm", "active", "retries", "overruns")
STOPS = ("reached", "time limit", "stalled", "held")
ACTIVE_MARGIN = 1e-5       # m (rad for C_i): a constraint this close to its boundary at the end is "active"
ROUND_OFF_MARGIN = 1e-12   # m: the step check's 1e-15 slack on errors (m or m^2) seen as a plain margin
TARGET_DISC_RADIUS_MM = 7


# ---------------------------------------------------------------- the 149 targets
def fundus_targets(radius: float, disc_radius_mm: int = TARGET_DISC_RADIUS_MM):
    """The paper's targets (docs/reference/math.md section 8): every integer-mm (i, j) with i^2 + j^2 <= 7^2,
    projected onto the fundus sphere: ``r * normalize((i, j, -sqrt(r^2 - i^2 - j^2)))``.

    Returns ``(ij, points)``: ``ij`` (149, 2) integers in mm, ``points`` (149, 3) in metres,
    relative to c in the eye frame (|point| = r). Ordered by j then i (row by row).
    """
    r_mm = radius * 1e3
    ij = np.array([(i, j) for j in range(-disc_radius_mm, disc_radius_mm + 1)
                   for i in range(-disc_radius_mm, disc_radius_mm + 1)
                   if i * i + j * j <= disc_radius_mm ** 2], dtype=int)
    v = np.column_stack([ij[:, 0], ij[:, 1], -np.sqrt(r_mm ** 2 - (ij ** 2).sum(axis=1))]).astype(float)
    points = radius * v / np.linalg.norm(v, axis=1, keepdims=True)
    return ij, points


# ---------------------------------------------------------------- the measures
def yoshikawa(J: np.ndarray) -> float:
    """Yoshikawa's manipulability sqrt(det(J J')) = product of the singular values of J (rows <= cols)."""
    return float(np.prod(np.linalg.svd(J, compute_uv=False)))


def orbital_jacobian(state) -> np.ndarray:
    """J'_OM = (p_1 - p_2)' (J_p1 - J_p2) / |p_1 - p_2| (1 x n): derivative of the plain chord."""
    a, b = state.arms
    u = a.p - b.p
    return (u @ (a.J_p - b.J_p)) / np.linalg.norm(u)


def augmented_jacobians(state):
    """``(J_without, J_with)`` of the paper (full-width Jacobians already hold the zero blocks)."""
    a, b = state.arms
    J_without = np.vstack([a.J_t, b.J_t, a.J_p, b.J_p])
    J_with = np.vstack([a.J_t, b.J_t, orbital_jacobian(state)[None, :]])
    return J_without, J_with


def rcm_constraint_rows(state, mode: str) -> np.ndarray:
    """Jacobian rows of the active RCM constraints at ``state``.

    * fixed: for each arm, the velocity of the shaft point at the insertion point (distance d_i
      behind the tip, ``J_t - d J_l``) projected on two unit vectors orthogonal to the shaft:
      2 rows per arm (4 rows). These are the directions C_R restricts (the point-to-line
      distance grows exactly when this velocity is non-zero); sliding along the shaft is free.
      Their null space equals that of J_p (J_p = (I - l p'/(p'l)) (J_t - d J_l), whose kernel
      of the oblique projector is span(l)), i.e. "both RCMs stand still".
    * orbital: the one row J'_OM (the chord between the RCMs is kept: the eye stays rigid).
    """
    if mode == "orbital":
        return orbital_jacobian(state)[None, :]
    rows = []
    for s in state.arms:
        # two unit vectors orthogonal to the shaft
        e = np.eye(3)[int(np.argmin(np.abs(s.l)))]
        e1 = np.cross(s.l, e)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(s.l, e1)
        V = s.J_t - s.d * s.J_l
        rows += [e1 @ V, e2 @ V]
    return np.vstack(rows)


def nullspace_basis(A: np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    """Orthonormal basis (n x k) of the null space of A (SVD)."""
    _, s, Vt = np.linalg.svd(A)
    rank = int(np.sum(s > rtol * (s[0] if s.size else 1.0)))
    return Vt[rank:].T


def nullspace_manipulability(state, mode: str, light_guide_still: bool = False) -> float:
    """Tip manipulability in the null space of the active RCM constraints.

        w_ns = sqrt(det(J_t1 N N' J_t1'))

    with ``N`` an orthonormal basis of the null space of ``A`` = :func:`rcm_constraint_rows`
    (fixed: the 4 C_R rows; orbital: J'_OM), optionally stacked with ``J_t2`` when
    ``light_guide_still`` (the study's light-guide tip is commanded still). It is Yoshikawa's
    measure of the needle-tip velocities the arms can produce without violating the RCM
    constraints to first order (J_t1 N maps orthonormal null-space coordinates to tip velocity),
    in m^3 (per rad^3). Justification: J_without is singular by construction (its J_p rows are
    constraints, not tasks), so its w says nothing; w_ns asks the question the paper means,
    how freely the tip moves while the RCMs are respected. Because every motion that keeps both
    RCMs still also keeps their chord, null(A_fixed) is a subspace of null(J'_OM), so at one
    configuration w_ns(orbital) >= w_ns(fixed).
    """
    A = rcm_constraint_rows(state, mode)
    if light_guide_still:
        A = np.vstack([A, state.arms[1].J_t])
    N = nullspace_basis(A)
    M = state.arms[0].J_t @ N
    return float(math.sqrt(max(np.linalg.det(M @ M.T), 0.0)))


# ---------------------------------------------------------------- positioning
@dataclass
class Positioning:
    target_id: int
    mode: str
    i_mm: int
    j_mm: int
    x_mm: float
    y_mm: float
    z_mm: float
    reached: bool
    tip_error_mm: float
    eye_angle_deg: float
    eye_tilt_deg: float
    w: float
    w_nullspace: float
    w_nullspace_lg_still: float
    w_without: float
    w_with: float
    sigma_min_rel: float
    sim_time_s: float
    held_steps: int
    worst_constraint: str
    worst_margin_mm: float
    light_guide_drift_mm: float
    stop: str = ""                    # why the run stopped: STOPS
    binding: str = ""                 # the constraint with the smallest margin at the end
    binding_margin_mm: float = 0.0
    active: str = ""                  # every constraint within ACTIVE_MARGIN at the end, ";"-separated
    retries: int = 0                  # solves the controller retried
    overruns: int = 0                 # steps held because the step budget ran out
    rcm_eye: list | None = None       # final RCM points in the eye frame (mm), for the plot


def study_params(params: dict) -> dict:
    """The study's controller parameters: the light guide holds its initial tip."""
    p = copy.deepcopy(params)
    p["light_guide_task"] = "hold"
    return p


def position(cell, params, mode: str, target_eye, *, approach="path", speed=0.005, max_time=10.0, tol=5e-5,
             reached_tol=1e-4, stall_window=1.0, stall_progress=2e-6, target_id=-1, ij=(0, 0)) -> Positioning:
    """Position the needle tip on an eye-fixed target with the real controller, then measure.

    Runs the closed loop ``q <- q + T qdot`` (as ``simulation.simulate``) from ``cell.q0``. The
    commanded tip (``approach``): ``"path"`` moves from the initial tip along the straight line
    to the target at ``speed`` (m/s, a surgeon's few mm/s; the line is eye-fixed, a chord of the
    eye), ``"step"`` commands the target at once. The run stops (``stop``) when the tip is within
    ``tol`` of the target, when the error improved by less than ``stall_progress`` over
    ``stall_window`` s after the path ended (stalled on a constraint), when every step of the
    last ``stall_window`` s was held, or at ``max_time`` (time limit). ``reached`` = final error
    <= ``reached_tol`` (0.1 mm; such a run's ``stop`` is "reached" however its loop ended). The
    eye follows the RCMs in orbital mode (R_e = I in fixed mode) and the target follows the eye.
    ``binding`` is the constraint with the smallest margin at the final pose.
    """
    if approach not in ("path", "step"):
        raise ValueError(f"approach must be 'path' or 'step', got {approach!r}")
    ctl = Controller(cell, params, mode=mode)
    T = ctl.period
    eye = ctl.eye
    target_eye = np.asarray(target_eye, float)
    q = cell.q0.copy()
    st0 = cell.state(q)
    lg0 = st0.arms[1].t.copy()
    start_eye = eye.R.T @ st0.arms[0].t
    length = float(np.linalg.norm(target_eye - start_eye))
    path_time = length / speed if approach == "path" else 0.0
    worst = {}
    held = run_held = 0
    window = max(1, int(round(stall_window / T)))
    history = []
    steps = int(round(max_time / T))
    stop = "time limit"
    k = 0
    for k in range(1, steps + 1):
        s = min(1.0, k * T / path_time) if path_time > 0.0 else 1.0
        tgt = eye.to_world(start_eye + s * (target_eye - start_eye))
        res = ctl.step(q, tgt)
        if res.ok:
            run_held = 0
        else:
            held += 1
            run_held += 1
        for name, m in res.margins.items():
            if m < worst.get(name, math.inf):
                worst[name] = m
        st = res.state
        q = q + T * res.qdot
        if run_held >= window:
            stop = "held"
            break
        if st is not None:
            eye.update([st.arms[0].p, st.arms[1].p], orbital=ctl.mode == "orbital")
            err = float(np.linalg.norm(st.arms[0].t + cell.center - eye.to_world(target_eye)))
            if err < tol:
                stop = "reached"
                break
            if k % 10 == 0 and k * T >= path_time:
                history.append(err)
                lag = window // 10
                if len(history) > lag and history[-1 - lag] - history[-1] < stall_progress:
                    stop = "stalled"
                    break
    st = cell.state(q)
    eye.update([st.arms[0].p, st.arms[1].p], orbital=ctl.mode == "orbital")
    for name, m in ctl.margins(st).items():
        worst[name] = min(worst.get(name, math.inf), m)
    tip_eye = eye.R.T @ st.arms[0].t
    error = float(np.linalg.norm(tip_eye - target_eye))
    J_without, J_with = augmented_jacobians(st)
    J = J_without if mode == "fixed" else J_with
    s = np.linalg.svd(J, compute_uv=False)
    name, margin = min(worst.items(), key=lambda kv: kv[1])
    final = ctl.margins(st)
    binding = min(final, key=final.get)
    reached = bool(error <= reached_tol)
    return Positioning(
        target_id=int(target_id), mode=mode, i_mm=int(ij[0]), j_mm=int(ij[1]),
        x_mm=1e3 * target_eye[0], y_mm=1e3 * target_eye[1], z_mm=1e3 * target_eye[2],
        reached=reached, tip_error_mm=1e3 * error,
        eye_angle_deg=math.degrees(eye.angle), eye_tilt_deg=math.degrees(eye.tilt),
        w=float(np.prod(s)), w_nullspace=nullspace_manipulability(st, mode),
        w_nullspace_lg_still=nullspace_manipulability(st, mode, light_guide_still=True),
        w_without=yoshikawa(J_without), w_with=yoshikawa(J_with), sigma_min_rel=float(s[-1] / s[0]),
        sim_time_s=k * T, held_steps=held, worst_constraint=name, worst_margin_mm=1e3 * margin,
        light_guide_drift_mm=1e3 * float(np.linalg.norm(st.arms[1].t - lg0)),
        stop="reached" if reached else stop, binding=binding, binding_margin_mm=1e3 * final[binding],
        active=";".join(sorted((n for n, m in final.items() if m < ACTIVE_MARGIN), key=final.get)),
        retries=ctl.stats.retries, overruns=ctl.stats.overruns,
        rcm_eye=[list(1e3 * (eye.R.T @ a.p)) for a in st.arms])


# ---------------------------------------------------------------- the study (optionally 2 processes)
_WORKER = {}


def _init_worker(config, options):
    from orbital_manipulation.core.cell import load_cell

    cell, params = load_cell(config)
    _WORKER.update(cell=cell, params=study_params(params), options=options)


def _run_task(task):
    target_id, mode, ij, point = task
    w = _WORKER
    t0 = time.perf_counter()
    res = position(w["cell"], w["params"], mode, point, target_id=target_id, ij=ij, **w["options"])
    return res, time.perf_counter() - t0


def _run_dask_task(job):
    """A Dask worker: one positioning (the cell loaded once per worker and parameter file)."""
    config, options, task = job
    key = (config, repr(sorted(options.items())))
    if _WORKER.get("key") != key:
        _init_worker(config, options)
        _WORKER["key"] = key
    return _run_task(task)


def select_targets(n_total: int, count: int | None) -> list[int]:
    """``count`` target ids spread over the disc (all when None)."""
    if count is None or count >= n_total:
        return list(range(n_total))
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, count)})


def run_study(config=None, target_ids=None, modes=("fixed", "orbital"), workers=None, options=None,
              progress=print, scheduler=None):
    """Every (target, mode) positioning; returns (list of Positioning sorted by mode then id, wall s)."""
    from orbital_manipulation.core.cell import load_cell

    cell, _ = load_cell(config)
    ij, points = fundus_targets(cell.radius)
    ids = list(range(len(points))) if target_ids is None else list(target_ids)
    tasks = [(t, m, tuple(ij[t]), points[t]) for m in modes for t in ids]
    options = dict(options or {})
    t0 = time.perf_counter()
    results = []
    if (scheduler or (workers or distributed.default_workers()) > 1) and len(tasks) > 1:
        with distributed.cluster(workers=workers, scheduler=scheduler) as client:
            jobs = [(config, options, task) for task in tasks]
            for _, (res, dt) in distributed.run_unordered(client, _run_dask_task, jobs):
                results.append(res)
                _report(progress, res, dt, len(results), len(tasks), t0)
    else:
        _init_worker(config, options)
        for task in tasks:
            res, dt = _run_task(task)
            results.append(res)
            _report(progress, res, dt, len(results), len(tasks), t0)
    results.sort(key=lambda r: (modes.index(r.mode), r.target_id))
    return results, time.perf_counter() - t0


def _report(progress, r, dt, done, total, t0):
    if progress:
        progress(f"[{done:3d}/{total}] {r.mode:7s} target {r.target_id:3d} ({r.i_mm:+d},{r.j_mm:+d}) mm: "
                 f"error {r.tip_error_mm:.3f} mm{'' if r.reached else ' NOT REACHED'}, eye {r.eye_angle_deg:5.1f} deg, "
                 f"w {r.w:.3e} (m/rad)^k, w_ns {1e9 * r.w_nullspace:.3e} mm^3/rad^3  "
                 f"({r.sim_time_s:.2f} s sim, {dt:.1f} s wall, "
                 f"{time.perf_counter() - t0:.0f} s total)", flush=True)


# ---------------------------------------------------------------- outputs
def _stats(v):
    v = np.asarray(v, float)
    if v.size == 0:
        return {}
    return {"min": float(v.min()), "median": float(np.median(v)), "mean": float(v.mean()), "max": float(v.max())}


def summarize(results, wall_time, cell, options) -> dict:
    out = {"targets": len({r.target_id for r in results}), "wall_time_s": wall_time, "options": options,
           "units": {"w": "product of the singular values of J, every row in m/rad: (m/rad)^7 for J_with "
                          "(orbital, 7 rows), (m/rad)^12 for J_without (fixed, 12 rows)",
                     "w_nullspace": "m^3/rad^3",
                     "positions": "mm, eye frame relative to the eye centre"},
           "modes": {}}
    for mode in ("fixed", "orbital"):
        rs = [r for r in results if r.mode == mode]
        if not rs:
            continue
        hit = [r for r in rs if r.reached]
        worst = min((r.worst_margin_mm, r.worst_constraint) for r in rs)
        out["modes"][mode] = {
            "runs": len(rs), "reached": len(hit),
            "stops": {k: sum(r.stop == k for r in rs) for k in STOPS},
            "misses": [{"target_id": r.target_id, "i_mm": r.i_mm, "j_mm": r.j_mm, "tip_error_mm": r.tip_error_mm,
                        "stop": r.stop, "binding": r.binding, "binding_margin_mm": r.binding_margin_mm,
                        "active": r.active} for r in rs if not r.reached],
            "tip_error_mm": _stats([r.tip_error_mm for r in rs]),
            "w": _stats([r.w for r in hit]),                       # over the reached targets only
            "w_misses": _stats([r.w for r in rs if not r.reached]),
            "w_with_reached": _stats([r.w_with for r in hit]),
            "w_without_max": max(r.w_without for r in rs),
            "w_nullspace": _stats([r.w_nullspace for r in rs]),
            "w_nullspace_lg_still": _stats([r.w_nullspace_lg_still for r in rs]),
            "sigma_min_rel": _stats([r.sigma_min_rel for r in rs]),
            "eye_angle_deg": _stats([r.eye_angle_deg for r in rs]),
            "sim_time_s": _stats([r.sim_time_s for r in rs]),
            "held_steps": int(sum(r.held_steps for r in rs)),
            "worst_margin_mm": worst[0],
            "worst_constraint": worst[1],
            # below zero by more than the step check's round-off slack / within it
            "violated_runs": sum(r.worst_margin_mm < -1e3 * ROUND_OFF_MARGIN for r in rs),
            "round_off_runs": sum(-1e3 * ROUND_OFF_MARGIN <= r.worst_margin_mm < 0 for r in rs),
            "held_stops": sum(r.stop == "held" for r in rs),
            "retries": int(sum(r.retries for r in rs)),
            "overruns": int(sum(r.overruns for r in rs)),
        }
    orb = [r for r in results if r.mode == "orbital"]
    if orb:
        # "larger far from the RCMs": correlation of w_with with the distance from the RCM side
        rcm_dirs = np.array([[p[0], p[1]] for p in initial_rcms_mm(cell)])
        mid = rcm_dirs.mean(axis=0)
        mid /= np.linalg.norm(mid)
        xy = np.array([[r.x_mm, r.y_mm] for r in orb])
        toward = xy @ mid   # coordinate towards the RCMs' side (mm)
        w = np.array([r.w for r in orb])
        out["orbital_w_vs_rcm_side"] = {
            "rcm_side_direction_xy": mid.tolist(),
            "pearson_r_w_with_vs_coordinate_towards_rcms": float(np.corrcoef(toward, w)[0, 1]) if len(w) > 2 else None,
            "median_w_far_half": float(np.median(w[toward < 0])) if np.any(toward < 0) else None,
            "median_w_near_half": float(np.median(w[toward >= 0])) if np.any(toward >= 0) else None,
        }
    return out


def initial_rcms_mm(cell):
    """The RCM points at the start pose (mm, relative to c)."""
    st = cell.state(cell.q0)
    return [1e3 * a.p for a in st.arms]
