"""How to open a recording: the `rerun` viewer command as this installation has it."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path


def rerun_command() -> str:
    """`rerun` when it is on PATH, else the one installed beside this Python (`.venv/bin/rerun`, which a
    new user's shell does not find unless the venv is activated)."""
    if shutil.which("rerun") is not None:
        return "rerun"
    beside = Path(sys.executable).parent / "rerun"
    if not beside.exists():
        return "rerun"
    try:
        return str(beside.relative_to(Path.cwd()))
    except ValueError:  # not under the working directory
        return str(beside)
