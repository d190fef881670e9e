"""`orbital_manipulation replay BAG [--config FILE] [--mode orbital|fixed] --out DIR`: what-if on a recording.

The operator input recorded in BAG is sent again through the ROS-free closed loop under another
configuration, and the run is written as a graph bag (``DIR/replay``, ``tools.sim_bag``) that
``report``, ``check_bag`` and the view read like any other:

* operator input: the device samples (``/touch/measured_cp``, ``/touch/buttons``) through the
  haptic bridge's maths (``devices.haptic.HapticBridge``, the recorded ``haptic_bridge``
  parameters unless ``--config`` changes them); a bag without device topics: the recorded needle
  targets (``/needle_arm/servo_cp``);
* the loop: ``core.control_loop.ControlLoop`` (lockstep, holds, mode switches: what the live
  graph runs) with ideal arms (each set-point reached in one period), started at the bag's first
  registration (``/controller/registration``: joint state and mode), its later registrations
  replayed as mode switches at their stamps (none with ``--mode``), at exactly the recorded T;
* parameters: the bag's ``params.yaml`` (keys it lacks: ``config/default.yaml``), ``--config``
  layered over it, ``--mode`` over both.

The replay's wall clock never decides anything (the step budget's time limit and the step
deadline are off, ProxSuite's portable build): the same bag and parameters give the same bag.
Then ``tools.replay_compare`` writes the side-by-side ``DIR/comparison.md``.
Exit status: 0 no constraint crossed in the replay, 1 one was (the replayed bag is kept),
2 bad input (no usable operator input, an unknown bag layout, bad parameters, DIR in the bag),
3 the configuration fails its start-up check at the recorded start (as ``simulate``).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

DEVICE_TOPIC, BUTTONS_TOPIC, TARGET_TOPIC = "/touch/measured_cp", "/touch/buttons", "/needle_arm/servo_cp"
REPLAY_NAME = "replay"          # DIR/replay: the replayed bag
REPRODUCIBLE_BUILD = "portable"   # ProxSuite build: bit-reproducible rows on any worker (core/qp_solver.py)


class ReplayInputError(ValueError):
    """The bag cannot be replayed (exit 2): the message says why in one line."""


@dataclass
class Recording:
    """What a replay takes from a bag: the parameter file, the registrations, the operator input."""

    path: Path
    parameter_data: dict              # the bag's params.yaml ({node: {"ros__parameters": ...}})
    registrations: list               # [(stamp ns, q (n,), mode)], the first one is the start
    end_ns: int                       # last joint-state stamp
    input_kind: str                   # "device" | "servo_cp"
    input_stamps: np.ndarray          # (N,) ns
    input_positions: np.ndarray       # (N, 3) device frame (device) or world (servo_cp)
    button_stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    buttons: list = field(default_factory=list)

    @property
    def start_ns(self) -> int:
        return int(self.registrations[0][0])

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


def read_recording(bag) -> Recording:
    """The bag's registrations and operator input; ``ReplayInputError`` when it has none usable."""
    from orbital_manipulation.bags import io as B
    from orbital_manipulation.bags import samples as S
    from orbital_manipulation.bags import topics as T
    from orbital_manipulation.core.config import read_parameter_file

    bag = Path(bag)
    if not (bag / "metadata.yaml").is_file():
        raise ReplayInputError(f"{bag}: not a rosbag2 bag folder (no metadata.yaml)")
    if not (bag / B.PARAMS_NAME).is_file():
        raise ReplayInputError(f"{bag}: unknown layout: no {B.PARAMS_NAME} next to the bag (the recorder stores "
                               "the run's parameter file there)")
    topics = B.bag_topics(bag)
    if T.REGISTRATION_TOPIC not in topics:
        raise ReplayInputError(f"{bag}: unknown layout: no {T.REGISTRATION_TOPIC} (a bag of an older release: "
                               "where the controller registered the RCMs is not recorded)")
    wanted = [t for t in (T.REGISTRATION_TOPIC, T.REFERENCE_TOPIC, DEVICE_TOPIC, BUTTONS_TOPIC, TARGET_TOPIC)
              if t in topics]
    raw = B.read_bag(bag, wanted)
    cell, _, _ = S.bag_parameters(bag)
    names = list(cell.joint_names)
    regs = []
    d = raw[T.REGISTRATION_TOPIC]
    for st, msg in zip(d.stamps, d.messages):
        pos = dict(zip(msg.name, msg.position))
        if all(n in pos for n in names) and str(msg.header.frame_id) in ("orbital", "fixed"):
            regs.append((int(st), np.array([pos[n] for n in names], float), str(msg.header.frame_id)))
    if not regs:
        raise ReplayInputError(f"{bag}: unknown layout: no registration with this cell's joints and a mode")
    regs.sort(key=lambda r: r[0])
    ref = raw.get(T.REFERENCE_TOPIC)
    end = int(ref.stamps.max()) if ref is not None and len(ref) else regs[0][0]
    rec = Recording(bag, read_parameter_file(bag / B.PARAMS_NAME), regs, end, "", np.zeros(0, np.int64),
                    np.zeros((0, 3)))
    dev = raw.get(DEVICE_TOPIC)
    if dev is not None and len(dev):
        p = np.array([B.position(m) for m in dev.messages], float)
        if np.isfinite(p).all(axis=1).any():
            rec.input_kind, rec.input_stamps, rec.input_positions = "device", dev.stamps.astype(np.int64), p
            b = raw.get(BUTTONS_TOPIC)
            if b is not None:
                rec.button_stamps = b.stamps.astype(np.int64)
                rec.buttons = [list(m.buttons) for m in b.messages]
    if not rec.input_kind and raw.get(TARGET_TOPIC) is not None and len(raw[TARGET_TOPIC]):
        d = raw[TARGET_TOPIC]
        rec.input_kind, rec.input_stamps = "servo_cp", d.stamps.astype(np.int64)
        rec.input_positions = np.array([B.position(m) for m in d.messages], float)
    if not rec.input_kind:
        raise ReplayInputError(f"{bag}: no usable operator input: no finite {DEVICE_TOPIC} sample and no "
                               f"{TARGET_TOPIC}")
    if rec.end_ns <= rec.start_ns:
        raise ReplayInputError(f"{bag}: no joint states after the first registration: nothing to replay")
    return rec


