"""The launcher's child processes: one node process each, its output logged, and the ordered stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from orbital_manipulation.ros.launch.config import NodeSpec


class Child:
    """One node process; its merged stdout/stderr goes to a log file and WARN/ERROR lines to us."""

    def __init__(self, spec: NodeSpec, cmd, env, log_path: Path, echo: bool):
        self.spec = spec
        self.log_path = log_path
        self.log = log_path.open("w")
        self.tail: list[str] = []
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True, bufsize=1,
                                     start_new_session=True)   # Ctrl-C reaches only the launcher
        self.echo = echo
        self.stopping = False
        self.thread = threading.Thread(target=self._pump, daemon=True)
        self.thread.start()

    def _pump(self):
        for line in self.proc.stdout:
            self.log.write(line)
            self.tail = (self.tail + [line.rstrip()])[-20:]
            if line.startswith("viewer: open "):       # the browser view's URL (launch --view)
                sys.stdout.write(f"\r\033[K{line.strip()}\n")
                sys.stdout.flush()
            elif self.echo and not self.stopping and ("[ERROR]" in line or "[WARN]" in line or "Traceback" in line):
                sys.stderr.write(f"\r\033[K[{self.spec.label}] {line.strip()}\n")
        self.log.flush()

    def poll(self):
        return self.proc.poll()

    def cpu_seconds(self) -> float | None:
        """User + system CPU time of the node so far (Linux /proc), None if unknown."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return None

    def signal(self, sig):
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout):
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def close(self):
        self.thread.join(timeout=2.0)
        try:
            self.log.close()
        except Exception:
            pass


def stop_children(children: list[Child], timeout: float = 8.0) -> dict:
    """SIGINT, then SIGTERM, then SIGKILL; every node before the recorder. Returns {label: code}."""
    codes = {}
    groups = [[c for c in children if c.spec.name != "recorder"], [c for c in children if c.spec.name == "recorder"]]
    for c in children:
        c.stopping = True                 # shutdown tracebacks of half-started nodes are noise
    for group in groups:
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            alive = [c for c in group if c.poll() is None]
            if not alive:
                break
            for c in alive:
                c.signal(sig)
            deadline = time.monotonic() + wait
            for c in alive:
                c.wait(max(0.0, deadline - time.monotonic()))
            if sig != signal.SIGINT:
                for c in alive:
                    if c.poll() is not None:
                        print(f"  {c.spec.label} needed {signal.Signals(sig).name}", file=sys.stderr)
        for c in group:
            codes[c.spec.label] = c.poll()
            c.close()
    return codes

