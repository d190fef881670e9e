"""Real-time scheduling for the control loop's threads (docs/reference/control_host.md): SCHED_FIFO and CPU
affinity (``apply_realtime``), the sleep that keeps the GIL (``sleep_holding_gil``), the
publisher thread's CPUs and the PM QoS CPU latency request."""

from __future__ import annotations

import ctypes
import os
import time


def apply_realtime(priority: int, cpus: list[int]) -> list[str]:
    """SCHED_FIFO ``priority`` (0: leave the scheduling alone) and CPU affinity ``cpus`` ([]: any)
    for the calling thread. Returns the warnings (what the OS refused; normal scheduling then)."""
    warnings = []
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except (OSError, ValueError) as exc:
            warnings.append(f"CPU affinity {cpus} refused ({exc}); the loop runs on any CPU")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"SCHED_FIFO priority {priority} refused ({exc}; it needs root or CAP_SYS_NICE); "
                            "the loop runs with normal scheduling")
    return warnings


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


# ctypes.PyDLL, unlike CDLL, keeps the GIL during the call: the sleep that holds it
_clock_nanosleep = ctypes.PyDLL(None).clock_nanosleep
_clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
_TIMER_ABSTIME, _EINTR = 1, 4


def threads() -> list[tuple[int, str]]:
    """(thread id, name) of every thread of this process (Linux /proc; [] elsewhere)."""
    out = []
    try:
        for tid in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{tid}/comm") as f:
                out.append((int(tid), f.read().strip()))
    except OSError:
        pass
    return out


def sleep_holding_gil(until: float) -> None:
    """Sleep until ``until`` (``time.monotonic()`` s, i.e. CLOCK_MONOTONIC) without releasing the
    GIL: no other Python thread of the process runs meanwhile (``clock_nanosleep``, absolute).
    Returns at once when ``until`` has passed."""
    sec = int(until)
    ts = _Timespec(sec, int((until - sec) * 1e9))
    while _clock_nanosleep(time.CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(ts), None) == _EINTR:
        pass


def publisher_cpus(placement: str, loop_cpus) -> set | None:
    """The publisher thread's CPUs: the loop's (``"loop"``) or the others (``"others"``, which it
    inherits from the thread that starts it); None: leave it alone (no loop CPUs configured).

    On the loop's CPUs the publisher runs only while the loop sleeps (FIFO one below it) and
    every GIL hand-over between the two stays on one CPU. Off them, each hand-over is a wake-up
    across CPUs, and the publisher competes with the other processes for the other CPU
    (measured: docs/reference/control_host.md)."""
    if not loop_cpus or placement != "loop":
        return None
    return set(int(c) for c in loop_cpus)


def request_cpu_latency(us: int, log=None):
    """Hold a PM QoS CPU latency request of ``us`` microseconds (``/dev/cpu_dma_latency``, as
    cyclictest does) while the returned file stays open; -1: none. A loop that sleeps between
    cycles otherwise wakes on a cold core and its cycle costs more CPU (docs/reference/control_host.md).
    Refused (no root): one warning, None."""
    if us < 0:
        return None
    import struct

    try:
        f = open("/dev/cpu_dma_latency", "wb", buffering=0)
        f.write(struct.pack("i", us))
        return f
    except OSError as exc:
        if log is not None:
            log.warning(f"CPU latency request of {us} us refused ({exc}); idle CPUs may sleep between cycles")
        return None
