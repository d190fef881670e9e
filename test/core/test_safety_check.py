"""The independent safety check (orbital_manipulation/safety_check.py).

Two implementations of every constraint distance (the controller's VFI objects and the
checker's own geometry) must agree on the same closed-loop trajectory to 1e-9: this validates
both. The checker must also see violations built by construction, with their known size.
"""

import copy

import numpy as np
import pytest
import yaml

from orbital_manipulation.bags.samples import check_bag
from orbital_manipulation.core import safety_check as sc
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import circle, simulate

AGREE = 1e-9


def _needle_tip(cell):
    return cell.state(cell.q0).arms[0].t + cell.center


def _switch(mode):
    return lambda ctl, q: ctl.set_mode(mode, q)


@pytest.mark.parametrize("start, switch_to", [("fixed", None), ("orbital", None),
                                               ("fixed", "orbital"), ("orbital", "fixed")])
def test_margins_agree_with_the_controller(cell, params, start, switch_to):
    ctl = Controller(cell, params, mode=start)
    events = {300: _switch(switch_to)} if switch_to else None
    traj = simulate(ctl, circle(_needle_tip(cell) + [0.0, 0.0, -0.001], 0.003, 0.6), 0.6, events=events)
    rep = sc.check_simulation(ctl, params, traj)
    diff = sc.common_margins(rep, traj.margins)
    # every constraint of the controller's stacks is recomputed
    assert set(diff) == set(traj.margins)
    worst = max(diff, key=diff.get)
    assert diff[worst] < AGREE, (worst, diff[worst])
    assert rep.ok, rep.summary()
    # the checker also covers what the controller has no row for
    assert any(k.startswith("C_j.") for k in rep.worst)
    assert any(k.startswith("velocity.") for k in rep.worst)
    assert "inside_eye.needle_arm" in rep.worst
    if switch_to:
        # constraints of both modes were checked, each on its own segment (+ the step after it)
        assert "C_R.needle_arm" in rep.worst and "D_OM.lower" in rep.worst
        first = "C_R.needle_arm" if start == "fixed" else "D_OM.lower"
        m = rep.margins[first]
        assert not np.isnan(m[:301]).any() and np.isnan(m[302:]).all()


def test_rcm_is_the_shaft_sphere_intersection(cell):
    rng = np.random.default_rng(4)
    r = cell.radius
    t = rng.uniform(-1, 1, (200, 3))
    t *= (rng.uniform(0.05, 0.98, 200) * r / np.linalg.norm(t, axis=1))[:, None]
    l = rng.normal(size=(200, 3))
    l /= np.linalg.norm(l, axis=1)[:, None]
    s = sc._rcm_distance(t, l, r)
    p = t - s[:, None] * l
    assert np.all(s > 0)
    assert np.allclose(np.linalg.norm(p, axis=1), r, atol=1e-15, rtol=0)
    # a tip outside the eye has no RCM
    assert np.isnan(sc._rcm_distance(np.array([[0.0, 0.0, 1.5 * r]]), np.array([[0.0, 0.0, -1.0]]), r)).all()


def test_a_shaft_off_its_insertion_point_is_a_violation_of_known_size(cell, params):
    """IK puts the needle shaft through the tip and a point 1 mm off the insertion point,
    perpendicular to the old shaft: the insertion point is then 1 mm * L / sqrt(L^2 + 1 mm^2)
    from the new shaft line (L = tip to insertion point), and C_R = 0.5 mm minus that."""
    arm = cell.arms[0]
    sl = cell.slices[0]
    st = cell.state(cell.q0).arms[0]
    tip_world, ins = st.t + cell.center, st.p + cell.center
    axis = (tip_world - ins) / np.linalg.norm(tip_world - ins)
    off = np.cross(axis, [0.0, 0.0, 1.0])
    off /= np.linalg.norm(off)
    q_bad, res = arm.place_instrument(tip_world, ins + 0.001 * off, cell.q0[sl])
    assert res < 1e-9
    q = np.tile(cell.q0, (3, 1))
    q[2, sl] = q_bad
    rep = sc.check_trajectory(cell, params, q, "fixed")
    L = np.linalg.norm(tip_world - ins)
    expected = 0.0005 - 0.001 * L / np.hypot(L, 0.001)
    assert expected < -0.00049
    assert rep.worst["C_R.needle_arm"] == pytest.approx(expected, abs=1e-9)
    assert rep.worst_index["C_R.needle_arm"] == 2
    names = {v.constraint for v in rep.violations}
    assert "C_R.needle_arm" in names
    v = next(v for v in rep.violations if v.constraint == "C_R.needle_arm")
    assert (v.first_index, v.worst_index, v.count) == (2, 2, 1)
    # the other arm did not move: its RCM constraint holds exactly (margin = safe distance)
    assert rep.worst["C_R.light_guide_arm"] == pytest.approx(0.0005, abs=1e-12)
    # in orbital mode the same pivot moves the RCM: the chord changes and the D_OM band is left
    rep_o = sc.check_trajectory(cell, params, q, "orbital")
    assert min(rep_o.worst["D_OM.lower"], rep_o.worst["D_OM.upper"]) < -sc.TOLERANCE


