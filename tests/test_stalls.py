"""A frozen worker rank or a frozen run-log writer (SIGSTOP) ends the run instead of
holding it for good: exit 1 naming what stalled, or exit 75 on a SIGTERM; the log keeps
its committed generations and resumes to the uninterrupted run's history."""

import os
import signal
import subprocess
import time

import pytest
from mpi_util import REPO, rank_pid, stop_signal, wait_for_writer
from test_resume import (
    JOB,
    SLOW_SETS,
    _same_as_reference,
    _spawn,
    _wait_generations,
    reference,
    slow_run,
)

from distga.cli import main
from distga.runlog import RunReader

__all__ = ["reference", "slow_run"]  # test_resume's fixtures, shared

SLOW = SLOW_SETS  # the job of test_resume's slow_run (the reference), after JOB


def _writer_pid(out) -> int:
    with RunReader(out) as r:
        return int(str(r.attrs["writer"]).rpartition(":")[2])


def _finish(p, timeout: float = 60):
    """``p.communicate``; a run still going at ``timeout`` is killed (it hangs) and fails."""
    try:
        return p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        raise AssertionError(f"the run did not end within {timeout} s") from None


def _release(pid: int) -> None:
    """Kill a process this test froze, if the run left it behind."""
    for sig in (signal.SIGKILL, signal.SIGCONT):
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return


def _resume_matches(out, reference) -> None:
    assert main(["resume", str(out), "--quiet"]) == 0
    _same_as_reference(out, reference)


def _frozen_run(out, stall: float, n, freeze, job=JOB):
    """Start the SLOW settings of ``job`` with ``parallel.stall_seconds = stall``, freeze
    the process ``freeze(out)`` names once 3 generations are in; the process and the
    frozen pid."""
    args = ["run", job, "--out", str(out), *SLOW, "--set", f"parallel.stall_seconds={stall}"]
    p = _spawn([*args, "--set", "parallel.stall_factor=1"], n=n)
    _wait_generations(out, 3, p)
    pid = freeze(out)
    os.kill(pid, signal.SIGSTOP)
    return p, pid


def _sigterm_while_frozen(out, n, freeze, job=JOB) -> None:
    """A run whose process ``freeze(out)`` is frozen (no stall limit in sight), then the
    stop signal (to mpiexec, which forwards it to the ranks): it must exit 75 within 10 s."""
    p, pid = _frozen_run(out, 600, n, freeze, job)
    try:
        time.sleep(1.0)  # rank 0 is waiting for the frozen process by now
        t0 = time.monotonic()
        p.send_signal(stop_signal() if n else signal.SIGTERM)
        _, err = _finish(p)
        took = time.monotonic() - t0
    finally:
        _release(pid)
    assert p.returncode == 75, err
    assert took < 10, took


@pytest.mark.mpi
def test_a_frozen_worker_ends_the_run_naming_its_rank(tmp_path, reference):
    out = tmp_path / "w.h5"
    p, pid = _frozen_run(out, 2, 2, lambda o: rank_pid(o, 1))
    try:
        _, err = _finish(p)
    finally:
        _release(pid)
    assert p.returncode == 1, err
    assert "rank 1 has not answered" in err and "Traceback" not in err, err
    with RunReader(out) as r:
        assert r.status == "failed" and "rank 1" in r.attrs["stop_reason"]
        assert r.generations >= 3
    _resume_matches(out, reference)


@pytest.mark.mpi
def test_sigterm_during_a_worker_stall_exits_75_soon(tmp_path, reference):
    out = tmp_path / "t.h5"
    _sigterm_while_frozen(out, 2, lambda o: rank_pid(o, 1))
    with RunReader(out) as r:
        assert r.status == "interrupted" and r.generations >= 3
    _resume_matches(out, reference)


@pytest.mark.slow  # real processes, a stall waited out
def test_a_frozen_writer_ends_the_run_naming_it(tmp_path, reference):
    out = tmp_path / "f.h5"
    p, pid = _frozen_run(out, 2, None, _writer_pid)
    try:
        _, err = _finish(p)
    finally:
        _release(pid)
    assert p.returncode == 1, err
    assert f"writer process (pid {pid}) has not answered" in err, err
    assert len(err.strip().splitlines()) == 1, err
    wait_for_writer(out)
    with RunReader(out) as r:
        assert r.generations >= 3
    _resume_matches(out, reference)


@pytest.mark.slow
@pytest.mark.parametrize("n", [None, pytest.param(2, marks=pytest.mark.mpi)])
def test_sigterm_during_a_writer_stall_exits_75_soon(tmp_path, reference, n):
    out = tmp_path / "s.h5"
    _sigterm_while_frozen(out, n, _writer_pid)
    wait_for_writer(out)
    with RunReader(out) as r:
        assert r.generations >= 3
    _resume_matches(out, reference)


ISLANDS = str(REPO / "jobs" / "islands-ring.toml")  # 2 islands: rank 1 leads island 1


@pytest.mark.mpi
def test_a_frozen_island_leader_ends_the_run_naming_its_rank(tmp_path):
    out = tmp_path / "i.h5"
    p, pid = _frozen_run(out, 2, 2, lambda o: rank_pid(o, 1), ISLANDS)
    try:
        _, err = _finish(p)
    finally:
        _release(pid)
    assert p.returncode == 1, err
    assert "rank 1 (the leader of island 1's ranks [1]) has not answered" in err
    assert "Traceback" not in err, err
    with RunReader(out) as r:
        assert r.status == "failed" and "rank 1" in r.attrs["stop_reason"]
        done = r.generations
    assert done >= 3
    assert main(["resume", str(out), "--quiet"]) == 0
    with RunReader(out) as r:
        assert r.status in ("converged", "max_generations") and r.generations > done


@pytest.mark.mpi
def test_sigterm_during_an_island_leader_stall_exits_75_soon(tmp_path):
    out = tmp_path / "t.h5"
    _sigterm_while_frozen(out, 2, lambda o: rank_pid(o, 1), ISLANDS)
    with RunReader(out) as r:
        assert r.status == "interrupted" and r.generations >= 3
