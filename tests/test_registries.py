"""Registries of the named parts (an unknown name is refused at job load, a registered one
is usable at once), the thread-pool backend, and the written protocols."""

import concurrent.futures as cf
import inspect
import threading

import numpy as np
import pytest
from mpi_util import REPO, run_python

from distga.cli import main
from distga.config import JobError, job_from_text
from distga.evaluators import ExecutorEvaluator, Interrupted, SerialEvaluator
from distga.ga import SELECTIONS
from distga.islands import REPLACEMENTS, TOPOLOGIES, topology_edges
from distga.problems import PROBLEMS, AnalyticProblem, ProblemKind, SuspensionProblem
from distga.protocols import Evaluator, Recorder
from distga.registry import Registry
from distga.runlog import RunReader

ACTIVE = str(REPO / "jobs" / "paper-active.toml")
ISLANDS = str(REPO / "jobs" / "islands-ring.toml")
QUICK = ["--set", "ga.population=30", "--set", "ga.max_generations=5", "--quiet"]


@pytest.fixture
def registered():
    """Register entries for one test and take them away after it."""
    added = []

    def add(registry, name, entry):
        registry.register(name, entry)
        added.append((registry, name))
        return entry

    yield add
    for registry, name in added:
        registry.unregister(name)


@pytest.mark.parametrize(
    "key,registry",
    [
        ("ga.selection", SELECTIONS),
        ("islands.topology", TOPOLOGIES),
        ("islands.emigrants", None),
        ("islands.replacement", REPLACEMENTS),
        ("problem.kind", PROBLEMS),
        ("parallel.backend", None),
    ],
)
def test_an_unknown_name_is_refused_at_job_load(key, registry):
    section, name = key.split(".")
    with pytest.raises(JobError) as e:
        job_from_text(f'[{section}]\n{name} = "nonesuch"\n')
    assert str(e.value).startswith(f"{key}: 'nonesuch' is not allowed; allowed: ")
    if registry is not None:
        assert str(e.value).endswith(", ".join(registry.names()))


def test_a_name_is_registered_once():
    r = Registry("x.y")
    r.register("a", 1)
    with pytest.raises(ValueError, match="'a' is registered already"):
        r.register("a", 2)
    with pytest.raises(ValueError, match=r"x.y: unknown 'b'; allowed: a"):
        r.get("b")
    assert r.get("a") == 1 and list(r) == ["a"] and "a" in r and 3 not in r


def test_a_registered_selection_is_the_one_that_runs(tmp_path, registered):
    """Every parent is design 0: without mutation, generation 2 is design 0 thirty times."""
    registered(SELECTIONS, "first", lambda fitness, n, rng, config: np.zeros(n, dtype=np.int64))
    out = tmp_path / "r.h5"
    extra = ["--set", 'ga.selection="first"', "--set", "ga.mutation_probability=0"]
    assert main(["run", ACTIVE, "--out", str(out), *QUICK, *extra]) == 0
    with RunReader(out) as r:
        g = r.population()["genomes"]
        assert r.job.count('selection = "first"') == 1
    assert (g[1] == g[0][0]).all() and not (g[0] == g[0][0]).all()


def test_a_selection_that_returns_bad_indices_is_named(tmp_path, registered, capsys):
    """Found by the GA's warm-up, on a throwaway population of 4, before the log is made."""
    registered(SELECTIONS, "broken", lambda fitness, n, rng, config: np.arange(n) + 1)
    out = tmp_path / "r.h5"
    assert main(["run", ACTIVE, "--out", str(out), *QUICK, "--set", 'ga.selection="broken"']) == 1
    assert "ValueError: ga.selection 'broken': an index is outside 0..3" in capsys.readouterr().err
    assert not out.exists()


def test_a_registered_topology_and_replacement_run_an_island_job(tmp_path, registered):
    star = registered(
        TOPOLOGIES, "star", lambda count, seed, gen, edges: [(i, 0) for i in range(1, count)]
    )

    def first_slots(fitness, incoming, rng):
        return np.arange(len(incoming)), np.arange(len(incoming))

    registered(REPLACEMENTS, "first_slots", first_slots)
    assert topology_edges("star", 3) == star(3, 0, 0, []) == [(1, 0), (2, 0)]
    out = tmp_path / "r.h5"
    extra = ["--set", "islands.count=3", "--set", 'islands.topology="star"']
    extra += ["--set", 'islands.replacement="first_slots"', "--set", "islands.migration_interval=2"]
    assert main(["run", ISLANDS, "--out", str(out), *QUICK, *extra]) == 0
    with RunReader(out) as r:
        m = r.migrations()
        g0 = r.population(0)["genomes"]
    assert len(m) and set(m["target"]) == {0} and set(m["source"]) == {1, 2}
    # the migrants of generation 2 sit in island 0's first rows, as the policy puts them
    arrived = m[m["generation"] == 2]
    assert np.array_equal(g0[1][: len(arrived)], np.stack(arrived["genome"]))


def test_a_registered_problem_kind_reads_its_params(tmp_path, registered):
    registered(
        PROBLEMS, "small_bowl", ProblemKind(lambda params: AnalyticProblem(**params), ("params",))
    )
    job = tmp_path / "j.toml"
    job.write_text('[problem]\nkind = "small_bowl"\n[problem.params]\nn_var = 3\n')
    out = tmp_path / "r.h5"
    assert main(["run", str(job), "--out", str(out), *QUICK]) == 0
    with RunReader(out) as r:
        assert r.population()["designs"].shape[2] == 3
    with pytest.raises(JobError, match="problem.n_var: only the analytic problem reads it"):
        job_from_text('[problem]\nkind = "small_bowl"\nn_var = 4\n')