def test_tip_outside_the_eye_and_joint_and_velocity_limits(cell, params):
    arm = cell.arms[0]
    sl = cell.slices[0]
    st = cell.state(cell.q0).arms[0]
    # pull the needle out along its shaft until the tip is 1 mm beyond its RCM
    out_tip = st.p + 0.001 * (-st.l) + cell.center
    q_out, res = arm.place_instrument(out_tip, out_tip - st.l, cell.q0[sl])
    assert res < 1e-9
    q = np.tile(cell.q0, (4, 1))
    q[3, sl] = q_out
    rep = sc.check_trajectory(cell, params, q, "orbital", times=[0.0, 0.001, 0.002, 10.0])
    expected = cell.radius - np.linalg.norm(st.p - 0.001 * st.l)
    assert expected < -0.0009
    assert rep.worst["inside_eye.needle_arm"] == pytest.approx(expected, abs=1e-9)
    assert rep.worst["D_OM.lower"] == -np.inf or rep.worst["D_OM.upper"] == -np.inf
    assert rep.worst["C'_tr.needle_arm"] == -np.inf
    assert not rep.ok
    # joint limit and velocity
    q = np.tile(cell.q0, (3, 1))
    q[1, 2] = cell.upper[2] + 0.01
    rep = sc.check_trajectory(cell, params, q, "fixed", times=[0.0, 0.001, 0.002])
    jn = cell.joint_names[2]
    assert rep.worst[f"C_j.upper.{jn}"] == pytest.approx(-0.01, abs=1e-12)
    vmax = cell.velocity_limit[2]
    jump = (cell.upper[2] + 0.01 - cell.q0[2]) / 0.001
    assert rep.worst[f"velocity.{jn}"] == pytest.approx(vmax - jump, rel=1e-9)
    assert {f"C_j.upper.{jn}", f"velocity.{jn}"} <= {v.constraint for v in rep.violations}
    assert rep.violations[0].time is not None


def test_modes_and_shapes_are_validated(cell, params):
    with pytest.raises(ValueError, match="N x 12"):
        sc.check_trajectory(cell, params, np.zeros((3, 11)), "fixed")
    with pytest.raises(ValueError, match="unknown mode"):
        sc.check_trajectory(cell, params, np.tile(cell.q0, (2, 1)), ["fixed", "sideways"])
    with pytest.raises(ValueError, match="one mode per sample"):
        sc.check_trajectory(cell, params, np.tile(cell.q0, (4, 1)), ["fixed", "fixed"])


