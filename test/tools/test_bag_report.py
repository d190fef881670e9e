"""`orbital_manipulation report` (and `study fov --bag`) on a small bag written by the real
recorder node (a separate process over DDS), fed with a short closed-loop simulation."""

import json
import math

import numpy as np
import pytest
from node_helpers import DEFAULT, NodeProcess, Probe, write_params

from orbital_manipulation.cli import main as cli_main
from orbital_manipulation.core.controller import Controller
from orbital_manipulation.core.simulation import circle, simulate

EVERY = 2          # publish every 2nd control step (stamps 2 ms apart)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, cell_and_params):
    """(bag path, trajectory, published step indices, controller margin names)."""
    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

    from orbital_manipulation.ros.msgs import LATCHED, RECORD, joint_state_msg, pose_msg
    from orbital_manipulation.ros.nodes.vfi_controller import margin_names

    cell, params = cell_and_params
    ctl = Controller(cell, params, mode="orbital")
    start = cell.state(cell.q0).arms[0].t + cell.center
    traj = simulate(ctl, circle(start - np.array([2e-3, 0, 0]), 2e-3, 1.0), 0.5)
    names = margin_names(Controller(cell, params, mode="orbital"))

    tmp = tmp_path_factory.mktemp("bag_report")
    bag = tmp / "bag"
    extra = write_params(tmp / "rec.yaml", {"/**/recorder": {"bag_path": str(bag), "config_path": str(DEFAULT)}})
    probe = Probe("bag_report_probe")
    node = probe.node
    pubs = {
        "js": [node.create_publisher(JointState, f"/{a}/measured_js", RECORD) for a in cell.names],
        "jp": [node.create_publisher(JointState, f"/{a}/servo_jp", RECORD) for a in cell.names],
        "cp": node.create_publisher(PoseStamped, "/needle_arm/servo_cp", RECORD),
        "eye": node.create_publisher(PoseStamped, "/eye/measured_cp", RECORD),
        "status": node.create_publisher(String, "/controller/status", RECORD),
        "margins": node.create_publisher(Float64MultiArray, "/controller/margins", RECORD),
    }
    mode_pub = node.create_publisher(String, "/controller/mode", LATCHED)
    names_pub = node.create_publisher(String, "/controller/margin_names", LATCHED)
    mode_pub.publish(String(data="orbital"))
    names_pub.publish(String(data=json.dumps(names)))
    rec = NodeProcess("recorder", tmp, extra, label="recorder_report")
    streams = [*pubs["js"], *pubs["jp"], pubs["cp"], pubs["eye"], pubs["status"], pubs["margins"]]
    try:
        probe.spin_until(lambda: all(p.get_subscription_count() > 0 for p in streams), 60, "the recorder subscribed")
        from orbital_manipulation.core.eye import eye_rotation
        from orbital_manipulation.core.geometry import quat_from_matrix  # noqa: F401  (pose_msg uses it)

        steps = list(range(0, len(traj.status), EVERY))
        t0 = 1_000_000_000
        init = [traj.rcm[0, 0], traj.rcm[0, 1]]
        for k in steps:
            ns = t0 + int(round(traj.time[k] * 1e9))
            stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            q = traj.q[k]
            for i, sl in enumerate(cell.slices):
                names_i = cell.joint_names[sl]
                pubs["js"][i].publish(joint_state_msg(names_i, q[sl], stamp=stamp))
                qdot = (traj.q[k + 1, sl] - q[sl]) / ctl.period
                pubs["jp"][i].publish(joint_state_msg(names_i, traj.q[k + 1, sl], qdot, stamp=stamp))
            pubs["cp"].publish(pose_msg(traj.target[k], stamp=stamp))
            R = eye_rotation(init, [traj.rcm[k, 0], traj.rcm[k, 1]])
            pubs["eye"].publish(pose_msg(cell.center, R, stamp=stamp))
            pubs["status"].publish(String(data=json.dumps({"mode": "orbital", "ok": True, "status": traj.status[k],
                                                           "solve_time_us": 50.0 + k % 7, "rate_hz": 1000.0})))
            m = Float64MultiArray()
            m.layout.dim = [MultiArrayDimension(label="constraint", size=len(names), stride=len(names))]
            m.data = [float(traj.margins[n][k]) if n in traj.margins else math.nan for n in names]
            pubs["margins"].publish(m)
        for p in streams + [mode_pub, names_pub]:
            assert p.wait_for_all_acked(timeout=rclpy.duration.Duration(seconds=30))
        assert rec.stop() == 0, rec.output()
    finally:
        if rec.proc.poll() is None:
            rec.stop()
        probe.close()
    return bag, traj, steps, names


