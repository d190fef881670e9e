"""Robot-side nodes as real processes over DDS: arm_interface, vfi_controller, eye_model.

Every wait is on a condition (messages received, a service answered) with a timeout.
"""

import json
import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from node_helpers import NodeProcess, Probe, write_params
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

from orbital_manipulation.bags.io import stamp_ns
from orbital_manipulation.ros.msgs import STREAM_PUB, joint_state_msg, pose_msg, position_from_msg


@pytest.fixture(scope="module")
def probe():
    p = Probe("robot_nodes_probe")
    yield p
    p.close()


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("node_logs")


def positions(msg):
    return np.asarray(msg.position, float)


def status(msgs):
    return json.loads(msgs[-1].data) if msgs else {}


def recorded(probe, msgtype, topic, latched=False, keep=True):
    """The probe's record of ``topic``, subscribed on first use: each test sets up what it reads
    (run alone with -k, it must not depend on an earlier test's subscriptions)."""
    if topic not in probe.msgs:
        probe.latched(msgtype, topic) if latched else probe.record(msgtype, topic, keep=keep)
    return probe.msgs[topic]


# ------------------------------------------------------------------ arm_interface alone
@pytest.fixture(scope="module")
def test_arm(logs):
    """A needle-arm interface in its own namespace (/test_arm), so the graph below never drives it."""
    extra = write_params(logs / "test_arm.yaml", {"/test_arm/arm_interface": {
        "arm": "needle_arm", "backend": "sim", "rate_hz": 500.0, "cp_rate_hz": 50.0, "command_timeout": 0.02}})
    node = NodeProcess("arm_interface", logs, extra, ns="/test_arm")
    yield node
    assert node.stop() == 0, node.output()


def test_arm_interface_publishes_named_joint_states_and_follows_servo_jp(probe, test_arm, cell):
    probe.record(JointState, "/test_arm/measured_js", keep=False)
    probe.record(PoseStamped, "/test_arm/measured_cp", keep=False)
    probe.latched(String, "/test_arm/status")
    js, cp, st = (probe.msgs[t] for t in ("/test_arm/measured_js", "/test_arm/measured_cp", "/test_arm/status"))
    probe.spin_until(lambda: js and cp and st, 30, "measured_js, measured_cp and status of /test_arm")
    names = cell.joint_names[cell.slices[0]]
    assert list(js[-1].name) == names
    q0 = cell.q0[cell.slices[0]]
    np.testing.assert_allclose(positions(js[-1]), q0, atol=1e-12)
    tip, _ = cell.arms[0].tip_pose(q0)
    np.testing.assert_allclose(position_from_msg(cp[-1]), tip, atol=1e-9)
    assert cp[-1].header.frame_id == "world"
    assert status(st)["state"] == "holding" and status(st)["reason"] == "no command yet"

    pub = probe.node.create_publisher(JointState, "/test_arm/servo_jp", STREAM_PUB)
    target = q0 + np.array([0.01, -0.01, 0.01, 0.02, -0.02, 0.03])

    def reached():
        pub.publish(joint_state_msg(names, target, np.zeros(6)))
        return js and np.max(np.abs(positions(js[-1]) - target)) < 1e-9

    probe.spin_until(reached, 20, "the arm at the commanded set-point")
    # it reported following while it followed (a probe starved for longer than the 20 ms command
    # timeout after that may already see the hold that timeout causes: not this test's subject)
    assert "following" in [json.loads(m.data)["state"] for m in st], [m.data for m in st]
    # joint velocities reported stay within the limits
    assert np.all(np.abs(np.asarray(js[-1].velocity)) <= cell.velocity_limit[cell.slices[0]] + 1e-9)