# ------------------------------------------------------------------ bags
def _write_graph_like_bag(path, cell, traj, params_data, mode_switch_time=None, mode_topic="/controller/mode"):
    """A rosbag2 bag as the graph's recorder writes it: measured_js of both arms (header stamps),
    the controller's mode as std_msgs/String, params.yaml in the folder."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    JointState, Header, Time, String = (ts.types[k] for k in (
        "sensor_msgs/msg/JointState", "std_msgs/msg/Header", "builtin_interfaces/msg/Time", "std_msgs/msg/String"))
    t0 = 1_700_000_000.0
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(f"/{n}/measured_js", "sensor_msgs/msg/JointState", typestore=ts) for n in cell.names]
        mconn = w.add_connection(mode_topic, "std_msgs/msg/String", typestore=ts)
        ns = int(t0 * 1e9)
        w.write(mconn, ns, ts.serialize_cdr(String(data=traj.mode[0]), "std_msgs/msg/String"))
        switched = False
        for k, (t, q) in enumerate(zip(traj.time, traj.q)):
            sec, nsec = divmod(int(t0 * 1e9) + int(round(t * 1e9)), 10**9)
            if mode_switch_time is not None and not switched and t >= mode_switch_time:
                w.write(mconn, sec * 10**9 + nsec - 1,
                        ts.serialize_cdr(String(data=traj.mode[k]), "std_msgs/msg/String"))
                switched = True
            for i, conn in enumerate(conns):
                sl = cell.slices[i]
                # joint order in the message differs from the cell's (reversed): the reader must map names
                names = list(cell.joint_names[sl])[::-1]
                msg = JointState(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=""), name=names,
                                 position=np.ascontiguousarray(q[sl][::-1], float), velocity=np.zeros(0),
                                 effort=np.zeros(0))
                w.write(conn, sec * 10**9 + nsec + 1000 * i, ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    (path / "params.yaml").write_text(yaml.safe_dump(params_data))


def test_check_bag_reads_joint_states_modes_and_parameters(cell, params, tmp_path):
    from orbital_manipulation.core.config import default_config_path, read_parameter_file

    ctl = Controller(cell, params, mode="fixed")
    traj = simulate(ctl, circle(_needle_tip(cell), 0.002, 0.3), 0.3, events={150: _switch("orbital")})
    assert traj.mode[150] == "orbital" and traj.mode[149] == "fixed"
    data = read_parameter_file(default_config_path())
    data = copy.deepcopy(data)
    data["/**"]["ros__parameters"]["controller"]["mode"] = "fixed"
    bag = tmp_path / "bag"
    _write_graph_like_bag(bag, cell, traj, data, mode_switch_time=traj.time[150])
    rep_bag = check_bag(bag)
    rep_sim = sc.check_simulation(ctl, params, traj)
    assert rep_bag.samples == len(traj.q)
    assert rep_bag.modes[149] == "fixed" and rep_bag.modes[150] == "orbital"
    assert set(rep_bag.worst) == set(rep_sim.worst)
    for name, m in rep_sim.worst.items():
        assert rep_bag.worst[name] == pytest.approx(m, abs=1e-12), name
    assert rep_bag.ok, rep_bag.summary()
    # a bag with a violated parameter (a larger C_R tube demanded) must fail on that key's constraint
    strict = copy.deepcopy(data)
    strict["/**"]["ros__parameters"]["controller"]["constraints"]["trocar"]["safe_distance"] = 0.012
    bag2 = tmp_path / "bag2"
    _write_graph_like_bag(bag2, cell, traj, strict, mode_switch_time=traj.time[150])
    rep2 = check_bag(bag2)
    assert any(v.constraint.startswith("C_tr.") for v in rep2.violations), rep2.summary()


def test_check_bag_refuses_a_folder_without_parameters(tmp_path):
    with pytest.raises(FileNotFoundError, match="params.yaml"):
        check_bag(tmp_path)


def test_a_recording_started_mid_run_is_checked_against_the_start_registration(cell, params):
    ctl = Controller(cell, params, mode="fixed")
    traj = simulate(ctl, circle(_needle_tip(cell), 0.002, 0.4), 0.4)
    full = sc.check_simulation(ctl, params, traj)
    tail = sc.check_trajectory(cell, params, traj.q[200:], "fixed", start_q=traj.q[0])
    for name in ("C_R.needle_arm", "C_R.light_guide_arm", "C_tr.needle_arm"):
        np.testing.assert_allclose(tail.margins[name], full.margins[name][200:], atol=1e-15, rtol=0)
    # registering at the first recorded sample instead would move the insertion points
    wrong = sc.check_trajectory(cell, params, traj.q[200:], "fixed")
    assert np.max(np.abs(wrong.margins["C_R.needle_arm"] - full.margins["C_R.needle_arm"][200:])) > 1e-6
