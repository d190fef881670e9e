"""Bags: the ROS-free writer/reader, and the recorder node (a real process) on SIGINT and SIGTERM."""

import signal

import numpy as np
import pytest
from node_helpers import DEFAULT, NodeProcess, Probe, write_params
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import WriterError

from orbital_manipulation.bags.io import BagWriter, bag_topics, read_bag, read_params, typestore
from orbital_manipulation.ros.interfaces import CONTRACT_TOPICS, LATCHED_TOPICS


def test_writer_round_trip_with_anyreader(tmp_path):
    ts = typestore()
    Float64 = ts.types["std_msgs/msg/Float64"]
    String = ts.types["std_msgs/msg/String"]
    bag = BagWriter(tmp_path / "bag", params_file=DEFAULT)
    bag.add_topic("/eye/angle", "std_msgs/msg/Float64")
    bag.add_topic("/robot_description", "std_msgs/String", latched=True)
    for k in range(5):
        bag.write("/eye/angle", 1000 + k, ts.serialize_cdr(Float64(data=0.1 * k), "std_msgs/msg/Float64"))
    bag.write("/robot_description", 999, ts.serialize_cdr(String(data="<robot/>"), "std_msgs/msg/String"))
    bag.close()
    bag.close()   # idempotent
    assert (tmp_path / "bag" / "metadata.yaml").is_file()
    assert list((tmp_path / "bag").glob("*.mcap"))
    with AnyReader([tmp_path / "bag"]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            "/eye/angle": "std_msgs/msg/Float64", "/robot_description": "std_msgs/msg/String"}
    data = read_bag(tmp_path / "bag")
    assert [m.data for m in data["/eye/angle"].messages] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert data["/eye/angle"].times == [1000, 1001, 1002, 1003, 1004]
    assert data["/robot_description"].messages[0].data == "<robot/>"
    assert read_params(tmp_path / "bag") == DEFAULT.read_text()
    with pytest.raises(WriterError):
        BagWriter(tmp_path / "bag")   # never overwrites


def test_contract_topic_types_exist_in_the_jazzy_typestore():
    ts = typestore()
    for topic, msgtype in CONTRACT_TOPICS.items():
        assert msgtype in ts.types, (topic, msgtype)
    assert set(LATCHED_TOPICS) <= set(CONTRACT_TOPICS)


@pytest.fixture(scope="module")
def probe():
    p = Probe("bag_probe")
    yield p
    p.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_recorder_writes_a_readable_bag_and_closes_it_on_signal(tmp_path, probe, sig):
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from orbital_manipulation.ros.msgs import LATCHED, RECORD, joint_state_msg, pose_msg

    # a latched description published before the recorder exists must still land in the bag
    desc = probe.node.create_publisher(String, "/robot_description", LATCHED)
    desc.publish(String(data="<robot name='test'/>"))
    js = probe.node.create_publisher(JointState, "/needle_arm/measured_js", RECORD)
    cp = probe.node.create_publisher(PoseStamped, "/needle_arm/servo_cp", RECORD)

    bag = tmp_path / "run"
    config = write_params(tmp_path / "merged.yaml", {"/**/recorder": {"note": "the launcher's merged file"}})
    extra = write_params(tmp_path / "rec.yaml", {"/**/recorder": {
        "bag_path": str(bag), "config_path": str(config),
        "topics": ["/robot_description", "/needle_arm/measured_js", "/needle_arm/servo_cp", "/test/extra"]}})
    extra_pub = probe.node.create_publisher(String, "/test/extra", RECORD)  # type found by discovery
    rec = NodeProcess("recorder", tmp_path, extra, label=f"recorder_{sig.name}")
    probe.spin_until(lambda: js.get_subscription_count() > 0 and cp.get_subscription_count() > 0
                     and extra_pub.get_subscription_count() > 0, 40, "the recorder subscribed")
    n = 50
    for k in range(n):
        js.publish(joint_state_msg([f"needle_arm_joint{i + 1}" for i in range(6)], np.full(6, 0.01 * k)))
        cp.publish(pose_msg([0.0, 0.0, 0.3 + 1e-4 * k]))
        extra_pub.publish(String(data=f"m{k}"))
    for pub in (js, cp, extra_pub):
        assert pub.wait_for_all_acked(timeout=__import__("rclpy").duration.Duration(seconds=20))
    assert rec.stop(sig) == 0, rec.output()

    assert (bag / "metadata.yaml").is_file(), rec.output()
    topics = bag_topics(bag)
    assert topics["/needle_arm/measured_js"] == ("sensor_msgs/msg/JointState", n)
    assert topics["/needle_arm/servo_cp"] == ("geometry_msgs/msg/PoseStamped", n)
    assert topics["/robot_description"] == ("std_msgs/msg/String", 1)
    assert topics["/test/extra"] == ("std_msgs/msg/String", n)
    data = read_bag(bag)
    q = np.array([m.position for m in data["/needle_arm/measured_js"].messages])
    np.testing.assert_allclose(q[:, 0], 0.01 * np.arange(n))
    assert data["/needle_arm/measured_js"].messages[0].name[0] == "needle_arm_joint1"
    assert data["/robot_description"].messages[0].data == "<robot name='test'/>"
    assert [m.data for m in data["/test/extra"].messages] == [f"m{k}" for k in range(n)]
    assert read_params(bag) == config.read_text()
    assert "bag closed" in rec.output()
    for pub in (desc, js, cp, extra_pub):
        probe.node.destroy_publisher(pub)


def test_recorder_refuses_an_existing_bag(tmp_path):
    (tmp_path / "exists").mkdir()
    extra = write_params(tmp_path / "rec.yaml", {"/**/recorder": {"bag_path": str(tmp_path / "exists")}})
    rec = NodeProcess("recorder", tmp_path, extra, label="recorder_exists")
    assert rec.wait(60) == 2
    out = rec.output()
    assert "parameter 'bag_path'" in out and "exists already" in out and "Traceback" not in out, out