def test_arm_interface_holds_on_command_timeout(probe, test_arm, cell):
    names = cell.joint_names[cell.slices[0]]
    js = recorded(probe, JointState, "/test_arm/measured_js", keep=False)
    st = recorded(probe, String, "/test_arm/status", latched=True)
    probe.spin_until(lambda: js and st, 30, "measured_js and status of /test_arm")
    pub = probe.node.create_publisher(JointState, "/test_arm/servo_jp", STREAM_PUB)
    start = positions(js[-1]).copy()
    v = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.2])       # velocity-only command: integrated until timeout

    def moving():
        pub.publish(joint_state_msg(names, [], v))
        return np.abs(positions(js[-1])[5] - start[5]) > 0.01

    probe.spin_until(moving, 20, "the arm moving under velocity commands")
    probe.spin_until(lambda: status(st) == {"arm": "needle_arm", "state": "holding", "reason": "command timeout"},
                     10, "holding (command timeout)")
    # from now on the arm stands still: 30 consecutive identical joint states with zero velocity
    run = {"q": None, "n": 0}
    probe.record(JointState, "/test_arm/measured_js")          # keep every message from here on
    seen = probe.msgs["/test_arm/measured_js"]
    seen.clear()

    def stationary():
        while seen:
            m = seen.pop(0)
            q = positions(m)
            if run["q"] is not None and np.array_equal(q, run["q"]) and not np.any(np.asarray(m.velocity)):
                run["n"] += 1
            else:
                run["q"], run["n"] = q, 0
        return run["n"] >= 30

    probe.spin_until(stationary, 10, "the arm standing still after the timeout")
    assert abs(run["q"][5] - start[5]) > 0.01
    assert status(st)["state"] == "holding"


def test_arm_interface_rejects_bad_commands_with_a_reason(probe, test_arm, cell):
    names = cell.joint_names[cell.slices[0]]
    js = recorded(probe, JointState, "/test_arm/measured_js", keep=False)
    st = recorded(probe, String, "/test_arm/status", latched=True)
    probe.spin_until(lambda: js and st, 30, "joint states and status")
    pub = probe.node.create_publisher(JointState, "/test_arm/servo_jp", STREAM_PUB)
    before = positions(js[-1]).copy()
    bad = before.copy()
    bad[2] = math.nan

    def rejected():
        pub.publish(joint_state_msg(names, bad, np.zeros(6)))
        s = status(st)
        return s.get("state") == "holding" and "not finite" in s.get("reason", "")

    probe.spin_until(rejected, 10, "the NaN command rejected")
    wrong = joint_state_msg(names[:5], before[:5])

    def rejected_names():
        pub.publish(wrong)
        return "do not match" in status(st).get("reason", "")

    probe.spin_until(rejected_names, 10, "the 5-joint command rejected")
    np.testing.assert_array_equal(positions(js[-1]), before)
    assert test_arm.proc.poll() is None, "the arm interface must not crash on bad input"


# ------------------------------------------------------------------ eye_model alone: its reference
def test_eye_angle_is_measured_from_the_controllers_registration(probe, logs, cell, params):
    """The eye's reference is /controller/registration, not the first joint states it receives
    (in the quick-start run those came 2.3 s into the motion: the angle was up to 15 deg off)."""
    from orbital_manipulation.core.controller import Controller
    from orbital_manipulation.core.simulation import circle, simulate
    from orbital_manipulation.ros.msgs import LATCHED

    ctl = Controller(cell, params, mode="orbital")
    start = cell.state(cell.q0).arms[0].t + cell.center
    traj = simulate(ctl, circle(start - np.array([2e-3, 0, 0]), 2e-3, 1.0), 0.5)
    k = int(np.argmax(traj.eye_angle))
    assert traj.eye_angle[k] > math.radians(0.5)
    ns = "/eye_ref"
    node = NodeProcess("eye_model", logs, ns=ns)
    try:
        probe.record(Float64, f"{ns}/eye/angle", keep=False)
        angle = probe.msgs[f"{ns}/eye/angle"]
        js = [probe.node.create_publisher(JointState, f"{ns}/{a}/measured_js", STREAM_PUB) for a in cell.names]
        reg = probe.node.create_publisher(JointState, f"{ns}/controller/registration", LATCHED)

        def publish_moved():      # the arms already stand at step k (the eye model came up late)
            for i, sl in enumerate(cell.slices):
                js[i].publish(joint_state_msg(cell.joint_names[sl], traj.q[k, sl]))

        probe.spin_until(lambda: all(p.get_subscription_count() > 0 for p in js), 30, "eye_model subscribed")
        for _ in range(20):
            publish_moved()
            probe.spin_batch()
        registration = joint_state_msg(cell.joint_names, traj.q[0], np.zeros(cell.n))
        registration.header.frame_id = "orbital"
        reg.publish(registration)

        def measured_from_registration():
            publish_moved()
            return angle and abs(angle[-1].data - traj.eye_angle[k]) < 1e-9

        probe.spin_until(measured_from_registration, 30,
                         f"eye/angle = {math.degrees(traj.eye_angle[k]):.3f} deg (from the registration at q0)")
        # a re-registration (a mode switch) at the current configuration: the angle restarts at 0
        registration = joint_state_msg(cell.joint_names, traj.q[k], np.zeros(cell.n))
        registration.header.frame_id = "orbital"
        reg.publish(registration)

        def restarted():
            publish_moved()
            return angle and abs(angle[-1].data) < 1e-6     # arccos near 1: ~1e-8 of round-off

        probe.spin_until(restarted, 30, "eye/angle 0 after re-registration at the current joint states")
    finally:
        assert node.stop() == 0, node.output()