def test_report_writes_every_figure_and_the_summary(recorded, tmp_path, cell):
    bag, traj, steps, names = recorded
    out = tmp_path / "report"
    assert cli_main(["report", str(bag), "--out", str(out)]) == 0
    for png in ("trajectories.png", "margins.png", "orbital.png", "timing.png"):
        assert (out / png).stat().st_size > 20000, png
    s = json.loads((out / "summary.json").read_text())
    assert s["joint_samples"] == len(steps)
    assert s["modes"] == ["orbital"]
    assert s["duration_s"] == pytest.approx(traj.time[steps[-1]], abs=1e-9)
    # margins recomputed from the recorded joint states equal the controller's at those steps
    for n, v in traj.margins.items():
        assert s["worst_recomputed"][n] == pytest.approx(float(np.min(v[steps])), abs=1e-9), n
        assert s["worst_recorded"][n] == pytest.approx(float(np.min(v[steps])), abs=1e-12), n
    assert s["eye_angle_deg"][1] == pytest.approx(math.degrees(traj.eye_angle[steps].max()), abs=1e-6)
    assert s["eye_angle_deg"][1] > 0.5 and s["eye_source"] == "/eye/measured_cp"
    dev = s["D_OM_deviation_mm2"]
    assert -dev["D_safe"] <= dev["min"] <= dev["max"] <= dev["D_safe"] and dev["max"] > dev["min"]
    assert s["worst_unit"]["C_i"] == "rad" and s["worst_unit"]["D_OM.lower"] == "m"
    assert s["control"]["source"] == "/needle_arm/servo_jp"
    assert s["control"]["period_ms"]["median"] == pytest.approx(EVERY * 1e3 * traj.time[1], rel=1e-6)
    assert 50.0 <= s["solve_time_us"]["median"] <= 56.0
    md = (out / "summary.md").read_text()
    for n in traj.margins:
        assert f"| {n} |" in md
    assert "VIOLATED" not in md


def test_fov_from_the_bag(recorded, tmp_path, cell):
    bag, traj, steps, _ = recorded
    out = tmp_path / "fov"
    assert cli_main(["study", "fov", "--bag", str(bag), "--out", str(out), "--grid-mm", "0.2"]) == 0
    res = json.loads((out / "fov.json").read_text())
    assert res["rotation_source"] == "/eye/measured_cp"
    assert res["max_eye_angle_deg"]["orbital"] == pytest.approx(math.degrees(traj.eye_angle[steps].max()), abs=1e-4)
    assert res["area_mm2"]["orbital"] > res["area_mm2"]["fixed"]
    assert res["area_mm2"]["fixed"] == pytest.approx(res["static_cap_area_mm2"], rel=1e-2)
    assert (out / "fov.png").stat().st_size > 20000


