"""Runs that survive: SIGTERM and resume, SIGKILL at random moments, live reading."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mpi_util import REPO, mpiexec, rank_pid, stop_signal, wait_for_writer

from distga.cli import main
from distga.runlog import RunReader

JOB = str(REPO / "jobs" / "paper-active.toml")
FIELDS = ("genomes", "designs", "objective", "constraints", "fitness", "best_index", "new_analyses")


def _spawn(args, n=None, env=None):
    cmd = [sys.executable, "-m", "distga", *args]
    if n:
        cmd = mpiexec() + ["-n", str(n)] + cmd
    return subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})),
        start_new_session=True,
    )


def _wait_generations(path, k, proc, timeout=120):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        if path.exists():
            try:
                with RunReader(path) as r:
                    if r.generations >= k:
                        return r.generations
            except Exception:
                pass
        time.sleep(0.05)
    raise AssertionError("run did not progress")


# some 15 new designs a generation, each 150 analyses long: 0.05-0.1 s a generation
SLOW_REPEAT = 150
# slow_run's job, as arguments after the paper job's file
SLOW_SETS = ["--seed", "4", "--quiet", "--set", f"problem.repeat={SLOW_REPEAT}"]
SLOW_SETS += ["--set", "ga.population=40", "--set", "ga.max_generations=40"]


@pytest.fixture(scope="module")
def slow_run(job_file):
    """``run`` of the paper job at 0.05-0.1 s a generation (repeat), so that signals land
    mid-run: the arguments before ``--out``."""
    changes = {
        "seed": 4,
        "problem": {"repeat": SLOW_REPEAT},
        "ga": {"population": 40, "max_generations": 40},
    }
    return ["run", str(job_file(changes)), "--quiet"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, slow_run):
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    assert main([*slow_run, "--out", str(out)]) == 0
    with RunReader(out) as r:
        return {k: v for k, v in r.population().items() if k in FIELDS}, r.best(), r.status


def _same_as_reference(path, reference):
    ref, best, status = reference
    with RunReader(path) as r:
        got = r.population()
        r.check_sums(None)  # a resumed log's checksums hold, on any number of ranks
        assert r.status == status
        for k in FIELDS:
            assert np.array_equal(got[k], ref[k]), k
        assert np.array_equal(r.best()["design"], best["design"])
        assert r.best()["objective"] == best["objective"]


@pytest.mark.mpi
def test_repeats_of_the_signal_within_a_second_keep_exit_75(tmp_path, slow_run):
    """A scheduler and mpiexec both deliver the time-limit signal: repeats within the
    debounce second, which land while the ranks shut down, must not kill them (Python puts
    the default action back before MPI finalises). The first goes to mpiexec, which
    forwards it; the repeats to the ranks, as a scheduler sends them (repeats to MPICH's
    mpiexec itself can kill the launcher as its ranks end: docs/troubleshooting.md)."""
    out = tmp_path / "r.h5"
    p = _spawn([*slow_run, "--out", str(out)], n=2)
    _wait_generations(out, 3, p)
    ranks = [rank_pid(out, r) for r in (0, 1)]
    p.send_signal(stop_signal())
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.9 and p.poll() is None:
        time.sleep(0.05)
        for pid in ranks:
            try:
                os.kill(pid, stop_signal())
            except ProcessLookupError:  # that rank has ended
                pass
    _, err = p.communicate(timeout=30)
    assert p.returncode == 75, err
    with RunReader(out) as r:
        assert r.status == "interrupted" and r.generations >= 3


@pytest.mark.slow
@pytest.mark.parametrize(
    "ranks,then",
    [
        (None, None),
        pytest.param(2, 2, marks=pytest.mark.mpi),
        pytest.param(None, 2, marks=pytest.mark.mpi),  # resumed on more ranks
        pytest.param(2, None, marks=pytest.mark.mpi),  # ... and on fewer
    ],
)
def test_sigterm_then_resume_gives_the_uninterrupted_run(
    tmp_path, slow_run, reference, ranks, then
):
    out = tmp_path / "t.h5"
    p = _spawn([*slow_run, "--out", str(out)], n=ranks)
    _wait_generations(out, 5, p)
    t0 = time.monotonic()
    os.killpg(p.pid, stop_signal()) if ranks else p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert time.monotonic() - t0 < 10
    assert p.returncode == 75, err
    with RunReader(out) as r:
        assert r.status == "interrupted" and 5 <= r.generations < len(reference[0]["genomes"])
        done = r.generations
    cmd = ["resume", str(out), "--quiet"]
    if then:
        q = _spawn(cmd, n=then)
        _, err = q.communicate(timeout=120)
        assert q.returncode == 0, err
    else:
        assert main(cmd) == 0
    _same_as_reference(out, reference)
    with RunReader(out) as r:  # each generation's ranks, and their designs add up
        t, new = r.timing(), r.population()["new_analyses"]
        counts = np.array([ranks or 1] * done + [then or 1] * (r.generations - done))
        assert np.array_equal(t["n_ranks"], counts)
        assert t["rank_designs"].shape == (r.generations, counts.max())
        assert np.array_equal(t["rank_designs"].sum(axis=1), new)
        assert int(r.attrs["n_ranks"]) == (then or 1)


@pytest.mark.slow
@pytest.mark.parametrize(
    "ranks,delays", [(None, (0.3, 1.1, 2.3)), pytest.param(2, (0.7, 1.9), marks=pytest.mark.mpi)]
)
def test_sigkill_at_random_moments_then_resume(tmp_path, slow_run, reference, ranks, delays):
    rng = np.random.default_rng(len(delays))
    for i, base in enumerate(delays):
        out = tmp_path / f"k{i}.h5"
        p = _spawn([*slow_run, "--out", str(out)], n=ranks)
        _wait_generations(out, 1, p)
        time.sleep(base + rng.random() * 0.2)
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate(timeout=30)
        wait_for_writer(out)
        with RunReader(out) as r:  # readable after the kill, every committed row intact
            g = r.generations
            assert g >= 1
            got = r.population()
            for k in ("genomes", "objective"):
                assert np.array_equal(got[k], reference[0][k][:g])
        if ranks:
            q = _spawn(["resume", str(out), "--quiet"], n=ranks)
            _, err = q.communicate(timeout=120)
            assert q.returncode == 0, err
        else:
            assert main(["resume", str(out), "--quiet"]) == 0
        _same_as_reference(out, reference)


@pytest.mark.slow
def test_live_reader_and_info_see_growing_consistent_generations(tmp_path, slow_run, capsys):
    out = tmp_path / "live.h5"
    p = _spawn([*slow_run, "--out", str(out)])
    _wait_generations(out, 1, p)
    seen, infos = [], []
    with RunReader(out) as r:
        while p.poll() is None and len(seen) < 200:
            g = r.refresh()
            data = r.population()
            assert (
                len(data["genomes"]) == g
                and (data["new_analyses"] + data["cache_hits"] == 40).all()
            )
            seen.append(g)
            if len(seen) % 5 == 1:  # distga info reads the running file too
                assert main(["info", str(out)]) == 0
                infos.append((g, capsys.readouterr().out))
            time.sleep(0.05)
    p.communicate(timeout=60)
    assert seen == sorted(seen) and seen[-1] > seen[0]
    running = [(g, text) for g, text in infos if "status running, " in text]
    assert len(running) >= 2, infos
    counts = [int(text.split("status running, ")[1].split()[0]) for _, text in running]
    assert counts == sorted(counts) and counts[-1] > counts[0]
    assert all(n >= g for n, (g, _) in zip(counts, running))  # committed ones, no fewer
    assert all("best f = " in text and "k1 = " in text for _, text in running)


def test_resume_refuses_a_conflicting_job_and_leaves_finished_runs_alone(tmp_path, capsys):
    out = tmp_path / "c.h5"
    quick = ["--set", "ga.population=20", "--set", "ga.max_generations=4", "--quiet"]
    assert main(["run", JOB, "--out", str(out), *quick]) == 0
    before = out.read_bytes()
    code = main(["run", JOB, "--out", str(out), "--resume", "--set", "ga.population=30"])
    err = capsys.readouterr().err
    assert code == 2 and "ga.population: stored 20, given 30" in err
    assert main(["resume", str(out)]) == 0
    assert "already finished" in capsys.readouterr().out
    assert out.read_bytes() == before


def test_warm_cache_changes_only_the_number_of_analyses(tmp_path):
    quick = ["--set", "ga.population=30", "--set", "ga.max_generations=10", "--quiet"]
    costly = ["--set", "problem.repeat=3"]
    a, b, c = tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "c.h5"
    assert main(["run", JOB, "--out", str(b), "--seed", "2", *quick]) == 0
    assert main(["run", JOB, "--out", str(a), "--seed", "1", "--overwrite", *quick, *costly]) == 0
    assert (  # a log of the same problem at another cost (repeat) serves as well
        main(["run", JOB, "--out", str(c), "--seed", "2", "--warm-cache", str(a), str(b), *quick])
        == 0
    )
    with RunReader(b) as rb, RunReader(c) as rc:
        pb, pc = rb.population(), rc.population()
        for k in ("genomes", "objective", "fitness"):
            assert np.array_equal(pb[k], pc[k])
        assert pc["new_analyses"].sum() == 0 < pb["new_analyses"].sum()


@pytest.mark.slow
def test_second_ctrl_c_ends_at_once_and_the_file_stays_readable(tmp_path, slow_run):
    out = tmp_path / "cc.h5"
    # generations of 40 new designs, some 3 s each in one chunk: the first Ctrl-C must wait
    slower = ["--set", "problem.repeat=3000", "--set", 'cache.scope="none"']
    p = _spawn([*slow_run, "--out", str(out), *slower])
    _wait_generations(out, 1, p)
    p.send_signal(signal.SIGINT)
    time.sleep(1.3)  # past the 1 s in which a repeat counts as the same request
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=30)
    assert time.monotonic() - t0 < 5
    assert p.returncode == 128 + signal.SIGINT
    with RunReader(out) as r:  # every committed generation is there
        g = r.generations
        assert g >= 1 and len(r.population()["genomes"]) == g


@pytest.mark.slow
def test_resume_refuses_a_run_whose_writer_is_alive_and_info_sees_it(
    tmp_path, slow_run, monkeypatch, capsys
):
    import distga.runcheck as cli  # the checks before a run

    out = tmp_path / "live.h5"
    p = _spawn([*slow_run, "--out", str(out), "--set", "problem.repeat=1000"])
    try:
        _wait_generations(out, 1, p)
        assert main(["info", str(out)]) == 0
        assert "status running," in capsys.readouterr().out  # a live writer: no "killed?"
        monkeypatch.setattr(cli, "WRITER_WAIT_SECONDS", 0.5)
        assert main(["resume", str(out)]) == 2
        assert "still running" in capsys.readouterr().err
        assert main(["run", JOB, "--out", str(out), "--overwrite", "--quiet"]) == 2
        assert "a run in progress cannot be overwritten" in capsys.readouterr().err
        with RunReader(out) as r:
            writer_pid = int(r.attrs["writer"].rpartition(":")[2])
        os.kill(writer_pid, signal.SIGKILL)  # the writer first: nobody closes the log
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate(timeout=30)
    with RunReader(out) as r:
        assert r.status == "running" and r.generations >= 1
    assert main(["info", str(out)]) == 0
    assert "no writer: killed? resume it" in capsys.readouterr().out
    assert main(["resume", str(out), "--quiet"]) == 0
    with RunReader(out) as r:
        assert r.status in ("converged", "max_generations")


@pytest.mark.slow
def test_a_killed_writer_ends_the_run_with_its_message_and_the_log_resumes(
    tmp_path, slow_run, reference
):
    out = tmp_path / "w.h5"
    p = _spawn([*slow_run, "--out", str(out)])
    _wait_generations(out, 3, p)
    with RunReader(out) as r:
        writer_pid = int(r.attrs["writer"].rpartition(":")[2])
    os.kill(writer_pid, signal.SIGKILL)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 1
    last = err.strip().splitlines()[-1]  # the real cause, not a follow-up error
    assert "writer process" in last and "ended unexpectedly" in last, err
    assert "Traceback" not in err and "resume it" in last  # one line a user can act on
    with RunReader(out) as r:
        assert r.status == "running" and r.generations >= 3  # nobody left to mark it
    assert main(["resume", str(out), "--quiet"]) == 0
    _same_as_reference(out, reference)


@pytest.mark.slow
def test_two_resumes_at_once_one_goes_on_the_other_is_refused_in_one_line(tmp_path, job_file):
    # some 4 s left after the stop (0.1 s a generation), so that the second resume starts
    # while the first runs, however slowly the machine starts processes
    slower = {
        "seed": 4,
        "problem": {"repeat": 300},
        "ga": {"population": 40, "max_generations": 40},
    }
    out = tmp_path / "two.h5"
    p = _spawn(["run", str(job_file(slower)), "--quiet", "--out", str(out)])
    _wait_generations(out, 5, p)
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=30) == 75
    resumes = [_spawn(["resume", str(out), "--quiet"]) for _ in range(2)]
    errs = [q.communicate(timeout=120)[1] for q in resumes]
    results = [(q.returncode, err) for q, err in zip(resumes, errs)]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    (err,) = [err for code, err in results if code == 2]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("distga: error:"), err
    with RunReader(out) as r:  # the winner's run, unharmed: whole, and its checksums hold
        assert (r.status, r.generations) == ("max_generations", 40)
        r.check_sums()