# ------------------------------------------------------------------ controller + two arms + eye model
@pytest.fixture(scope="module")
def graph(logs):
    nodes = [NodeProcess("arm_interface", logs, ns="/needle_arm"),
             NodeProcess("arm_interface", logs, ns="/light_guide_arm"),
             NodeProcess("vfi_controller", logs),
             NodeProcess("eye_model", logs)]
    running = {n.label: n for n in nodes}
    yield running                     # tests may replace a node (restart): stop what runs at the end
    codes = {label: n.stop() for label, n in running.items()}
    assert all(c == 0 for c in codes.values()), (codes, [n.output() for n in running.values()])


def test_controller_latches_description_mode_and_margin_names(probe, graph):
    for t in ("/robot_description", "/controller/mode", "/controller/margin_names"):
        recorded(probe, String, t, latched=True)
    probe.spin_until(lambda: all(probe.msgs[t] for t in ("/robot_description", "/controller/mode",
                                                          "/controller/margin_names")), 40, "latched topics")
    assert "needle_arm_joint1" in probe.msgs["/robot_description"][-1].data
    assert probe.msgs["/controller/mode"][-1].data == "orbital"
    names = json.loads(probe.msgs["/controller/margin_names"][-1].data)
    assert {"D_OM.lower", "C_R.needle_arm", "C_r", "C_t"} <= set(names)


def test_needle_tip_moves_to_the_target_within_every_margin(probe, graph, cell):
    probe.record(PoseStamped, "/needle_arm/measured_cp", keep=False)
    st = recorded(probe, String, "/controller/status")
    margins = recorded(probe, Float64MultiArray, "/controller/margins")
    names_msgs = recorded(probe, String, "/controller/margin_names", latched=True)
    cp = probe.msgs["/needle_arm/measured_cp"]
    probe.spin_until(lambda: cp and st and status(st).get("ok"), 40, "the controller tracking")
    start = position_from_msg(cp[-1])
    target = start + np.array([0.0015, 0.0005, -0.001])
    pub = probe.node.create_publisher(PoseStamped, "/needle_arm/servo_cp", STREAM_PUB)
    margins.clear()

    def arrived():
        pub.publish(pose_msg(target))
        return np.linalg.norm(position_from_msg(cp[-1]) - target) < 1e-4

    probe.spin_until(arrived, 30, "the needle tip within 0.1 mm of the target")
    # (on this loaded machine a status may momentarily say "stale joint states": wait for a solve)
    probe.spin_until(lambda: status(st).get("ok"), 20, "a solved step at the target")
    s = status(st)
    assert s["ok"] and s["status"] == "solved" and s["mode"] == "orbital"
    np.testing.assert_allclose(s["target"], target, atol=1e-12)
    values = np.array([m.data for m in margins])
    assert len(values) > 3
    probe.spin_until(lambda: names_msgs, 20, "controller/margin_names (latched)")
    names = json.loads(names_msgs[-1].data)
    worst = {n: float(np.nanmin(values[:, k])) for k, n in enumerate(names) if not np.all(np.isnan(values[:, k]))}
    # every margin holds, the D_OM band too (+-7.8 um of RCM distance with the defaults): the
    # controller's lockstep makes both arms finish each coordinated step before the next
    crossed = {n: v for n, v in worst.items() if v < 0.0}
    assert not crossed, f"margins crossed (m): {crossed}"


