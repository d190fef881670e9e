"""Style as a test: ruff (pyflakes, pycodestyle, import order; lines <= 120) over the package,
the tests and setup.py, with the repository's ruff.toml."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def ruff() -> list[str]:
    try:
        import ruff  # noqa: F401  (declared in the test extra)
    except ImportError:
        exe = shutil.which("ruff")
        if exe is None:
            pytest.fail("ruff is missing: pip install -e '.[test]' installs it")
        return [exe]
    return [sys.executable, "-m", "ruff"]


def test_ruff_is_clean():
    run = subprocess.run([*ruff(), "check", "--no-cache", "orbital_manipulation", "test", "setup.py"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr


def test_the_line_limit_is_enforced(tmp_path):
    """The lint can fail: a 121-character line is reported with the repository's settings."""
    bad = tmp_path / "long.py"
    bad.write_text("x = '" + "a" * 115 + "'\n")
    run = subprocess.run([*ruff(), "check", "--no-cache", "--config", str(REPO / "ruff.toml"), str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode != 0 and "E501" in run.stdout, run.stdout
