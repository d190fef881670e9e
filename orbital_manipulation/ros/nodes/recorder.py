"""recorder: the graph's topics into a rosbag2 bag (metadata.yaml + MCAP), without rosbag2.

    ros2 run orbital_manipulation recorder --ros-args --params-file config/default.yaml \
        -p bag_path:=bags/run1 -p config_path:=/path/to/merged.yaml

Subscribes with ``raw=True`` to every topic of ``topics`` ([] = every contracted topic,
``interfaces.CONTRACT_TOPICS``) from the start: the CDR bytes go into the bag unchanged, stamped
with the receive time (as rosbag2 does). Known topics get their type from the contract; any
other listed topic is subscribed as soon as a publisher shows its type. Latched topics
(``interfaces.LATCHED_TOPICS``: /robot_description, /controller/margin_names, /controller/mode,
/<arm>/status) are subscribed transient local so the bag holds them even if published before
the recorder started. ``config_path`` (the merged parameter file the launcher gives every node)
is copied into the bag folder as ``params.yaml``; with "" the recorder stores its own
parameters. Publishes ``recorder/status`` (std_msgs/String, latched, every second): JSON
{"bag", "messages", "topics": {topic: messages written}}. SIGINT/SIGTERM: the messages still
queued are taken (until 0.1 s without one, at most 2 s), then the bag is closed (last chunk +
metadata.yaml). Refuses a ``bag_path`` that exists (rosbags never overwrites).
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import yaml
from std_msgs.msg import String

from orbital_manipulation.bags.io import BagWriter, bag_bytes, default_bag_path, ros_type_name
from orbital_manipulation.core.spec import ConfigError
from orbital_manipulation.ros.diagnostics import Diagnostics
from orbital_manipulation.ros.interfaces import CONTRACT_TOPICS, LATCHED_TOPICS, relative
from orbital_manipulation.ros.msgs import LATCHED, RECORD
from orbital_manipulation.ros.node import OMNode
from orbital_manipulation.ros.runner import main_for


def message_class(msgtype: str):
    """rclpy message class of ``pkg/msg/Name``."""
    pkg, _, name = ros_type_name(msgtype).split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


class Recorder(OMNode):
    def __init__(self):
        super().__init__("recorder")
        p = self.params
        self.topics = list(p["topics"]) or list(CONTRACT_TOPICS)
        for t in self.topics:
            if not t.startswith("/"):
                raise ConfigError("topics", f"topic names must be absolute, got {t!r}")
        path = Path(p["bag_path"]) if p["bag_path"] else default_bag_path()
        if path.exists():
            raise ConfigError("bag_path", f"{path} exists already (a bag is never overwritten)")
        config = p["config_path"]
        if config and not Path(config).is_file():
            raise ConfigError("config_path", f"no such file: {config}")
        own = None if config else yaml.safe_dump(
            {"/**": {"ros__parameters": {k: v for k, v in p.items() if k in ("cell", "controller")}},
             "/**/recorder": {"ros__parameters": {k: v for k, v in p.items() if k not in ("cell", "controller")}}},
            sort_keys=False)
        self.bag = BagWriter(path, params_file=config or None, params_text=own)
        self.path = path
        self._subs = {}
        self._unknown = []
        for topic in self.topics:
            if topic in CONTRACT_TOPICS:
                self.subscribe(topic, CONTRACT_TOPICS[topic])
            else:
                self._unknown.append(topic)
        if self._unknown:
            self.create_timer(0.5, self.discover)
        self.pub_status = self.create_publisher(String, relative("/recorder/status"), LATCHED)
        self.create_timer(1.0, self.publish_status)
        self.diagnostics = Diagnostics(self, hardware_id="rosbag2 recorder")
        self.diagnostics.update(Diagnostics.OK, "recording", lambda: {
            "bag": str(self.path), "bag size (MB)": bag_bytes(self.path) / 1e6,
            "messages": sum(self.bag.counts.values()),
            "topics without messages": len([t for t, n in self.bag.counts.items() if n == 0])})
        self.get_logger().info(f"recording {len(self.topics)} topics into {path}")

    def publish_status(self) -> None:
        """recorder/status (latched JSON, every second): the bag path and the messages written per
        topic so far, so a user (or a test) sees that the streams arrive before relying on the bag."""
        self.pub_status.publish(String(data=json.dumps(
            {"bag": str(self.path), "messages": sum(self.bag.counts.values()), "topics": dict(self.bag.counts)})))

    def subscribe(self, topic: str, msgtype: str) -> None:
        latched = topic in LATCHED_TOPICS
        self.bag.add_topic(topic, msgtype, latched=latched)
        clock = self.get_clock()
        write = self.bag.write

        def callback(data, topic=topic):
            write(topic, clock.now().nanoseconds, data)

        self._subs[topic] = self.create_subscription(message_class(msgtype), topic, callback,
                                                     LATCHED if latched else RECORD, raw=True)

    def discover(self) -> None:
        if not self._unknown:
            return
        known = dict(self.get_topic_names_and_types())
        for topic in list(self._unknown):
            types = known.get(topic)
            if types:
                self.subscribe(topic, types[0])
                self._unknown.remove(topic)
                self.get_logger().info(f"recording {topic} ({types[0]})")

    def drain(self, executor, quiet: float = 0.1, limit: float = 2.0) -> None:
        """On shutdown: take the messages still queued (until none came for ``quiet`` s)."""
        import time

        end = time.monotonic() + limit
        last, still = -1, time.monotonic()
        while time.monotonic() < end:
            total = sum(self.bag.counts.values())
            if total != last:
                last, still = total, time.monotonic()
            elif time.monotonic() - still > quiet:
                break
            executor.spin_once(timeout_sec=0.02)

    def cleanup(self) -> None:
        if self.bag.closed:
            return
        self.bag.close()      # first: nothing below may keep the bag open
        total = sum(self.bag.counts.values())
        empty = [t for t, n in self.bag.counts.items() if n == 0]
        self.get_logger().info(f"bag closed: {self.path} ({total} messages"
                               + (f"; no messages on {empty}" if empty else "") + ")")


main = main_for(Recorder, "recorder")