def test_eye_model_publishes_pose_angle_and_markers(probe, graph, cell):
    probe.record(PoseStamped, "/eye/measured_cp", keep=False)
    probe.record(Float64, "/eye/angle", keep=False)
    probe.record(MarkerArray, "/eye/markers", keep=False)
    probe.spin_until(lambda: all(probe.msgs[t] for t in ("/eye/measured_cp", "/eye/angle", "/eye/markers")),
                     30, "eye model topics")
    np.testing.assert_allclose(position_from_msg(probe.msgs["/eye/measured_cp"][-1]), cell.center, atol=1e-12)
    angle = probe.msgs["/eye/angle"][-1].data
    assert 0.0 <= angle < math.radians(10.0)
    markers = probe.msgs["/eye/markers"][-1].markers
    assert [m.id for m in markers] == [0, 1, 2, 3, 4, 5]
    assert all(m.header.frame_id == "world" for m in markers)
    rcm = markers[2].points
    for p in rcm:   # RCM points lie on the eye sphere
        assert np.linalg.norm(np.array([p.x, p.y, p.z]) - cell.center) == pytest.approx(cell.radius, abs=1e-9)
    # the markers at markers_rate_hz (10 Hz), not at every tick of rate_hz (30 Hz): load only
    # lengthens the intervals
    from orbital_manipulation.ros.msgs import RECORD

    arrays = []
    probe.node.create_subscription(MarkerArray, "/eye/markers", arrays.append, RECORD)
    probe.spin_until(lambda: len(arrays) >= 4, 30, "four more eye/markers")
    marker_stamps = [stamp_ns(m.markers[0].header.stamp) for m in arrays]
    assert min(np.diff(marker_stamps)) >= 0.09e9, f"markers faster than 10 Hz: {np.diff(marker_stamps)} ns"


def test_every_node_publishes_typed_diagnostics_and_a_hold_is_a_warning(probe, graph):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    probe.record(DiagnosticArray, "/diagnostics", keep=True)
    diags = probe.msgs["/diagnostics"]

    def latest():
        out = {}
        for msg in diags:
            for st in msg.status:
                out[st.name] = st
        return out

    names = {"vfi_controller", "needle_arm/arm_interface", "light_guide_arm/arm_interface", "eye_model"}
    probe.spin_until(lambda: names <= set(latest()) and latest()["vfi_controller"].level == DiagnosticStatus.OK
                     and any(kv.key == "solve time (us)" for kv in latest()["vfi_controller"].values),
                     30, f"/diagnostics from {sorted(names)} with the controller solving")
    ctl = {kv.key: kv.value for kv in latest()["vfi_controller"].values}
    assert {"rate (Hz)", "solve time (us)", "worst margin", "worst margin constraint", "hold reason",
            "mode"} <= set(ctl)
    assert ctl["worst margin"].split()[-1] in ("mm", "mrad"), ctl      # the margin names its unit
    probe.spin_until(lambda: latest()["eye_model"].level == DiagnosticStatus.OK
                     and "registered" in latest()["eye_model"].message, 20, "the eye model OK: registered")
    assert probe.call(Trigger, "/controller/hold", Trigger.Request()).success
    probe.spin_until(lambda: latest()["vfi_controller"].level == DiagnosticStatus.WARN
                     and "hold requested" in latest()["vfi_controller"].message, 20, "the controller WARN: held")
    assert probe.call(Trigger, "/controller/resume", Trigger.Request()).success
    probe.spin_until(lambda: latest()["vfi_controller"].level == DiagnosticStatus.OK, 20, "the controller OK again")


