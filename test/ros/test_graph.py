"""The full node graph through `orbital_manipulation launch`: real processes over DDS (localhost),
real Pinocchio/ProxSuite, real rosbag2 bags read back with rosbags' AnyReader.

Two launches (module-scoped, each bag reused by every assertion):
- orbital mode, scripted circle, with a clutch schedule that releases the clutch for 1.5 s while
  the device keeps moving (no motion while released, no jump on re-engage);
- fixed mode, scripted raster, switched to orbital manipulation at run time through the
  /controller/set_orbital service once the needle has moved.

The graph runs at 250 Hz here (controller and arm interfaces; the scripted device at 100 Hz:
the override file written below) so that seven Python nodes fit on a shared 2-core machine. The
closed-loop simulation of both patterns at T = 4 ms keeps every margin positive (orbital circle:
worst D_OM 1.4 um; fixed raster switched to orbital: worst D_OM 6.5 um); the safety replay of the
recorded joint states must find no margin crossed either (no tolerance is loosened: a crossing
fails the test). The README's default stays 1 kHz.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from node_helpers import LaunchProcess

EXE = Path(sys.executable).parent / "orbital_manipulation"
DURATION = 10.0
ARM_RATE = 50.0
RATE = 250.0
CONTRACT = {
    "/touch/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/touch/buttons": "sensor_msgs/msg/Joy",
    "/needle_arm/servo_cp": "geometry_msgs/msg/PoseStamped",
    "/needle_arm/measured_js": "sensor_msgs/msg/JointState",
    "/light_guide_arm/measured_js": "sensor_msgs/msg/JointState",
    "/needle_arm/servo_jp": "sensor_msgs/msg/JointState",
    "/light_guide_arm/servo_jp": "sensor_msgs/msg/JointState",
    "/needle_arm/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/light_guide_arm/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/eye/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/eye/markers": "visualization_msgs/msg/MarkerArray",
    "/controller/mode": "std_msgs/msg/String",
    "/controller/status": "std_msgs/msg/String",
    "/controller/margins": "std_msgs/msg/Float64MultiArray",
    "/robot_description": "std_msgs/msg/String",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",     # every node's typed status
}
CLUTCH = [0.5, 4.5, 6.0, 1.0e9]        # released in [4.5, 6.0) s of the pattern clock


def write_config(path: Path, extra: dict) -> Path:
    # the arms publish their joint states after every set-point (lockstep); their own timer only
    # adds messages every node must take: 50 Hz keeps the 2-core machine's CPU for the loop
    arm = {"ros__parameters": {"rate_hz": ARM_RATE}}
    data = {"/**": {"ros__parameters": {"controller": {"rate_hz": RATE}}},
            "/needle_arm/arm_interface": arm, "/light_guide_arm/arm_interface": arm,
            "/**/touch_device": {"ros__parameters": {"rate_hz": 100.0}}}
    for key, section in extra.items():
        data.setdefault(key, {"ros__parameters": {}})["ros__parameters"].update(section["ros__parameters"])
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def ros():
    import rclpy

    rclpy.init()
    node = rclpy.create_node("graph_test_probe")
    yield rclpy, node
    node.destroy_node()
    rclpy.shutdown()


def wait_for_motion(rclpy, node, launch, distance, timeout):
    """Spin until /needle_arm/measured_cp has moved ``distance`` from its first sample."""
    from geometry_msgs.msg import PoseStamped

    from orbital_manipulation.ros.msgs import STREAM_SUB

    first, moved = [], [0.0]

    def cb(msg):
        p = np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
        if not first:
            first.append(p)
        moved[0] = max(moved[0], float(np.linalg.norm(p - first[0])))

    sub = node.create_subscription(PoseStamped, "/needle_arm/measured_cp", cb, STREAM_SUB)
    deadline = time.monotonic() + timeout
    try:
        while moved[0] < distance and time.monotonic() < deadline and launch.proc.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_subscription(sub)
    return moved[0]


def run(tmp, ros, name, mode, pattern, extra, switch_to=None, quiet=True):
    rclpy, node = ros
    cfg = write_config(tmp / f"{name}.yaml", extra)
    bag = tmp / name
    launch = LaunchProcess(["--mode", mode, "--pattern", pattern, "--config", str(cfg), "--bag", str(bag),
                     "--duration", str(DURATION)] + (["--quiet"] if quiet else []), cwd=tmp)
    info = {"bag": bag, "switch": None, "switch_error": None, "moved_before_switch": None}
    try:
        # failures here are recorded, and asserted by the tests that need them
        if not launch.connected.wait(90):
            info["switch_error"] = "graph never connected"
        elif switch_to is not None:
            from std_srvs.srv import SetBool

            # switch once the needle has moved 1 mm in the first mode (or after 6 s)
            info["moved_before_switch"] = wait_for_motion(rclpy, node, launch, 0.001, 6.0)
            client = node.create_client(SetBool, "/controller/set_orbital")
            if not client.wait_for_service(timeout_sec=20.0):
                info["switch_error"] = "no /controller/set_orbital service"
            else:
                future = client.call_async(SetBool.Request(data=switch_to == "orbital"))
                rclpy.spin_until_future_complete(node, future, timeout_sec=20.0)
                if future.done():
                    info["switch"] = future.result()
                else:
                    info["switch_error"] = "set_orbital call did not complete"
            node.destroy_client(client)
    finally:
        info["rc"] = launch.finish(DURATION + 120)
    info["output"] = launch.output
    return info


@pytest.fixture(scope="module")
def orbital(tmp_path_factory, ros):
    tmp = tmp_path_factory.mktemp("graph_orbital")
    # not --quiet: the launcher's progress lines (the live monitor) run too
    return run(tmp, ros, "orbital", "orbital", "circle",
               {"/**/touch_device": {"ros__parameters": {"clutch_schedule": CLUTCH}}}, quiet=False)


@pytest.fixture(scope="module")
def fixed(tmp_path_factory, ros):
    tmp = tmp_path_factory.mktemp("graph_fixed")
    # a slower raster than the default (12 vs 20 mm/s of device motion): in fixed mode the step
    # check re-solves near the C_R tubes, and this 2-core machine then loops at ~50 Hz
    raster = {"width": 0.04, "height": 0.04, "spacing": 0.015, "speed": 0.012, "center_offset": [-0.02, 0.0, 0.0]}
    return run(tmp, ros, "fixed", "fixed", "raster",
               {"/**/touch_device": {"ros__parameters": {"raster": raster}}}, switch_to="orbital")


def read(bag, topics):
    """{topic: [(time ns, msg)]} for ``topics``, sorted by time: the header stamp where the
    message has one (when it was measured or sent; the recorder's receive time lags under
    load), else the bag's receive time."""
    from rosbags.highlevel import AnyReader

    out = {t: [] for t in topics}
    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        for conn, t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            header = getattr(msg, "header", None)
            out[conn.topic].append((stamp(msg) if header is not None else t, msg))
    for rows in out.values():
        rows.sort(key=lambda r: r[0])
    return out


