"""``bench --drivers``: the real backends against their fakes, composed layout
(figures: docs/notebook/drivers_measured.md).

    python -m orbital_manipulation.cli bench --drivers [--driver-periods 1,2,4,8] [--json FILE]

For each backend (ros2_control, sas) and driver period: ``launch --arms <kind>`` (the control host
in its own process, the scripted circle), both arms' driver fakes in this process, logging every
set-point they receive (``time.monotonic()``: one clock for every process of the machine). Then,
on the needle arm: a stall (no state) and, once resumed, a freeze (the arm ignores commands) that
/controller/resume clears. Figures:

* set-points per second received by the needle's fake while following (target 1/period +- 1 %);
* controller step -> driver receive latency: a set-point is the guard's reference r, which takes a
  planned set-point bit for bit, so each received value is matched to the command of the bag's
  /controller/servo_jp with the same values (its stamp: when the step was issued); p99 vs
  1 period + 1 ms;
* the needle tip's tracking error median (the launch summary's ``tracking_mm``);
* stall -> hold, our side: the last state's arrival (the middleware's receive time) -> the first
  held set-point sent (bound ``state_timeout`` + 1 period); end to end: the fake's last state
  published -> the first held set-point the fake received (the transport both ways added);
* freeze -> hold, our side: from when the guard could see it (its tracking error first beyond
  ``tracking_tolerance``: ``tracking_detectable``) -> the first held set-point sent (bound
  ``tracking_timeout`` + 1 period); end to end: the same, to the fake's receipt; and from the fault
  itself (the fake's freeze) to the fake's receipt. The host's times are in /controller/status
  ``drivers`` (``HostDrivers.driver_status``).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

KINDS = ("ros2_control", "sas")
PERIODS_MS = (1.0, 2.0, 4.0, 8.0)
ARMS = ("needle_arm", "light_guide_arm")
FOLLOW_S = 4.0          # s following before the stall (the set-point rate and latency window)


def _wait(cond, timeout, what, proc=None, last=None):
    end = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"launch ended ({proc.returncode}) waiting for {what}")
        if time.monotonic() > end:
            raise RuntimeError(f"timed out waiting for {what}" + (f" (last status: {last()})" if last else ""))
        time.sleep(0.01)


def _fake(kind: str, arm: str, period: float, cell):
    """One fake driver node (record on) for ``arm``, on the default topics of config/default.yaml."""
    from orbital_manipulation.ros.drivers.fakes import FakeRos2Control, FakeSas

    i = cell.names.index(arm)
    sl = cell.slices[i]
    common = dict(namespace=f"/{arm}", lag_periods=1, record=True)
    if kind == "ros2_control":
        return FakeRos2Control(cell.q0[sl], period, f"/{arm}/forward_position_controller/commands",
                               f"/{arm}/joint_states", [f"joint{k}" for k in range(1, 7)], **common)
    return FakeSas(cell.q0[sl], period, f"/{arm}/sas_driver", cell.lower[sl], cell.upper[sl], **common)


def fake_process(kind: str, arm: str, period: float, out: str) -> int:
    """A fake in a process of its own (a fake sharing this process's interpreter lock with the probe
    would be the bottleneck): stdin ``fault <name>`` sets its fault and answers the time and its last
    state's time (JSON); ``quit`` (or EOF) writes the set-points received to ``out`` and ends."""
    import rclpy

    from orbital_manipulation.core.cell import Cell
    from orbital_manipulation.core.parameters import load_shared
    from orbital_manipulation.ros.drivers.fake_cli import FAKE_PRIORITY, realtime_fake, spin_fake

    for w in realtime_fake(FAKE_PRIORITY):
        print(w, file=sys.stderr)
    rclpy.init()
    node = _fake(kind, arm, period, Cell.from_config(load_shared()["cell"]))
    done = threading.Event()

    def commands():
        for line in sys.stdin:
            words = line.split()
            if words[:1] == ["fault"]:
                node.fault = words[1]
                print(json.dumps({"t": time.monotonic(), "last_state": node.last_state_time}), flush=True)
            elif words[:1] == ["quit"]:
                break
        done.set()

    threading.Thread(target=commands, daemon=True).start()
    spin_fake(node, done.is_set)
    Path(out).write_text(json.dumps(node.received))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


