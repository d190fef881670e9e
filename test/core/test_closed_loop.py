"""Closed loop (q <- q + T qdot) in both modes: every constraint holds along runs whose targets try
to violate it; the orbital sweep rotates the eye inside the D_OM band; fixed RCMs stay in the C_R
tube; run-time mode switches re-register; the needle reaches fundus targets in orbital mode.

Tolerance: a margin (metres, or radians for C_i) may not go below -TOL_M / -TOL_RAD. To make a
push reach its boundary within a short run, the pushed constraint's safe value is placed
``GAP`` beyond its value at the start (a configuration key, as a user would set it), and the
target lies far past that boundary. Each test checks that the boundary was actually reached.
"""


import numpy as np
import pytest

from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import eye_fixed, simulate

TOL_M = 1e-6       # m
TOL_RAD = 1e-5     # rad (C_i)
GAP = 3e-4         # pushed boundary placed 0.3 mm from the start
PUSH_STEPS = 1000  # 1 s: a VFI (eta = 1) lets the margin shrink at most like exp(-eta t), to 0.37 GAP
REACHED = 0.6 * GAP   # the push went into that exponential approach (the row was active)


def run(ctl, cell, needle_target, light_guide_target=None, steps=400, q0=None):
    """Custom closed loop (light-guide target allowed): worst margins, statuses, joints, tips."""
    q = cell.q0.copy() if q0 is None else q0.copy()
    worst, status, Q, tips, rcms = {}, [], [q], [], []
    for _ in range(steps):
        res = ctl.step(q, needle_target, light_guide_target)
        for name, m in res.margins.items():
            worst[name] = min(worst.get(name, np.inf), m)
        status.append(res.status)
        st = res.state if res.state is not None else cell.state(q)
        tips.append([a.t for a in st.arms])
        rcms.append([a.p for a in st.arms])
        q = q + ctl.period * res.qdot
        Q.append(q)
    return worst, status, np.array(Q), np.array(tips), np.array(rcms)


def assert_all_hold(worst):
    bad = {k: v for k, v in worst.items() if v < -(TOL_RAD if k == "C_i" else TOL_M)}
    assert not bad, bad


def start(cell):
    st = cell.state(cell.q0)
    return st.arms[0].t, st.arms[1].t, st.arms[0].l, st.arms[1].l


