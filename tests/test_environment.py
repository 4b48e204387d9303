"""Runs in awkward surroundings: closed or full standard streams, a read-only install,
a locale that is not UTF-8, long names, links, and a kill while the log is being made."""

import os
import shutil
import signal
import stat
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mpi_util import REPO

from distga import _numba_cache
from distga.cli import main
from distga.outcome import failure_reason
from distga.runlog import RunLogError, RunReader, WriterProcess, repair

ACTIVE = str(REPO / "jobs" / "paper-active.toml")
SMALL = ["--set", "problem.t_end=1.0", "--set", "ga.population=20", "--set", "ga.max_generations=4"]


def _shell(script: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "-c", script], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


def _distga(out, *extra) -> str:
    args = " ".join([ACTIVE, *SMALL, "--out", str(out), *extra])
    return f"'{sys.executable}' -m distga run {args}"


def _finished(out, generations=4):
    with RunReader(out) as r:
        return r.status == "max_generations" and r.generations == generations


@pytest.mark.slow
def test_closed_standard_input_and_output_do_not_take_the_writers_pipes(tmp_path):
    """Started from cron or with ``<&- >&-``: the pipes to the writer get numbers 0 and 1,
    which the child's own standard streams would replace."""
    out = tmp_path / "closed.h5"
    p = _shell(f"exec <&- >&-; {_distga(out)}")
    assert p.returncode == 0, p.stderr
    assert _finished(out)


@pytest.mark.slow
def test_output_to_a_full_device_ends_the_printing_not_the_run(tmp_path):
    out = tmp_path / "full.h5"
    p = _shell(f"{_distga(out)} > /dev/full")
    assert p.returncode == 0, p.stderr
    assert _finished(out)
    q = _shell(f"'{sys.executable}' -m distga info '{out}' > /dev/full")
    assert q.returncode == 1 and "cannot write the output" in q.stderr
    assert "damaged" not in q.stderr


