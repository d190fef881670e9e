"""The contract module (ros/interfaces.py) is the one source of the node list, the layouts and the
topics: what the recorder, the launcher, the ROS-free safety replay and setup.py use agrees with it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from orbital_manipulation.ros import interfaces as itf

REPO = Path(__file__).resolve().parent.parent


def test_the_recorder_records_the_contract_and_latches_its_latched_topics():
    from orbital_manipulation.ros import bag

    assert bag.CONTRACT_TOPICS is itf.CONTRACT_TOPICS and bag.LATCHED_TOPICS is itf.LATCHED_TOPICS
    assert set(itf.LATCHED_TOPICS) <= set(itf.CONTRACT_TOPICS)
    assert {itf.PACKED_JOINT_TOPIC, itf.PACKED_COMMAND_TOPIC} <= set(itf.CONTRACT_TOPICS)
    assert len({t.name for t in itf.TOPICS}) == len(itf.TOPICS)          # no topic twice


def test_the_safety_replay_reads_the_topics_the_host_publishes():
    # the bag layer's joint samples (what the safety replay checks) come from contract topics,
    # the host's full-rate record among them
    from orbital_manipulation.ros import bag

    assert {itf.PACKED_JOINT_TOPIC, itf.PACKED_COMMAND_TOPIC} <= set(bag.SAMPLE_TOPICS)
    assert set(bag.SAMPLE_TOPICS) <= set(itf.CONTRACT_TOPICS)


@pytest.mark.parametrize("layout", itf.LAYOUTS)
def test_each_layout_runs_every_node_once_and_every_node_has_a_schema(layout):
    from orbital_manipulation.ros.node_config import NODE_SCHEMAS

    procs = itf.layout_nodes(layout)
    assert procs[0][0].name == "recorder"                               # records from the start
    nodes = [(n.namespace, n.name) for p, hosted in procs for n in (p, *hosted)]
    assert len(nodes) == len(set(nodes))
    names = {n for _, n in nodes}
    assert {"vfi_controller", "arm_interface", "eye_model", "haptic_bridge", "touch_device"} <= names
    assert [ns for ns, n in nodes if n == "arm_interface"] == [f"/{a}" for a in itf.ARMS]
    assert all(n in NODE_SCHEMAS for n in names)
    hosts = [p for p, hosted in procs if hosted]
    assert (len(hosts) == 1 and hosts[0].executable == itf.HOST) if layout == "composed" else not hosts
    with pytest.raises(ValueError, match="unknown layout"):
        itf.layout_nodes("sideways")


def test_setup_installs_every_executable_of_the_contract():
    text = (REPO / "setup.py").read_text()
    assert 'run_path' in text and '"interfaces.py"' in text                 # the list is read from the contract
    launcher = (REPO / "orbital_manipulation" / "ros" / "launcher.py").read_text()
    assert not re.search(r'NodeSpec\("eye_model"', launcher)               # no second node list there
    assert set(itf.EXECUTABLES) == set(itf.NODES) | {itf.HOST}
