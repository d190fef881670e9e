"""The run summary as text: the launcher's printed lines and the report's summary.md.

Both render a ``bags.summary.RunSummary``; neither computes a figure.
"""

from __future__ import annotations

import math

from orbital_manipulation.core.units import ROUND_OFF, format_margin

MAX_DIAGNOSTICS_PRINTED = 8
MAX_DIAGNOSTICS_MARKDOWN = 200


def _f(v, fmt=".2f") -> str:
    return "?" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _control_text(c: dict) -> str:
    pm = c.get("period_ms", {})
    text = (f"{_f(c.get('rate_hz'), '.1f')} Hz ({c.get('source')}; period median {_f(pm.get('median'))} ms, "
            f"p99 {_f(pm.get('p99'))} ms, max {_f(pm.get('max'))} ms")
    if "on_time_fraction" in c:
        text += f", on time {100 * c['on_time_fraction']:.2f} %"
    return text + ")"


def _grouped_worst(worst: dict) -> list[tuple[str, str, float]]:
    """(shown name, constraint, margin): the joint-limit and velocity rows one line per group."""
    groups = {}
    for name, m in worst.items():
        group = name.split(".")[0] if name.startswith(("C_j.", "velocity.")) else name
        if group not in groups or m < groups[group][1]:
            groups[group] = (name, m)
    return [(name if group == name else f"{group} (worst: {name.split('.', 1)[1]})", name, m)
            for group, (name, m) in sorted(groups.items(), key=lambda kv: kv[1][1])]


def lines(s) -> list[str]:
    """The summary the launcher prints after a run (bag figures only)."""
    mb = s.bag_bytes / 1e6
    per_min = mb / s.duration_s * 60 if s.duration_s > 0 else math.nan
    out = ["summary (from the recorded bag)",
           f"  bag            {s.bag}  ({mb:.1f} MB, {per_min:.1f} MB/min)",
           f"  duration       {s.duration_s:.2f} s recorded"]
    if s.control:
        out.append(f"  control rate   {_control_text(s.control)}")
    out.append(f"  mode(s)        {', '.join(s.modes) or '?'}")
    out.append(f"  eye rotation   angle {_f(s.eye_angle_deg[0])}..{_f(s.eye_angle_deg[1])} deg, "
               f"tilt {_f(s.eye_tilt_deg[0])}..{_f(s.eye_tilt_deg[1])} deg ({s.eye_source or 'not recorded'})")
    if s.tracking_mm:
        t = s.tracking_mm
        out.append(f"  tracking error median {t['median']:.3f} mm, p95 {t['p95']:.3f} mm, max {t['max']:.3f} mm "
                   f"(needle tip from {t['tip_source']} vs the servo_cp target in force)")
    if s.latency_ms:
        lat = s.latency_ms
        out.append(f"  latency        device sample -> arm command median {lat['median']:.2f} ms, p99 "
                   f"{lat['p99']:.2f} ms ({lat['samples']} samples; controller stamps)")
    if s.transport_ms:
        tr = s.transport_ms
        out.append(f"  transport      device sample -> servo_cp at the recorder median {tr['median']:.2f} ms, p99 "
                   f"{tr['p99']:.2f} ms (transport to the recorder: receive time - stamp)")
    if s.chord_um:
        out.append(f"  RCM chord      spread {s.chord_um['spread_um']:.1f} um over {s.chord_um['pairs']} pose pairs")
    if s.status_messages:
        fs = s.final_status
        text = f"  controller     {s.status_messages} status messages, {s.status_not_ok} not ok (holding)"
        if s.solve_time_us:
            text += f"; QP solve median {s.solve_time_us['median']:.0f} us, p99 {s.solve_time_us['p99']:.0f} us"
        if "overruns" in fs:
            text += f"; {fs['overruns']} step overruns"
        if "max_step_us" in fs:
            text += f", longest step {_f(fs['max_step_us'], '.0f')} us"
        out.append(text)
    rate = s.control.get("rate_hz", 0.0)
    if s.configured_rate_hz > 0 and rate < 0.9 * s.configured_rate_hz:
        out.append(f"  WARNING        control rate {rate:.0f} Hz is below the configured "
                   f"{s.configured_rate_hz:.0f} Hz: the machine is overloaded (the margins below are what this "
                   "run achieved)")
    if s.safety_ran:
        out.append(f"  safety         {s.safety_samples} joint samples replayed (safety_check): "
                   + ("no margin crossed" if not s.violations else f"{len(s.violations)} CROSSED"))
    out += [f"    CROSSED {v}" for v in s.violations]
    if s.worst:
        out.append("  worst margin per constraint (>= 0 holds):")
        out += [f"    {shown:44s} {format_margin(name, m):>14s}" for shown, name, m in _grouped_worst(s.worst)]
    if s.diagnostics:
        shown = s.diagnostics[:MAX_DIAGNOSTICS_PRINTED]
        out.append(f"  diagnostics    {len(s.diagnostics)} change(s) of a node's /diagnostics level or message "
                   "(the report lists all):")
        out += [f"    t {d['t_s']:7.2f} s  {d['node']}: {d['level']} {d['message']}" for d in shown]
        if len(s.diagnostics) > len(shown):
            out.append(f"    ... {len(s.diagnostics) - len(shown)} more")
    if s.missing:
        out.append("  not in the bag (an earlier release's?), left out: " + "; ".join(s.missing))
    out += [f"  ERROR {e}" for e in s.errors]
    return out


