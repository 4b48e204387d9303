"""A run killed while it stops on a signal (Open MPI 4.1's launcher sends the ranks
SIGTERM, then SIGKILL a second later): the log is ``interrupted``, not ``failed``."""

import signal
import subprocess
import time

import pytest
from mpi_util import REPO, distga_cmd, wait_for_writer

from distga.runlog import UNFINISHED, RunReader

pytestmark = pytest.mark.slow  # real processes: the whole suite runs these, the fast tier not

ACTIVE = str(REPO / "jobs" / "paper-active.toml")
# about a second a generation: the kill lands well inside the one after the signal
SLOW = ["--set", "problem.repeat=300", "--set", "cache.scope=none", "--quiet"]


def _generations(out) -> int:
    try:
        with RunReader(out) as r:
            return r.generations
    except Exception:  # not made yet, or read while written
        return 0


def test_a_run_killed_while_it_stops_is_left_interrupted(tmp_path):
    out = tmp_path / "r.h5"
    p = subprocess.Popen(
        distga_cmd() + ["run", ACTIVE, "--out", str(out), *SLOW],
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        deadline = time.monotonic() + 300
        while _generations(out) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _generations(out) >= 2, p.stderr.read() if p.poll() is not None else ""
        p.send_signal(signal.SIGTERM)  # just after a commit: the next takes a second
        time.sleep(0.2)
        p.kill()
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        err = p.communicate(timeout=60)[1]
    assert p.returncode == -signal.SIGKILL
    wait_for_writer(out)
    with RunReader(out) as r:
        assert r.status == "interrupted", (r.status, r.attrs["stop_reason"], err)
        assert "killed while it stopped" in r.attrs["stop_reason"]
        assert r.generations >= 2 and r.status in UNFINISHED  # resumable
    assert "the log is closed with status interrupted" in err
