"""Secure by default: localhost-only discovery, no node opens a network port of its own.

One launcher run (the whole graph: recorder, two arm interfaces, controller, eye model, haptic
bridge, scripted device) is started with ``ROS_AUTOMATIC_DISCOVERY_RANGE`` *removed* from its
environment. Once the graph is connected, every node process is inspected through /proc
(psutil): it runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and holds no TCP socket at
all - no listening port, no HTTP or other server; its only inet sockets are the UDP sockets of
the DDS transport. Then one node is killed: the launcher must name it, stop the rest and exit
with code 1 (a dead node never leaves the graph half running).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import psutil
import pytest

from orbital_manipulation.ros.interfaces import EXECUTABLES, layout_nodes
from orbital_manipulation.ros.node import safe_environment

ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"


def test_entry_points_default_to_localhost_and_respect_an_explicit_choice(tmp_path):
    code = ("import os; from orbital_manipulation.ros.node import safe_environment; "
            "safe_environment(); print(os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'])")
    env = {k: v for k, v in os.environ.items() if k != ENV}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "LOCALHOST", out
    env[ENV] = "SUBNET"          # a multi-host deployment opts in explicitly
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "SUBNET", out

    from orbital_manipulation.ros.launch.config import child_environment

    saved = os.environ.pop(ENV, None)
    try:
        assert child_environment(tmp_path)[ENV] == "LOCALHOST"
    finally:
        if saved is not None:
            os.environ[ENV] = saved
    assert callable(safe_environment)


@pytest.fixture(scope="module")
def launch(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("security")
    env = {k: v for k, v in os.environ.items() if k != ENV}
    env["PYTHONUNBUFFERED"] = "1"
    log = open(tmp / "launch.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "orbital_manipulation.cli", "launch", "--duration", "0",
                             "--bag", str(tmp / "bag"), "--quiet", "--connect-timeout", "120"],
                            stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp)
    yield proc, tmp / "launch.log"
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            for c in psutil.Process(proc.pid).children(recursive=True):
                c.kill()
            proc.kill()
    log.close()


def _wait_for(path, text, proc, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = path.read_text()
        if text in out:
            return out
        if proc.poll() is not None:
            raise AssertionError(f"launcher exited ({proc.returncode}) before '{text}':\n{out}")
        time.sleep(0.2)   # polling a log file for a condition, not a synchronisation delay
    raise AssertionError(f"no '{text}' within {timeout} s:\n{path.read_text()}")


def _nodes(proc):
    """The node processes of the launcher (its children running a node console script)."""
    out = {}
    for c in psutil.Process(proc.pid).children(recursive=True):
        try:
            cmd = " ".join(c.cmdline())
        except psutil.NoSuchProcess:
            continue
        for name in EXECUTABLES:
            if f"/{name} " in cmd + " " or f".{name} " in cmd + " ":
                label = name if "__ns:=" not in cmd else cmd.split("__ns:=")[1].split()[0].strip("/") + "/" + name
                out[label] = c
    return out


def test_no_node_opens_a_network_port_and_all_run_localhost_only(launch):
    proc, log = launch
    _wait_for(log, "graph connected", proc, 240)
    nodes = _nodes(proc)
    assert {p.label for p, _ in layout_nodes("composed")} <= set(nodes), nodes   # the default layout
    report = {}
    for label, p in list(nodes.items()) + [("launcher", psutil.Process(proc.pid))]:
        if label != "launcher":
            # (the launcher sets it for its own monitor node in-process, os.environ.setdefault
            # before rclpy.init; /proc shows only the environment it was started with)
            environ = p.environ()
            assert environ.get(ENV) == "LOCALHOST", (label, environ.get(ENV))
        conns = p.net_connections(kind="inet")
        tcp = [c for c in conns if c.type == socket.SOCK_STREAM]
        assert not tcp, f"{label} holds TCP sockets: {tcp}"
        listening = [c for c in conns if c.status == psutil.CONN_LISTEN]
        assert not listening, f"{label} listens on {listening}"
        udp = [c for c in conns if c.type == socket.SOCK_DGRAM]
        # DDS (Fast DDS) talks over UDP; nothing is connected to a remote peer
        assert all(not c.raddr for c in udp), (label, udp)
        report[label] = sorted({c.laddr.ip for c in udp})
    print("\nUDP bind addresses per node:", report)


def test_launcher_names_a_dead_node_and_stops_the_rest(launch):
    proc, log = launch
    nodes = _nodes(proc)
    victim = nodes["eye_model"]
    others = [p for label, p in nodes.items() if label != "eye_model"]
    victim.kill()
    code = proc.wait(120)
    out = log.read_text()
    assert code == 1, out
    assert "eye_model exited with code" in out, out
    for p in others:
        assert not p.is_running() or p.status() == psutil.STATUS_ZOMBIE, f"{p} still running after the launcher"
