"""A user's own problem class (``problem.class`` and ``[problem.params]``): the shipped
example on 1 and 2 ranks with the cache, the log and resume, and every bad class."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from mpi_util import REPO, mpiexec, own_lines, run, stop_signal

from distga.cli import main
from distga.config import JobError, job_from_text
from distga.problems import UserProblem, make_problem
from distga.runlog import RunReader

pytestmark = pytest.mark.slow  # real processes: the whole suite runs these, the fast tier not

EXAMPLE = str(REPO / "examples" / "quarter-car.toml")
ON_PATH = {"PYTHONPATH": os.pathsep.join([str(REPO / "examples"), str(REPO / "tests")])}
FIELDS = ("genomes", "designs", "objective", "constraints", "peaks", "fitness", "new_analyses")
BOWL = """seed = 3
[problem]
class = "user_problems:Bowl"
[problem.params]
n_var = 3
[ga]
population = 24
max_generations = 12
"""


@pytest.fixture(autouse=True)
def _example_importable(monkeypatch):
    """The example's folder on this process's path, as PYTHONPATH puts it on a rank's."""
    monkeypatch.syspath_prepend(str(REPO / "examples"))


def _history(path):
    with RunReader(path) as r:
        pop = r.population()
        return {k: pop[k] for k in FIELDS}, r.best(), r.status, r.generations


def _same(a, b):
    ha, hb = _history(a), _history(b)
    for k in FIELDS:
        assert np.array_equal(ha[0][k], hb[0][k]), k
    assert np.array_equal(ha[1]["design"], hb[1]["design"])
    assert ha[2:] == hb[2:]


def _bowl(tmp_path, text=BOWL):
    job = tmp_path / "bowl.toml"
    job.write_text(text)
    return str(job)


@pytest.mark.mpi
def test_the_example_runs_the_same_on_1_and_2_ranks_and_logs_its_class(tmp_path):
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    p = run(["run", EXAMPLE, "--out", str(one), "--quiet"], env=ON_PATH)
    assert p.returncode == 0, p.stderr
    p = run(["run", EXAMPLE, "--out", str(two), "--quiet"], n=2, env=ON_PATH)
    assert p.returncode == 0, p.stderr
    _same(one, two)
    with RunReader(two) as r:
        assert r.status == "converged" and int(r.attrs["n_ranks"]) == 2
        assert json.loads(r.attrs["names"]) == ["ks", "cs"]
        spec = json.loads(r.attrs["problem"])
        assert spec["problem"] == "class" and spec["class"] == "quarter_car:QuarterCar"
        assert spec["params"]["travel"] == 0.04
        pop = r.population()
        assert pop["constraints"].shape[2] == 2 and pop["peaks"].shape[2] == 1
        # no peaks of its own: the log's one peaks column is the objective
        assert np.array_equal(pop["peaks"][:, :, 0], pop["objective"])
        # the cache served the designs seen before
        assert pop["cache_hits"].sum() > 0
        assert pop["new_analyses"].sum() + pop["cache_hits"].sum() == 40 * r.generations
        assert r.best()["feasible"]
    info = run(["info", str(two)])
    assert info.returncode == 0 and "ks = " in info.stdout and "cs = " in info.stdout


# each generation some 0.1 s (a finer step), so that the signal lands mid-run
SLOW = ["--set", "problem.params.dt=0.0002", "--set", "ga.stop_share=1.0", "--quiet"]
SLOW += ["--set", "ga.max_generations=30"]