# ---------------------------------------------------------------- one time base
def _graph_shaped_bag(path, cell, params, traj, every, hold_s=2.0):
    """A bag shaped like the node graph's, written with the recorder's writer (``BagWriter``):
    the arms stand still for ``hold_s`` (their joint states recorded from t0), then the
    controller registers (latched /controller/registration) and commands the steps of ``traj``
    (servo_jp stamped at send time, each a coordinated step), the bridge's targets (servo_cp,
    device stamps), the arms' joint states and tip poses after each step, and header-less
    /controller/status JSON. Returns (t0 ns, per step: command stamp ns)."""
    from orbital_manipulation.bags.io import BagWriter, typestore
    from orbital_manipulation.core.config import default_config_path

    ts = typestore()
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    JS, String = T["sensor_msgs/msg/JointState"], T["std_msgs/msg/String"]
    PS, Pose = T["geometry_msgs/msg/PoseStamped"], T["geometry_msgs/msg/Pose"]
    Point, Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]

    def header(ns, frame=""):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    def js(ns, names, q, v=None, frame=""):
        return JS(header=header(ns, frame), name=list(names), position=np.asarray(q, float),
                  velocity=np.zeros(0) if v is None else np.asarray(v, float), effort=np.zeros(0))

    def pose(ns, p):
        return PS(header=header(ns, "world"), pose=Pose(position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                                        orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)))

    DA, DS, KV = (T[k] for k in ("diagnostic_msgs/msg/DiagnosticArray", "diagnostic_msgs/msg/DiagnosticStatus",
                                 "diagnostic_msgs/msg/KeyValue"))

    def diag(ns, level, message):
        return DA(header=header(ns), status=[DS(level=level, name="vfi_controller", message=message,
                                                hardware_id="orbital_manipulation",
                                                values=[KV(key="hold reason", value=message)])])

    w = BagWriter(path, params_file=default_config_path())
    types = {"/controller/registration": JS, "/controller/mode": String, "/controller/status": String,
             "/needle_arm/servo_cp": PS, "/needle_arm/measured_cp": PS,
             "/diagnostics": DA, **{f"/{a}/{t}": JS for a in cell.names for t in ("measured_js", "servo_jp")}}
    for topic, cls in types.items():
        w.add_topic(topic, cls.__msgtype__, latched=topic in ("/controller/registration", "/controller/mode"))

    def put(topic, recv_ns, msg):
        w.write(topic, recv_ns, ts.serialize_cdr(msg, type(msg).__msgtype__))

    t0 = 1_000 * 10**9
    put("/controller/mode", t0, String(data="orbital"))
    for j in range(int(hold_s * 100)):                      # standing still, 100 Hz
        ns = t0 + j * 10_000_000
        for a, sl in zip(cell.names, cell.slices):
            put(f"/{a}/measured_js", ns + 300_000, js(ns, cell.joint_names[sl], traj.q[0, sl]))
    t_reg = t0 + int(hold_s * 1e9)
    put("/controller/registration", t_reg + 50_000, js(t_reg, cell.joint_names, traj.q[0], frame="orbital"))
    put("/diagnostics", t0 + 10**6, diag(t0 + 10**6, 0, "waiting for joint states"))
    put("/diagnostics", t_reg + 5 * 10**8, diag(t_reg + 5 * 10**8, 1, "hold requested"))
    put("/diagnostics", t_reg + 6 * 10**8, diag(t_reg + 6 * 10**8, 1, "hold requested"))   # unchanged
    put("/diagnostics", t_reg + 7 * 10**8, diag(t_reg + 7 * 10**8, 0, "solved"))
    sent = []
    for k in range(0, len(traj.target), every):
        st = t_reg + int(round(traj.time[k] * 1e9)) + 1_000
        sent.append(st)
        put("/needle_arm/servo_cp", st + 200_000, pose(st - 100, traj.target[k]))
        for a, sl in zip(cell.names, cell.slices):
            v = (traj.q[k + 1, sl] - traj.q[k, sl]) / traj.time[1]
            put(f"/{a}/servo_jp", st + 300_000, js(st, cell.joint_names[sl], traj.q[k + 1, sl], v))
            put(f"/{a}/measured_js", st + 400_000, js(st + 100_000, cell.joint_names[sl], traj.q[k + 1, sl], v))
        tip = cell.state(traj.q[k + 1]).arms[0].t + cell.center
        put("/needle_arm/measured_cp", st + 450_000, pose(st + 100_000, tip))
        put("/controller/status", st + 500_000, String(data=json.dumps({"ok": True, "solve_time_us": 40.0})))
    w.close()
    return t0, t_reg, sent


@pytest.fixture(scope="module")
def graph_bag(tmp_path_factory, cell_and_params):
    cell, params = cell_and_params
    ctl = Controller(cell, params, mode="orbital")
    start = cell.state(cell.q0).arms[0].t + cell.center
    # a period that does not divide the 2 s hold (a 2 s shift must show)
    traj = simulate(ctl, circle(start - np.array([2e-3, 0, 0]), 2e-3, 1.7), 2.5)
    bag = tmp_path_factory.mktemp("graph_bag") / "bag"
    every = 2
    t0, t_reg, sent = _graph_shaped_bag(bag, cell, params, traj, every)
    steps = list(range(0, len(traj.target), every))
    tips = np.array([cell.state(traj.q[k + 1]).arms[0].t + cell.center for k in steps])
    err_mm = 1e3 * np.linalg.norm(tips - traj.target[steps], axis=1)
    return bag, traj, t0, t_reg, sent, err_mm