class FakeChild:
    """The parent's handle on a ``fake_process``."""

    def __init__(self, kind, arm, period, work: Path):
        self.out = work / f"{arm}_{kind}_{1e3 * period:g}ms_received.json"
        self.period = period
        self.proc = subprocess.Popen([sys.executable, "-m", "orbital_manipulation.tools.bench.drivers", "--fake", kind,
                                      "--arm", arm, "--period", repr(period), "--out", str(self.out)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=dict(os.environ))
        self.received = []

    def fault(self, name: str) -> dict:
        self.proc.stdin.write(f"fault {name}\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(30)
            self.received = json.loads(self.out.read_text())
        except (OSError, ValueError, subprocess.TimeoutExpired):
            self.proc.kill()


class Rig:
    """The two fakes (child processes) and a probe here (controller status, resume)."""

    def __init__(self, kind: str, period: float, work: Path):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String
        from std_srvs.srv import Trigger

        from orbital_manipulation.ros.interfaces import absolute

        self.fakes = {a: FakeChild(kind, a, period, work) for a in ARMS}
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.probe = rclpy.create_node("bench_drivers_probe", context=self.ctx)
        self.status = []
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        self.probe.create_subscription(String, absolute("/controller/status"),
                                       lambda m: self.status.append(json.loads(m.data)), qos)
        self.resume = self.probe.create_client(Trigger, absolute("/controller/resume"))
        self.Trigger = Trigger
        self.ex.add_node(self.probe)
        self.thread = threading.Thread(target=self.ex.spin, daemon=True)
        self.thread.start()

    def driver(self, arm="needle_arm"):
        st = self.status[-1] if self.status else {}
        return st.get("drivers", {}).get(arm)

    def following(self, proc, timeout=30.0) -> int:
        """Until the needle's guard follows and the controller is ok; a hold the machine's load caused
        (a tracking fault needs /controller/resume) is resumed. Returns the resumes it took."""
        resumes, end = 0, time.monotonic() + timeout
        while not (self.driver() and self.driver()[0] == "following" and self.status[-1].get("ok")):
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"not following (last status: {self.driver()})")
            if self.driver() and "tracking fault" in self.driver()[1]:
                self.call_resume()
                resumes += 1
            time.sleep(0.05)
        return resumes

    def call_resume(self):
        _wait(self.resume.service_is_ready, 10, "/controller/resume")
        future = self.resume.call_async(self.Trigger.Request())
        _wait(future.done, 10, "the resume response")
        return future.result()

    def close(self):
        import rclpy

        for f in self.fakes.values():
            f.close()
        self.ex.shutdown(timeout_sec=5.0)
        self.thread.join(5.0)
        self.probe.destroy_node()
        rclpy.shutdown(context=self.ctx)


def first_received_after(fake, t):
    return next((tr for tr, _ in fake.received if tr >= t), math.nan)


def latency_ms(bag: Path, fake, offset_ns: int, t0: float, t1: float):
    """controller step -> driver receive (ms) of the needle's set-points received in [t0, t1]."""
    from orbital_manipulation.bags.io import read_bag
    from orbital_manipulation.bags.samples import joint_points
    from orbital_manipulation.bags.topics import PACKED_COMMAND_TOPIC

    data = read_bag(bag, [PACKED_COMMAND_TOPIC])
    stamps = {}
    for st, _names, position, _v in joint_points(data.get(PACKED_COMMAND_TOPIC)):
        if len(position):
            stamps.setdefault(tuple(float(v) for v in position[:6]), int(st))
    seen, out = set(), []
    for tr, values in fake.received:
        key = tuple(values)
        if t0 <= tr <= t1 and key in stamps and key not in seen:
            seen.add(key)
            out.append((tr * 1e9 + offset_ns - stamps[key]) * 1e-6)
    return np.asarray(out)


def measure(kind: str, period: float, work: Path) -> dict:
    cfg = work / f"{kind}_{1e3 * period:g}ms.yaml"
    section = {"period": period}
    cfg.write_text(yaml.safe_dump({"/**/arm_interface": {"ros__parameters": {kind: section}}}))
    bag = work / f"{kind}_{1e3 * period:g}ms"
    rig = Rig(kind, period, work)
    log = (work / f"{bag.name}.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "orbital_manipulation.cli", "launch", "--arms", kind, "--config",
                             str(cfg), "--duration", "0", "--connect-timeout", "60", "--quiet", "--bag", str(bag)],
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    offset_ns = time.time_ns() - time.monotonic_ns()
    needle = rig.fakes["needle_arm"]
    out = {"backend": kind, "period_ms": 1e3 * period}
    try:
        _wait(lambda: rig.status and rig.driver(), 120, "the graph", proc)
        spurious = rig.following(proc, 60)
        t0, d0 = time.monotonic(), rig.driver()
        time.sleep(FOLLOW_S)
        t1, d1 = time.monotonic(), rig.driver()
        out["setpoints_per_s"] = (d1[4] - d0[4]) / (d1[5] - d0[5])       # sent, the host's count and clock
        out["status_holds"] = sum(1 for st in rig.status if st.get("held"))
        # the stall (a status published before it may still arrive: wait for the hold begun after it)
        spurious += rig.following(proc)
        t_set = needle.fault("stall")["t"]
        _wait(lambda: rig.driver()[0] == "holding" and "stale" in rig.driver()[1] and rig.driver()[2] > t_set
              and rig.driver()[7] is not None, 10, "the stall hold's first set-point", proc, rig.driver)
        t_last = needle.fault("stall")["last_state"]
        d = rig.driver()
        t_hold = d[2]
        out["stall_to_hold_ms"] = (t_hold, t_last)
        out["stall_guard_ms"] = 1e3 * (d[7] - d[6])
        needle.fault("none")
        _wait(lambda: rig.driver()[5] > t_hold + 0.5, 20, "a status after the stall", proc, rig.driver)
        spurious += rig.following(proc)
        time.sleep(1.0)
        spurious += rig.following(proc)
        # the freeze
        t_fault = needle.fault("freeze")["t"]
        _wait(lambda: rig.driver()[0] == "holding" and "tracking" in rig.driver()[1] and rig.driver()[2] > t_fault
              and rig.driver()[7] is not None, 20, "the freeze hold's first set-point", proc, rig.driver)
        _, _, t_hold, t_detect, _, _, _, t_sent = rig.driver()
        out["freeze_guard_ms"] = 1e3 * (t_sent - t_detect)
        out["freeze_detectable_to_hold_ms"] = (t_hold, t_detect)
        out["freeze_fault_to_hold_ms"] = (t_hold, t_fault)
        needle.fault("none")
        res = rig.call_resume()
        out["resume"] = res.message
        out["load_holds_resumed"] = spurious
        time.sleep(0.5)
    finally:
        proc.send_signal(2)
        try:
            proc.wait(90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        rig.close()
        log.close()
    out["exit_code"] = proc.returncode
    # from the set-points the needle's fake received: the first held one after each hold began
    rx = [tr for tr, _ in needle.received if t0 <= tr <= t1]
    out["received_per_s"] = (len(rx) - 1) / (rx[-1] - rx[0]) if len(rx) > 1 else math.nan
    for key in ("stall_to_hold_ms", "freeze_detectable_to_hold_ms", "freeze_fault_to_hold_ms"):
        if isinstance(out.get(key), tuple):
            t_hold, t_from = out[key]
            out[key] = 1e3 * (first_received_after(needle, t_hold) - t_from)
    lat = latency_ms(bag, needle, offset_ns, t0, t1)
    out["latency_ms_p99"] = float(np.percentile(lat, 99)) if lat.size else math.nan
    out["latency_ms_median"] = float(np.median(lat)) if lat.size else math.nan
    out["latency_matched"] = int(lat.size)
    summary = json.loads((bag / "summary.json").read_text()) if (bag / "summary.json").is_file() else {}
    out["tracking_mm_median"] = summary.get("tracking_mm", {}).get("median", math.nan)
    out["safe"] = summary.get("safe")
    return out


def bounds(kind_row: dict, params: dict) -> dict:
    p = 1e-3 * kind_row["period_ms"]
    return {"rate": 1.0 / p, "latency_ms": 1e3 * (p + 1e-3), "stall_ms": 1e3 * (params["state_timeout"] + p),
            "freeze_ms": 1e3 * (params["tracking_timeout"] + p)}


def table(rows: list[dict], params: dict) -> list[str]:
    head = ("| backend | period ms | set-points/s (target) | received /s | latency p99 ms (bound) "
            "| needle tracking median mm | stall -> hold ms, ours (bound) | end to end "
            "| freeze detectable -> hold ms, ours (bound) | end to end | freeze fault -> hold ms | safe |")
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        b = bounds(r, params)
        g = r.get
        lines.append(f"| {r['backend']} | {r['period_ms']:g} | {g('setpoints_per_s', math.nan):.1f} "
                     f"({b['rate']:.0f}) | {g('received_per_s', math.nan):.1f} | "
                     f"{g('latency_ms_p99', math.nan):.2f} ({b['latency_ms']:.0f}) | "
                     f"{g('tracking_mm_median', math.nan):.3f} | {g('stall_guard_ms', math.nan):.1f} "
                     f"({b['stall_ms']:.0f}) | {g('stall_to_hold_ms', math.nan):.1f} | "
                     f"{g('freeze_guard_ms', math.nan):.1f} ({b['freeze_ms']:.0f}) | "
                     f"{g('freeze_detectable_to_hold_ms', math.nan):.1f} | "
                     f"{g('freeze_fault_to_hold_ms', math.nan):.1f} | {g('safe')} |")
    return lines


def run(kinds=KINDS, periods_ms=PERIODS_MS, keep: str | None = None) -> dict:
    from orbital_manipulation.core.config import merge_files, node_parameters
    from orbital_manipulation.core.parameters import NODE_SCHEMAS, validate_node

    data = merge_files(None)
    params = validate_node(node_parameters(data, "arm_interface", "/needle_arm"), NODE_SCHEMAS["arm_interface"])
    model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                  if ln.startswith("model name")), "?")
    machine = {"nproc": os.cpu_count(), "cpu": model, "load_average_start": list(os.getloadavg())}
    rows = []
    with tempfile.TemporaryDirectory(prefix="om_bench_drivers_") as tmp:
        work = keep or tmp
        Path(work).mkdir(parents=True, exist_ok=True)
        for kind in kinds:
            for ms in periods_ms:
                try:
                    rows.append(measure(kind, 1e-3 * ms, Path(work)))
                except RuntimeError as exc:
                    rows.append({"backend": kind, "period_ms": ms, "error": str(exc)})
                r = rows[-1]
                print(f"{kind} {ms:g} ms: " + json.dumps(r, default=float), flush=True)
    machine["load_average_end"] = list(os.getloadavg())
    lines = table(rows, params)
    print(f"machine: {machine['nproc']} CPUs, {model}; load average {machine['load_average_start'][0]:.1f} -> "
          f"{machine['load_average_end'][0]:.1f}")
    print("\n".join(lines))
    return {"machine": machine, "rows": rows, "table": lines}


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kinds", default=",".join(KINDS))
    p.add_argument("--periods", default=",".join(f"{v:g}" for v in PERIODS_MS), help="ms, comma separated")
    p.add_argument("--json", default=None)
    p.add_argument("--fake", choices=KINDS, help=argparse.SUPPRESS)
    p.add_argument("--arm", help=argparse.SUPPRESS)
    p.add_argument("--period", type=float, help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    p.add_argument("--keep", metavar="DIR", default=None, help="keep the bags and logs in DIR")
    a = p.parse_args(argv)
    # run directly (python -m ...), not through the cli: DDS stays on this machine all the same
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if a.fake:
        return fake_process(a.fake, a.arm, a.period, a.out)
    result = run(a.kinds.split(","), [float(v) for v in a.periods.split(",")], a.keep)
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
