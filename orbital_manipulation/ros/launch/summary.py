"""The launcher's bag summary: what `launch` prints after a run, computed from the recorded bag."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orbital_manipulation.core.units import format_margin


def tracking_errors(target_stamps, target_positions, tip_stamps, tip_positions) -> np.ndarray:
    """|tip - target| (m) of each measured tip against the latest target stamped at or before it
    (header stamps, ns; the target in force when the tip was measured), for the tips that have one:
    the bag summary's tracking error and the launcher's live tip error."""
    ts = np.asarray(target_stamps, dtype=np.int64)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    targets = np.asarray(target_positions, float).reshape(-1, 3)[order]
    k = np.searchsorted(ts, np.asarray(tip_stamps, dtype=np.int64), side="right") - 1
    ok = k >= 0
    tips = np.asarray(tip_positions, float).reshape(-1, 3)
    return np.linalg.norm(tips[ok] - targets[k[ok]], axis=1)


@dataclass
class Summary:
    bag: str
    duration: float = 0.0
    run_time: float = 0.0
    control_rate: float = 0.0
    period_p99_ms: float = math.nan
    modes: list = field(default_factory=list)
    worst: dict = field(default_factory=dict)
    violations: list = field(default_factory=list)
    safety_samples: int = 0
    eye_angle_deg: tuple = (math.nan, math.nan)
    eye_tilt_deg: tuple = (math.nan, math.nan)
    tracking_mm: dict = field(default_factory=dict)
    latency_ms: dict = field(default_factory=dict)
    live_latency_ms: dict = field(default_factory=dict)
    cpu: dict = field(default_factory=dict)        # node -> share of one core over the run
    load: float = math.nan                         # 1-minute load average at the end
    configured_rate: float = 0.0
    command_topic: str = "/needle_arm/servo_jp"    # where the control rate was measured
    layout: str = ""
    bag_bytes: int = 0
    topics: dict = field(default_factory=dict)
    errors: list = field(default_factory=list)
    diagnostics: list = field(default_factory=list)   # "t ... s  node: LEVEL message" changes (/diagnostics)

    @property
    def safe(self) -> bool:
        return not self.violations and not self.errors

    def text(self) -> str:
        mb = self.bag_bytes / 1e6
        per_min = mb / self.duration * 60 if self.duration > 0 else math.nan
        lines = [
            "summary (from the recorded bag)",
            f"  bag            {self.bag}  ({mb:.1f} MB, {per_min:.1f} MB/min)",
            f"  duration       {self.duration:.2f} s recorded"
            + (f" ({self.run_time:.1f} s after the graph connected)" if self.run_time else ""),
            f"  control rate   {self.control_rate:.1f} Hz ({self.command_topic}; "
            f"p99 period {self.period_p99_ms:.2f} ms)"
            + (f", {self.layout} layout" if self.layout else ""),
            f"  mode(s)        {', '.join(self.modes) or '?'}",
            f"  eye rotation   angle {self.eye_angle_deg[0]:.2f}..{self.eye_angle_deg[1]:.2f} deg, "
            f"tilt {self.eye_tilt_deg[0]:.2f}..{self.eye_tilt_deg[1]:.2f} deg",
        ]
        if self.tracking_mm:
            t = self.tracking_mm
            lines.append(f"  tracking error median {t['median']:.3f} mm, p95 {t['p95']:.3f} mm, max {t['max']:.3f} mm "
                         "(needle tip vs servo_cp)")
        if self.latency_ms:
            lat = self.latency_ms
            lines.append(f"  latency (bag)  device -> servo_cp median {lat['bridge_median']:.2f} ms, "
                         f"p99 {lat['bridge_p99']:.2f} ms "
                         f"(recorder receive times); device -> arm command median {lat['command_median']:.2f} ms, "
                         f"p99 {lat['command_p99']:.2f} ms ({lat.get('command_source', 'recorder receive times')})")
        if self.live_latency_ms:
            lat = self.live_latency_ms
            lines.append(f"  latency (live) device -> arm command median {lat['median']:.2f} ms, "
                         f"p99 {lat['p99']:.2f} ms ({lat['samples']} samples; the controller's stamps, received live)")
        if self.configured_rate and self.control_rate < 0.9 * self.configured_rate:
            lines.append(f"  WARNING        control rate {self.control_rate:.0f} Hz is below the configured "
                         f"{self.configured_rate:.0f} Hz: the machine is overloaded (the margins below are what "
                         "this run achieved)")
        if self.cpu:
            cores = os.cpu_count() or 1
            lines.append(f"  CPU            nodes used {100 * sum(self.cpu.values()):.0f}% of one core ("
                         + ", ".join(f"{k.replace('/arm_interface', ' arm')} {100 * v:.0f}%"
                                     for k, v in self.cpu.items())
                         + f"); load average {self.load:.1f} on {cores} cores")
        lines.append(f"  safety         {self.safety_samples} joint samples replayed (safety_check): "
                     + ("no margin crossed" if not self.violations else f"{len(self.violations)} CROSSED"))
        for v in self.violations:
            lines.append(f"    CROSSED {v}")
        if self.worst:
            lines.append("  worst margin per constraint (>= 0 holds):")
            groups = {}
            for name, m in self.worst.items():
                group = name.split(".")[0] if name.startswith(("C_j.", "velocity.")) else name
                if group not in groups or m < groups[group][1]:
                    groups[group] = (name, m)
            for group, (name, m) in sorted(groups.items(), key=lambda kv: kv[1][1]):
                shown = name if group == name else f"{group} (worst: {name.split('.', 1)[1]})"
                lines.append(f"    {shown:44s} {format_margin(name, m):>14s}")
        if self.diagnostics:
            shown = self.diagnostics[:8]
            lines.append(f"  diagnostics    {len(self.diagnostics)} change(s) of a node's /diagnostics level or "
                         "message "
                         "(the report lists all):")
            lines += [f"    {d}" for d in shown]
            if len(self.diagnostics) > len(shown):
                lines.append(f"    ... {len(self.diagnostics) - len(shown)} more")
        for e in self.errors:
            lines.append(f"  ERROR {e}")
        return "\n".join(lines)

    def to_dict(self):
        from orbital_manipulation.core.units import si_unit

        d = dict(vars(self))
        d["violations"] = [str(v) for v in self.violations]
        d["units"] = {"duration": "s", "run_time": "s", "control_rate": "Hz", "period_p99_ms": "ms",
                      "eye_angle_deg": "deg", "eye_tilt_deg": "deg", "tracking_mm": "mm", "latency_ms": "ms",
                      "live_latency_ms": "ms", "cpu": "share of one core", "bag_bytes": "bytes",
                      "worst": {n: si_unit(n) for n in self.worst}}
        return d


def _angle_tilt(q):
    """Eye rotation angle and tilt (angle between R e_z and e_z), degrees, of a quaternion (x, y, z, w)."""
    from orbital_manipulation.core.eye import rotation_angle, tilt_angle
    from orbital_manipulation.core.geometry import matrix_from_quat

    R = matrix_from_quat(q)
    return math.degrees(rotation_angle(R)), math.degrees(tilt_angle(R))


def summarize_bag(path, safety: bool = True) -> Summary:
    """Everything the launcher reports, computed from the bag (the truth of the record), on
    the bag layer's one time base (``ros.bag``: header stamps)."""
    from orbital_manipulation.ros import bag as B

    path = Path(path)
    s = Summary(bag=str(path))
    s.bag_bytes = B.bag_bytes(path)
    topics = B.bag_topics(path)
    s.topics = {t: v[0] for t, v in topics.items()}
    wanted = {"/needle_arm/servo_cp", "/touch/measured_cp", "/needle_arm/measured_cp", "/eye/measured_cp",
              "/eye/angle", "/eye/tilt", "/controller/status", B.DIAGNOSTICS_TOPIC, *B.SAMPLE_TOPICS}
    data = B.read_bag(path, [t for t in wanted if t in topics])
    s.duration = B.joint_state_span(data)
    if B.DIAGNOSTICS_TOPIC in data:
        s.diagnostics = [f"t {t:7.2f} s  {name}: {level} {message}"
                         for t, name, level, message
                         in B.diagnostic_events(data[B.DIAGNOSTICS_TOPIC], B.time_origin(data))]
    empty = B.TopicData("")
    s.modes = list(dict.fromkeys(str(m.data) for m in data.get(B.MODE_TOPIC, empty).messages))
    # the control host records every command on the packed topic (the per-arm one is decimated)
    s.command_topic = B.PACKED_COMMAND_TOPIC if len(data.get(B.PACKED_COMMAND_TOPIC, empty)) else "/needle_arm/servo_jp"
    servo = data.get(s.command_topic, empty)
    sent = B.sample_stamps(servo)                 # when the controller sent each command
    if len(sent) > 1:
        span = (sent[-1] - sent[0]) * 1e-9
        s.control_rate = (len(sent) - 1) / span if span > 0 else 0.0
        s.period_p99_ms = float(np.percentile(np.diff(sent), 99) * 1e-6)
    else:
        s.errors.append(f"no {s.command_topic} in the bag: the controller never commanded the arm")
    angle, tilt = data.get("/eye/angle", empty), data.get("/eye/tilt", empty)
    eye = data.get("/eye/measured_cp", empty)
    if len(angle) and len(tilt):     # the eye model's own numbers
        a = np.degrees([float(m.data) for m in angle.messages])
        t = np.degrees([float(m.data) for m in tilt.messages])
        s.eye_angle_deg = (float(a.min()), float(a.max()))
        s.eye_tilt_deg = (float(t.min()), float(t.max()))
    elif len(eye):
        e = np.array([_angle_tilt(B.quaternion(m)) for m in eye.messages])
        s.eye_angle_deg = (float(e[:, 0].min()), float(e[:, 0].max()))
        s.eye_tilt_deg = (float(e[:, 1].min()), float(e[:, 1].max()))
    target, tip = data.get("/needle_arm/servo_cp", empty), data.get("/needle_arm/measured_cp", empty)
    if len(target) and len(tip):
        err = 1e3 * tracking_errors(target.stamps, [B.position(m) for m in target.messages],
                                    tip.stamps, [B.position(m) for m in tip.messages])
        if err.size:
            s.tracking_mm = {"median": float(np.median(err)), "p95": float(np.percentile(err, 95)),
                             "max": float(err.max())}
        # latency: the recorder's receive times against the device stamps (a latency, not a series)
        touch_stamps = set(data.get("/touch/measured_cp", empty).stamps.tolist())
        tc = target.stamps
        tl = np.asarray(target.times, dtype=np.int64)
        from_device = np.array([int(x) in touch_stamps for x in tc])
        if from_device.any():
            bridge = (tl - tc)[from_device] * 1e-6
            # device sample -> first arm command planned with it: the controller's own pairs
            # (status target_uses, one clock); without them, the recorder's receive times
            uses = [u for st in B.json_messages(data.get("/controller/status", empty)) if isinstance(st, dict)
                    for u in st.get("target_uses", ())]
            source = "the controller's stamps" if uses else "recorder receive times"
            if uses:
                cmd = np.array([(c - t) * 1e-6 for t, c in uses if int(t) in touch_stamps])
            else:
                servo_recv = np.sort(np.asarray(servo.times, dtype=np.int64))
                j = np.searchsorted(servo_recv, tl[from_device], side="left")
                good = j < len(servo_recv)
                cmd = (servo_recv[j[good]] - tc[from_device][good]) * 1e-6
            s.latency_ms = {"bridge_median": float(np.median(bridge)), "bridge_p99": float(np.percentile(bridge, 99)),
                            "command_median": float(np.median(cmd)) if cmd.size else math.nan,
                            "command_p99": float(np.percentile(cmd, 99)) if cmd.size else math.nan,
                            "samples": int(from_device.sum()), "command_source": source}
    if safety:
        try:
            report = B.check_bag(path, samples=B.read_joint_samples(path, data=data))
            s.worst = dict(report.worst)
            s.violations = list(report.violations)
            s.safety_samples = report.samples
        except Exception as exc:  # noqa: BLE001 - a summary must still be printed
            s.errors.append(f"safety replay failed: {type(exc).__name__}: {exc}")
    return s

