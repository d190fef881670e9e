"""ProxSuite objects still referenced at interpreter exit are released (core/qp.py ``release_all``):
nanobind reports none leaked, even for a controller a daemon thread keeps alive to the end."""

import os
import subprocess
import sys
from pathlib import Path

SCRIPT = """
import threading, time
from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
cell, params = load_cell()
ctl = Controller(cell, params)
assert ctl.step(cell.q0, cell.tips(cell.q0)[0][0]).ok
threading.Thread(target=lambda c=ctl: time.sleep(60), daemon=True).start()   # alive at exit
"""


def test_a_controller_alive_at_exit_leaks_no_proxsuite_instances():
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "leaked" not in run.stderr, run.stderr
