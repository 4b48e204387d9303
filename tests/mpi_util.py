"""Launch real ``mpiexec`` subprocesses with a timeout (so a hang fails instead of freezing)."""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
from pathlib import Path

from distga.mpiexec import mpiexec_command

REPO = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=1)
def _launcher() -> tuple[str, ...]:
    cmd = mpiexec_command(os.environ.get("DISTGA_TEST_MPIEXEC") or None)
    if cmd is None:
        raise RuntimeError("no mpiexec beside this Python or on PATH")
    return tuple(cmd)


def mpiexec() -> list[str]:
    """The mpiexec of this environment (the MPI wheel's), with the flags it needs."""
    return list(_launcher())


def open_mpi() -> bool:
    """Whether this environment's launcher is Open MPI's."""
    return "--oversubscribe" in mpiexec()


def stop_signal():
    """SIGTERM, or SIGUSR1 under Open MPI, whose launcher kills its ranks on SIGTERM and
    exits 1 (docs/parallel.md); SIGUSR1 it passes on and returns the ranks' 75."""
    import signal

    return signal.SIGUSR1 if open_mpi() else signal.SIGTERM


def own_lines(stderr: str) -> list[str]:
    """The non-blank lines of ``stderr`` less the launcher's own banners (Open MPI frames
    its "exited with non-zero status" notice in lines of dashes)."""
    lines, inside = [], False
    for ln in stderr.splitlines():
        if re.fullmatch(r"-{40,}", ln.strip()):
            inside = not inside
        elif ln.strip() and not inside:
            lines.append(ln)
    return lines


def rank_pid(out, rank: int) -> int:
    """The pid of MPI rank ``rank`` of the run writing ``out`` (from /proc)."""
    keys = {f"{v}={rank}".encode() for v in ("PMI_RANK", "OMPI_COMM_WORLD_RANK")}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmd = fh.read()
            with open(f"/proc/{d}/environ", "rb") as fh:
                env = set(fh.read().split(b"\0"))
        except OSError:
            continue
        if str(out).encode() in cmd and keys & env:
            return int(d)
    raise AssertionError(f"no rank {rank} found for {out}")


def distga_cmd() -> list[str]:
    return [sys.executable, "-m", "distga"]


def run(
    args: list[str],
    n: int | None = None,
    timeout: float = 240,
    env: dict | None = None,
    cwd: Path | None = None,
) -> subprocess.CompletedProcess:
    """``distga ARGS`` on ``n`` MPI ranks (``None``: no mpiexec at all)."""
    cmd = distga_cmd() + args
    if n is not None:
        cmd = mpiexec() + ["-n", str(n)] + cmd
    full_env = dict(os.environ, PYTHONUNBUFFERED="1")
    full_env.update(env or {})
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, env=full_env, cwd=cwd or REPO
    )


def run_python(code: str, n: int, timeout: float = 240, env: dict | None = None):
    cmd = mpiexec() + ["-n", str(n), sys.executable, "-c", code]
    full_env = dict(os.environ, PYTHONUNBUFFERED="1", DISTGA_MPI="1")
    full_env.update(env or {})
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, env=full_env, cwd=REPO
    )


def wait_for_writer(path, timeout: float = 30.0) -> None:
    """Wait until the run log's writer process has closed ``path`` and exited.

    A killed run's writer finishes the log after the launcher is gone: MPICH's launcher
    waits for it (it holds rank 0's stderr), Open MPI's may return first.
    """
    import time

    from distga.runlog import RunReader, writer_state

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with RunReader(path) as r:
                if writer_state(str(r.attrs["writer"])) != "alive":
                    return
        except Exception:  # opened while the writer closes it: look again
            pass
        time.sleep(0.05)
    raise AssertionError(f"the writer of {path} did not finish within {timeout} s")