def test_hold_resume_and_mode_switch_services(probe, graph):
    st = recorded(probe, String, "/controller/status")
    modes = recorded(probe, String, "/controller/mode", latched=True)
    probe.spin_until(lambda: status(st).get("ok") and modes, 40, "the controller tracking, its mode latched")
    res = probe.call(Trigger, "/controller/hold", Trigger.Request())
    assert res.success
    probe.spin_until(lambda: "hold requested" in (status(st).get("held") or ""), 10, "status held")
    res = probe.call(Trigger, "/controller/resume", Trigger.Request())
    assert res.success and res.message == "resumed"
    probe.spin_until(lambda: status(st).get("ok"), 10, "status ok after resume")

    res = probe.call(SetBool, "/controller/set_orbital", SetBool.Request(data=False))
    assert res.success, res.message
    probe.spin_until(lambda: modes[-1].data == "fixed" and status(st).get("mode") == "fixed", 10, "fixed mode")
    res = probe.call(SetBool, "/controller/set_orbital", SetBool.Request(data=True))
    assert res.success, res.message
    probe.spin_until(lambda: modes[-1].data == "orbital" and status(st).get("mode") == "orbital", 10, "orbital mode")


def test_stale_joint_states_hold_and_recover(probe, graph, logs):
    st = recorded(probe, String, "/controller/status")
    probe.spin_until(lambda: status(st).get("ok"), 40, "the controller tracking")
    lg = graph["light_guide_arm_arm_interface"]
    assert lg.stop() == 0
    probe.spin_until(lambda: "stale joint states of ['light_guide_arm']" in (status(st).get("held") or ""),
                     10, "the controller holding on stale light-guide joint states")
    graph["light_guide_arm_arm_interface"] = NodeProcess("arm_interface", logs, ns="/light_guide_arm",
                                                         label="light_guide_arm_arm_interface_2")
    probe.spin_until(lambda: status(st).get("ok"), 40, "the controller tracking again")


def test_controller_exits_naming_the_constraint_violated_at_start(graph, logs, cell):
    """A second controller whose C_t (tip distance) is below the arms' current tip distance."""
    import yaml
    from node_helpers import DEFAULT

    tips = cell.tips(cell.q0)
    distance = float(np.linalg.norm(tips[0][0] - tips[1][0]))
    data = yaml.safe_load(DEFAULT.read_text())
    data["/**"]["ros__parameters"]["controller"]["constraints"]["tip"]["safe_distance"] = 0.5 * distance
    bad = logs / "tight_tip.yaml"
    bad.write_text(yaml.safe_dump(data, sort_keys=False))
    proc = NodeProcess("vfi_controller", logs, bad, label="startup_error", base=None,
                       remap=["robot_description:=/startup_check/robot_description"])
    assert proc.wait(90) == 3, proc.output()
    out = proc.output()
    assert "start-up check failed" in out and "constraint C_t" in out and "Traceback" not in out, out


# ------------------------------------------------------------------ bad parameter files
BAD = [  # node, namespace, section, dotted key, bad value, the key the error must name
    ("arm_interface", "/needle_arm", "/needle_arm/arm_interface", "rate_hz", -5.0, "rate_hz"),
    ("arm_interface", "/light_guide_arm", "/light_guide_arm/arm_interface", "backend", "denso", "backend"),
    ("vfi_controller", None, "/**/vfi_controller", "state_timeout", "soon", "state_timeout"),
    ("vfi_controller", None, "/**", "controller.rate_hz", 0.0, "controller.rate_hz"),
    ("eye_model", None, "/**/eye_model", "instrument_length", 5.0, "instrument_length"),
    ("recorder", None, "/**/recorder", "topics", ["relative/topic"], "topics"),
    ("recorder", None, "/**/recorder", "bag_path", None, "bag_path"),          # None: key removed
]


