"""Fan-out of independent tasks on Dask (``dask.distributed``): the campaign and both studies.

By default an in-process ``LocalCluster``: one single-threaded worker *process* per core
(``--workers N`` to choose), scheduler and workers listening on 127.0.0.1 only, no dashboard
(nothing is served off this machine; the scheduler's small HTTP server - health and metrics
routes, no dashboard - listens on 127.0.0.1 too). ``--scheduler tcp://HOST:8786`` connects to an existing
cluster instead, e.g. on this machine::

    dask scheduler --host 127.0.0.1 --port 8786 --dashboard-address 127.0.0.1:8787
    dask worker tcp://127.0.0.1:8786 --nworkers 2 --nthreads 1 --host 127.0.0.1

(the workers must import the same ``orbital_manipulation``: same venv, same PYTHONPATH).
Tasks carry everything they need (the parameter file as text, not a path), so workers on
other machines work too. Results come back as they finish (``as_completed``).

A scheduler that cannot be reached raises ``ConnectionError`` naming it.
``add_arguments(parser)`` adds ``--workers`` / ``--scheduler``; ``check_arguments(args)``
validates them (``ValueError`` with the option's name); ``cluster(args)`` is a context manager
yielding a connected ``Client``; ``run_unordered(client, fn, items)`` yields
``(item, result)`` in completion order. ``worker_cache(key, make)`` keeps one object per
worker process (a loaded cell) across tasks.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
import warnings

from orbital_manipulation.tools.arguments import positive_int

_SCHEDULER = re.compile(r"^(tcp|tls|inproc|ws|wss)://[^\s/]+(:\d+)?$")
_CACHE: dict = {}


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:          # not Linux
        return max(1, os.cpu_count() or 1)


def scheduler_address(text: str) -> str:
    """argparse type: a Dask scheduler address ``tcp://HOST:PORT``."""
    import argparse

    if not _SCHEDULER.match(text or ""):
        raise argparse.ArgumentTypeError(f"expected a scheduler address like tcp://127.0.0.1:8786, got {text!r}")
    return text


def add_arguments(p, default_workers_help: str = "one per core") -> None:
    g = p.add_argument_group("distribution (Dask)")
    g.add_argument("--workers", type=positive_int, default=None,
                   help=f"worker processes of the local Dask cluster (default: {default_workers_help})")
    g.add_argument("--scheduler", type=scheduler_address, default=None, metavar="ADDRESS",
                   help="use an existing Dask cluster, e.g. tcp://127.0.0.1:8786 (started with "
                        "`dask scheduler --host 127.0.0.1` and `dask worker tcp://127.0.0.1:8786`)")


def check_arguments(args) -> None:
    if getattr(args, "scheduler", None) and getattr(args, "workers", None):
        raise ValueError("--workers chooses the size of the local cluster; with --scheduler the cluster "
                         "has the workers it was started with (give one of them)")


@contextlib.contextmanager
def cluster(args=None, workers: int | None = None, scheduler: str | None = None, quiet: bool = True):
    """A Dask ``Client``: on ``scheduler`` if given, else on a new local cluster of ``workers``
    single-threaded processes bound to 127.0.0.1 without a dashboard (closed on exit)."""
    import logging

    from dask.distributed import Client, LocalCluster

    if args is not None:
        workers = workers or getattr(args, "workers", None)
        scheduler = scheduler or getattr(args, "scheduler", None)
    if quiet:   # the cluster's INFO lines (ports, nanny restarts) are not the user's output
        for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.core",
                     "distributed.worker", "distributed.http.proxy"):
            logging.getLogger(name).setLevel(logging.WARNING)
        # at close on a loaded machine: "Worker process still alive after 4.0 seconds, killing"
        logging.getLogger("distributed.nanny").setLevel(logging.ERROR)
    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ConnectionError(f"cannot connect to the Dask scheduler at {scheduler}: {exc}") from exc
        with client:
            yield client
        return
    n = workers or default_workers()
    with warnings.catch_warnings():   # another cluster holds 8787: Dask moves its HTTP server (health) to a free port
        warnings.filterwarnings("ignore", message="Port 8787 is already in use", category=UserWarning)
        lc = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          scheduler_port=0, dashboard_address=None, worker_dashboard_address=None,
                          silence_logs=logging.WARNING if quiet else False)
    with lc, Client(lc) as client:
        yield client


def describe(client) -> str:
    """'2 workers (local cluster tcp://127.0.0.1:40123)'."""
    info = client.scheduler_info()
    n = len(info.get("workers", {}))
    return f"{n} worker{'s' if n != 1 else ''} at {client.scheduler.address}"


def run_unordered(client, fn, items, *, window: int | None = None):
    """Submit ``fn(item)`` for every item, yield ``(item, result)`` as each finishes.

    At most ``window`` tasks are in flight (default: 4 per worker), so a campaign of 10^5
    sessions never holds 10^5 futures, and an interrupted one has little work lost.
    A task that raised re-raises here.
    """
    from dask.distributed import as_completed

    items = iter(items)
    nworkers = max(1, len(client.scheduler_info().get("workers", {})))
    window = window or 4 * nworkers
    pending = {}
    ac = as_completed()
    for item in items:
        fut = client.submit(fn, item, pure=False)
        pending[fut.key] = item
        ac.add(fut)
        if len(pending) >= window:
            break
    for fut in ac:
        item = pending.pop(fut.key)
        result = fut.result()
        fut.release()
        nxt = next(items, _END)
        if nxt is not _END:
            f2 = client.submit(fn, nxt, pure=False)
            pending[f2.key] = nxt
            ac.add(f2)
        yield item, result


_END = object()


def worker_cache(key, make):
    """One ``make()`` per worker process and key (e.g. a cell loaded from a parameter text)."""
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def config_text(path) -> str | None:
    """The parameter file's text (sent with every task), None for the embedded default."""
    if path is None:
        return None
    with open(path) as f:
        return f.read()


def load_cell_from_text(text: str | None):
    """``load_cell`` of a parameter file given as text (cached per worker process)."""
    from orbital_manipulation.core.cell import load_cell

    def make():
        if text is None:
            return load_cell()
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        path = os.path.join(tempfile.gettempdir(), f"om_config_{os.getuid()}_{digest}.yaml")
        if not os.path.exists(path):
            tmp = f"{path}.{os.getpid()}"
            with open(tmp, "w") as f:
                f.write(text)
            os.replace(tmp, path)
        return load_cell(path)

    return worker_cache(("cell", text), make)