def _same_history(a, b):
    with RunReader(a) as ra, RunReader(b) as rb:
        assert ra.generations == rb.generations and ra.n_islands == rb.n_islands
        for i in range(ra.n_islands):
            pa, pb = ra.population(i), rb.population(i)
            for k in ("genomes", "objective", "constraints", "peaks", "fitness", "new_analyses"):
                assert np.array_equal(pa[k], pb[k]), k


@pytest.mark.parametrize("job", [ACTIVE, ISLANDS])
def test_the_thread_backend_gives_the_serial_history(tmp_path, job):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    assert main(["run", job, "--out", str(a), *QUICK]) == 0
    threads = ["--set", 'parallel.backend="threads"', "--set", "parallel.threads=3"]
    assert main(["run", job, "--out", str(b), *QUICK, *threads]) == 0
    _same_history(a, b)
    with RunReader(b) as r:
        assert r.attrs["mpi_library"] == "none (ThreadPoolExecutor, 3 workers)"
    with pytest.raises(
        JobError, match='parallel.threads: only read with parallel.backend = "threads"'
    ):
        job_from_text("[parallel]\nthreads = 2\n")


class InThisThread(cf.Executor):
    """The least ``Executor``: runs each call at once, in the caller's thread."""

    def submit(self, fn, /, *args, **kwargs):
        f = cf.Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except Exception as e:
            f.set_exception(e)
        return f


@pytest.mark.parametrize("problem", [SuspensionProblem("passive"), AnalyticProblem(5, work=10)])
def test_any_executor_and_chunking_give_the_serial_evaluation(problem):
    X = np.random.default_rng(7).uniform(problem.lower, problem.upper, size=(37, problem.n_var))
    want = SerialEvaluator(problem).analyse(X)
    pool = cf.ThreadPoolExecutor(4)
    try:
        for ex, workers, chunk in ((pool, 4, None), (pool, 3, 5), (InThisThread(), 2, 1)):
            ev = ExecutorEvaluator(problem, ex, workers, chunk=chunk)
            got = ev.analyse(X)
            for k in ("objective", "constraints", "peaks", "diverged"):
                assert np.array_equal(getattr(got, k), getattr(want, k)), (k, workers, chunk)
            t = ev.take_timing()
            assert t.designs[0] == 37 and t.busy[0] > 0
    finally:
        pool.shutdown()


def test_the_executor_backend_drops_a_batch_on_a_stop_and_passes_errors_on():
    problem = AnalyticProblem(2)
    release = threading.Event()

    def slow(X):
        release.wait(5)
        return AnalyticProblem.evaluate(problem, X)

    stop = {"now": False}
    with cf.ThreadPoolExecutor(2) as pool:
        ev = ExecutorEvaluator(problem, pool, 2, stop_requested=lambda: stop["now"])
        problem.evaluate = slow
        stop["now"] = True
        with pytest.raises(Interrupted):
            threading.Timer(0.3, release.set).start()
            ev.analyse(np.full((6, 2), 5.0))
        problem.evaluate = lambda X: 1 / 0
        stop["now"] = False
        with pytest.raises(ZeroDivisionError):
            ev.analyse(np.full((6, 2), 5.0))


def _conforms(cls, protocol):
    """Every method of ``protocol`` is on ``cls``, taking the protocol's parameters in the
    same order (more only with defaults)."""
    for name, member in vars(protocol).items():
        if name.startswith("_") or not callable(member):
            continue
        mine = list(inspect.signature(getattr(cls, name)).parameters.values())[1:]
        theirs = list(inspect.signature(member).parameters.values())[1:]
        named = [p for p in theirs if p.kind is not p.VAR_KEYWORD]
        assert [p.name for p in mine[: len(named)]] == [p.name for p in named], (cls, name)
        assert all(p.default is not p.empty or p.kind is p.VAR_KEYWORD for p in mine[len(named) :])
        if any(p.kind is p.VAR_KEYWORD for p in theirs):
            assert any(p.kind is p.VAR_KEYWORD for p in mine), (cls, name)


def test_the_evaluators_and_the_writer_are_what_the_protocols_say():
    from distga.runlog import WriterProcess

    for ev in (
        SerialEvaluator(AnalyticProblem(2)),
        ExecutorEvaluator(AnalyticProblem(2), InThisThread(), 1),
    ):
        assert isinstance(ev, Evaluator)
        _conforms(type(ev), Evaluator)
    _conforms(WriterProcess, Recorder)
    assert isinstance(WriterProcess.closed, property)


@pytest.mark.mpi
def test_the_mpi_evaluator_is_what_the_protocol_says():
    code = """
import inspect, sys
sys.path.insert(0, "tests")
from test_registries import _conforms
from distga.parallel import MasterWorkerEvaluator, world
from distga.problems import AnalyticProblem
from distga.protocols import Evaluator
ev = MasterWorkerEvaluator(AnalyticProblem(2), world())
assert isinstance(ev, Evaluator)
_conforms(MasterWorkerEvaluator, Evaluator)
ev.close()
print("conforms")
"""
    p = run_python(code, n=1)
    assert p.returncode == 0 and "conforms" in p.stdout, p.stderr
