"""rosbag2 bags without rosbag2 (ROS-free): a writer, reading back, the one time base.

The recorder node subscribes with ``raw=True`` (CDR bytes exactly as rosbag2 stores them) and
hands them to ``BagWriter``, a thin wrapper of ``rosbags.rosbag2.Writer(path, version=9,
storage_plugin=StoragePlugin.MCAP)`` with message definitions from the ROS 2 Jazzy typestore:
the result (metadata.yaml + one .mcap) is a rosbag2 Jazzy bag that ``ros2 bag info/play``,
Foxglove and ``rosbags.highlevel.AnyReader`` read. The parameter file used for the run is
stored next to it as ``params.yaml``.

The bag layer (``bags/``): every reader of a bag in the package goes through this module (the
report, the run summary, the safety replay, the bench), so there is one time base:

* ``read_bag(path, topics)``: every message deserialised, per topic (``TopicData``), with
  ``stamps``: the header stamp of each message (ns), or, for a message without a header, its
  receive time mapped onto the header-stamp clock (``REFERENCE_TOPIC``);
* ``time_origin(data)``: t = 0 of a bag (the first joint-state header stamp); ``seconds``;
* ``stamp_ns``/``header_ns``: the only builtin_interfaces/Time -> ns conversion;
* ``find_bag(path)``: a bag folder, or the newest bag in a folder of bags.

The joint samples and the safety replay of a graph bag are in ``bags/samples.py``.

It imports rosbags (never rclpy).
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from orbital_manipulation.bags.topics import JOINT_TOPICS, REFERENCE_TOPIC

PARAMS_NAME = "params.yaml"

_TYPESTORE = None


def typestore():
    """The ROS 2 Jazzy typestore (message definitions and CDR (de)serialisation)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def decode_cdr(data: bytes, msgtype: str):
    """A message's CDR bytes (a raw take or a bag record) -> the typestore's message object
    (fields named as in rclpy's: ``msg.header.stamp.sec``, ``msg.pose.position.x``)."""
    return typestore().deserialize_cdr(data, msgtype)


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


# ------------------------------------------------------------------ stamps: the one time base


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time (rclpy's or rosbags') -> integer nanoseconds. The only such
    conversion of the package: every series of a bag is put on this clock."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header_ns(msg) -> int | None:
    """The header stamp of ``msg`` in ns, or None (no header, or a zero stamp: never set)."""
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is None:
        return None
    ns = stamp_ns(st)
    return ns if ns > 0 else None


def joint_points(d: "TopicData | None") -> list:
    """Every joint sample of a topic as ``(stamp_ns, names, position, velocity)``: one per
    sensor_msgs/JointState, one per point of the control host's trajectory_msgs/JointTrajectory
    batches (its full-rate record: the header stamp plus each point's ``time_from_start``)."""
    out = []
    if d is None:
        return out
    for st, msg in zip(d.stamps, d.messages):
        points = getattr(msg, "points", None)
        if points is None:
            out.append((int(st), msg.name, msg.position, msg.velocity))
            continue
        t0 = stamp_ns(msg.header.stamp)
        for p in points:
            out.append((t0 + stamp_ns(p.time_from_start), msg.joint_names, p.positions, p.velocities))
    return out


def sample_stamps(d: "TopicData | None") -> np.ndarray:
    """The sorted stamps (ns) of every joint sample of a topic (``joint_points``)."""
    return np.sort(np.array([p[0] for p in joint_points(d)], dtype=np.int64))


@dataclass
class TopicData:
    """One topic of a bag: its messages in log order, with two clocks.

    ``times``: when the recorder received each message (the bag's log time, ns);
    ``stamps``: **the time base** (ns): the header stamp, or, for a message without one
    (std_msgs/String status, Float64MultiArray margins ...), its receive time mapped onto the
    header-stamp clock through ``REFERENCE_TOPIC`` (``read_bag`` fills it).
    """

    msgtype: str
    times: list = field(default_factory=list)        # bag (receive) time, ns
    messages: list = field(default_factory=list)     # deserialised rosbags message objects
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.messages)


def _receive_to_stamp(reference: TopicData | None):
    """A function receive time (ns) -> header-stamp clock (ns), from the reference topic: the
    offset stamp - receive interpolated over the run (constant beyond its ends); identity
    without a reference."""
    if reference is None or not len(reference):
        return lambda t: np.asarray(t, dtype=np.int64)
    recv = np.asarray(reference.times, dtype=np.int64)
    st = np.array([header_ns(m) or t for m, t in zip(reference.messages, reference.times)], dtype=np.int64)
    order = np.argsort(recv, kind="stable")
    recv, st = recv[order], np.maximum.accumulate(st[order])
    offset = (st - recv).astype(float)
    return lambda t: (np.asarray(t, dtype=np.int64)
                      + np.rint(np.interp(np.asarray(t, float), recv.astype(float), offset)).astype(np.int64))