def test_report_puts_every_series_on_the_header_stamp_time_base(graph_bag, tmp_path):
    """Joint samples (from the registration) and targets (from the first joint state, 2 s
    earlier) on one clock: a shift between them would show in the tracking error."""
    from orbital_manipulation.bags.data import load

    bag, traj, t0, t_reg, sent, err_mm = graph_bag
    data = load(bag)
    assert data.t0_ns == t0
    # the registration sample, then each executed step at its command stamp
    assert data.times[0] == pytest.approx((t_reg - t0) * 1e-9, abs=1e-12)
    np.testing.assert_allclose(data.times[1:], (np.array(sent) - t0) * 1e-9, atol=1e-12)
    np.testing.assert_allclose(data.target_times, (np.array(sent) - 100 - t0) * 1e-9, atol=1e-12)
    # header-less status: its receive time mapped onto the header clock (0.5 ms after the
    # send stamp, received 0.5 ms later; the joint states lag their stamps by 0.3 ms)
    assert np.max(np.abs(data.status_times - (np.array(sent) - t0) * 1e-9)) < 1e-3
    out = tmp_path / "report"
    assert cli_main(["report", str(bag), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["tracking_mm"]["median"] == pytest.approx(float(np.median(err_mm)), rel=1e-9)
    assert s["tracking_mm"]["max"] == pytest.approx(float(err_mm.max()), rel=1e-9)
    assert s["duration_s"] == pytest.approx((sent[-1] + 100_000 - t0) * 1e-9, abs=1e-9)
    # when and why the system left OK, on the same time base
    assert s["diagnostics"] == [
        {"t_s": pytest.approx(2.5, abs=1e-9), "node": "vfi_controller", "level": "WARN", "message": "hold requested"},
        {"t_s": pytest.approx(2.7, abs=1e-9), "node": "vfi_controller", "level": "OK", "message": "solved"}]
    md = (out / "summary.md").read_text()
    assert "| 2.500 | vfi_controller | WARN | hold requested |" in md, md


def test_the_run_summary_on_a_graph_shaped_bag(graph_bag, tmp_path):
    """The summary the launcher prints (``lines()``) and the report's agree: one RunSummary."""
    from orbital_manipulation.bags.summary import summarize

    bag, traj, t0, t_reg, sent, err_mm = graph_bag
    summ = summarize(bag)
    text = "\n".join(summ.lines())
    assert summ.tracking_mm["median"] == pytest.approx(float(np.median(err_mm)), rel=1e-9)
    assert summ.tracking_mm["tip_source"] == "/needle_arm/measured_cp"
    assert summ.duration_s == pytest.approx((sent[-1] + 100_000 - t0) * 1e-9, abs=1e-9)
    assert summ.safety_samples == len(sent) + 1 and not summ.violations and summ.safe, text
    assert summ.control["source"] == "/needle_arm/servo_jp"
    assert summ.control["rate_hz"] == pytest.approx((len(sent) - 1) / ((sent[-1] - sent[0]) * 1e-9), rel=1e-9)
    assert "    t    2.50 s  vfi_controller: WARN hold requested" in summ.lines()
    assert "    t    2.70 s  vfi_controller: OK solved" in summ.lines()
    assert "/touch/measured_cp (latency)" in summ.missing, summ.missing   # this bag has no device samples
    assert "control rate" in text and "tracking error" in text and "no margin crossed" in text


def test_tracking_errors_pair_each_tip_with_the_target_in_force_at_its_stamp():
    """The bag summary's tracking error and the launcher's live tip error: each tip against the
    latest target stamped at or before it (targets in any order); a tip before every target has none."""
    from orbital_manipulation.bags.figures import tracking_errors

    targets = {30: [0.0, 0.0, 3e-3], 10: [0.0, 0.0, 1e-3], 20: [0.0, 0.0, 2e-3]}
    err = tracking_errors(list(targets), list(targets.values()), [5, 20, 25, 35],
                          [[0.0, 0.0, 0.0], [0.0, 0.0, 2e-3], [1e-3, 0.0, 2e-3], [0.0, 4e-3, 3e-3]])
    np.testing.assert_allclose(err, [0.0, 1e-3, 4e-3], rtol=0, atol=1e-15)
    assert tracking_errors([10], [[0.0, 0.0, 0.0]], [9], [[1.0, 0.0, 0.0]]).size == 0
