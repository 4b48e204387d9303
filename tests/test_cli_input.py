"""Command-line input from outside: bytes that are not UTF-8, a job file with a byte-order
mark, and two runs that race for the same ``--out``."""

import os
import subprocess
from types import SimpleNamespace

import pytest
from mpi_util import REPO, distga_cmd

from distga import cli
from distga.config import load_job
from distga.runlog import LogInUse, RunReader

pytestmark = pytest.mark.slow  # real processes: the whole suite runs these, the fast tier not

ACTIVE = str(REPO / "jobs" / "paper-active.toml")
RING = str(REPO / "jobs" / "islands-ring.toml")
QUICK = ["--set", "ga.population=30", "--set", "ga.max_generations=6", "--quiet"]


def _distga(args: list, env: dict | None = None, timeout: float = 240):
    """``distga ARGS`` in a subprocess; ARGS may hold bytes (argv as the shell gives it)."""
    return subprocess.run(
        distga_cmd() + args,
        capture_output=True,
        timeout=timeout,
        env=dict(os.environ, **(env or {})),
        cwd=REPO,
    )


def _one_error_line(stderr: bytes) -> str:
    lines = stderr.decode("utf-8", "backslashreplace").splitlines()
    assert len(lines) == 1 and lines[0].startswith("distga: error: "), lines
    return lines[0]


@pytest.mark.parametrize("arg", [b"name=\xff", b"ga.popul\xffation=10", b"ga.selection=r\xffnk"])
def test_a_set_argument_that_is_not_utf8_is_one_line_before_compute(tmp_path, arg):
    out = tmp_path / "r.h5"
    r = _distga(["run", ACTIVE, "--out", str(out), "--set", arg, "--quiet"], timeout=60)
    assert r.returncode == 2, r.stderr
    line = _one_error_line(r.stderr)
    assert "--set" in line and "not UTF-8" in line and "\\xff" in line
    assert list(tmp_path.iterdir()) == []  # nothing made, no run started


def test_file_names_that_are_not_utf8_print_under_a_strict_locale(tmp_path):
    # a locale such as en_US.UTF-8 makes standard output strict: the path of a log named
    # by bytes that are not UTF-8 is printed escaped, and the run and `info` go on
    out = os.path.join(os.fsencode(tmp_path), b"r\xff.h5")
    job = os.path.join(os.fsencode(tmp_path), b"j\xff.toml")
    with open(ACTIVE, "rb") as f, open(job, "wb") as g:
        g.write(f.read())
    strict = {"PYTHONIOENCODING": "utf-8:strict"}
    r = _distga(["run", job, "--out", out, *QUICK[:4]], env=strict)
    assert r.returncode == 0, r.stderr.decode(errors="replace")
    assert b"writing " + os.fsencode(str(tmp_path)) + b"/r\\udcff.h5" in r.stdout
    assert b"status " in r.stdout and r.stderr == b""
    info = _distga(["info", out], env=strict, timeout=60)
    assert info.returncode == 0 and info.stderr == b""
    assert b"r\\udcff.h5: seed 1" in info.stdout
    with RunReader(os.fsdecode(out)) as reader:
        assert reader.generations == 6


def test_a_job_file_with_a_byte_order_mark_is_read(tmp_path):
    job = tmp_path / "bom.toml"
    job.write_bytes(b"\xef\xbb\xbf" + open(ACTIVE, "rb").read())
    assert (
        load_job(job, ["ga.population=20"]).values == load_job(ACTIVE, ["ga.population=20"]).values
    )
    code = cli.main(["run", str(job), "--out", str(tmp_path / "r.h5"), *QUICK])
    assert code == 0


def _winner(tmp_path):
    out = tmp_path / "r.h5"
    assert cli.main(["run", ACTIVE, "--out", str(out), *QUICK]) == 0
    return out


def _loser(out, resume: bool) -> int:
    """The run of a second process whose checks passed before the first took ``out``
    (what ``cli.main`` runs after ``prepare_run``)."""
    from distga.evaluators import SerialEvaluator
    from distga.problems import make_problem
    from distga.stopflag import StopFlag

    job = load_job(ACTIVE, QUICK[1:4:2])
    args = SimpleNamespace(quiet=True, overwrite=False, warm_cache=[])
    evaluator = SerialEvaluator(make_problem(job.problem_spec()))
    return cli.run_job(job, out, resume, args, evaluator, StopFlag())


def test_the_loser_of_a_race_for_a_new_out_is_one_line_and_the_winner_unharmed(tmp_path, capsys):
    out = _winner(tmp_path)
    before = out.read_bytes()
    capsys.readouterr()
    assert _loser(out, resume=False) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "another run made it first" in err[0], err
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]  # no half-made file


def test_the_loser_of_a_race_to_resume_is_one_line(tmp_path, capsys, monkeypatch):
    # the run that resumes first holds the log (its lock): the other's repair is refused
    import distga.driver
    from distga.stopflag import StopFlag

    out = tmp_path / "r.h5"
    stopped = StopFlag()
    stopped.count = 1  # a signal came: the run stops after its first generation
    assert cli.main(["run", ACTIVE, "--out", str(out), *QUICK], stop=stopped) == 75
    before = out.read_bytes()

    def refused(path):
        raise LogInUse(f"{path}: another process is resuming this run log")

    monkeypatch.setattr(distga.driver, "repair", refused)
    capsys.readouterr()
    assert _loser(out, resume=True) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"distga: error: {out}: another process is resuming this run log"]
    assert out.read_bytes() == before


def test_two_runs_started_together_on_one_out(tmp_path):
    out = tmp_path / "r.h5"
    cmd = distga_cmd() + ["run", ACTIVE, "--out", str(out), *QUICK]
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
        for _ in range(2)
    ]
    results = [(p.wait(timeout=240), p.stderr.read()) for p in procs]
    for p in procs:
        p.stdout.close()
        p.stderr.close()
    assert sorted(code for code, _ in results) == [0, 2], results
    (loser,) = [err for code, err in results if code == 2]
    assert "exists" in _one_error_line(loser)  # whether its check or its writer saw it
    with RunReader(out) as r:
        assert r.status in ("converged", "max_generations") and r.generations >= 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]


class _CtrlC:
    """A serial evaluator whose third batch is a Ctrl-C with no stop flag installed."""

    def __init__(self, evaluator):
        self.inner, self.calls = evaluator, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def analyse(self, designs):
        self.calls += 1
        if self.calls == 3:
            raise KeyboardInterrupt
        return self.inner.analyse(designs)


@pytest.mark.parametrize("islands", [1, 2])
def test_a_ctrl_c_ends_one_population_and_islands_alike_interrupted(tmp_path, islands):
    from distga.evaluators import SerialEvaluator
    from distga.evaluators.router import LocalRouter
    from distga.problems import make_problem
    from distga.stopflag import StopFlag

    job = load_job(RING if islands > 1 else ACTIVE, ["ga.population=20", "ga.max_generations=8"])
    evaluator = _CtrlC(SerialEvaluator(make_problem(job.problem_spec())))
    if islands > 1:
        evaluator = LocalRouter(evaluator, islands)
    args = SimpleNamespace(quiet=True, overwrite=False, warm_cache=[])
    out = tmp_path / "c.h5"
    assert cli.run_job(job, out, False, args, evaluator, StopFlag()) == 75
    with RunReader(out) as r:
        assert r.status == "interrupted" and r.attrs["stop_reason"] == "keyboard interrupt"
        assert r.generations >= 1
    assert cli.main(["resume", str(out), "--quiet"]) == 0  # it goes on from there