def test_each_node_with_a_bad_parameter_file_exits_non_zero_naming_the_key(logs):
    """One complete parameter file per case (default.yaml with one value changed or removed): rcl
    would not let a second, layered file change a parameter's type. All start at once."""
    import copy

    import yaml
    from node_helpers import DEFAULT

    base = yaml.safe_load(DEFAULT.read_text())
    procs = []
    for k, (node, ns, section, key, value, named) in enumerate(BAD):
        data = copy.deepcopy(base)
        d = data[section]["ros__parameters"]
        parts = key.split(".")
        for part in parts[:-1]:
            d = d[part]
        if value is None:
            del d[parts[-1]]
        else:
            d[parts[-1]] = value
        path = logs / f"bad_{k}.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        procs.append((NodeProcess(node, logs, path, ns=ns, label=f"bad_{k}_{node}", base=None), named))
    for proc, named in procs:
        code = proc.wait(90)
        out = proc.output()
        assert code == 2, (proc.label, code, out)
        assert f"parameter '{named}'" in out, (proc.label, out)
        assert "Traceback" not in out, (proc.label, out)


def test_mixed_type_array_is_refused_naming_the_key(logs):
    bad = logs / "mixed.yaml"
    bad.write_text(DEFAULT_TEXT().replace("center: [0.0, 0.0, 0.30]", "center: [0, 0.0, 0.30]"))
    assert "center: [0, 0.0, 0.30]" in bad.read_text()
    proc = NodeProcess("eye_model", logs, bad, label="bad_mixed", base=None)
    assert proc.wait(90) == 2
    out = proc.output()
    assert "parameter 'cell.eye.center'" in out and "Traceback" not in out, out


def DEFAULT_TEXT():  # noqa: N802
    from node_helpers import DEFAULT

    return DEFAULT.read_text()


# ------------------------------------------------------------------ run-time parameters
def test_parameters_are_read_only_with_ranges_except_the_bridges_live_ones(logs):
    """`ros2 param set` on a start-up parameter is refused (it was silently ignored); the
    bridge's scale, max_speed and cutoff_hz take effect live, checked by the schema."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters

    # in its own namespace, its absolute topics remapped away from the graph of this module
    node = NodeProcess("haptic_bridge", logs, ns="/live", label="live_bridge",
                       remap=["/needle_arm/servo_cp:=/live/servo_cp", "/needle_arm/measured_cp:=/live/tip"])
    probe = Probe("live_params_probe")       # its own: the module's probe is busy with the graph's streams
    try:
        def set_double(name, value):
            req = SetParameters.Request(parameters=[ParameterMsg(name=name, value=ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
            return probe.call(SetParameters, "/live/haptic_bridge/set_parameters", req, timeout=30).results[0]

        r = set_double("scale", 0.2)
        assert r.successful, r.reason
        got = probe.call(GetParameters, "/live/haptic_bridge/get_parameters", GetParameters.Request(names=["scale"]))
        assert got.values[0].double_value == 0.2
        r = set_double("scale", 0.0)                # the schema: scale > 0
        assert not r.successful and "scale" in r.reason, r.reason
        r = set_double("max_speed", float("nan"))
        assert not r.successful and "max_speed" in r.reason, r.reason
        r = set_double("timeout", 1.0)
        assert not r.successful and "read-only" in r.reason.lower(), r.reason
        r = set_double("controller.eta", 2.0)
        assert not r.successful and "read-only" in r.reason.lower(), r.reason
        desc = probe.call(DescribeParameters, "/live/haptic_bridge/describe_parameters",
                          DescribeParameters.Request(names=["scale", "max_jump", "cell.eye.radius"])).descriptors
        assert [d.read_only for d in desc] == [False, True, True]
        assert (desc[0].floating_point_range[0].from_value, desc[0].floating_point_range[0].to_value) == (0.0, 10.0)
        assert desc[2].floating_point_range[0].to_value == 0.1
        probe.spin_until(lambda: "scale = 0.2 (live)" in node.output(), 10, "the live change logged")
    finally:
        probe.close()
        assert node.stop() == 0, node.output()


def test_arm_interface_without_a_namespace_says_which_namespace_it_needs(logs):
    proc = NodeProcess("arm_interface", logs, label="arm_no_ns")
    assert proc.wait(60) == 2
    out = proc.output()
    assert "-r __ns:=/needle_arm" in out and "/light_guide_arm" in out and "namespace selects" in out, out
