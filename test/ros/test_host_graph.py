"""The composed layout as real processes: the control host (ros/control_host.py) with
the recorder, the eye model, the haptic bridge and the scripted device. Each peer killed
(SIGKILL) must leave the loop running (its cycle count in /controller/status keeps growing and it
keeps tracking); the host killed leaves the recorder with a complete bag that passes the safety
replay over the host's full-rate record. (The sim backends' command timeout is inside the host,
so they die with it: a real arm's driver needs its own watchdog, docs/reference/control_host.md.)

No timing is asserted: only that the loop goes on and what is reported.
"""

from __future__ import annotations

import json
import signal

import pytest
from node_helpers import NodeProcess, write_params
from std_msgs.msg import String
from test_host_faults import base, drive_until, logs, make_probe, status, tracking  # noqa: F401 (fixtures)


def process(name, logs, base, extra=None, label=None):
    files = [write_params(logs / f"{label or name}.yaml", extra)] if extra else []
    return NodeProcess(name, logs, *files, label=label, base=base)


@pytest.fixture(scope="module")
def graph(logs, base):
    rec = {"/**/recorder": {"bag_path": str(logs / "bag_host"), "topics": [], "config_path": str(base)}}
    nodes = {"recorder": process("recorder", logs, base, rec),
             "control_host": process("control_host", logs, base),
             "eye_model": process("eye_model", logs, base),
             "haptic_bridge": process("haptic_bridge", logs, base),
             "touch_device": process("touch_device", logs, base)}
    yield nodes
    for n in nodes.values():
        if n.proc.poll() is None:
            n.stop()


@pytest.fixture(scope="module")
def gprobe(graph):
    p = make_probe("host_graph_probe")
    p.driver = lambda: None           # the scripted device drives the needle here
    p.record(String, "/recorder/status")
    yield p
    p.close()


def cycles(probe):
    return status(probe).get("cycles", 0)


@pytest.mark.parametrize("victim", ["eye_model", "haptic_bridge", "touch_device"])
def test_a_dying_peer_does_not_stop_the_loop(graph, gprobe, victim):
    drive_until(gprobe, lambda: tracking(gprobe), 90, "the composed graph tracking")
    graph[victim].proc.send_signal(signal.SIGKILL)
    graph[victim].proc.wait(10)
    c0 = cycles(gprobe)
    drive_until(gprobe, lambda: cycles(gprobe) > c0 + 200, 30, f"the loop cycling after {victim} died")
    assert graph["control_host"].proc.poll() is None, graph["control_host"].output()
    assert status(gprobe).get("ok") is True, status(gprobe)     # holding the last target, not faulted


def test_the_recorder_dying_does_not_stop_the_loop(graph, gprobe, logs, base):
    drive_until(gprobe, lambda: tracking(gprobe), 90, "the composed graph tracking")
    graph["recorder"].proc.send_signal(signal.SIGKILL)
    graph["recorder"].proc.wait(10)
    c0 = cycles(gprobe)
    drive_until(gprobe, lambda: cycles(gprobe) > c0 + 200, 30, "the loop cycling after the recorder died")
    assert graph["control_host"].proc.poll() is None
    assert status(gprobe).get("publish_dropped", 0) == 0


def test_the_host_killed_leaves_a_complete_bag_that_passes_the_safety_replay(graph, gprobe, logs, base):
    from orbital_manipulation.bags.samples import check_bag, read_joint_samples

    rec = process("recorder", logs, base, {"/**/recorder": {"bag_path": str(logs / "bag_kill"), "topics": [],
                                                              "config_path": str(base)}}, label="recorder_kill")
    def recorded():
        for m in gprobe.msgs["/recorder/status"]:
            st = json.loads(m.data)
            # batches of record_batch cycles on both full-rate streams, and the registration the
            # replay needs: discovery of the host's publishers completes one by one
            counts = st.get("topics", {}) if st.get("bag") == str(logs / "bag_kill") else {}
            if (counts.get("/controller/servo_jp", 0) > 20 and counts.get("/controller/measured_js", 0) > 20
                    and counts.get("/controller/registration", 0) >= 1):
                return True
        return False

    try:
        drive_until(gprobe, recorded, 90, "the new recorder taking in the full-rate record")
    except AssertionError:
        last = [json.loads(m.data) for m in gprobe.msgs["/recorder/status"]][-2:]
        raise AssertionError(f"the new recorder did not take in both full-rate streams and the registration; "
                             f"the last recorder statuses: {last}") from None
    graph["control_host"].proc.send_signal(signal.SIGKILL)
    graph["control_host"].proc.wait(10)
    assert rec.stop(signal.SIGINT) == 0, rec.output()
    bag = logs / "bag_kill"
    assert (bag / "metadata.yaml").is_file()
    samples = read_joint_samples(bag)
    report = check_bag(bag, start_q=None, samples=samples)
    assert samples.executed_steps > 100, (samples.executed_steps, samples.planned_steps)
    assert report.ok, report.summary()
