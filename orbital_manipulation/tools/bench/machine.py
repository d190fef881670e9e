"""The bench's machine figures: step statistics, the machine's identity and speed, the floor any
loop of the graph's period gets here, the busy loops of the loaded runs, the compiled kernels'
first-use time and the BLAS variant run."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")


# ---------------------------------------------------------------- statistics
def summary_us(samples_s) -> dict:
    x = np.asarray(samples_s, float) * 1e6
    if x.size == 0:
        return {"median": float("nan"), "p90": float("nan"), "p99": float("nan"), "max": float("nan"),
                "mean": float("nan")}
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"median": float(p50), "p90": float(p90), "p99": float(p99), "max": float(x.max()),
            "mean": float(x.mean())}


def speed_index() -> dict:
    """Two fixed micro-benchmarks (best of 5), to compare runs made under different load: a pure
    Python loop and one small numpy product, in us."""
    import timeit

    a, J = np.ones(3), np.ones((3, 12))
    py = min(timeit.repeat("x = 0.0\nfor i in range(100): x += i * 0.5", number=2000, repeat=5)) / 2000
    nc = min(timeit.repeat(lambda: a @ J, number=20000, repeat=5)) / 20000
    return {"python_loop_100_us": py * 1e6, "numpy_small_matmul_us": nc * 1e6}


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy
    import pinocchio
    import proxsuite
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": numpy.__version__, "pinocchio": pinocchio.__version__, "proxsuite": proxsuite.__version__,
            "load_average": list(os.getloadavg()), "speed_index": speed_index(),
            "openblas_env": {k: os.environ[k] for k in OPENBLAS_VARS if k in os.environ}}
    try:
        from threadpoolctl import threadpool_info
        info["blas"] = [{k: d.get(k) for k in ("internal_api", "architecture", "num_threads", "version")}
                        for d in threadpool_info() if d.get("user_api") == "blas"]
    except ImportError:
        info["blas"] = "threadpoolctl not installed"
    return info


_FLOOR_LOOP = """
import json, os, struct, sys, time
rate, seconds, work, cpus, priority = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), \\
    json.loads(sys.argv[4]), int(sys.argv[5])
try:
    dma = open("/dev/cpu_dma_latency", "wb", buffering=0)
    dma.write(struct.pack("i", 0))
except OSError:
    dma = None
try:
    if cpus:
        os.sched_setaffinity(0, set(cpus))
    if priority > 0:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
except OSError:
    pass
T, n = 1.0 / rate, int(seconds * rate)
stamps = [0.0] * n
deadline = time.monotonic()
for k in range(n):
    deadline += T
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    now = time.monotonic()
    if now - deadline > T:
        deadline = now
    end = now + work
    while time.monotonic() < end:
        pass
    stamps[k] = time.monotonic()
print(json.dumps(stamps))
"""


def steal_ticks() -> int:
    """The machine's steal time so far (/proc/stat, USER_HZ ticks: time the hypervisor ran
    something else while a vCPU wanted to run); -1 where unknown."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return -1


