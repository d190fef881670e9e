"""The pip-only `ros2` equivalents (ros/clients.py) against a running control host: the CLI is run
as a user would (``python -m orbital_manipulation.cli ...``, its own process), a Probe listens to
what the host reports. Every wait is on a condition with a timeout."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import yaml
from node_helpers import DEFAULT, NodeProcess, Probe
from std_msgs.msg import String

#: s: the CLI's --timeout against the live host (a loaded 2-core machine starts a process slowly)
LIVE_TIMEOUT = "20"


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("clients")


@pytest.fixture(scope="module")
def host(logs):
    """The composed control host (with its haptic bridge) at 250 Hz, normal scheduling."""
    data = yaml.safe_load(DEFAULT.read_text())
    data["/**"]["ros__parameters"]["controller"]["rate_hz"] = 250.0
    hp = data["/**/control_host"]["ros__parameters"]
    hp.update(sched_priority=0, cpu_affinity=[], cpu_dma_latency_us=-1)
    path = logs / "host.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    proc = NodeProcess("control_host", logs, base=path)
    yield proc
    assert proc.stop() == 0, proc.output()


@pytest.fixture(scope="module")
def probe(host):
    from std_srvs.srv import Trigger

    p = Probe("clients_probe")
    p.status = []
    p.node.create_subscription(String, "/controller/status", p.status.append, 100)
    ready = p.node.create_client(Trigger, "/controller/hold")
    p.spin_until(lambda: ready.service_is_ready() and status(p).get("ok"), 90,
                 f"the control host tracking:\n{host.output()}")
    yield p
    p.close()


def status(probe) -> dict:
    return json.loads(probe.status[-1].data) if probe.status else {}


def cli(probe, *args, timeout=90.0):
    """Run the CLI, spinning the probe meanwhile; (exit code, stdout, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "orbital_manipulation.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if probe is None:
            proc.wait(timeout)
        else:
            probe.spin_until(lambda: proc.poll() is not None, timeout, f"`orbital_manipulation {' '.join(args)}`")
    finally:
        if proc.poll() is None:
            proc.kill()
    out, err = proc.communicate(timeout=10)
    return proc.returncode, out.strip(), err.strip()


def test_the_start_up_hold_of_both_arms_is_logged_at_info(probe, host):
    """Before the first command a hold is expected (ros/nodes/arm_interface.py ``_log_state``)."""
    lines = [ln for ln in host.output().splitlines() if "holding (no command yet)" in ln]
    assert len(lines) == 2 and all(ln.startswith("[INFO]") for ln in lines), lines


def test_hold_and_resume(probe):
    code, out, err = cli(probe, "hold", "--timeout", LIVE_TIMEOUT)
    assert code == 0 and "holding" in out, (out, err)
    probe.spin_until(lambda: "hold requested" in (status(probe).get("held") or ""), 20, "status held")
    code, out, err = cli(probe, "resume", "--timeout", LIVE_TIMEOUT)
    assert code == 0 and out == "resumed", (out, err)
    probe.spin_until(lambda: status(probe).get("ok"), 20, "status ok after resume")


def test_mode_switches(probe):
    code, out, err = cli(probe, "mode", "fixed", "--timeout", LIVE_TIMEOUT)
    assert code == 0 and "fixed" in out, (out, err)
    probe.spin_until(lambda: status(probe).get("mode") == "fixed", 20, "fixed mode")
    code, out, err = cli(probe, "mode", "orbital", "--timeout", LIVE_TIMEOUT)
    assert code == 0, (out, err)
    probe.spin_until(lambda: status(probe).get("mode") == "orbital", 20, "orbital mode")


def test_param_get_and_describe(probe):
    code, out, err = cli(probe, "param", "get", "/vfi_controller", "controller.rate_hz", "--timeout", LIVE_TIMEOUT)
    assert code == 0 and out == "250.0", (out, err)
    code, out, err = cli(probe, "param", "describe", "vfi_controller", "controller.rate_hz", "--timeout", LIVE_TIMEOUT)
    assert code == 0, (out, err)
    assert "type: double" in out and "read_only: true" in out and "range: [" in out, out
    code, out, err = cli(probe, "param", "get", "/vfi_controller", "no.such.key", "--timeout", LIVE_TIMEOUT)
    assert code == 1 and "no parameter no.such.key" in err, (out, err)


def test_param_set_a_live_parameter_and_a_read_only_one_is_refused(probe):
    """The bridge's ``scale`` is live (HapticBridge.LIVE); an integer is read as the real it sets."""
    code, out, err = cli(probe, "param", "set", "/haptic_bridge", "scale", "0.2", "--timeout", LIVE_TIMEOUT)
    assert code == 0 and out == "/haptic_bridge scale = 0.2", (out, err)
    code, out, err = cli(probe, "param", "get", "/haptic_bridge", "scale", "--timeout", LIVE_TIMEOUT)
    assert code == 0 and out == "0.2", (out, err)
    code, out, err = cli(probe, "param", "set", "/haptic_bridge", "scale", "1", "--timeout", LIVE_TIMEOUT)
    assert code == 0 and out == "/haptic_bridge scale = 1.0", (out, err)
    code, out, err = cli(probe, "param", "set", "/vfi_controller", "controller.rate_hz", "100",
                         "--timeout", LIVE_TIMEOUT)
    assert code == 1 and "read-only" in err, (out, err)
    code, out, err = cli(probe, "param", "get", "/vfi_controller", "controller.rate_hz", "--timeout", LIVE_TIMEOUT)
    assert out == "250.0", (out, err)


def test_a_missing_node_is_one_line_naming_it_and_exit_1(probe):
    code, out, err = cli(probe, "param", "get", "/no_such_node", "x", "--timeout", "1")
    assert code == 1 and "/no_such_node not found within 1 s" in err and len(err.splitlines()) == 1, (out, err)


@pytest.mark.parametrize("args", [("mode", "sideways"), ("param", "set", "/haptic_bridge", "scale", "{a: 1}"),
                                  ("param", "get", "/", "x"), ("hold", "--timeout", "0"),
                                  ("resume", "--timeout", "inf"), ("mode", "fixed", "--timeout", "nan")])
def test_a_bad_argument_is_exit_2_without_waiting_for_the_graph(args):
    code, out, err = cli(None, *args, timeout=60)
    assert code == 2 and err, (out, err)


def test_param_table_prints_the_parameter_reference():
    """`param table` needs no graph: it prints the generated reference, the committed one."""
    from pathlib import Path

    run = subprocess.run([sys.executable, "-m", "orbital_manipulation.cli", "param", "table"],
                         capture_output=True, text=True, timeout=60)
    committed = (Path(__file__).resolve().parents[2] / "docs/reference/parameters.md").read_text()
    assert run.returncode == 0 and run.stdout == committed, run.stderr
