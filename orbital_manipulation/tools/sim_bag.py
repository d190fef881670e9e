"""A simulated closed-loop run as a rosbag2 bag of the node graph's topics (no rclpy).

``write_run_bag`` serialises a run of the core (``simulate``, a campaign session) with the
Jazzy typestore and writes it with ``bags.io.BagWriter`` (rosbag2 version 9, MCAP, the merged
parameter file as ``params.yaml``), on the same topics and message types the recorder stores,
so ``orbital_manipulation report`` and ``bags.samples.check_bag`` read it like a graph bag:

* ``/<arm>/measured_js`` (JointState, every step: q[k] stamped k T, the velocity executed),
* ``/<arm>/servo_jp`` (JointState: position = q + T qdot, velocity = qdot, stamped (k + 1) T,
  when the set-point is reached; a held step: no position, zero velocity, as the controller sends),
* ``/controller/registration`` (JointState, frame_id = mode) and ``/controller/mode`` at the
  start and at each mode switch, ``/controller/margin_names``, and at 100 Hz
  ``/controller/margins`` and ``/controller/status``, ``/<arm>/measured_cp`` (tip poses),
* ``/needle_arm/servo_cp`` (the needle target), ``/robot_description``, and for a session the
  device: ``/touch/measured_cp`` (the samples sent, NaN ones included) and ``/touch/buttons``.

Bag time = header stamps = simulated time from ``start_ns`` (default: now).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from orbital_manipulation.bags.io import BagWriter, typestore
from orbital_manipulation.core.controller import margin_names
from orbital_manipulation.ros.interfaces import CONTRACT_TOPICS, LATCHED_TOPICS

PUBLISH_EVERY_S = 0.01          # the controller's and arms' publish_rate_hz (100 Hz)


def session_parameter_text(config_text: str | None, mode: str, light_guide_task: str) -> str:
    """The complete parameter file of a run: ``config_text`` (default: the embedded file) with
    the run's starting mode and light-guide task, as the bag's ``params.yaml``."""
    from orbital_manipulation.core.config import default_config_path

    if config_text is None:
        config_text = Path(default_config_path()).read_text()
    data = yaml.safe_load(config_text)
    ctl = data["/**"]["ros__parameters"]["controller"]
    ctl["mode"], ctl["light_guide_task"] = mode, light_guide_task
    return yaml.safe_dump(data, sort_keys=False)


class _Msgs:
    """Message constructors of the Jazzy typestore and CDR serialisation."""

    def __init__(self):
        self.ts = typestore()
        t = self.ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.JointState, self.String = t["sensor_msgs/msg/JointState"], t["std_msgs/msg/String"]
        self.PoseStamped, self.Pose = t["geometry_msgs/msg/PoseStamped"], t["geometry_msgs/msg/Pose"]
        self.Point, self.Quaternion = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"]
        self.F64MA, self.Layout = t["std_msgs/msg/Float64MultiArray"], t["std_msgs/msg/MultiArrayLayout"]
        self.Dim, self.Joy = t["std_msgs/msg/MultiArrayDimension"], t["sensor_msgs/msg/Joy"]

    def cdr(self, msg) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))

    def header(self, ns: int, frame: str = ""):
        return self.Header(stamp=self.Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000)),
                           frame_id=frame)

    def joint_state(self, ns, names, position, velocity, frame=""):
        return self.JointState(header=self.header(ns, frame), name=list(names),
                               position=np.asarray(position, np.float64), velocity=np.asarray(velocity, np.float64),
                               effort=np.zeros(0, np.float64))

    def pose(self, ns, p, R=None, frame="world"):
        x, y, z, w = (0.0, 0.0, 0.0, 1.0) if R is None else Rotation.from_matrix(R).as_quat()
        return self.PoseStamped(header=self.header(ns, frame), pose=self.Pose(
            position=self.Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=self.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))))

    def string(self, text):
        return self.String(data=text)


def write_run_bag(path, cell, controller, params_text: str, q, qdot, modes, status, targets, margins,
                  registrations, device=(), clutch=(), start_ns: int | None = None) -> dict:
    """Write one run as a graph bag at ``path`` (must not exist); returns {topic: messages}.

    ``q`` (K + 1, n) at t = k T, ``qdot`` (K, n), ``modes``/``status`` per step, ``targets``
    (K, 3) world, ``margins`` per step ({name: margin}), ``registrations`` [(step, mode)]
    (step 0 = the start), ``device`` [(step, position)], ``clutch`` [(step, engaged)].
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists: a bag is never overwritten, choose another folder")
    T = controller.period
    step_ns = int(round(T * 1e9))
    t0 = time.time_ns() if start_ns is None else int(start_ns)
    at = lambda k: t0 + int(k) * step_ns  # noqa: E731
    publish_every = max(1, int(round(PUBLISH_EVERY_S / T)))
    m = _Msgs()
    names = [list(cell.joint_names[s]) for s in cell.slices]
    order = margin_names(controller)
    K = len(status)
    writer = BagWriter(path, params_text=params_text)
    try:
        topics = {}

        def put(topic, ns, msg):
            if topic not in writer:
                writer.add_topic(topic, CONTRACT_TOPICS[topic], latched=topic in LATCHED_TOPICS)
            writer.write(topic, ns, m.cdr(msg))
            topics[topic] = topics.get(topic, 0) + 1

        put("/robot_description", at(0), m.string(cell.urdf()))
        put("/controller/margin_names", at(0), m.string(json.dumps(order)))
        regs = dict(registrations)
        device_at, clutch_at = {}, {}
        for k, p in device:
            device_at.setdefault(int(k), []).append(p)
        for k, engaged in clutch:
            clutch_at.setdefault(int(k), []).append(engaged)
        for k in range(K + 1):
            ns = at(k)
            if k in regs:
                put("/controller/mode", ns, m.string(regs[k]))
                put("/controller/registration", ns, m.joint_state(ns, cell.joint_names, q[k], np.zeros(cell.n),
                                                                  frame=regs[k]))
            for engaged in clutch_at.get(k, ()):
                put("/touch/buttons", ns, m.Joy(header=m.header(ns, "touch_base"), axes=np.zeros(0, np.float32),
                                                buttons=np.asarray([1 if engaged else 0], np.int32)))
            for p in device_at.get(k, ()):
                put("/touch/measured_cp", ns, m.pose(ns, p, frame="touch_base"))
            v = qdot[k - 1] if k > 0 else np.zeros(cell.n)
            for i, arm in enumerate(cell.names):
                put(f"/{arm}/measured_js", ns, m.joint_state(ns, names[i], q[k][cell.slices[i]], v[cell.slices[i]]))
            if k == K:
                break
            held = status[k] != "solved"
            for i, arm in enumerate(cell.names):
                s = cell.slices[i]
                ns_cmd = at(k + 1)
                if held:    # stop where you are: no position, zero velocity
                    put(f"/{arm}/servo_jp", ns_cmd, m.joint_state(ns_cmd, names[i], [], np.zeros(len(names[i]))))
                else:
                    put(f"/{arm}/servo_jp", ns_cmd, m.joint_state(ns_cmd, names[i], q[k + 1][s], qdot[k][s]))
            if k % publish_every == 0:
                put("/needle_arm/servo_cp", ns, m.pose(ns, targets[k]))
                for i, arm in enumerate(cell.names):
                    tip, R = cell.arms[i].tip_pose(q[k][cell.slices[i]])
                    put(f"/{arm}/measured_cp", ns, m.pose(ns, tip, R))
                row = [float(margins[k].get(n, math.nan)) for n in order]
                put("/controller/margins", ns, m.F64MA(
                    layout=m.Layout(dim=[m.Dim(label="constraint", size=len(order), stride=len(order))],
                                    data_offset=0), data=np.asarray(row, np.float64)))
                worst = min(margins[k].items(), key=lambda kv: kv[1]) if margins[k] else (None, None)
                put("/controller/status", ns, m.string(json.dumps({
                    "mode": modes[k], "ok": not held, "status": status[k], "held": status[k] if held else None,
                    "steps": k, "target": [float(x) for x in targets[k]], "worst": list(worst)})))
    finally:
        writer.close()
    return topics
