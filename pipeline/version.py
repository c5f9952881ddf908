"""The code version recorded with every run: ``git describe`` of the checkout, else the package's."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from pipeline import __version__

__all__ = ["code_version"]

_ROOT = Path(__file__).resolve().parents[1]


@functools.cache
def code_version() -> str:
    """``<package version>+<git describe --always --dirty --tags>`` in a checkout, else the version."""
    try:
        proc = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=_ROOT,
                              capture_output=True, text=True, timeout=10)
        if proc.returncode == 0 and proc.stdout.strip():
            return f"{__version__}+{proc.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    return __version__
