"""THE run summary: every figure of a recorded run, defined once (ROS-free).

``summarize(bag) -> RunSummary``; the launcher prints ``lines()``, the bench stores
``as_dict()``, the report writes ``as_dict()`` (summary.json) and ``markdown()`` (summary.md).
Every time is a header stamp (``bags/io.py``); the computations are in ``bags/figures.py``.

* **tracking error** (``tracking_mm``: median, p95, max, mm): the needle tip (the recorded
  /needle_arm/measured_cp poses when present, else the tip of each joint sample by forward
  kinematics) against the target *in force at that stamp*: the newest /needle_arm/servo_cp
  stamped at or before the tip's stamp.
* **control rate and periods** (``control``): the send stamps of every command: the full-rate
  /controller/servo_jp when recorded (composed host), else /needle_arm/servo_jp (distributed;
  decimated in the composed layout), the topic named in ``control["source"]``; ``rate_hz`` =
  (commands - 1) / span, periods median / p99 / p99.9 / max, ``on_time_fraction`` (periods <=
  1.5 T, T from the bag's ``controller.rate_hz``). ``joint_states``: the same of the joint
  samples (/controller/measured_js, else /needle_arm/measured_js).
* **latency** (``latency_ms``): device sample -> the first arm command planned with it, from the
  controller's stamp pairs (/controller/status ``target_uses``). ``transport_ms``: device sample
  -> its servo_cp received by the recorder (receive time - stamp): transport to the recorder.
* **eye rotation**: angle and tilt (``core.eye``) of /eye/measured_cp, else /eye/angle, /eye/tilt.
* **RCM chord** (``chord_um``): |p1 - p2| of the RCMs from both arms' measured_cp, max - min.
* **controller**: QP solve times, status messages not ok (holds), the last status's counters
  (overruns, longest step, retries ...).
* **safety replay**: ``core.safety_check`` over the bag's joint samples (``bags/samples.py``).

``window`` ((start, end) ns): the control, latency, tracking and chord figures cover only it.
A bag of an earlier release may lack topics or parameters: each is named in ``missing`` (and
printed), the figures it feeds are left out, nothing raises.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from orbital_manipulation.bags import figures as F
from orbital_manipulation.bags import io as B
from orbital_manipulation.bags.samples import SAMPLE_TOPICS, bag_parameters, check_bag, read_joint_samples
from orbital_manipulation.bags.summary_text import lines, markdown
from orbital_manipulation.bags.topics import (
    DEVICE_TOPIC,
    DIAGNOSTICS_TOPIC,
    EYE_ANGLE_TOPIC,
    EYE_TILT_TOPIC,
    EYE_TOPIC,
    MARGIN_NAMES_TOPIC,
    MARGINS_TOPIC,
    MODE_TOPIC,
    PACKED_COMMAND_TOPIC,
    PACKED_JOINT_TOPIC,
    STATUS_TOPIC,
    TARGET_TOPIC,
    TIP_TOPICS,
)

#: the last status's counters the summary keeps (those the status carries)
STATUS_COUNTERS = ("steps", "overruns", "max_step_us", "retries", "retries_solved", "budget_overruns",
                   "max_extra_iterations", "missed_periods", "max_late_us", "publish_dropped")
UNITS = {"duration_s": "s", "bag_bytes": "bytes", "tracking_mm": "mm", "control": "rate_hz Hz, period_ms ms",
         "joint_states": "rate_hz Hz, period_ms ms", "configured_rate_hz": "Hz", "latency_ms": "ms",
         "transport_ms": "ms", "eye_angle_deg": "deg", "eye_tilt_deg": "deg", "chord_um": "um",
         "solve_time_us": "us", "worst": "worst_unit (SI)", "worst_recorded": "worst_unit (SI)",
         "worst_recomputed": "worst_unit (SI)", "D_OM_deviation_mm2": "mm^2",
         "diagnostics": "t_s: s since the first joint state"}


@dataclass
class RunSummary:
    """The figures of one recorded run (see the module docstring for each definition)."""

    bag: str
    bag_bytes: int = 0
    topics: dict = field(default_factory=dict)          # topic -> [type, messages]
    duration_s: float = 0.0                             # first to last joint-state stamp
    modes: list = field(default_factory=list)
    configured_rate_hz: float = math.nan                # controller.rate_hz of params.yaml
    joint_samples: int = 0
    control: dict = field(default_factory=dict)         # source, rate_hz, period_ms, cycles, on_time_fraction
    joint_states: dict = field(default_factory=dict)    # the same of the joint samples
    tracking_mm: dict = field(default_factory=dict)     # median, p95, max, samples, tip_source
    latency_ms: dict = field(default_factory=dict)      # device sample -> arm command: median, p99, max, samples
    transport_ms: dict = field(default_factory=dict)    # device sample -> servo_cp at the recorder
    eye_angle_deg: tuple = (math.nan, math.nan)         # (min, max)
    eye_tilt_deg: tuple = (math.nan, math.nan)
    eye_source: str = ""
    chord_um: dict = field(default_factory=dict)        # spread_um, min_um, max_um, pairs, exact_stamp_pairs
    solve_time_us: dict = field(default_factory=dict)   # median, p99, max
    status_messages: int = 0
    status_not_ok: int = 0                              # status messages with ok false (holds)
    final_status: dict = field(default_factory=dict)    # the last status's counters (STATUS_COUNTERS)
    safety_ran: bool = False
    safety_samples: int = 0
    executed_steps: int | None = None
    planned_steps: int | None = None
    worst: dict = field(default_factory=dict)           # the safety replay's worst margin per constraint (SI)
    violations: list = field(default_factory=list)      # its crossings (text)
    worst_recorded: dict = field(default_factory=dict)  # worst of /controller/margins
    worst_recomputed: dict = field(default_factory=dict)   # worst of bags.analysis (the report)
    D_OM_deviation_mm2: dict = field(default_factory=dict)  # min, max of D_OM - D_OM,init in orbital mode, D_safe
    diagnostics: list = field(default_factory=list)     # {t_s, node, level, message}: changes of /diagnostics
    window_ns: list | None = None
    missing: list = field(default_factory=list)         # what the bag lacks, and what is left out for it
    errors: list = field(default_factory=list)

    @property
    def safe(self) -> bool:
        """No margin crossed in the replay and nothing failed."""
        return not self.violations and not self.errors

    def lines(self) -> list[str]:
        return lines(self)

    def markdown(self) -> str:
        return markdown(self)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["safe"] = self.safe
        d["worst_unit"] = {n: _si_unit(n) for n in {**self.worst, **self.worst_recorded, **self.worst_recomputed}}
        d["units"] = UNITS
        return d


def _si_unit(name: str) -> str:
    from orbital_manipulation.core.units import si_unit

    return si_unit(name)


WANTED = {*SAMPLE_TOPICS, TARGET_TOPIC, DEVICE_TOPIC, *TIP_TOPICS, EYE_TOPIC, EYE_ANGLE_TOPIC, EYE_TILT_TOPIC,
          STATUS_TOPIC, MARGINS_TOPIC, MARGIN_NAMES_TOPIC, DIAGNOSTICS_TOPIC}


def summarize(bag, *, safety: bool = True, window=None, analysis: dict | None = None) -> RunSummary:
    """Every figure of the run recorded in ``bag`` (module docstring). ``safety``: run the
    safety replay; ``window``: (start, end) ns; ``analysis``: ``bags.analysis.analyse`` output
    (the report's), for the recomputed margins and the D_OM band."""
    path = Path(bag)
    s = RunSummary(bag=str(path), window_ns=list(window) if window else None)
    try:
        s.bag_bytes = B.bag_bytes(path)
        topics = B.bag_topics(path)
        data = B.read_bag(path, [t for t in WANTED if t in topics])
    except Exception as exc:  # noqa: BLE001 - a summary names what it could not read
        s.errors.append(f"cannot read the bag: {type(exc).__name__}: {exc}")
        return s
    s.topics = {t: [v[0], v[1]] for t, v in topics.items()}

    def need(*names, what):
        absent = [n for n in names if not (data.get(n) and len(data[n]))]
        if absent:
            s.missing.append(f"{' or '.join(absent)} ({what})")
        return not absent

    s.duration_s = B.joint_state_span(data)
    cell, samples = _samples(path, data, s)
    _control(data, s, window, need)
    _tracking(data, samples, s, window, need)
    _latency(data, s, window, need)
    e = F.eye_range(data)
    s.eye_angle_deg, s.eye_tilt_deg, s.eye_source = e
    if not e[2]:
        s.missing.append(f"{EYE_TOPIC} or {EYE_ANGLE_TOPIC}, {EYE_TILT_TOPIC} (eye rotation)")
    if need(*TIP_TOPICS, what="RCM chord") and cell is not None:
        s.chord_um = F.chord_figures(cell, data[TIP_TOPICS[0]], data[TIP_TOPICS[1]], window)
    _controller(data, s, need)
    if data.get(DIAGNOSTICS_TOPIC):
        s.diagnostics = [{"t_s": t, "node": n, "level": lv, "message": m}
                         for t, n, lv, m in B.diagnostic_events(data[DIAGNOSTICS_TOPIC], B.time_origin(data))]
    else:
        s.missing.append(f"{DIAGNOSTICS_TOPIC} (when and why a node left OK)")
    if safety and samples is not None:
        try:
            report = check_bag(path, samples=samples)
            s.safety_ran = True
            s.worst = dict(report.worst)
            s.violations = [str(v) for v in report.violations]
            s.safety_samples = report.samples
        except Exception as exc:  # noqa: BLE001 - a summary must still be printed
            s.errors.append(f"safety replay failed: {type(exc).__name__}: {exc}")
    if analysis is not None:
        _recomputed(analysis, s)
    return s


def _samples(path, data, s):
    """(cell, JointSamples) of the bag, or (cell or None, None) naming what is missing."""
    try:
        cell, params, _ = bag_parameters(path)
        s.configured_rate_hz = float(params["rate_hz"])
    except FileNotFoundError:
        s.missing.append(f"{B.PARAMS_NAME} (the cell: safety replay, RCM chord, on-time fraction)")
        return None, None
    except Exception as exc:  # noqa: BLE001 - an older params.yaml the validation refuses
        s.errors.append(f"{B.PARAMS_NAME} unusable: {type(exc).__name__}: {exc}")
        return None, None
    try:
        samples = read_joint_samples(path, cell=cell, data=data)
    except (ValueError, KeyError) as exc:
        s.missing.append(f"joint samples ({exc})")
        return cell, None
    s.joint_samples = int(len(samples.stamps))
    s.modes = list(dict.fromkeys(samples.modes))
    return cell, samples


def _control(data, s, window, need):
    cmd, topic = F.stream_stamps(data, PACKED_COMMAND_TOPIC, "/needle_arm/servo_jp")
    if topic:
        s.control = {"source": topic, **F.period_stats(cmd, s.configured_rate_hz, window)}
    else:
        s.errors.append(f"no {PACKED_COMMAND_TOPIC} or /needle_arm/servo_jp in the bag: "
                        "the controller never commanded the arm")
    js, topic = F.stream_stamps(data, PACKED_JOINT_TOPIC, "/needle_arm/measured_js")
    if topic:
        s.joint_states = {"source": topic, **F.period_stats(js, s.configured_rate_hz, window)}
    if not s.modes and data.get(MODE_TOPIC):
        s.modes = list(dict.fromkeys(str(m.data) for m in data[MODE_TOPIC].messages))


def _tracking(data, samples, s, window, need):
    if not need(TARGET_TOPIC, what="tracking error"):
        return
    st, tips, source = F.needle_tips(data, samples)
    if not source:
        s.missing.append(f"{TIP_TOPICS[0]} or joint samples (tracking error)")
        return
    keep = F.in_window(st, window)
    target = data[TARGET_TOPIC]
    err = 1e3 * F.tracking_errors(target.stamps, [B.position(m) for m in target.messages], st[keep], tips[keep])
    if err.size:
        s.tracking_mm = {**F.percentiles(err, 50, 95), "samples": int(err.size), "tip_source": source}


def _latency(data, s, window, need):
    if not need(DEVICE_TOPIC, what="latency"):
        return
    device = data[DEVICE_TOPIC].stamps
    statuses = B.json_messages(data[STATUS_TOPIC]) if data.get(STATUS_TOPIC) else []
    lat = F.command_latency(statuses, device, window)
    if lat.size:
        s.latency_ms = {**F.percentiles(lat, 50, 99), "samples": int(lat.size)}
    else:
        s.missing.append(f"{STATUS_TOPIC} target_uses (device -> arm command latency)")
    if data.get(TARGET_TOPIC):
        tr = F.transport_latency(data[TARGET_TOPIC], device, window)
        if tr.size:
            s.transport_ms = {**F.percentiles(tr, 50, 99), "samples": int(tr.size)}


def _controller(data, s, need):
    if need(STATUS_TOPIC, what="QP solve times, holds, overruns"):
        statuses = [x for x in B.json_messages(data[STATUS_TOPIC]) if isinstance(x, dict)]
        solve = [x["solve_time_us"] for x in statuses if "solve_time_us" in x]
        if solve:
            s.solve_time_us = F.percentiles(solve, 50, 99)
        s.status_messages = len(statuses)
        s.status_not_ok = sum(1 for x in statuses if not x.get("ok", True))
        if statuses:
            s.final_status = {k: statuses[-1][k] for k in STATUS_COUNTERS if k in statuses[-1]}
    if data.get(MARGINS_TOPIC) and data.get(MARGIN_NAMES_TOPIC):
        import json

        names = json.loads(data[MARGIN_NAMES_TOPIC].messages[-1].data)
        rows = [list(m.data) for m in data[MARGINS_TOPIC].messages if len(m.data) == len(names)]
        if rows:
            m = np.array(rows, float)
            s.worst_recorded = {n: float(np.nanmin(m[:, j])) for j, n in enumerate(names)
                                if np.any(np.isfinite(m[:, j]))}


def _recomputed(a: dict, s: RunSummary) -> None:
    s.worst_recomputed = {n: float(np.nanmin(v)) for n, v in a["margins"].items() if np.any(np.isfinite(v))}
    orb = np.array([m == "orbital" for m in a["modes"]])
    if orb.any():
        dev = 1e6 * (a["D_OM"] - a["D_OM_init"])[orb]
        s.D_OM_deviation_mm2 = {"min": float(dev.min()), "max": float(dev.max()), "D_safe": 1e6 * a["D_safe"]}
    if not s.eye_source and len(a["eye_angle"]):
        s.eye_angle_deg = (float(np.degrees(a["eye_angle"].min())), float(np.degrees(a["eye_angle"].max())))
        s.eye_tilt_deg = (float(np.degrees(a["eye_tilt"].min())), float(np.degrees(a["eye_tilt"].max())))
        s.eye_source = "joint states (Kabsch on the RCMs)"
