"""Helpers for tests that run the installed node console scripts as real processes over DDS.

``NodeProcess`` starts ``.venv/bin/<node> --ros-args --params-file default.yaml [...]`` with its
output in a file; ``Probe`` is an rclpy node in the test process (own context) that records
messages and waits on conditions with a timeout (never fixed sleeps).
"""

from __future__ import annotations

import atexit
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
DEFAULT = REPO / "config" / "default.yaml"


def write_params(path: Path, sections: dict) -> Path:
    """A parameter file with ``{section: {key: value}}`` (ros__parameters added)."""
    path.write_text(yaml.safe_dump({k: {"ros__parameters": v} for k, v in sections.items()}, sort_keys=False))
    return path


_STARTED: list = []


@atexit.register
def _kill_leftovers():
    """A failed test must not leave node processes behind (they would load the machine)."""
    for proc in _STARTED:
        if proc.poll() is None:
            proc.kill()


class NodeProcess:
    def __init__(self, node: str, log_dir: Path, *params_files, ns: str | None = None, remap=(), label=None,
                 base=DEFAULT):
        self.label = label or (node if ns is None else f"{ns.strip('/')}_{node}")
        self.log_path = Path(log_dir) / f"{self.label}.log"
        exe = [str(BIN / node)]
        if not (BIN / node).is_file():   # an entry point not installed as a console script (yet)
            module = (f"orbital_manipulation.ros.{node}" if node == "control_host"
                      else f"orbital_manipulation.ros.nodes.{node}")
            exe = [sys.executable, "-m", module]
        args = exe + ["--ros-args"]
        for f in ([base] if base else []) + list(params_files):
            args += ["--params-file", str(f)]
        if ns:
            args += ["-r", f"__ns:={ns}"]
        for r in remap:
            args += ["-r", r]
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, env=dict(os.environ))
        _STARTED.append(self.proc)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def stop(self, sig=signal.SIGINT, timeout=15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
                self._log.close()
                raise AssertionError(f"{self.label} did not stop within {timeout} s on {sig!r}:\n{self.output()}")
        self._log.close()
        return self.proc.returncode

    def wait(self, timeout=30.0) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            raise AssertionError(f"{self.label} still running after {timeout} s:\n{self.output()}")
        finally:
            self._log.close()


class Probe:
    """An rclpy node of the test process in its own context."""

    def __init__(self, name="probe"):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.msgs: dict[str, list] = {}

    def record(self, msgtype, topic, qos=None, keep=True):
        from orbital_manipulation.ros.msgs import RECORD

        self.msgs.setdefault(topic, [])
        store = self.msgs[topic]

        def cb(msg):
            store.append(msg) if keep else (store.clear(), store.append(msg))

        return self.node.create_subscription(msgtype, topic, cb, qos or RECORD)

    def latched(self, msgtype, topic):
        from orbital_manipulation.ros.msgs import LATCHED

        return self.record(msgtype, topic, LATCHED)

    def spin_until(self, cond, timeout=20.0, what="condition"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return
            self.spin_batch()
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def spin_batch(self, n: int = 50) -> None:
        """Take in up to ``n`` ready callbacks (waiting at most 20 ms for the first): the streams of
        several nodes arrive faster than one callback per condition check could keep up with."""
        self.executor.spin_once(timeout_sec=0.02)
        for _ in range(n - 1):
            self.executor.spin_once(timeout_sec=0.0)

    def call(self, srvtype, name, request, timeout=20.0, resend=5.0):
        """Call a service and wait for its response. A request sent just after discovery can lose
        its response: ``service_is_ready`` says this client matched the server, not that the
        server's response writer matched this client yet (a discovery race of ROS 2 services; a
        fresh-clone CI run once waited 30 s for a response that never came). So an unanswered
        request is sent again every ``resend`` s; every service the tests call is idempotent."""
        client = self.node.create_client(srvtype, name)
        self.spin_until(lambda: client.service_is_ready(), timeout, f"service {name}")
        deadline = time.monotonic() + timeout
        futures, sent = [client.call_async(request)], time.monotonic()
        while time.monotonic() < deadline:
            for future in futures:
                if future.done():
                    return future.result()
            if time.monotonic() - sent >= resend:
                futures.append(client.call_async(request))
                sent = time.monotonic()
            self.spin_batch()
        raise AssertionError(f"timed out after {timeout} s waiting for response of {name} "
                             f"({len(futures)} request(s) sent)")

    def close(self):
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class LaunchProcess:
    """`orbital_manipulation launch ARGS` as a subprocess (``python -m orbital_manipulation.cli``),
    its output read by a thread; ``connected`` is set at the launcher's "graph connected" line."""

    def __init__(self, args, cwd):
        self.lines: list[str] = []
        self.connected = threading.Event()
        self.proc = subprocess.Popen([sys.executable, "-m", "orbital_manipulation.cli", "launch", *map(str, args)],
                                     cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if line.startswith("graph connected"):
                self.connected.set()

    def wait_connected(self, timeout=150.0):
        deadline = time.monotonic() + timeout
        while not self.connected.wait(0.2):
            assert self.proc.poll() is None and time.monotonic() < deadline, self.output
        return self

    def finish(self, timeout=120.0, interrupt=False):
        """The exit code; SIGINT first when ``interrupt``, and when it has not ended in ``timeout``."""
        if interrupt and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(60)
        self.thread.join(5)
        return self.proc.returncode

    @property
    def output(self):
        return "\n".join(self.lines)
