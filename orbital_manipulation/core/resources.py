"""Where the package's data (config/, urdf/) lives: source tree, pip prefix or ament index."""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "orbital_manipulation"


def share_dir() -> Path:
    """The folder holding ``config/`` and ``urdf/``.

    Looked up in order: ``$ORBITAL_MANIPULATION_SHARE``; the source tree (editable install or
    a checkout); ``<prefix>/share/orbital_manipulation`` (pip or colcon install); the ament index.
    """
    env = os.environ.get("ORBITAL_MANIPULATION_SHARE")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[2])
    candidates.append(Path(sys.prefix) / "share" / PACKAGE)
    # colcon install: <install>/<pkg>/lib/pythonX.Y/site-packages/<pkg>/resources.py
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidates.append(parent / "share" / PACKAGE)
    for c in candidates:
        if (c / "config" / "default.yaml").is_file():
            return c
    try:  # a real ROS 2 workspace
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(PACKAGE))
    except Exception as exc:  # noqa: BLE001 - report every lookup we tried
        raise FileNotFoundError(
            f"cannot find {PACKAGE}'s config/ and urdf/ (tried {[str(c) for c in candidates]})"
        ) from exc


def share_path(*parts: str) -> Path:
    return share_dir().joinpath(*parts)


def resolve(path: str) -> Path:
    """A path from a parameter file: absolute, or relative to the package's share folder."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else share_path(path)