# ---------------------------------------------------------------- parameters
def replay_parameters(rec: Recording, config=None, overrides: dict | None = None, mode: str | None = None):
    """(merged parameter file, validated shared section, validated haptic_bridge parameters):
    the bag's params.yaml over config/default.yaml (a key the bag lacks), then ``config`` (a
    parameter file), then ``overrides`` (a parameter-file dict), then ``mode``. ConfigError names a bad key."""
    from orbital_manipulation.core import config as C
    from orbital_manipulation.core.parameters import NODE_SCHEMAS, SHARED, validate_node
    from orbital_manipulation.core.spec import validate

    data = C.deep_merge(C.read_parameter_file(C.default_config_path()), rec.parameter_data)
    if config is not None:
        data = C.deep_merge(data, C.read_parameter_file(config))
    if overrides:
        data = C.deep_merge(data, overrides)
    if mode is not None:
        data["/**"]["ros__parameters"]["controller"]["mode"] = mode
    shared = validate(C.node_parameters(data, None), SHARED)
    bridge = validate_node(C.node_parameters(data, "haptic_bridge"), NODE_SCHEMAS["haptic_bridge"])
    return data, shared, bridge


# ---------------------------------------------------------------- the closed loop
@dataclass
class ReplayRun:
    """One replayed run, step k at stamp start_ns + k T (the arrays ``write_run_bag`` takes)."""

    start_ns: int
    period: float
    q: np.ndarray                 # (K + 1, n)
    qdot: np.ndarray              # (K, n)
    modes: list
    status: list                  # "solved" or why the arms held
    targets: np.ndarray           # (K, 3)
    margins: list                 # per step {name: margin}
    registrations: list           # [(step, mode)]
    device: list                  # [(step, position)]
    clutch: list                  # [(step, engaged)]
    step_times: np.ndarray        # wall-clock s of each loop tick (the controller step and the loop)
    wall_s: float
    controller: object = None
    skipped_switches: int = 0

    @property
    def held_steps(self) -> int:
        return sum(s != "solved" for s in self.status)


