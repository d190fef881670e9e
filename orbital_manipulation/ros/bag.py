"""rosbag2 bags without rosbag2 (ROS-free): the contracted topics, a writer, reading back.

The recorder node subscribes with ``raw=True`` (CDR bytes exactly as rosbag2 stores them) and
hands them to ``BagWriter``, a thin wrapper of ``rosbags.rosbag2.Writer(path, version=9,
storage_plugin=StoragePlugin.MCAP)`` with message definitions from the ROS 2 Jazzy typestore:
the result (metadata.yaml + one .mcap) is a rosbag2 Jazzy bag that ``ros2 bag info/play``,
Foxglove and ``rosbags.highlevel.AnyReader`` read. The parameter file used for the run is
stored next to it as ``params.yaml``.

``read_bag(path)`` returns every message deserialised, per topic, for reports and tests.
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from orbital_manipulation.ros.interfaces import ARMS, CONTRACT_TOPICS, LATCHED_TOPICS  # noqa: F401  (re-exported)

PARAMS_NAME = "params.yaml"

_TYPESTORE = None


def typestore():
    """The ROS 2 Jazzy typestore (message definitions and CDR (de)serialisation)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def ros_type_name(msgtype: str) -> str:
    """``std_msgs/msg/String`` from ``std_msgs/msg/String`` or ``std_msgs/String``."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else msgtype


def default_bag_path(root: str | Path = "bags") -> Path:
    """``bags/om_<UTC date-time>`` (not created)."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S_%fZ")
    return Path(root) / f"om_{stamp}"


def offered_qos(latched: bool):
    """The offered QoS rosbag2 stores per topic (so ``ros2 bag play`` re-offers it)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    infinite = QosTime(sec=2147483647, nsec=4294967295)
    return [Qos(QosHistory.KEEP_LAST, 1 if latched else 10, QosReliability.RELIABLE,
                QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
                infinite, infinite, QosLiveliness.AUTOMATIC, infinite, False)]


class BagWriter:
    """A rosbag2 (version 9, MCAP) bag being written; ``write(topic, t_ns, cdr)``; ``close()``.

    ``path`` must not exist yet (rosbags never overwrites a bag). ``params_file`` (or
    ``params_text``) is stored as ``params.yaml`` inside the bag folder.
    """

    def __init__(self, path: str | Path, params_file: str | Path | None = None, params_text: str | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {}
        self.counts: dict[str, int] = {}
        self.closed = False
        if params_file:
            shutil.copyfile(params_file, self.path / PARAMS_NAME)
        elif params_text is not None:
            (self.path / PARAMS_NAME).write_text(params_text)

    def add_topic(self, topic: str, msgtype: str, latched: bool = False) -> None:
        if topic in self._connections:
            return
        msgtype = ros_type_name(msgtype)
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=offered_qos(latched))
        self.counts[topic] = 0

    def __contains__(self, topic) -> bool:
        return topic in self._connections

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        if self.closed:
            return
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Flush the last chunk and write metadata.yaml (idempotent)."""
        if not self.closed:
            self.closed = True
            self._writer.close()


# ------------------------------------------------------------------ reading back
@dataclass
class TopicData:
    msgtype: str
    times: list = field(default_factory=list)        # bag (receive) time, ns
    messages: list = field(default_factory=list)     # deserialised rosbags message objects


def read_bag(path: str | Path, topics=None) -> dict[str, TopicData]:
    """Every message of the bag (optionally only ``topics``), per topic, in time order."""
    from rosbags.highlevel import AnyReader

    out: dict[str, TopicData] = {}
    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for c in conns:
            out.setdefault(c.topic, TopicData(c.msgtype))
        for conn, t, raw in reader.messages(connections=conns):
            d = out[conn.topic]
            d.times.append(t)
            d.messages.append(reader.deserialize(raw, conn.msgtype))
    return out


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count) from the bag's metadata."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}


def json_messages(data: TopicData) -> list:
    """std_msgs/String JSON payloads decoded."""
    return [json.loads(m.data) for m in data.messages]


def read_params(path: str | Path) -> str | None:
    """The parameter file stored in the bag folder, or None."""
    p = Path(path) / PARAMS_NAME
    return p.read_text() if p.is_file() else None
