"""A full device: at the log's creation, mid-run and in the repair copy of a killed
log, one or two lines naming the path and "no space left", and a log that resumes to
the uninterrupted run's history once there is room. Needs a small tmpfs (root)."""

import os
import signal
import subprocess
import time

import pytest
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

pytestmark = pytest.mark.slow  # real processes: the whole suite runs these, the fast tier not

__all__ = ["reference", "slow_run"]  # test_resume's fixtures, shared

SLOW = SLOW_SETS  # the job of test_resume's slow_run (the reference), after JOB


@pytest.fixture
def small_fs(tmp_path):
    """A tmpfs of 160 KiB at ``tmp_path / "fs"``, unmounted after the test."""
    where = tmp_path / "fs"
    where.mkdir()
    try:
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(where)],
            check=True,
            capture_output=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError) as e:
        pytest.skip(f"cannot mount a tmpfs here (needs root and mount rights): {e}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def _fill(folder, leave: int):
    """A file that leaves ``leave`` bytes free in ``folder``'s file system."""
    st = os.statvfs(folder)
    filler = folder / "filler"
    filler.write_bytes(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
    return filler


def _grow(folder, size: str = "4m") -> None:
    subprocess.run(["mount", "-o", f"remount,size={size}", str(folder)], check=True, timeout=30)


def _one_or_two_lines(err: str, path) -> None:
    lines = err.strip().splitlines()
    assert 1 <= len(lines) <= 2, err
    assert "no space left" in err and str(path) in err and "Traceback" not in err, err


def _run(out, *more):
    cmd = ["run", JOB, "--out", str(out), *SLOW, *more]
    p = _spawn(cmd)
    _, err = p.communicate(timeout=120)
    return p.returncode, err


def test_a_full_device_at_creation_is_one_line_and_leaves_nothing(small_fs):
    out = small_fs / "r.h5"
    _fill(small_fs, 8 << 10)
    code, err = _run(out)
    assert code == 1, err
    _one_or_two_lines(err, out)
    assert sorted(p.name for p in small_fs.iterdir()) == ["filler"]


def test_a_device_full_mid_run_is_one_line_and_the_log_resumes(small_fs, reference):
    out = small_fs / "r.h5"
    code, err = _run(out)
    assert code == 1, err
    _one_or_two_lines(err, out)
    with RunReader(out) as r:
        assert 1 <= r.generations < len(reference[0]["genomes"])
    _grow(small_fs)
    assert main(["resume", str(out), "--quiet"]) == 0
    _same_as_reference(out, reference)


def test_no_room_for_the_repair_copy_is_one_line_and_keeps_the_log(small_fs, tmp_path, reference):
    killed = tmp_path / "k.h5"
    p = _spawn(["run", JOB, "--out", str(killed), *SLOW])
    _wait_generations(killed, 3, p)
    with RunReader(killed) as r:
        writer = int(str(r.attrs["writer"]).rpartition(":")[2])
    os.kill(writer, signal.SIGKILL)  # the writer first: nothing closes the log
    p.kill()
    p.communicate(timeout=30)
    time.sleep(0.2)
    out = small_fs / "k.h5"
    out.write_bytes(killed.read_bytes())
    before = out.read_bytes()
    filler = _fill(small_fs, 4 << 10)
    q = _spawn(["resume", str(out), "--quiet"])
    _, err = q.communicate(timeout=120)
    assert q.returncode == 1, err
    _one_or_two_lines(err, out)
    assert out.read_bytes() == before
    assert sorted(p.name for p in small_fs.iterdir()) == ["filler", "k.h5"]
    filler.unlink()
    _grow(small_fs)
    assert main(["resume", str(out), "--quiet"]) == 0
    _same_as_reference(out, reference)