@pytest.mark.slow
def test_a_job_file_is_read_as_utf8_in_any_locale(tmp_path):
    job = tmp_path / "utf8.toml"
    job.write_text(open(ACTIVE).read() + "# N·s/m, Ω\n", encoding="utf-8")
    out = tmp_path / "u.h5"
    env = dict(os.environ, PYTHONUTF8="0", LC_ALL="C", LANG="C")
    p = subprocess.run(
        [sys.executable, "-m", "distga", "run", str(job), *SMALL, "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=REPO,
    )
    assert p.returncode == 0, p.stderr
    assert _finished(out)


def test_numba_gets_a_cache_folder_where_it_would_find_none(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", "")  # unset for the code, put back after
    monkeypatch.delitem(sys.modules, "numba")
    monkeypatch.setattr(_numba_cache.tempfile, "gettempdir", lambda: str(tmp_path))
    writable = {"tree": False, "user": False}

    real_usable = _numba_cache._usable

    def usable(folder):  # numba's two places as the test says, any other one as it is
        if os.path.basename(folder) in ("__pycache__", "numba"):
            return writable["tree" if folder.endswith("__pycache__") else "user"]
        return real_usable(folder)

    monkeypatch.setattr(_numba_cache, "_usable", usable)
    _numba_cache.ensure_cache_dir()
    mine = tmp_path / f"distga-numba-{os.getuid()}"
    assert os.environ["NUMBA_CACHE_DIR"] == str(mine)
    assert stat.S_IMODE(os.stat(mine).st_mode) == 0o700
    os.chmod(mine, 0o777)  # as if another user had made it for us: not taken
    os.environ["NUMBA_CACHE_DIR"] = ""
    _numba_cache.ensure_cache_dir()
    other = os.environ["NUMBA_CACHE_DIR"]
    assert other != str(mine) and os.path.basename(other).startswith("distga-numba-")
    assert stat.S_IMODE(os.stat(other).st_mode) == 0o700
    os.rmdir(other)
    for where in ("tree", "user"):  # either of numba's own places: left to numba
        os.environ["NUMBA_CACHE_DIR"] = ""
        writable[where] = True
        _numba_cache.ensure_cache_dir()
        assert os.environ["NUMBA_CACHE_DIR"] == ""
        writable[where] = False


def test_the_writer_child_runs_the_copy_of_distga_that_started_it(tmp_path):
    """Rank 0 may load distga from a folder it put on ``sys.path`` itself, where the
    child's own path would find another copy (an editable install, a checkout)."""
    copy = tmp_path / "elsewhere"
    shutil.copytree(
        REPO / "distga", copy / "distga", ignore=shutil.ignore_patterns("*.nbi", "*.nbc")
    )
    with open(copy / "distga" / "runlog" / "child.py", "a") as fh:  # this copy's mark
        fh.write("\n\ndef writer_identity():\n    return 'the-copy:1'\n")
    code = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(copy)!r})
        import distga
        from distga.runlog import WriterProcess
        import time
        w = WriterProcess()
        args = [b""]
        while len(args) < 5:  # the child's own, once its exec is through
            time.sleep(0.01)
            args = open(f"/proc/{{w._proc.pid}}/cmdline", "rb").read().split(b"\\0")
        print(args[4].decode())
        w.create({str(tmp_path / "c.h5")!r}, {{"job": "x"}}, n_islands=1, population=2,
                 genome_length=2, n_var=1, n_constraints=1, n_peaks=1, n_ranks=1)
        w.close()
        """
    )
    p = subprocess.run(
        [sys.executable, "-I", "-c", code], capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == str(copy / "distga")
    with RunReader(tmp_path / "c.h5") as r:
        assert r.attrs["writer"] == "the-copy:1"


# a log with many populations takes a while to make: long enough to kill its writer then
MANY = dict(n_islands=300, population=2, genome_length=2, n_var=1, n_constraints=1, n_peaks=1)


@pytest.mark.slow
@pytest.mark.parametrize("existing", [False, True])
def test_a_writer_killed_while_it_makes_the_log_leaves_none_behind(tmp_path, existing):
    """A node failure or the OOM killer while the datasets are made: no half-made log
    appears (one would be unreadable and refused by ``--resume``), and a log that
    ``--overwrite`` was replacing is still there, whole."""
    out = tmp_path / "made.h5"
    if existing:
        assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet"]) == 0
        before = out.read_bytes()
    w = WriterProcess()
    w._call("create", str(out), {"job": "x"}, reply=True, overwrite=existing, n_ranks=1, **MANY)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".made.h5.*.creating")):
        assert time.monotonic() < deadline, "the log was not being made"
        time.sleep(0.002)
    os.kill(w._proc.pid, signal.SIGKILL)
    with pytest.raises(RunLogError, match="ended unexpectedly"):
        w._answers()
    w.abandon()
    if existing:
        assert out.read_bytes() == before
    else:
        assert not out.exists()
        p = _shell(_distga(out, "--quiet"))  # the batch scripts then start it again
        assert p.returncode == 0, p.stderr
        assert _finished(out)


def _killed_log(path):
    """A log of 3 generations whose writer was killed (marked open for writing)."""
    code = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_writer_process import SHAPES, _write
        from distga.runlog import WriterProcess
        w = WriterProcess().create({str(path)!r}, {{"job": "x"}}, **SHAPES)
        _write(w, 3)
        w._answers()
        os.kill(w._proc.pid, signal.SIGKILL)
        """
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_repair_keeps_links_permissions_and_long_names(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    target = real / ("r" * 250 + ".h5")  # room for no suffix: the temporary name is short
    _killed_log(target)
    os.chmod(target, 0o640)
    link = tmp_path / "link.h5"
    link.symlink_to(target)
    assert repair(link) == 3
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o640
    with RunReader(target) as r:
        assert r.generations == 3 and r.f["populations/0/genomes"].shape[0] == 3
    assert sorted(p.name for p in real.iterdir()) == [target.name]


def test_repair_leaves_a_cleanly_closed_log_as_it_is(tmp_path):
    out = tmp_path / "clean.h5"
    assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet"]) == 0
    inode, data = os.stat(out).st_ino, out.read_bytes()
    assert repair(out) == 4
    assert os.stat(out).st_ino == inode and out.read_bytes() == data


def test_a_failure_reason_keeps_the_error_at_the_end_of_a_traceback():
    text = "writing the run log x.h5 failed:\nTraceback (most recent call last):\n"
    text += '  File "a.py", line 1, in f\n' * 40
    # as h5py words a failed write: the time in it ends a line
    text += "OSError: [Errno 27] Can't synchronously write data (file write failed: time = "
    text += "Mon Dec 14 06:00:00 2026\n, filename = 'x.h5', error message = 'File too large')\n"
    reason = failure_reason(RunLogError(text))
    assert reason.startswith(
        "RunLogError: writing the run log x.h5 failed: ... OSError: [Errno 27]"
    )
    assert reason.endswith("error message = 'File too large')") and 'File "a.py"' not in reason
    long = failure_reason(ValueError("a" * 400 + "b" * 500))
    assert len(long) == 500 and long.startswith("ValueError: aaa") and long.endswith("bbb")


def test_out_paths_the_file_system_refuses_are_one_line(tmp_path, capsys):
    code = main(["run", ACTIVE, "--out", str(tmp_path / ("x" * 300 + ".h5"))])
    assert code == 2 and "File name too long" in capsys.readouterr().err


def test_a_read_only_log_is_not_overwritten_or_resumed(tmp_path, capsys, monkeypatch):
    out = tmp_path / "ro.h5"
    assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet"]) == 0
    real_access = os.access  # root may write anything: stand in for another user
    monkeypatch.setattr(
        os,
        "access",
        lambda p, mode: False if str(p) == str(out) and mode == os.W_OK else real_access(p, mode),
    )
    assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet", "--overwrite"]) == 2
    assert "is read-only, so it cannot be overwritten" in capsys.readouterr().err
    assert main(["resume", str(out)]) == 0  # finished: nothing to write
    assert "already finished" in capsys.readouterr().out
    import h5py

    with h5py.File(out, "r+") as f:
        f.attrs["status"] = "interrupted"
    assert main(["resume", str(out), "--quiet"]) == 2
    assert "is read-only, so it cannot be resumed" in capsys.readouterr().err
    with RunReader(out) as r:
        assert r.generations == 4 and np.isfinite(r.best()["objective"])


def _marked_running_elsewhere(tmp_path):
    """A finished log made to read as one that a writer on another host is writing."""
    import h5py

    out = tmp_path / "remote.h5"
    assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet"]) == 0
    with h5py.File(out, "r+") as f:
        f.attrs["status"] = "running"
        f.attrs["writer"] = "a-host-that-is-not-this-one:4242"
    return out


@pytest.mark.slow
def test_a_log_that_a_writer_on_another_host_keeps_changing_is_left_alone(
    tmp_path, capsys, monkeypatch
):
    """On a shared file system the writer's process cannot be looked up: its log changing
    (every generation, and every few seconds while it waits) says it is alive."""
    import threading

    import h5py

    from distga import runcheck

    monkeypatch.setattr(runcheck, "STALE_SECONDS", 1.0)
    out = _marked_running_elsewhere(tmp_path)
    data = out.read_bytes()
    done = threading.Event()

    def heartbeat():
        while not done.wait(0.2):
            os.utime(out)

    beat = threading.Thread(target=heartbeat)
    beat.start()
    try:
        for extra, doing in ((["--overwrite"], "overwritten"), (["--resume"], "resumed")):
            assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet", *extra]) == 2
            err = capsys.readouterr().err
            assert "its writer on a-host-that-is-not-this-one" in err and doing in err
    finally:
        done.set()
        beat.join()
    assert out.read_bytes() == data
    # its host died: the log stopped changing, a moment ago (watched for 1 s), or long ago
    for age in (0.0, 5.0):
        t0 = time.monotonic()
        os.utime(out, (time.time() - age,) * 2)
        assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet", "--overwrite"]) == 0
        assert _finished(out)
        with h5py.File(out, "r+") as f:
            f.attrs["status"] = "running"
            f.attrs["writer"] = "a-host-that-is-not-this-one:4242"
        if age == 0.0:
            assert time.monotonic() - t0 > 1.0


@pytest.mark.slow
def test_a_waiting_writer_touches_its_log(tmp_path):
    from distga.runlog.child import HEARTBEAT_SECONDS

    out = tmp_path / "beat.h5"
    w = WriterProcess().create(out, {"job": "x"}, n_ranks=1, **{**MANY, "n_islands": 1})
    try:
        old = time.time() - 100
        os.utime(out, (old, old))
        time.sleep(HEARTBEAT_SECONDS + 1.5)
        assert time.time() - os.stat(out).st_mtime < HEARTBEAT_SECONDS + 1.0
    finally:
        w.close()


def test_a_log_replaced_while_its_run_writes_it_fails_the_run(tmp_path):
    """A second run's ``--overwrite`` (or a deletion) while the first one writes: the
    first one says so at its close (or within a heartbeat) instead of ending well."""
    out = tmp_path / "taken.h5"
    w = WriterProcess().create(out, {"job": "x"}, n_ranks=1, **{**MANY, "n_islands": 1})
    os.replace(_new_file(tmp_path), out)
    with pytest.raises(RunLogError, match="deleted or replaced by another process"):
        w.close()


def _new_file(tmp_path):
    p = tmp_path / "other"
    p.write_bytes(b"another run's log")
    return p


def test_overwrite_keeps_the_permissions_and_a_link_loop_is_one_line(tmp_path, capsys):
    out = tmp_path / "shared.h5"
    assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet"]) == 0
    os.chmod(out, 0o664)
    assert main(["run", ACTIVE, *SMALL, "--out", str(out), "--quiet", "--overwrite"]) == 0
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o664
    loop = tmp_path / "loop.h5"
    loop.symlink_to(loop)
    for extra in ([], ["--overwrite"]):
        assert main(["run", ACTIVE, "--out", str(loop), *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "loop.h5" in err
