"""The provenance line every benchmark result file opens with: the command that wrote it, the code
revision and the machine."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def written_by(command: str) -> str:
    """``Written by `COMMAND` at code revision REV; machine: ARCH, N cores, Python X.Y.Z`` (no final stop)."""
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()
    return (f"Written by `{command}` at code revision {rev}; machine: {platform.machine()}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}")