def run_replay(rec: Recording, cell, params: dict, bridge_params: dict, follow_switches: bool = True) -> ReplayRun:
    """The closed loop on the recorded operator input (see the module docstring)."""
    from orbital_manipulation.core.control_loop import ControlLoop
    from orbital_manipulation.devices.haptic import HapticBridge, HapticParams

    T = 1.0 / params["rate_hz"]
    step_ns = int(round(T * 1e9))
    start = rec.start_ns
    K = int((rec.end_ns - start) // step_ns)
    # the replay's wall clock decides nothing: the step budget and deadline see zero elapsed time
    loop = ControlLoop(cell, params, state_timeout=math.inf, step_timeout=math.inf, timer=lambda: 0.0,
                       stamp_clock=lambda: start)
    bridge = None
    if rec.input_kind == "device":
        eye = params_eye(cell)
        bridge = HapticBridge(HapticParams.from_config(bridge_params, eye[0], eye[1]))
    switches = [(int(s), m) for s, _, m in rec.registrations[1:]] if follow_switches else []
    skipped = 0 if follow_switches else len(rec.registrations) - 1
    events = _input_events(rec)
    Q, QD, targets = np.empty((K + 1, cell.n)), np.zeros((K, cell.n)), np.empty((K, 3))
    modes, status, margins, regs, device, clutch, times = [], [], [], [], [], [], np.empty(K)
    q = rec.registrations[0][1].copy()
    j = 0
    wall0 = time.perf_counter()
    for k in range(K):
        stamp = start + k * step_ns
        rel = (stamp - start) * 1e-9
        for i, sl in enumerate(cell.slices):
            loop.joint_state(i, q[sl], stamp, rel)
        if switches and stamp >= switches[0][0]:
            loop.request_mode(switches.pop(0)[1])
        if bridge is not None:
            bridge.set_tip(cell.arms[0].tip_pose(q[cell.slices[0]])[0])
        while j < len(events) and events[j][0] <= stamp:
            st, kind, value = events[j]
            j += 1
            t = (st - start) * 1e-9
            if kind == "target":
                loop.set_target(value, st)
            elif kind == "buttons":
                bridge.set_buttons(value, t)
                clutch.append((k, bool(len(value) > bridge.p.clutch_button and value[bridge.p.clutch_button])))
            else:
                out = bridge.device(value, t, stamp=t)
                device.append((k, np.asarray(value, float)))
                if out.target is not None:
                    loop.set_target(out.target, st)
        if bridge is not None:
            out = bridge.check(rel)
            if out.target is not None:
                loop.set_target(out.target, loop.target_stamp)
        t0 = time.perf_counter()
        tick = loop.tick(rel, stamp)
        times[k] = time.perf_counter() - t0
        if tick.registered:
            regs.append((k, tick.registered))
        Q[k] = q
        if tick.command is not None and tick.command.q_des is not None:
            q = np.concatenate(tick.command.q_des)
            QD[k] = np.concatenate(tick.command.qdot)
        targets[k] = loop.last_target if loop.last_target is not None else cell.tips(q)[0][0]
        modes.append(loop.mode)
        status.append("solved" if tick.ok else tick.status)
        margins.append(dict(tick.result.margins) if tick.result is not None else {})
    Q[K] = q
    return ReplayRun(start, T, Q, QD, modes, status, targets, margins, regs or [(0, loop.mode)], device, clutch,
                     times, time.perf_counter() - wall0, loop.controller, skipped)


def params_eye(cell):
    """(eye centre, eye radius) of the cell: the haptic bridge's clamp ball is inside it."""
    return tuple(float(x) for x in cell.center), float(cell.radius)


def _input_events(rec: Recording) -> list:
    """[(stamp ns, kind, value)] in stamp order: device samples, button changes, targets
    (stable: at equal stamps the buttons come first, as the session writer issues them)."""
    if rec.input_kind == "servo_cp":
        return [(int(s), "target", p) for s, p in zip(rec.input_stamps, rec.input_positions)]
    ev = [(int(s), 0, "buttons", b) for s, b in zip(rec.button_stamps, rec.buttons)]
    ev += [(int(s), 1, "device", p) for s, p in zip(rec.input_stamps, rec.input_positions)]
    ev.sort(key=lambda e: (e[0], e[1]))
    return [(s, kind, v) for s, _, kind, v in ev]


# ---------------------------------------------------------------- one replay, end to end
@dataclass
class ReplayResult:
    bag: Path
    run: ReplayRun
    safety: object                # core.safety_check.SafetyReport of the replayed bag
    cell: object
    params: dict


def check_out_dir(bag, out) -> Path:
    """DIR/replay, refused (ReplayInputError) inside the input bag or when it exists."""
    bag, out = Path(bag).resolve(), Path(out).resolve()
    if out == bag or bag in out.parents:
        raise ReplayInputError(f"--out {out} is inside the input bag {bag}: a replay never writes into it")
    target = out / REPLAY_NAME
    if target.exists():
        raise ReplayInputError(f"{target} exists (a bag is never overwritten): choose another --out")
    return target


def replay(bag, out, config=None, overrides: dict | None = None, mode: str | None = None,
           rec: Recording | None = None) -> ReplayResult:
    """Replay ``bag`` into ``out``/replay and check it independently (``bags.samples.check_bag``)."""
    from orbital_manipulation.bags.samples import check_bag
    from orbital_manipulation.core.cell import Cell
    from orbital_manipulation.tools.sim_bag import write_run_bag

    target = check_out_dir(bag, out)
    rec = rec or read_recording(bag)
    data, shared, bridge = replay_parameters(rec, config, overrides, mode)
    if mode is None:     # the start mode is the one the bag registered in
        data["/**"]["ros__parameters"]["controller"]["mode"] = shared["controller"]["mode"] = rec.registrations[0][2]
    cell = Cell.from_config(shared["cell"])
    params = shared["controller"]
    run = run_replay(rec, cell, params, bridge, follow_switches=mode is None)
    if run.controller is None:
        raise ReplayInputError(f"{bag}: the replay never built its controller (shorter than one period T)")
    write_run_bag(target, cell, run.controller, yaml.safe_dump(data, sort_keys=False), run.q, run.qdot, run.modes,
                  run.status, run.targets, run.margins, run.registrations, device=run.device, clutch=run.clutch,
                  start_ns=run.start_ns)
    return ReplayResult(target, run, check_bag(target), cell, params)


def load_proxsuite() -> None:
    """The reproducible ProxSuite build, before the controller is imported (a warning otherwise)."""
    from orbital_manipulation.core.qp_solver import import_proxsuite

    try:
        import_proxsuite(REPRODUCIBLE_BUILD)
    except RuntimeError as exc:
        print(f"replay: warning: {exc}; the replay may differ from a sweep's row by round-off", file=sys.stderr)


def add_arguments(p):
    p.add_argument("bag", metavar="BAG", help="a graph bag (launch, simulate --bag, a replay) with params.yaml")
    p.add_argument("--config", help="a (partial) ROS 2 parameter file layered over the bag's params.yaml")
    p.add_argument("--mode", choices=("orbital", "fixed"), default=None,
                   help="the mode of the whole replay (default: the recorded start mode and mode switches)")
    p.add_argument("--out", required=True, help="output folder: DIR/replay (the bag), DIR/comparison.md, plots")


def main(args) -> int:
    load_proxsuite()
    from orbital_manipulation.core.controller import StartupError
    from orbital_manipulation.core.spec import ConfigError
    from orbital_manipulation.tools import replay_compare

    try:
        res = replay(args.bag, args.out, config=args.config, mode=args.mode)
    except (ReplayInputError, ConfigError, FileNotFoundError) as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    except StartupError as exc:         # as simulate: the configuration fails at the recorded start
        print(f"replay: start-up check failed at the bag's registration: {exc}", file=sys.stderr)
        return 3
    run = res.run
    sim_s = len(run.status) * run.period
    print(f"replayed {args.bag}: {sim_s:.2f} s in {run.wall_s:.2f} s ({sim_s / max(run.wall_s, 1e-9):.1f}x real "
          f"time), {len(run.status)} steps, {run.held_steps} held; wrote {res.bag}")
    comp = replay_compare.write_comparison(args.bag, res, args.out)
    print(comp["text"])
    print(f"wrote {Path(args.out) / 'comparison.md'} and its plots")
    if not res.safety.ok:
        print(f"replay: a constraint was crossed in the replay ({len(res.safety.violations)} violation(s)); "
              f"the replayed bag is kept: orbital_manipulation report {res.bag} --out DIR", file=sys.stderr)
        return 1
    return 0