# ------------------------------------------------------------------ pushes against each constraint
@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_light_guide_pushed_into_the_retina(cell, params, mode):
    t1, t2, _, _ = start(cell)
    params["constraints"]["retina"]["margin"] = cell.radius - (np.linalg.norm(t2) + GAP)
    ctl = Controller(cell, params, mode=mode)
    lg_target = cell.center + 2.5 * t2 * (cell.radius / np.linalg.norm(t2))      # 18 mm out: beyond the wall
    worst, status, _, tips, _ = run(ctl, cell, cell.center + t1, lg_target, steps=PUSH_STEPS)
    assert_all_hold(worst)
    assert worst["C_r"] < REACHED


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_shafts_pushed_together(cell, params, mode):
    """Needle target on the line from its port through the light-guide tip: C_s keeps them apart."""
    t1, t2, l1, _ = start(cell)
    P1 = cell.insertion_points[0]
    dist = np.linalg.norm(np.cross(t2 - t1, l1))
    params["constraints"]["shaft"]["safe_distance"] = dist - GAP
    ctl = Controller(cell, params, mode=mode)
    u = (t2 - P1) / np.linalg.norm(t2 - P1)
    worst, *_ = run(ctl, cell, cell.center + t2 + 0.002 * u, steps=PUSH_STEPS)
    assert_all_hold(worst)
    assert worst["C_s"] < REACHED


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_needle_pulled_out_of_the_eye(cell, params, mode):
    """Target 3 mm outside the eye on the shaft axis: C_tr (fixed) / C'_tr (orbital) keep the tip in."""
    t1, _, l1, _ = start(cell)
    P1 = cell.insertion_points[0]
    ctl = Controller(cell, params, mode=mode)
    if mode == "fixed":
        name, depth = "C_tr.needle_arm", np.linalg.norm(t1 - ctl.registration.insertion_points[0])
    else:
        name, depth = "C'_tr.needle_arm", cell.state(cell.q0).arms[0].d
    needle_trocar = next(c for c in ctl.stack if c.name == name)    # this arm only (the key sets both)
    needle_trocar.safe_value = (depth - GAP) ** 2
    worst, _, _, tips, _ = run(ctl, cell, cell.center + P1 - 0.003 * l1, steps=PUSH_STEPS)
    assert_all_hold(worst)
    assert worst[name] < REACHED
    assert np.max(np.linalg.norm(tips[:, 0], axis=1)) < cell.radius


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_needle_target_beyond_the_retina_keeps_the_tip_inside(cell, params, mode):
    ctl = Controller(cell, params, mode=mode)
    worst, status, Q, tips, _ = run(ctl, cell, cell.center + np.array([0.0, 0.0, -0.03]), steps=400)
    assert_all_hold(worst)
    r_tip = np.linalg.norm(tips[:, 0], axis=1)
    assert np.max(r_tip) < cell.radius
    final = cell.state(Q[-1]).arms[0].t
    assert np.linalg.norm(final) < cell.radius


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_needle_pushed_away_from_the_light_guide(cell, params, mode):
    """C_t (8 mm moved to 0.3 mm beyond the start) with the needle target 3 mm further away along v
    and the light guide told to hold its tip (otherwise the constraints just make it follow)."""
    t1, t2, _, _ = start(cell)
    params["constraints"]["tip"]["safe_distance"] = np.linalg.norm(t1 - t2) + GAP
    ctl = Controller(cell, params, mode=mode)
    v = (t1 - t2) / np.linalg.norm(t1 - t2)
    worst, *_ = run(ctl, cell, cell.center + t1 + 0.003 * v, cell.center + t2, steps=PUSH_STEPS)
    assert_all_hold(worst)
    assert worst["C_t"] < REACHED


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_needle_pushed_out_of_the_light_cone(cell, params, mode):
    """C_i with its cone narrowed to 3 deg, the needle target 3 mm sideways (27 deg off the axis)."""
    t1, t2, _, l2 = start(cell)
    params["constraints"]["illumination"]["half_angle_deg"] = 3.0
    ctl = Controller(cell, params, mode=mode)
    side = np.cross(l2, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    worst, *_ = run(ctl, cell, cell.center + t1 + 0.003 * side, steps=PUSH_STEPS)
    assert_all_hold(worst)
    assert worst["C_i"] < np.radians(3.0) * 0.5          # from ~3 deg at the start to within 1.5 deg


@pytest.mark.parametrize("mode", ["fixed", "orbital"])
def test_joint_limits_close_to_the_start(params, mode):
    """Every needle joint limited to q0 +- 0.2 deg, target 3 mm away: C_j (the QP box) holds."""
    cell, _ = load_cell()                      # own cell: its limits are changed
    t1, _, _, _ = start(cell)
    sl = cell.slices[0]
    cell.lower[sl] = cell.q0[sl] - np.radians(0.2)
    cell.upper[sl] = cell.q0[sl] + np.radians(0.2)
    ctl = Controller(cell, params, mode=mode)
    worst, _, Q, _, _ = run(ctl, cell, cell.center + t1 + np.array([0.0, 0.0, -0.003]), steps=PUSH_STEPS)
    assert_all_hold(worst)
    assert np.all(Q >= cell.lower - 1e-12) and np.all(Q <= cell.upper + 1e-12)
    progress = np.max(np.abs(Q[:, sl] - cell.q0[sl]))
    assert progress > 0.5 * np.radians(0.2)        # pressed towards a limit (exp(-eta_j t)), never past it


def test_fixed_rcms_stay_in_the_c_r_tube_with_an_unreachable_target(cell, params):
    ctl = Controller(cell, params, mode="fixed")
    worst, status, Q, _, rcms = run(ctl, cell, cell.center + np.array([0.03, -0.03, 0.0]), steps=PUSH_STEPS)
    assert_all_hold(worst)
    assert min(worst["C_R.needle_arm"], worst["C_R.light_guide_arm"]) < REACHED      # pushed to the tube wall
    for i in range(2):
        P = ctl.registration.insertion_points[i]        # the RCM registered at start (5 um from the port)
        line_miss = [np.linalg.norm(np.cross(P - cell.state(q).arms[i].t, cell.state(q).arms[i].l)) for q in Q[::10]]
        assert max(line_miss) <= 0.0005 + TOL_M


# ------------------------------------------------------------------ sweeps across the fundus
def fundus(x_mm, y_mm, radius):
    v = np.array([x_mm, y_mm, -np.sqrt((radius * 1e3) ** 2 - x_mm ** 2 - y_mm ** 2)])
    return radius * v / np.linalg.norm(v)


def sweep(radius, duration):
    """Eye-fixed target sliding across the fundus from (-5, -3) mm to (5, 3) mm."""
    a, b = fundus(-5.0, -3.0, radius), fundus(5.0, 3.0, radius)

    def f(t, eye):
        s = min(1.0, t / duration)
        p = (1 - s) * a + s * b
        return eye.to_world(0.95 * radius * p / np.linalg.norm(p))
    return f


def test_orbital_sweep_rotates_the_eye_inside_the_d_om_band(cell, params):
    ctl = Controller(cell, params, mode="orbital")
    tr = simulate(ctl, sweep(cell.radius, 1.0), 1.2)
    worst = tr.worst_margins()
    assert_all_hold(worst)
    assert worst["D_OM.lower"] >= -TOL_M and worst["D_OM.upper"] >= -TOL_M
    chord2 = np.sum((tr.rcm[:, 0] - tr.rcm[:, 1]) ** 2, axis=1)
    band = params["constraints"]["orbital"]["safe_squared_distance"]
    assert np.all(np.abs(chord2 - chord2[0]) <= band * (1 + 1e-6))
    angle = np.degrees(np.max(tr.eye_angle))
    assert angle > 5.0, angle
    assert tr.failures == 0
    final_target = ctl.eye.to_world(ctl.eye.to_eye(tr.target[-1]))
    assert np.linalg.norm(tr.needle_tip[-1] - final_target) < 5e-4


def test_fixed_sweep_keeps_the_rcms_at_the_insertion_points(cell, params):
    ctl = Controller(cell, params, mode="fixed")
    tr = simulate(ctl, sweep(cell.radius, 1.0), 1.0)
    assert_all_hold(tr.worst_margins())
    assert np.all(tr.eye_angle == 0.0)
    for i in range(2):
        dist = np.linalg.norm(tr.rcm[:, i] - ctl.registration.insertion_points[i], axis=1)
        assert np.max(dist) <= 0.0005 * 1.2          # line within 0.5 mm; its sphere crossing within 0.6 mm


def test_mode_switch_at_run_time_re_registers(cell, params):
    ctl = Controller(cell, params, mode="orbital")
    registered = {}

    def to_fixed(c, q):
        c.set_mode("fixed", q)
        registered["fixed"] = [p.copy() for p in c.registration.insertion_points]

    def to_orbital(c, q):
        c.set_mode("orbital", q)
        registered["D_OM"] = c.registration.orbital_distance_init

    tr = simulate(ctl, sweep(cell.radius, 0.9), 0.9, events={300: to_fixed, 600: to_orbital})
    assert tr.mode[299] == "orbital" and tr.mode[300] == "fixed" and tr.mode[600] == "orbital"
    assert_all_hold(tr.worst_margins())
    for i in range(2):                                # registered where the RCMs were at the switch
        assert np.allclose(registered["fixed"][i], tr.rcm[300, i])
        dist = np.linalg.norm(tr.rcm[300:600, i] - registered["fixed"][i], axis=1)
        assert np.max(dist) <= 0.0005 * 1.2
    assert np.isclose(registered["D_OM"], np.sum((tr.rcm[600, 0] - tr.rcm[600, 1]) ** 2))
    assert np.ptp(tr.eye_angle[300:600]) < 1e-12       # the eye does not move in fixed mode
    assert tr.failures == 0


# ------------------------------------------------------------------ reachability (docs/reference/math.md section 8)
REACH_SUBSET = [(-7, 0), (7, 0), (0, -7), (0, 7), (5, 5), (-5, -5), (3, -4), (0, 0)]


def test_orbital_mode_reaches_fundus_targets(cell, params):
    """A deterministic subset of the 149 targets (the full count: ``study manipulability``).

    The targets lie on the retina, so the last part of each approach runs along the needle's eye
    wall C_w (eta_w = 1/s): the radial gap closes at most exponentially, e^-t, hence 4 s."""
    for i, j in REACH_SUBSET:
        ctl = Controller(cell, params, mode="orbital")
        p = fundus(float(i), float(j), cell.radius)
        tr = simulate(ctl, eye_fixed(p), 4.0)
        assert_all_hold(tr.worst_margins())
        err = np.linalg.norm(tr.needle_tip[-1] - ctl.eye.to_world(p))
        assert err < 1e-4, ((i, j), err)
