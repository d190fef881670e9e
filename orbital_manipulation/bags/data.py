"""What the report, the view's replay and the field-of-view study read from a bag (ROS-free).

``load(path) -> BagData``: the joint samples, targets, eye poses, controller status and margins
and command stamps of a graph bag, every series in seconds since the bag layer's time origin
(``bags/io.py``: header stamps, the first joint-state stamp is t = 0), and the cell rebuilt from
the bag's ``params.yaml``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orbital_manipulation.bags import io as B
from orbital_manipulation.bags.samples import SAMPLE_TOPICS, read_joint_samples
from orbital_manipulation.bags.topics import ARMS, DIAGNOSTICS_TOPIC
from orbital_manipulation.core.geometry import matrix_from_quat


@dataclass
class BagData:
    """What the report needs from a bag; every time in s since ``t0_ns`` (the bag layer's
    ``time_origin``: the first joint-state header stamp)."""

    path: str
    cell: object
    params: dict
    times: np.ndarray                 # (N,) paired joint samples
    q: np.ndarray                     # (N, 12)
    modes: list
    t0_ns: int
    target_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))     # world
    eye_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    eye_R: list = field(default_factory=list)
    status_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status: list = field(default_factory=list)                              # dicts
    margin_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margin_names: list = field(default_factory=list)
    margins: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    command_times: dict = field(default_factory=dict)                       # arm -> (K,) s
    topics: dict = field(default_factory=dict)                              # topic -> (type, count)
    duration_s: float = 0.0               # first to last joint-state stamp
    diagnostics: list = field(default_factory=list)   # (t s, status name, level, message) changes


def load(path) -> BagData:
    """Joint samples (``samples.read_joint_samples``), targets, eye, controller status/margins
    and command stamps, every series on the bag layer's one time base (header stamps, seconds
    since ``io.time_origin``: the first joint-state stamp)."""
    path = Path(path)
    topics = B.bag_topics(path)
    wanted = {*SAMPLE_TOPICS, "/needle_arm/servo_cp", "/eye/measured_cp", "/controller/status",
              "/controller/margins", "/controller/margin_names", DIAGNOSTICS_TOPIC}
    raw = B.read_bag(path, [t for t in wanted if t in topics])
    js = read_joint_samples(path, data=raw)
    t0_ns = B.time_origin(raw)

    def rel(topic):
        return B.seconds(raw[topic].stamps, t0_ns)

    data = BagData(str(path), js.cell, js.params, js.times(t0_ns), np.asarray(js.q, float), list(js.modes), t0_ns,
                   topics=topics, duration_s=B.joint_state_span(raw))
    if "/needle_arm/servo_cp" in raw:
        d = raw["/needle_arm/servo_cp"]
        data.target_times = rel("/needle_arm/servo_cp")
        data.targets = np.array([B.position(m) for m in d.messages]).reshape(-1, 3)
    if "/eye/measured_cp" in raw:
        d = raw["/eye/measured_cp"]
        data.eye_times = rel("/eye/measured_cp")
        data.eye_R = [matrix_from_quat(B.quaternion(m)) for m in d.messages]
    if "/controller/status" in raw:
        data.status_times = rel("/controller/status")
        data.status = B.json_messages(raw["/controller/status"])
    if "/controller/margins" in raw and "/controller/margin_names" in raw:
        names = json.loads(raw["/controller/margin_names"].messages[-1].data)
        d = raw["/controller/margins"]
        keep = [k for k, m in enumerate(d.messages) if len(m.data) == len(names)]
        if keep:
            data.margin_names = names
            data.margin_times = rel("/controller/margins")[keep]
            data.margins = np.array([list(d.messages[k].data) for k in keep], float)
    if DIAGNOSTICS_TOPIC in raw:
        data.diagnostics = B.diagnostic_events(raw[DIAGNOSTICS_TOPIC], t0_ns)
    for arm in ARMS:
        topic = f"/{arm}/servo_jp" if f"/{arm}/servo_jp" in raw else f"/{arm}/measured_js"
        data.command_times[arm] = np.sort(rel(topic))
    return data
