"""The MPI launcher of this environment, for the scripts and tests that start MPI jobs
(the standard library only: finding it starts no MPI)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path


def mpiexec_command(exe: str | None = None) -> list[str] | None:
    """The command that launches MPI jobs here: ``exe``, else the ``mpiexec`` beside this
    Python (the MPI wheel's), else the one on PATH (a cluster's), with the flags Open
    MPI needs to run as root and with more ranks than cores; None if there is none."""
    if exe is None:
        beside = Path(sys.executable).parent / "mpiexec"
        exe = str(beside) if beside.exists() else shutil.which("mpiexec")
        if exe is None:
            return None
    v = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    if "Open MPI" in v.stdout + v.stderr or "OpenRTE" in v.stdout + v.stderr:
        return [exe, "--allow-run-as-root", "--oversubscribe"]
    return [exe]