def read_bag(path: str | Path, topics=None) -> dict[str, TopicData]:
    """Every message of the bag (optionally only ``topics``), per topic, in log order, each
    with its ``stamps`` on the one time base (see ``TopicData``)."""
    from rosbags.highlevel import AnyReader

    out: dict[str, TopicData] = {}
    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        want = None if topics is None else set(topics) | {REFERENCE_TOPIC}
        conns = [c for c in reader.connections if want is None or c.topic in want]
        for c in conns:
            out.setdefault(c.topic, TopicData(c.msgtype))
        for conn, t, raw in reader.messages(connections=conns):
            d = out[conn.topic]
            d.times.append(t)
            d.messages.append(reader.deserialize(raw, conn.msgtype))
    to_stamp = _receive_to_stamp(out.get(REFERENCE_TOPIC))
    for d in out.values():
        own = [header_ns(m) for m in d.messages]
        mapped = to_stamp(d.times) if any(s is None for s in own) else None
        d.stamps = np.array([s if s is not None else mapped[k] for k, s in enumerate(own)], dtype=np.int64)
    if topics is not None and REFERENCE_TOPIC not in topics:
        out.pop(REFERENCE_TOPIC, None)
    return out


def time_origin(data: dict[str, TopicData]) -> int:
    """t = 0 of every series read from one bag: the first joint-state header stamp (either
    arm), else the first stamp of any topic."""
    firsts = [int(data[t].stamps.min()) for t in JOINT_TOPICS if t in data and len(data[t])]
    if not firsts:
        firsts = [int(d.stamps.min()) for d in data.values() if len(d)]
    return min(firsts) if firsts else 0


def seconds(stamps, origin_ns: int) -> np.ndarray:
    """Stamps (ns) as seconds since ``origin_ns``."""
    return (np.asarray(stamps, dtype=np.int64) - int(origin_ns)) * 1e-9


def joint_state_span(data: dict[str, TopicData]) -> float:
    """Duration of a recording (s): first to last joint-state header stamp (either arm)."""
    spans = [data[t].stamps for t in JOINT_TOPICS if t in data and len(data[t])]
    if not spans:
        return 0.0
    allst = np.concatenate(spans)
    return float((allst.max() - allst.min()) * 1e-9)


LEVEL_NAMES = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


def diagnostic_events(d: TopicData, origin_ns: int) -> list:
    """When and why a node left OK (and came back), from /diagnostics: every change of level or
    message of every status after the first, and a first one that is not OK, as
    (t s since ``origin_ns``, status name, level name, message)."""
    out, last = [], {}
    for t, msg in zip(seconds(d.stamps, origin_ns), d.messages):
        for status in msg.status:
            raw = status.level
            level = LEVEL_NAMES.get(raw[0] if isinstance(raw, (bytes, bytearray)) else int(raw), str(raw))
            now = (level, str(status.message))
            if last.get(status.name) != now:
                if status.name in last or level != "OK":
                    out.append((float(t), str(status.name), level, str(status.message)))
                last[status.name] = now
    return out


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count) from the bag's metadata."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}


def bag_bytes(path: str | Path) -> int:
    """Size of a bag folder on disk (without the launcher's copied node logs)."""
    path = Path(path)
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and f.parent.name != "logs")


def json_messages(data: TopicData) -> list:
    """std_msgs/String JSON payloads decoded."""
    return [json.loads(m.data) for m in data.messages]


def read_params(path: str | Path) -> str | None:
    """The parameter file stored in the bag folder, or None."""
    p = Path(path) / PARAMS_NAME
    return p.read_text() if p.is_file() else None


def quaternion(msg) -> np.ndarray:
    """(x, y, z, w) of a PoseStamped / Pose."""
    o = getattr(msg, "pose", msg).orientation
    return np.array([o.x, o.y, o.z, o.w], float)


def position(msg) -> np.ndarray:
    """(x, y, z) of a PoseStamped / Pose."""
    p = getattr(msg, "pose", msg).position
    return np.array([p.x, p.y, p.z], float)


def bag_start_ns(path: str | Path) -> int:
    """The start time of a bag (ns, its metadata.yaml), or the file's modification time."""
    meta = Path(path) / "metadata.yaml"
    try:
        import yaml

        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        return int(info["starting_time"]["nanoseconds_since_epoch"])
    except (OSError, KeyError, TypeError, ValueError, ImportError):
        return meta.stat().st_mtime_ns


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (it holds metadata.yaml)."""
    return (Path(path) / "metadata.yaml").is_file()


def find_bag(path: str | Path) -> tuple[Path, str | None]:
    """(the bag, a note or None) for a bag folder, or a folder holding bags (its newest, said in
    the note). A missing path or a folder that is neither raises ``FileNotFoundError`` with one
    line saying which."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if is_bag(path):
        return path, None
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: not a bag folder (a rosbag2 bag is a folder holding metadata.yaml)")
    bags = sorted((p for p in path.iterdir() if p.is_dir() and is_bag(p)),
                  key=lambda p: (bag_start_ns(p), (p / "metadata.yaml").stat().st_mtime_ns))
    if not bags:
        raise FileNotFoundError(f"{path}: neither a bag (no metadata.yaml) nor a folder of bags")
    names = ", ".join(p.name for p in bags)
    return bags[-1], f"{path} holds {len(bags)} bag(s) ({names}): taking the newest, {bags[-1].name}"