@pytest.mark.mpi
def test_the_example_interrupted_on_2_ranks_resumes_to_the_uninterrupted_run(tmp_path):
    ref, out = tmp_path / "ref.h5", tmp_path / "cut.h5"
    assert main(["run", EXAMPLE, "--out", str(ref), *SLOW]) == 0
    cmd = mpiexec() + ["-n", "2", sys.executable, "-m", "distga", "run", EXAMPLE]
    env = dict(os.environ, PYTHONUNBUFFERED="1", **ON_PATH)
    p = subprocess.Popen(
        [*cmd, "--out", str(out), *SLOW],
        env=env,
        cwd=REPO,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert p.poll() is None, p.communicate()
        try:
            with RunReader(out) as r:
                if r.generations >= 3:
                    break
        except Exception:  # not made yet, or being made
            pass
        time.sleep(0.05)
    os.killpg(p.pid, stop_signal())
    _, err = p.communicate(timeout=60)
    assert p.returncode == 75, err
    with RunReader(out) as r:
        assert r.status == "interrupted" and 3 <= r.generations < 30
    q = run(["resume", str(out), "--quiet"], n=2, env=ON_PATH)
    assert q.returncode == 0, q.stderr
    _same(ref, out)


def test_the_example_warms_its_cache_from_an_earlier_run(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    assert main(["run", EXAMPLE, "--out", str(a), "--quiet"]) == 0
    assert main(["run", EXAMPLE, "--out", str(b), "--quiet", "--warm-cache", str(a)]) == 0
    ha, hb = _history(a), _history(b)
    for k in ("genomes", "objective", "constraints", "fitness"):
        assert np.array_equal(ha[0][k], hb[0][k]), k
    assert hb[0]["new_analyses"].sum() == 0 < ha[0]["new_analyses"].sum()
    # another problem's log (other params) cannot warm it
    assert (
        main(
            [
                "run",
                EXAMPLE,
                "--out",
                str(tmp_path / "c.h5"),
                "--quiet",
                "--set",
                "problem.params.bump=0.06",
                "--warm-cache",
                str(a),
            ]
        )
        == 2
    )


BAD = [
    ("user_problems:Missing", {}, "module 'user_problems' has no 'Missing'"),
    ("no_such_module:Bowl", {}, "cannot import module 'no_such_module' (ModuleNotFoundError"),
    ("user_problems", {}, 'expected "module.path:ClassName"'),
    ("user_problems:NoEvaluate", {}, "has no member 'evaluate'"),
    ("user_problems:BadShapes", {}, "evaluate's constraints has shape (2,); expected (n, m)"),
    ("user_problems:RaisesInInit", {}, "building it with problem.params raised KeyError"),
    ("user_problems:RaisesInEvaluate", {}, "evaluate raised ZeroDivisionError: no way"),
    ("user_problems:Bowl", {"n_var": 0}, "names must be 1..10000 distinct strings"),
    ("user_problems:Bowl", {"colour": "red"}, "unexpected keyword argument 'colour'"),
]


@pytest.mark.parametrize("path,params,message", BAD, ids=[b[0] + str(b[1]) for b in BAD])
def test_a_bad_class_is_one_line_before_any_compute(tmp_path, capsys, path, params, message):
    table = "".join(f"{k} = {json.dumps(v)}\n" for k, v in params.items())
    job = _bowl(tmp_path, f'[problem]\nclass = "{path}"\n[problem.params]\n{table}')
    out = tmp_path / "r.h5"
    assert main(["run", job, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"distga: error: problem.class {path!r}: ")
    assert message in err, err
    assert not out.exists()


def test_a_class_that_raises_on_some_designs_fails_the_run_cleanly(tmp_path, capsys):
    out = tmp_path / "r.h5"
    args = ["run", _bowl(tmp_path), "--out", str(out), "--quiet"]
    assert main([*args, "--set", "problem.params.fail_above=0.9"]) == 1
    with RunReader(out) as r:
        assert r.status == "failed" and r.generations == 0
        assert (
            "problem.class 'user_problems:Bowl': evaluate raised FloatingPointError"
            in (r.attrs["stop_reason"])
        )


@pytest.mark.mpi
def test_a_class_that_raises_on_a_worker_fails_the_run_cleanly(tmp_path):
    out = tmp_path / "r.h5"
    p = run(
        [
            "run",
            _bowl(tmp_path),
            "--out",
            str(out),
            "--quiet",
            "--set",
            "problem.params.fail_above=0.9",
            "--set",
            "problem.params.fail_on_rank=1",
            "--set",
            "parallel.min_parallel_seconds=0",
        ],
        n=2,
        env=ON_PATH,
        timeout=120,
    )
    assert p.returncode == 1, p.stderr
    with RunReader(out) as r:
        assert r.status == "failed"
        assert (
            "rank 1" in r.attrs["stop_reason"] and "FloatingPointError" in (r.attrs["stop_reason"])
        )


@pytest.mark.mpi
def test_a_class_that_cannot_be_built_on_a_worker_ends_every_rank(tmp_path):
    out = tmp_path / "r.h5"
    t0 = time.monotonic()
    p = run(
        [
            "run",
            _bowl(tmp_path),
            "--out",
            str(out),
            "--quiet",
            "--set",
            "problem.params.build=true",
            "--set",
            "problem.params.fail_on_rank=1",
        ],
        n=2,
        env=ON_PATH,
        timeout=120,
    )
    assert p.returncode == 1, p.stderr
    assert time.monotonic() - t0 < 60
    assert own_lines(p.stderr) == [
        "distga: error: rank 1: problem.class 'user_problems:Bowl': building it with "
        "problem.params raised RuntimeError: Bowl cannot be built on rank 1"
    ], p.stderr
    assert not out.exists()  # nothing ran


def test_the_optional_fields_and_their_defaults():
    p = UserProblem("user_problems:Bowl", {"n_var": 2})
    assert (p.n_var, p.n_constraints, p.n_peaks) == (2, 1, 2)
    assert make_problem(p.describe()).describe() == p.describe()
    X = np.array([[0.25, 0.25], [1.0, 0.0], [0.0, 1.0]])
    e = p.evaluate(X)
    assert np.array_equal(e.objective, [0.0, 0.625, 0.625])
    assert np.array_equal(e.peaks[:, 1], 2 * e.objective)
    assert np.array_equal(e.feasible, [True, False, True])
    q = UserProblem("quarter_car:QuarterCar", {})  # no peaks, no diverged
    e = q.evaluate(np.array([[20e3, 1000.0]]))
    assert q.n_peaks == 1 and np.array_equal(e.peaks[:, 0], e.objective)
    assert not e.diverged[0]


def test_non_finite_results_are_diverged_and_unconstrained_is_one_zero_column(monkeypatch):
    from types import SimpleNamespace

    import user_problems

    def evaluate(self, X):
        f = X[:, 0].copy()
        f[X[:, 0] > 0.5] = np.nan
        return SimpleNamespace(objective=f, constraints=np.zeros((len(X), 0)))

    monkeypatch.setattr(user_problems.Bowl, "evaluate", evaluate)
    p = UserProblem("user_problems:Bowl", {"n_var": 1})
    assert p.n_constraints == 1
    e = p.evaluate(np.array([[0.2], [0.9]]))
    assert np.array_equal(e.diverged, [False, True])
    assert e.objective[1] == np.inf and (e.constraints[1] == np.inf).all()
    assert np.array_equal(e.constraints[0], [0.0]) and e.feasible[0]


def test_a_later_evaluation_of_other_shapes_is_an_error_naming_the_class(monkeypatch):
    import user_problems

    p = UserProblem("user_problems:Bowl", {"n_var": 2})
    wide = user_problems.Bowl.evaluate

    def evaluate(self, X):
        r = wide(self, X)
        r.constraints = np.column_stack([r.constraints, r.constraints])
        return r

    monkeypatch.setattr(user_problems.Bowl, "evaluate", evaluate)
    with pytest.raises(
        ValueError,
        match=r"'user_problems:Bowl': evaluate's constraints has "
        r"shape \(1, 2\); expected \(n, 1\)",
    ):
        p.evaluate(np.array([[0.1, 0.2]]))


def test_the_job_keys_class_and_params():
    job = job_from_text(BOWL, ["problem.params.centre=0.5"])
    assert job.section("problem")["kind"] == "class"
    spec = job.problem_spec()
    assert spec == {
        "problem": "class",
        "class": "user_problems:Bowl",
        "params": {"n_var": 3, "centre": 0.5},
    }
    again = job_from_text(job.text(), stored=True)  # the log's text builds it again
    assert again.problem_spec() == spec and again.values == job.values
    bad = [
        ('[problem]\nkind = "class"\n', "problem.class: needed with problem.kind = 'class'"),
        ('[problem]\nclass = "a:B"\nkind = "analytic"\n', "problem.class: only the class"),
        ("[problem.params]\nx = 1\n", "problem.params: only the class problem reads it"),
        ('[problem]\nclass = "a:B"\n[problem.params]\nx = {y = 1}\n', "problem.params.x: "),
        ("[problem]\nclass = 3\n", "problem.class: expected a string"),
    ]
    for text, message in bad:
        with pytest.raises(JobError) as e:
            job_from_text(text)
        assert str(e.value).startswith(message), str(e.value)


def test_a_class_that_writes_into_its_designs_leaves_the_callers_alone(monkeypatch):
    import user_problems

    bowl = user_problems.Bowl.evaluate

    def evaluate(self, X):
        X[:] = 0.0
        return bowl(self, X)

    monkeypatch.setattr(user_problems.Bowl, "evaluate", evaluate)
    X = np.full((2, 3), 0.5)
    UserProblem("user_problems:Bowl", {}).evaluate(X)
    assert (X == 0.5).all()
