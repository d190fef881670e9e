"""Every margin and the eye rotation recomputed from a bag's joint samples (ROS-free).

``analyse`` takes plain arrays (times, joint states, modes, targets), so it also runs on a
simulation; ``eye_rotations_from_bag`` gives the eye rotations of a ``BagData``.
"""

from __future__ import annotations

import numpy as np

from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.eye import eye_rotation, orbital_distance, rotation_angle, tilt_angle


def analyse(cell, params, times, q, modes, target_times=None, targets=None, max_samples=4000) -> dict:
    """Recompute the geometry and every margin from joint samples through the core.

    ``times`` (N,) s, ``q`` (N, n), ``modes`` (N,) "fixed"/"orbital"; the controller is
    registered at the first sample and re-registered at every mode switch (as the node does).
    At most ``max_samples`` evenly spaced samples (plus every mode switch) are evaluated.
    Returns arrays: times, needle/light-guide tips (world), target (interpolated, world),
    tracking error, margins {name: (M,) with NaN where not in the active stack}, D_OM, its band,
    eye rotation angle/tilt (Kabsch on the RCMs in orbital mode, identity in fixed mode).
    """
    times = np.asarray(times, float)
    q = np.asarray(q, float)
    N = len(times)
    switches = [k for k in range(1, N) if modes[k] != modes[k - 1]]
    idx = np.unique(np.concatenate([np.linspace(0, N - 1, min(N, max_samples)).round().astype(int),
                                    switches, [0, N - 1]]).astype(int))
    ctl = Controller(cell, params, mode=modes[0], q=q[0])
    dsafe = params["constraints"]["orbital"]["safe_squared_distance"]
    tips, lg, dom, dom_init, angle, tilt, ms = [], [], [], [], [], [], []
    names = []
    R = np.eye(3)
    for k in idx:
        if k in switches:
            ctl.set_mode(modes[k], q[k])
        st = cell.state(q[k])
        tips.append(st.arms[0].t + cell.center)
        lg.append(st.arms[1].t + cell.center)
        p1, p2 = st.arms[0].p, st.arms[1].p
        dom.append(orbital_distance(p1, p2))
        dom_init.append(ctl.registration.orbital_distance_init)
        if ctl.mode == "orbital":
            R = eye_rotation(ctl.eye.initial_rcms, [p1, p2])
        angle.append(rotation_angle(R))
        tilt.append(tilt_angle(R))
        m = ctl.margins(st)
        for n in m:
            if n not in names:
                names.append(n)
        ms.append(m)
    margins = {n: np.array([m.get(n, np.nan) for m in ms]) for n in names}
    t = times[idx]
    out = {"times": t, "needle_tip": np.array(tips), "light_guide_tip": np.array(lg), "margins": margins,
           "D_OM": np.array(dom), "D_OM_init": np.array(dom_init), "D_safe": dsafe,
           "eye_angle": np.array(angle), "eye_tilt": np.array(tilt), "modes": [modes[k] for k in idx],
           "light_guide_hold": ctl.registration.light_guide_hold + cell.center,
           "light_guide_task": params["light_guide_task"]}
    if targets is not None and len(targets):
        tt = np.asarray(target_times, float)
        tg = np.asarray(targets, float)
        j = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 1)   # zero-order hold
        tgt = tg[j]
        tgt[t < tt[0]] = np.nan
        out["target"] = tgt
        out["tracking_error"] = np.linalg.norm(out["needle_tip"] - tgt, axis=1)
    return out


def eye_rotations_from_bag(data, cell):
    """Eye rotations over the bag: /eye/measured_cp when recorded, else from the joint states."""
    if data.eye_R:
        return list(data.eye_R), "/eye/measured_cp"
    ctl = Controller(cell, data.params, mode=data.modes[0], q=data.q[0])
    rot = []
    for k in range(len(data.times)):
        if data.modes[k] != "orbital":
            rot.append(np.eye(3))
            continue
        st = cell.state(data.q[k])
        rot.append(eye_rotation(ctl.eye.initial_rcms, [st.arms[0].p, st.arms[1].p]))
    return rot, "joint states (Kabsch on the RCMs)"