def xyz(msg):
    p = msg.pose.position
    return np.array([p.x, p.y, p.z])


def stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


# ------------------------------------------------------------------ both runs
@pytest.mark.parametrize("run_name", ["orbital", "fixed"])
def test_launch_succeeds_and_summarises_the_bag(run_name, request):
    info = request.getfixturevalue(run_name)
    assert info["rc"] == 0, info["output"]
    out = info["output"]
    assert "summary (from the recorded bag)" in out and "no margin crossed" in out, out
    assert "control rate" in out and "eye rotation" in out and "tracking error" in out, out
    if run_name == "orbital":   # the live monitor's progress lines, with the live tip error
        assert re.search(r"^t +\d+\.\d/\d+ s  control +\d+ Hz  tip error +\d+\.\d\d mm", out, re.M), out
    summary = json.loads((info["bag"] / "summary.json").read_text())
    assert summary["exit_code"] == 0 and not summary["violations"]


@pytest.mark.parametrize("run_name", ["orbital", "fixed"])
def test_bag_holds_every_contracted_topic_with_the_standard_types(run_name, request):
    from rosbags.highlevel import AnyReader

    bag = request.getfixturevalue(run_name)["bag"]
    assert (bag / "metadata.yaml").is_file() and (bag / "params.yaml").is_file()
    with AnyReader([bag]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
    for topic, msgtype in CONTRACT.items():
        assert types.get(topic) == msgtype, f"{topic}: {types.get(topic)} (want {msgtype})"
        assert counts[topic] > 0, f"{topic}: no messages"


@pytest.mark.parametrize("run_name", ["orbital", "fixed"])
def test_replayed_joint_states_satisfy_every_constraint(run_name, request):
    from orbital_manipulation.bags.samples import check_bag, read_joint_samples

    samples = read_joint_samples(request.getfixturevalue(run_name)["bag"])
    report = check_bag(None, samples=samples)
    # the replay is over the coordinated steps the arms made
    counts = {"executed_steps": samples.executed_steps, "planned_steps": samples.planned_steps}
    assert report.samples > 20 * DURATION, (report.samples, counts)   # a loaded 2-core VM loops at > 20 Hz
    assert report.ok, report.summary()


@pytest.mark.parametrize("run_name", ["orbital", "fixed"])
def test_needle_follows_the_scripted_device(run_name, request):
    bag = request.getfixturevalue(run_name)["bag"]
    m = read(bag, ["/touch/measured_cp", "/touch/buttons", "/needle_arm/servo_cp", "/needle_arm/measured_cp"])
    tip = np.array([xyz(msg) for _, msg in m["/needle_arm/measured_cp"]])
    t_tip = np.array([t for t, _ in m["/needle_arm/measured_cp"]])
    target = np.array([xyz(msg) for _, msg in m["/needle_arm/servo_cp"]])
    t_target = np.array([t for t, _ in m["/needle_arm/servo_cp"]])
    dev = np.array([xyz(msg) for _, msg in m["/touch/measured_cp"]])
    t_dev = np.array([t for t, _ in m["/touch/measured_cp"]])
    # the device moved in its x-y plane; the needle moved with it, 10 times smaller, horizontally.
    # Lower bound: below. Upper bound, per engaged stretch of the clutch (a release
    # re-anchors the target where the needle stopped, so over a whole clutched run the needle's
    # path is shifted arcs, whose extent may exceed a tenth of the device's): within a stretch,
    # the needle moves at most a tenth of the device's motion in that stretch.
    early = dev[t_dev <= t_tip[-1] - 1_000_000_000]
    followed = early.max(axis=0) - early.min(axis=0)
    assert followed[0] > 0.01 and followed[1] > 0.01, followed   # the device moved in both axes
    # the bridge turned that into a needle target moving in both axes (at a tenth of the device's
    # motion, re-anchored at each clutch release: over a clutched run its path is shifted arcs,
    # whose extent may be less than a tenth of the device's whole-run extent), and the needle
    # covered that target's extent up to 1 s before the end (it lags by the filter, the speed
    # limit and the loop)
    lead = target[t_target <= t_tip[-1] - 1_000_000_000]
    target_extent = lead.max(axis=0) - lead.min(axis=0)
    tip_extent = tip.max(axis=0) - tip.min(axis=0)
    for k in (0, 1):
        assert target_extent[k] >= 0.02 * followed[k], (target_extent, followed)
        assert tip_extent[k] >= 0.8 * target_extent[k], (tip_extent, target_extent)
    buttons = [(t, bool(msg.buttons[0])) for t, msg in m["/touch/buttons"]]
    # the bag holds the pattern from its start (the device's clock waits for the recorder): the
    # clutch released, then engaged at CLUTCH[0]
    assert buttons and not buttons[0][1], "the bag misses the device's first samples: " + str(buttons[:3])
    edges = [t for (t, b), (_, prev) in zip(buttons[1:], buttons[:-1]) if b != prev]
    bounds = [t_dev[0]] + edges + [max(t_dev[-1], t_tip[-1]) + 1]
    stretches = 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        engaged = [on for t, on in buttons if a <= t < b]
        in_dev, in_tip = (t_dev >= a) & (t_dev < b), (t_tip >= a) & (t_tip < b)
        if not engaged or not engaged[0] or in_dev.sum() < 2 or in_tip.sum() < 2:
            continue
        stretches += 1
        dev_ext = dev[in_dev].max(axis=0) - dev[in_dev].min(axis=0)
        tip_ext = tip[in_tip].max(axis=0) - tip[in_tip].min(axis=0)
        for k in (0, 1):
            assert tip_ext[k] <= 1.1 * 0.1 * dev_ext[k] + 1e-4, (a, b, tip_ext, dev_ext)
    assert stretches >= 1
    # the needle tracks the bridge's target (latest target sent before each tip sample)
    k = np.searchsorted(t_target, t_tip, side="right") - 1
    ok = k >= 0
    err = np.linalg.norm(tip[ok] - target[k[ok]], axis=1)
    assert np.median(err) < 2e-4, f"median tracking error {np.median(err) * 1e3:.3f} mm"


# ------------------------------------------------------------------ orbital run: clutch
def test_released_clutch_stops_the_needle_and_reengaging_does_not_jump(orbital):
    m = read(orbital["bag"], ["/touch/buttons", "/touch/measured_cp", "/needle_arm/servo_cp",
                              "/needle_arm/measured_cp"])
    buttons = [(t, bool(msg.buttons[0])) for t, msg in m["/touch/buttons"]]
    changes = [(t, b) for (t, b), (_, prev) in zip(buttons[1:], buttons[:-1]) if b != prev]
    releases = [t for t, b in changes if not b]
    engages = [t for t, b in changes if b]
    assert releases, "the clutch was never released"
    t_rel = releases[0]
    t_eng = next((t for t in engages if t > t_rel), None)
    assert t_eng is not None, "the clutch was not engaged again after the release"
    tip = [(t, xyz(msg)) for t, msg in m["/needle_arm/measured_cp"]]
    target = [(t, xyz(msg)) for t, msg in m["/needle_arm/servo_cp"]]
    dev = np.array([xyz(msg) for t, msg in m["/touch/measured_cp"] if t_rel <= t < t_eng])
    # the device kept moving while released ...
    assert np.linalg.norm(dev.max(axis=0) - dev.min(axis=0)) > 0.02
    # ... the needle did not: the bridge holds the tip measured at the release instant, so the
    # needle only settles back by its lag (a few 10 um at 1 kHz, up to ~0.1 mm when the graph is
    # starved of CPU), then stands still for the second half of the release at the latest.
    # Following the device it would move ~3 mm.
    settle = np.array([p for t, p in tip if t_rel <= t < t_eng])
    held = np.array([p for t, p in tip if t_rel + (t_eng - t_rel) // 2 <= t < t_eng])
    assert len(held) > 10
    assert np.linalg.norm(settle - settle[0], axis=1).max() < 5e-4
    excursion = np.linalg.norm(held - held[0], axis=1).max()
    assert excursion < 2e-5, f"needle moved {excursion * 1e3:.3f} mm with the clutch released"
    # no jump on engage: the commands start where the needle is (the bridge anchors at its
    # measured tip; a hold command may still be in flight, off by the tracking error before the
    # engage) and move away no faster than the speed limit (10 mm/s) plus 0.2 mm (two device
    # samples); the tip makes no step either. Without the anchor they would jump by the
    # device's motion while released (~3 mm).
    before = [p for t, p in target if t < t_eng]
    after = [(t, p) for t, p in target if t_eng <= t <= t_eng + 300_000_000]
    assert before and len(after) > 5
    tip_at_engage = [p for t, p in tip if t <= t_eng][-1]
    offset = np.linalg.norm(before[-1] - tip_at_engage)
    for t, p in after:
        allowed = 0.01 * (t - t_eng) * 1e-9 + offset + 2e-4
        d = np.linalg.norm(p - tip_at_engage)
        assert d <= allowed, f"command {d * 1e3:.3f} mm from the needle {1e-6 * (t - t_eng):.0f} ms after the engage"
    window = np.array([p for t, p in tip if t_eng - 100_000_000 <= t <= t_eng + 500_000_000])
    tip_steps = np.linalg.norm(np.diff(window, axis=0), axis=1)
    assert tip_steps.max() < 3e-4, f"needle tip stepped {tip_steps.max() * 1e3:.3f} mm around the engage"
    # and afterwards the needle moves again with the device
    later = np.array([p for t, p in tip if t > t_eng + 500_000_000])
    assert np.linalg.norm(later.max(axis=0) - later.min(axis=0)) > 1e-3


# ------------------------------------------------------------------ fixed run: mode switch
def test_mode_switch_at_run_time_is_visible_in_the_bag(fixed):
    assert fixed["switch_error"] is None, fixed["switch_error"]
    assert fixed["switch"] is not None and fixed["switch"].success, fixed["switch"]
    m = read(fixed["bag"], ["/controller/mode", "/controller/status", "/eye/measured_cp"])
    modes = [msg.data for _, msg in m["/controller/mode"]]
    assert modes[0] == "fixed" and "orbital" in modes, modes
    t_switch = next(t for t, msg in m["/controller/mode"] if msg.data == "orbital")
    status_modes = [(t, json.loads(msg.data)["mode"]) for t, msg in m["/controller/status"]]
    assert any(md == "fixed" for t, md in status_modes if t < t_switch)
    assert any(md == "orbital" for t, md in status_modes if t > t_switch)
    # once the status says orbital it stays so (the order of the status stream, not the
    # recorder's receive stamps: it may take in a backlog of one topic after another's message)
    first = next(k for k, (t, md) in enumerate(status_modes) if md == "orbital")
    assert all(md == "orbital" for t, md in status_modes[first:]), [md for t, md in status_modes[first:]]


# ------------------------------------------------------------------ bad parameters
@pytest.fixture(scope="module")
def bad_params(tmp_path_factory):
    from orbital_manipulation.core.config import merge_files

    tmp = tmp_path_factory.mktemp("bad_params")
    user = tmp / "user.yaml"
    user.write_text(yaml.safe_dump({
        "/**/haptic_bridge": {"ros__parameters": {"max_speed": -0.5}},
        "/**/touch_device": {"ros__parameters": {"circle": {"radius": 0.03, "period": 0.0}}},
    }))
    full = tmp / "full.yaml"
    full.write_text(yaml.safe_dump(merge_files(user)))
    return user, full


@pytest.mark.parametrize("node, key", [("haptic_bridge", "max_speed"), ("touch_device", "circle.period")])
def test_node_alone_with_a_bad_parameter_file_exits_naming_the_parameter(node, key, bad_params):
    exe = Path(sys.executable).parent / node
    proc = subprocess.run([str(exe), "--ros-args", "--params-file", str(bad_params[1])],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert f"parameter '{key}'" in proc.stdout + proc.stderr, proc.stdout + proc.stderr


def test_launcher_refuses_a_bad_config_before_starting_anything(bad_params, tmp_path):
    proc = subprocess.run([str(EXE), "launch", "--config", str(bad_params[0]), "--bag", str(tmp_path / "b"),
                           "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "parameter 'max_speed'" in proc.stderr and "haptic_bridge" in proc.stderr, proc.stderr
    assert not (tmp_path / "b").exists()


def test_the_haptic_bridge_gets_its_force_inputs_in_the_default_layout(orbital):
    """The default (composed) layout hosts the haptic bridge in the control host, which feeds it
    the measured tip, the controller status and the margins in-process instead of topics: its
    /diagnostics say the force is computed from live inputs while the device is engaged (a
    missing feed reads "no needle tip" / "no controller status" for good; a "... stale" moment
    is what a loaded machine may show, and is not counted)."""
    m = read(orbital["bag"], ["/diagnostics"])
    reasons = [kv.value for _, msg in m["/diagnostics"] for st in msg.status if "haptic_bridge" in st.name
               for kv in st.values if kv.key == "force"]
    assert reasons, "no haptic_bridge diagnostics in the bag"
    assert "live" in reasons, sorted(set(reasons))
    assert not any(r.startswith(("no needle tip", "no controller")) for r in reasons[len(reasons) // 2:]), \
        sorted(set(reasons))
