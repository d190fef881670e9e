"""The compiler of the control step's kernels: numba ``@njit(cache=True)`` (docs/reference/compiled_stack.md).

``kernel`` compiles a function on its first call (never at import) and caches the machine code
on disk (``__pycache__`` next to the source, or numba's user-wide cache when that is not
writable; ``NUMBA_CACHE_DIR`` moves it). numba keys a function's cache on its own source file
only, so a kernel that calls a kernel of another module would keep stale code after that module
changes: ``refresh_stale_caches`` (run once per process, at the first controller) drops the
cache of every kernel older than the newest kernel source file, and the kernels compile again.
"""

from __future__ import annotations

import os

from numba import njit

_KERNELS = []          # every dispatcher made by ``kernel``, for refresh_stale_caches
_REFRESHED = [False]


def kernel(function):
    """``numba.njit(cache=True)``: compiled on first call, cached on disk."""
    dispatcher = njit(cache=True)(function)
    _KERNELS.append(dispatcher)
    return dispatcher


def _sources() -> list[str]:
    return sorted({d.py_func.__code__.co_filename for d in _KERNELS})


def refresh_stale_caches() -> int:
    """Drop the on-disk cache of every kernel older than the newest kernel source file (numba does
    not see changes in the modules a kernel calls into); returns how many were dropped. Uses
    numba's FunctionCache internals defensively: without them it does nothing."""
    if _REFRESHED[0]:
        return 0
    _REFRESHED[0] = True
    try:
        newest = max(os.stat(f).st_mtime for f in _sources())
    except (OSError, ValueError):
        return 0
    dropped = 0
    for d in _KERNELS:
        try:
            index = d._cache._cache_file._index_path
            if os.path.exists(index) and os.stat(index).st_mtime < newest:
                d._cache.flush()
                dropped += 1
        except (AttributeError, OSError):
            continue
    return dropped
