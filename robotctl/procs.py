"""Starting this repository's helper processes (`python -m <module>`): the simulator server,
the torque guardian, teleop's commit worker."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# The directory holding the packages, so a child imports them however the parent did
# (installed, editable, or run from a checkout).
REPO_ROOT = str(Path(__file__).resolve().parents[1])


def python_module(module: str, *args: str, **popen_kwargs) -> subprocess.Popen:
    """Popen of `python -m module args...` with this interpreter and REPO_ROOT first on
    PYTHONPATH; popen_kwargs go to Popen unchanged."""
    env = dict(popen_kwargs.pop("env", None) or os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (REPO_ROOT, env.get("PYTHONPATH")) if p)
    return subprocess.Popen([sys.executable, "-m", module, *args], env=env, **popen_kwargs)