def _cell(name, v) -> str:
    if v is None:
        return ""
    return f"**{format_margin(name, v)}**" if v < -ROUND_OFF else format_margin(name, v)


def markdown(s) -> str:
    """The report's summary.md."""
    L = [f"# Bag report: `{s.bag}`", "",
         f"- duration **{s.duration_s:.2f} s**, {s.joint_samples} joint samples, modes: {', '.join(s.modes) or '?'}"]
    if s.tracking_mm:
        e = s.tracking_mm
        L.append(f"- needle tracking error: median {e['median']:.3f} mm, p95 {e['p95']:.3f} mm, "
                 f"max {e['max']:.3f} mm (tip from {e['tip_source']}, against the servo_cp target in force)")
    L.append(f"- eye rotation: max angle {_f(s.eye_angle_deg[1])} deg, max tilt {_f(s.eye_tilt_deg[1])} deg "
             f"({s.eye_source or 'not recorded'})")
    if s.D_OM_deviation_mm2:
        d = s.D_OM_deviation_mm2
        L.append(f"- D_OM - D_OM,init in [{d['min']:.4f}, {d['max']:.4f}] mm^2 "
                 f"(band: +-D_safe = +-{d['D_safe']:.4f} mm^2)")
    if s.control:
        L.append(f"- control rate: {_control_text(s.control)}")
    if s.joint_states:
        L.append(f"- joint states: {_control_text(s.joint_states)}")
    if s.latency_ms:
        lat = s.latency_ms
        L.append(f"- latency, device sample -> arm command: median {lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms "
                 f"({lat['samples']} samples, controller stamps)")
    if s.transport_ms:
        tr = s.transport_ms
        L.append(f"- transport to the recorder, device sample -> servo_cp received: median {tr['median']:.2f} ms, "
                 f"p99 {tr['p99']:.2f} ms")
    if s.chord_um:
        L.append(f"- RCM chord spread: {s.chord_um['spread_um']:.1f} um ({s.chord_um['pairs']} pose pairs)")
    if s.solve_time_us:
        t = s.solve_time_us
        L.append(f"- QP solve time: median {t['median']:.0f} us, p99 {t['p99']:.0f} us, max {t['max']:.0f} us")
    L.append(f"- controller status messages: {s.status_messages}, not ok: {s.status_not_ok}"
             + "".join(f", {k} {v}" for k, v in s.final_status.items()))
    if s.safety_ran:
        L.append(f"- safety replay: {s.safety_samples} joint samples, "
                 + ("no margin crossed" if not s.violations else f"**{len(s.violations)} crossed**"))
        L += [f"  - CROSSED {v}" for v in s.violations]
    if s.missing:
        L.append("- not in this bag (left out): " + "; ".join(s.missing))
    L += [f"- ERROR {e}" for e in s.errors]
    L += ["", "## Worst margin per constraint (>= 0 holds)", "",
          "| constraint | safety replay | recomputed from joint states | recorded /controller/margins |",
          "|---|---|---|---|"]
    rep, rec, rcp = s.worst, s.worst_recorded, s.worst_recomputed
    names = set(rep) | set(rec) | set(rcp)
    for n in sorted(names, key=lambda n: min(d[n] for d in (rep, rec, rcp) if n in d)):
        L.append(f"| {n} | {_cell(n, rep.get(n))} | {_cell(n, rcp.get(n))} | {_cell(n, rec.get(n))} |")
    L += ["", "## Diagnostics: when and why a node left OK (/diagnostics)", ""]
    events = s.diagnostics
    if not events:
        L.append("no /diagnostics in this bag" if "/diagnostics" not in s.topics else "every node stayed OK")
    else:
        L += ["| t (s) | node | level | message |", "|---|---|---|---|"]
        L += [f"| {e['t_s']:.3f} | {e['node']} | {e['level']} | {e['message']} |"
              for e in events[:MAX_DIAGNOSTICS_MARKDOWN]]
        if len(events) > MAX_DIAGNOSTICS_MARKDOWN:
            L.append(f"| ... | {len(events) - MAX_DIAGNOSTICS_MARKDOWN} more in summary.json | | |")
    L += ["", "## Topics", "", "| topic | type | messages |", "|---|---|---|"]
    L += [f"| {k} | {v[0]} | {v[1]} |" for k, v in sorted(s.topics.items())]
    L += ["", "Figures: trajectories.png, margins.png, orbital.png, timing.png", ""]
    return "\n".join(L)
