"""The joint samples of a graph bag and their independent safety replay (ROS-free).

* ``read_joint_samples(path)``: the configurations (N x 12), modes and parameters of a graph
  bag, on the bag layer's one time base (``bags/io.py``);
* ``bag_parameters(path)``: the cell and the validated parameters of its ``params.yaml``;
* ``check_bag(path)``: the independent safety replay of the samples (``core.safety_check``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orbital_manipulation.bags.io import PARAMS_NAME, bag_topics, joint_points, read_bag, seconds
from orbital_manipulation.bags.topics import (
    COMMAND_TOPICS,
    JOINT_TOPICS,
    MODE_TOPIC,
    PACKED_COMMAND_TOPIC,
    PACKED_JOINT_TOPIC,
    REGISTRATION_TOPIC,
)


@dataclass
class JointSamples:
    """The configurations of a graph bag, on the one time base.

    ``stamps`` (N,) header stamps (ns); ``q`` (N, n) ordered by the cell's joint names;
    ``modes`` (N,); ``velocities`` (N, n) as the arms reported them (finite differences where
    not); ``executed_steps``/``planned_steps``: the coordinated steps both arms executed, of
    those the controller commanded (None for a recording without the controller's commands).
    """

    cell: object
    params: dict
    stamps: np.ndarray
    q: np.ndarray
    modes: list
    velocities: np.ndarray
    executed_steps: int | None = None
    planned_steps: int | None = None
    #: sample indices the controller registered the RCMs at (/controller/registration: the start, each
    #: mode switch and a real arm's resume, ros/host_drivers.py); None: the first sample and the mode switches
    registrations: list | None = None

    def times(self, origin_ns: int | None = None) -> np.ndarray:
        """Seconds since ``origin_ns`` (default: the first sample)."""
        return seconds(self.stamps, self.stamps[0] if origin_ns is None else origin_ns)


def bag_parameters(path: str | Path, cell=None):
    """(cell, validated controller parameters, validated shared section) from the bag's params.yaml."""
    from orbital_manipulation.core.cell import Cell
    from orbital_manipulation.core.parameters import recorded_shared

    params_file = Path(path) / PARAMS_NAME
    if not params_file.is_file():
        raise FileNotFoundError(f"{params_file}: the recorder stores the parameter file in the bag folder")
    shared, filled = recorded_shared(params_file)
    if filled:
        warnings.warn(f"{params_file} was recorded before these parameters existed; their defaults are used: "
                      + ", ".join(filled), stacklevel=2)
    if cell is None:
        cell = Cell.from_config(shared["cell"])
    return cell, shared["controller"], shared


SAMPLE_TOPICS = (*JOINT_TOPICS, *COMMAND_TOPICS, PACKED_JOINT_TOPIC, PACKED_COMMAND_TOPIC, MODE_TOPIC,
                 REGISTRATION_TOPIC)


def read_joint_samples(path: str | Path, cell=None, data: dict | None = None) -> JointSamples:
    """Joint samples, modes and parameters of a graph bag (``data``: ``read_bag`` output
    holding at least ``SAMPLE_TOPICS``, to read the bag once).

    When the bag holds the controller's commands and registrations, the samples are the
    coordinated steps both arms executed, as measured (``core.safety_check.executed_steps``),
    plus the registrations in the controller's own clock; otherwise each needle sample with the
    light-guide sample nearest in time. The mode: the registration's (``frame_id``) in force, or
    the last ``/controller/mode`` at or before each sample, before either the ``controller.mode``
    parameter. Every time is a header stamp (``TopicData.stamps``).
    """
    from orbital_manipulation.core.safety_check import (
        MODES,
        executed_steps,
        finite_difference_velocities,
        pair_joint_samples,
    )

    path = Path(path)
    cell, params, _ = bag_parameters(path, cell)
    if data is None:
        data = read_bag(path, [t for t in SAMPLE_TOPICS if t in bag_topics(path)])
    joints = [list(cell.joint_names[s]) for s in cell.slices]

    def ordered(msg_names, values, names):
        if len(values) != len(msg_names):
            return None
        pos = dict(zip(msg_names, values))
        return np.array([pos[n] for n in names]) if all(n in pos for n in names) else None

    # the composed host's full-rate record (both arms in one message per cycle and per command)
    # replaces the per-arm streams, which it decimates
    packed = bool(data.get(PACKED_JOINT_TOPIC) and len(data[PACKED_JOINT_TOPIC])
                  and data.get(PACKED_COMMAND_TOPIC) and len(data[PACKED_COMMAND_TOPIC]))
    joint_topics = (PACKED_JOINT_TOPIC,) * 2 if packed else JOINT_TOPICS
    command_topics = (PACKED_COMMAND_TOPIC,) * 2 if packed else COMMAND_TOPICS
    arrays = []
    for i, topic in enumerate(joint_topics):
        ts, qs, vs = [], [], []
        for st, names, position, velocity in joint_points(data.get(topic)):
            q = ordered(names, position, joints[i])
            if q is None:
                continue
            v = ordered(names, velocity, joints[i])
            ts.append(st)
            qs.append(q)
            vs.append(np.full(len(q), np.nan) if v is None else v)
        if not ts:
            raise ValueError(f"{path}: no joint states on {JOINT_TOPICS}")
        ts, qs, vs = np.asarray(ts, dtype=np.int64), np.asarray(qs, float), np.asarray(vs, float)
        order = np.argsort(ts, kind="stable")
        ts, qs, vs = ts[order], qs[order], vs[order]
        arrays.append((ts, qs, np.where(np.isnan(vs), finite_difference_velocities(ts, qs), vs)))
    commands = ({}, {})
    for i, topic in enumerate(command_topics):
        for st, names, position, velocity in joint_points(data.get(topic)):
            q = ordered(names, position, joints[i])
            if q is None or len(position) == 0:
                continue                    # a hold (stop where you are), not a planned step
            v = ordered(names, velocity, joints[i])
            commands[i][int(st)] = (q, np.full(len(q), np.nan) if v is None else v)
    registrations = []
    d = data.get(REGISTRATION_TOPIC)
    for st, msg in zip(d.stamps if d else (), d.messages if d else ()):
        q = ordered(msg.name, msg.position, list(cell.joint_names))
        if q is not None:
            registrations.append((int(st), q, str(msg.header.frame_id)))
    registrations.sort(key=lambda r: r[0])

    def valid(m):
        return m if m in MODES else params["mode"]

    if commands[0] and commands[1] and registrations:   # the graph's lockstep bags: executed steps
        stamps, q, velocities, executed, planned = executed_steps(arrays, commands)
        if executed:
            reg_t = np.array([r[0] for r in registrations], dtype=np.int64)
            stamps = np.concatenate([stamps, reg_t])
            q = np.vstack([q, [r[1] for r in registrations]])
            velocities = np.vstack([velocities, np.zeros((len(registrations), cell.n))])
            order = np.argsort(stamps, kind="stable")
            stamps, q, velocities = stamps[order], q[order], velocities[order]
            k = np.searchsorted(reg_t, stamps, side="right") - 1
            modes = [params["mode"] if j < 0 else valid(registrations[j][2]) for j in k]
            at = sorted(int(np.flatnonzero(order == len(order) - len(reg_t) + r)[0]) for r in range(len(reg_t)))
            at = sorted(set(at) | {0} | {j for j in range(1, len(modes)) if modes[j] != modes[j - 1]})
            return JointSamples(cell, params, stamps, q, modes, velocities, executed, planned, at)
    # a recording without the controller's commands: nearest in time
    stamps, q, velocities, _ = pair_joint_samples(arrays)
    modes = [params["mode"]] * len(stamps)
    d = data.get(MODE_TOPIC)
    if d is not None and len(d):
        k = np.searchsorted(d.stamps, stamps, side="right") - 1
        modes = [params["mode"] if j < 0 else valid(str(d.messages[j].data)) for j in k]
    return JointSamples(cell, params, stamps, q, modes, velocities)


def check_bag(path: str | Path, tolerance: float | None = None, cell=None, start_q=None, samples=None):
    """The independent safety replay (``core.safety_check.check_trajectory``) of a graph bag.

    ``start_q``: where the controller registered, for a bag started after the controller
    (default: the bag's first joint sample). ``samples``: ``read_joint_samples`` output."""
    from orbital_manipulation.core.safety_check import TOLERANCE, check_trajectory

    js = samples if samples is not None else read_joint_samples(path, cell)
    return check_trajectory(js.cell, js.params, js.q, js.modes, times=js.times(), registrations=js.registrations,
                            tolerance=TOLERANCE if tolerance is None else tolerance,
                            velocities=js.velocities, start_q=start_q)
