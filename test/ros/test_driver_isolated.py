"""The driver tests whose 1 ms threads run in the test process (driver_fakes_cases.py: the fakes, the
guarded backends and their senders in one interpreter; driver_graph_cases.py: the whole graph with its
probe), each in a fresh pytest process; the connection cases with one CPU kept busy by a niced
spinning process.

On an idle VM of the kind CI runs on, a vCPU that went idle wakes up to hundreds of ms late, even with
the PM QoS request the driver connections hold (/dev/cpu_dma_latency 0): the connection cases' sender
threads, sharing one interpreter with the fakes, then made 20-60 set-points a second of 250 and every
test of a hold failed; with one core kept busy they pass, as they do on a loaded machine
(docs/notebook/drivers_measured.md). The graph cases need no busy core since the control host's loop
thread sends the set-points and the fakes run in processes of their own at SCHED_FIFO where granted
(three runs in a row on the idle machine, same page). The tests and every assertion in them are
unchanged; what an idle driver host needs is a known limit of that page.
"""

import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


@pytest.fixture
def busy_core(request):
    if not request.param:
        yield
        return
    spin = subprocess.Popen(["nice", "-n", "19", sys.executable, "-c", "while True: pass"])
    yield
    spin.kill()
    spin.wait(10)


@pytest.mark.parametrize("module, busy_core", [("driver_fakes_cases.py", True), ("driver_graph_cases.py", False)],
                         indirect=["busy_core"])
def test_in_a_fresh_interpreter(module, busy_core):
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(HERE / module)],
                         cwd=HERE.parents[1], capture_output=True, text=True, timeout=1200)
    tail = run.stdout.strip().splitlines()[-1:] if run.stdout.strip() else []
    assert run.returncode == 0 and tail and " passed" in tail[0] and "failed" not in tail[0], \
        run.stdout[-8000:] + run.stderr[-2000:]