def machine_floor(rate_hz: float, seconds: float, work_us: float = 300.0) -> dict:
    """What this machine gives any loop of the graph's period: a bare Python loop (no ROS, no
    GIL contention) of period 1/rate on the control host's loop CPUs and SCHED_FIFO priority,
    ``work_us`` of busy work per cycle, against absolute deadlines as the host's loop; its
    commands' figures as the graph's (``period_ms``, ``on_time_fraction``, ``achieved_rate_hz``),
    with the steal time the hypervisor took meanwhile. The graph's figures are then read against
    this floor, measured in the same bench, minutes apart."""
    from orbital_manipulation.core.config import default_config_path, node_parameters, read_parameter_file

    host = node_parameters(read_parameter_file(default_config_path()), "control_host")
    cpus = [int(c) for c in host.get("cpu_affinity", [])]
    cpus = [c for c in cpus if c < (os.cpu_count() or 1)]
    priority = int(host.get("sched_priority", 0))
    steal0, load0 = steal_ticks(), os.getloadavg()[0]
    proc = subprocess.run([sys.executable, "-c", _FLOOR_LOOP, str(rate_hz), str(seconds), str(work_us * 1e-6),
                           json.dumps(cpus), str(priority)], capture_output=True, text=True, timeout=seconds * 3 + 60)
    steal1 = steal_ticks()
    if proc.returncode != 0:
        raise RuntimeError(f"the floor loop failed: {proc.stderr.strip()[-300:]}")
    stamps = np.array(json.loads(proc.stdout))
    stamps = stamps[int(min(1.0, seconds / 10) * rate_hz):]          # the first second warms up
    dt = np.diff(stamps)
    T = 1.0 / rate_hz
    return {"achieved_rate_hz": float(dt.size / (stamps[-1] - stamps[0])),
            "on_time_fraction": float(np.mean(dt <= 1.5 * T)),
            "period_ms": {"median": float(np.median(dt) * 1e3), "p99": float(np.percentile(dt, 99) * 1e3),
                          "p999": float(np.percentile(dt, 99.9) * 1e3), "max": float(dt.max() * 1e3)},
            "cycles": int(dt.size), "work_us": work_us, "cpus": cpus, "sched_priority": priority,
            "steal_ms": None if steal0 < 0 else (steal1 - steal0) * 1e3 / os.sysconf("SC_CLK_TCK"),
            "load_average": [load0, os.getloadavg()[0]]}


def busy_loops(n: int = 2) -> list:
    """``n`` busy loops of the bench's own (one per core), the load of the ``--loaded`` runs."""
    procs = []
    for k in range(n):
        code = (f"import os\ntry:\n    os.sched_setaffinity(0, {{{k % (os.cpu_count() or 1)}}})\nexcept OSError:\n"
                "    pass\nwhile True:\n    pass\n")
        procs.append(subprocess.Popen([sys.executable, "-c", code]))
    return procs


_COMPILE_PROBE = """
import json, time
t0 = time.perf_counter()
from orbital_manipulation.core.cell import load_cell
from orbital_manipulation.core.controller import Controller
cell, params = load_cell()
t1 = time.perf_counter()
for mode in ("fixed", "orbital"):
    Controller(cell, params, mode=mode)
t2 = time.perf_counter()
for mode in ("fixed", "orbital"):
    Controller(cell, params, mode=mode)
t3 = time.perf_counter()
print(json.dumps((t2 - t1) - (t3 - t2)))
"""


def compile_seconds() -> tuple[float, float]:
    """First-use time of the compiled kernels, each in a fresh process: (with an empty numba
    cache, i.e. compiling; with the on-disk cache): the first construction of both modes'
    controllers minus a second one."""
    import tempfile

    out = []
    with tempfile.TemporaryDirectory(prefix="om_numba_cache_") as empty:
        for env_extra in ({"NUMBA_CACHE_DIR": empty}, {}):
            env = {**os.environ, **env_extra}
            proc = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], env=env, capture_output=True, text=True)
            try:
                out.append(float(json.loads(proc.stdout.strip().splitlines()[-1])))
            except (ValueError, IndexError):
                out.append(float("nan"))
    return out[0], out[1]


def openblas_unset_run(steps: int) -> dict:
    """The control-step figures again in a child process with OPENBLAS_CORETYPE and
    OPENBLAS_L2_SIZE both unset (for that command only), and which BLAS kernel it then runs."""
    import tempfile

    env = {k: v for k, v in os.environ.items() if k not in OPENBLAS_VARS}
    out = Path(tempfile.mkdtemp(prefix="om_bench_")) / "openblas_unset.json"
    cmd = [sys.executable, "-m", "orbital_manipulation.cli", "bench", "--no-graph", "--no-scaling",
           "--steps", str(steps), "--json", str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0 or not out.is_file():
        return {"error": proc.stderr[-500:]}
    data = json.loads(out.read_text())
    blas = data["machine"].get("blas")
    return {"control_step_us": data["control_step_us"],
            "blas": blas[0].get("architecture") if isinstance(blas, list) and blas else blas}

