"""ProxSuite, in the build chosen: ``OM_PROXSUITE_BUILD=auto|avx512|avx2|portable``.

ProxSuite's Python package ships three builds of the same solver and loads the most vectorised
one the CPU supports (``auto``, the default: fastest). The vectorised builds' reductions depend
on the memory alignment of the solver's internal work space, which changes from one solver
object to the next, so the same QP sequence can end with round-off differences (1e-19 rad/s
seen at the 9th step of a session) - and a closed loop with a step check, clamping and holds
amplifies them (2.6e-4 rad after 400 steps of a push session). The ``portable`` build
(SSE2 only, 16-byte vectors, which every allocation satisfies) is bit-reproducible: the
campaign and ``simulate --seed`` (its replay) use it, so a seed gives the same numbers on any
worker, scheduler and machine of the same architecture.

``import_proxsuite(build=None)`` returns the ``proxsuite`` module, loading the build asked for
(argument, else the environment variable) if ProxSuite is not imported yet; if another build is
already loaded in this process it raises ``RuntimeError`` naming it. ``loaded_build()`` names the
build in use.
"""

from __future__ import annotations

import os
import sys
import types

ENV = "OM_PROXSUITE_BUILD"
BUILDS = ("auto", "avx512", "avx2", "portable")
_MODULES = {"proxsuite_pywrap_avx512": "avx512", "proxsuite_pywrap_avx2": "avx2", "proxsuite_pywrap": "portable"}


def loaded_build() -> str | None:
    """'avx512', 'avx2' or 'portable' when ProxSuite is imported, else None."""
    mod = sys.modules.get("proxsuite")
    sub = getattr(mod, "_submodule", None) if mod is not None else None
    if sub is None:
        return None
    return _MODULES.get(sub.__name__.rsplit(".", 1)[-1], sub.__name__)


def import_proxsuite(build: str | None = None):
    build = build or os.environ.get(ENV, "auto") or "auto"
    if build not in BUILDS:
        raise ValueError(f"{ENV} must be one of {BUILDS}, got {build!r}")
    current = loaded_build()
    if current is not None:
        if build != "auto" and current != build:
            raise RuntimeError(f"ProxSuite's {current} build is already loaded in this process, {build} was asked "
                               f"for: set {ENV}={build} before the process imports the controller")
        return sys.modules["proxsuite"]
    if build != "auto" and "proxsuite.instructionset" not in sys.modules:
        # ProxSuite picks its build from proxsuite.instructionset's CPU checks: answer them
        choice = types.ModuleType("proxsuite.instructionset")
        choice.has_AVX512F = lambda: build == "avx512"
        choice.has_AVX2 = lambda: build in ("avx512", "avx2")
        sys.modules["proxsuite.instructionset"] = choice
        try:
            import proxsuite
        finally:
            del sys.modules["proxsuite.instructionset"]
    else:
        import proxsuite
    got = loaded_build()
    if build != "auto" and got != build:
        raise RuntimeError(f"ProxSuite's {build} build could not be loaded (got {got})")
    return proxsuite
