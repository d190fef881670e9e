"""The contract module (ros/interfaces.py) is the one source of the node list, the layouts and the
topics: what the recorder, the launcher, the ROS-free safety replay and setup.py use agrees with it."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from orbital_manipulation.ros import interfaces as itf

REPO = Path(__file__).resolve().parents[2]


def test_the_recorder_records_the_contract_and_latches_its_latched_topics():
    from orbital_manipulation.bags import topics

    assert topics.PACKED_JOINT_TOPIC is itf.PACKED_JOINT_TOPIC and topics.ARMS is itf.ARMS
    assert set(itf.LATCHED_TOPICS) <= set(itf.CONTRACT_TOPICS)
    assert {itf.PACKED_JOINT_TOPIC, itf.PACKED_COMMAND_TOPIC} <= set(itf.CONTRACT_TOPICS)
    assert len({t.name for t in itf.TOPICS}) == len(itf.TOPICS)          # no topic twice


def test_the_safety_replay_reads_the_topics_the_host_publishes():
    # the bag layer's joint samples (what the safety replay checks) come from contract topics,
    # the host's full-rate record among them
    from orbital_manipulation.bags import samples

    assert {itf.PACKED_JOINT_TOPIC, itf.PACKED_COMMAND_TOPIC} <= set(samples.SAMPLE_TOPICS)
    assert set(samples.SAMPLE_TOPICS) <= set(itf.CONTRACT_TOPICS)


@pytest.mark.parametrize("layout", itf.LAYOUTS)
def test_each_layout_runs_every_node_once_and_every_node_has_a_schema(layout):
    from orbital_manipulation.core.parameters import NODE_SCHEMAS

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
    launcher = (REPO / "orbital_manipulation" / "ros" / "launch" / "config.py").read_text()
    assert not re.search(r'NodeSpec\("eye_model"', launcher)               # no second node list there
    assert set(itf.EXECUTABLES) == set(itf.NODES) | {itf.HOST}


# ------------------------------------------------------------------ the names the nodes use
PACKAGE = REPO / "orbital_manipulation"
ENDPOINTS = {"create_publisher", "create_subscription", "create_service", "create_client"}
HELPERS = {"absolute", "relative", "arm_relative"}


def _calls(tree, names):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            if name in names:
                yield name, node


def _spellings(arg):
    """The names a helper's literal argument spells: a string, or an f-string whose
    placeholders (an arm: ``f"/{a}/servo_jp"``) are filled with every arm; None otherwise."""
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return [arg.value]
    if isinstance(arg, ast.JoinedStr):
        out = [""]
        for part in arg.values:
            fills = [part.value] if isinstance(part, ast.Constant) else list(itf.ARMS)
            out = [o + f for o in out for f in fills]
        return out
    return None


def _scan(source: str, where: str):
    """(endpoints naming a topic or service by a literal, [(helper, name spelled, where)])."""
    tree = ast.parse(source)
    inline, spelled = [], []
    for _, call in _calls(tree, ENDPOINTS):
        arg = call.args[1] if len(call.args) > 1 else next(
            (k.value for k in call.keywords if k.arg in ("topic", "srv_name")), None)
        assert arg is not None, f"{where}:{call.lineno}: no name argument"
        # a string with a letter in it is a name spelled inline, unless a helper checks it or it
        # is a key that looks a name up (a parameter: p["status_topic"])
        checked = {id(a) for _, h in _calls(arg, HELPERS) for a in ast.walk(h)}
        checked |= {id(a) for n in ast.walk(arg) if isinstance(n, ast.Subscript) for a in ast.walk(n.slice)}
        for node in ast.walk(arg):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in checked \
                    and any(ch.isalnum() for ch in node.value):
                inline.append(f"{where}:{call.lineno}: {node.value!r}")
    for helper, call in _calls(tree, HELPERS):
        names = _spellings(call.args[0]) if call.args else None
        for name in names or ():
            spelled.append((helper, name, f"{where}:{call.lineno}"))
    return inline, spelled


def _package_sources():
    """Every module of the package but the interface module itself (the helpers' own code)."""
    return {str(p.relative_to(REPO)): p.read_text() for p in sorted(PACKAGE.rglob("*.py"))
            if p != PACKAGE / "ros" / "interfaces.py"}


def test_every_name_a_node_publishes_subscribes_serves_or_calls_is_in_the_contract():
    """No node spells a topic or service inline: each ``create_publisher`` / ``create_subscription``
    / ``create_service`` / ``create_client`` of the package takes its name from the interface
    module (``absolute``, ``relative``, ``arm_relative``, a constant, or a parameter), and every
    name handed to those helpers is a topic or service of the contract. Read from the sources
    (``ast``): nothing is started."""
    inline, spelled = [], []
    for where, text in _package_sources().items():
        i, s = _scan(text, where)
        inline += i
        spelled += s
    assert not inline, "names spelled inline (take them from ros/interfaces.py):\n" + "\n".join(inline)
    assert len(spelled) > 40            # the scan sees the nodes (a broken scan would pass trivially)
    helpers = {"absolute": itf.absolute, "relative": itf.relative, "arm_relative": itf.arm_relative}
    bad = []
    for helper, name, where in spelled:
        try:
            helpers[helper](name)
        except ValueError as exc:
            bad.append(f"{where}: {helper}({name!r}): {exc}")
    assert not bad, "\n".join(bad)
    # no stale entry: every topic and service of the contract is used (published, subscribed,
    # served or called) somewhere, the host's two full-rate streams through their constants
    used = {f"/{a}/{name}" for h, name, _ in spelled if h == "arm_relative" for a in itf.ARMS}
    used |= {name for h, name, _ in spelled if h != "arm_relative"}
    assert itf.NAMES - used == {itf.PACKED_JOINT_TOPIC, itf.PACKED_COMMAND_TOPIC}
    host = (PACKAGE / "ros" / "control_host.py").read_text()
    assert "PACKED_JOINT_TOPIC" in host and "PACKED_COMMAND_TOPIC" in host


def test_the_viewers_default_topics_are_in_the_contract():
    """The viewer takes its topics from parameters (remappable); their defaults are contract names."""
    import yaml

    viewer = yaml.safe_load((REPO / "config" / "default.yaml").read_text())["/**/viewer"]["ros__parameters"]
    topics = {k: v for k, v in viewer.items() if k.endswith("_topic")}
    assert len(topics) == 6
    for key, name in topics.items():
        assert itf.relative("/" + name) == name, key


def test_the_scan_finds_a_name_spelled_inline_and_a_name_outside_the_contract():
    """The check above can fail: a literal name, a literal inside an expression and an unknown
    name handed to a helper are all found; names from helpers, constants and parameters are not."""
    source = '''
node.create_publisher(String, "controller/status", QOS)
node.create_subscription(String, "/" + "eye/angle", cb, QOS)
node.create_publisher(String, topic=f"{a}/servo_jp", qos_profile=QOS)
node.create_publisher(String, relative("/controller/nonsense"), QOS)
node.create_publisher(String, relative(f"/{a}/servo_jp"), QOS)
node.create_publisher(String, PACKED_COMMAND_TOPIC.lstrip("/"), QOS)
node.create_subscription(String, p["status_topic"], cb, QOS)
'''
    inline, spelled = _scan(source, "probe.py")
    assert [s.split(": ", 1)[1] for s in inline] == ["'controller/status'", "'eye/angle'", "'/servo_jp'"]
    assert ("relative", "/controller/nonsense", "probe.py:5") in spelled
    assert {n for h, n, _ in spelled if n.endswith("servo_jp")} == {f"/{a}/servo_jp" for a in itf.ARMS}
    with pytest.raises(ValueError, match="/controller/nonsense"):
        itf.relative("/controller/nonsense")
