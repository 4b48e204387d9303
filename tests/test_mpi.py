"""The MPI master/worker layer, run with real mpiexec in subprocesses."""

import time

import h5py
import numpy as np
import pytest
from mpi_util import REPO, run, run_python, wait_for_writer

pytestmark = pytest.mark.mpi

JOB = str(REPO / "jobs" / "paper-active.toml")
# every batch spread over the ranks, however small (the default keeps tiny ones on rank 0)
SMALL = {"ga": {"population": 40, "max_generations": 12}, "parallel": {"min_parallel_seconds": 0}}


@pytest.fixture(scope="module")
def small_run(job_file):
    """``run`` of a small paper job whose every batch is spread: the arguments before --out."""
    return ["run", str(job_file(SMALL)), "--quiet"]


def _history(path):
    with h5py.File(path, "r") as f:
        p = f["populations/0"]
        return {
            k: p[k][()]
            for k in ("genomes", "designs", "objective", "constraints", "fitness", "best_index")
        } | {
            "best": f["best/design"][()],
            "n_ranks": f.attrs["n_ranks"],
            "lib": f.attrs["mpi_library"],
            "status": f.attrs["status"],
            "rank_designs": f["timing/rank_designs"][()],
            "new": p["new_analyses"][()],
        }


def test_same_history_on_1_2_3_4_ranks(tmp_path, small_run):
    hist = {}
    for n in (None, 2, 3, 4):
        out = tmp_path / f"r{n}.h5"
        r = run([*small_run, "--out", str(out), "--seed", "5"], n=n)
        assert r.returncode == 0, r.stderr
        hist[n] = _history(out)
    ref = hist[None]
    assert ref["n_ranks"] == 1
    for n in (2, 3, 4):
        h = hist[n]
        assert h["n_ranks"] == n and "MPI" in h["lib"]
        for k in (
            "genomes",
            "designs",
            "objective",
            "constraints",
            "fitness",
            "best_index",
            "best",
        ):
            assert np.array_equal(h[k], ref[k]), (n, k)
        # cache hits never reach a worker: analyses done == new analyses
        assert h["rank_designs"].sum() == h["new"].sum()
        assert (h["rank_designs"].sum(axis=1) == h["new"]).all()
        assert h["rank_designs"][:, 1:].sum() > 0  # the workers did work


def test_messages_over_the_eager_limit_do_not_deadlock(tmp_path):
    """A population of 4000: tasks of hundreds of designs and their results are far over
    any MPI's eager limit, where a blocking send of a task waits for the worker, which
    waits to hand in its result. The run ends, with the serial run's history."""
    big = ["--set", "ga.population=4000", "--set", "ga.max_generations=2", "--quiet"]
    hist = {}
    for n in (None, 2):
        out = tmp_path / f"big{n}.h5"
        r = run(["run", JOB, "--out", str(out), "--seed", "3", *big], n=n, timeout=120)
        assert r.returncode == 0, r.stderr
        hist[n] = _history(out)
    assert hist[2]["rank_designs"][:, 1].sum() > 0  # rank 1 took tasks
    for k in ("genomes", "objective", "constraints", "best"):
        assert np.array_equal(hist[2][k], hist[None][k]), k


SERIAL_VS_MPI = """
import math, sys, time, traceback
import numpy as np
from mpi4py import MPI
from distga.problems import SuspensionProblem
from distga.parallel import MasterWorkerEvaluator, serve
from distga.parallel.protocol import THREAD_SECONDS
def timed(f, x):
    t0 = time.perf_counter()
    f(x)
    return time.perf_counter() - t0
comm = MPI.COMM_WORLD
repeat = None
if comm.rank == 0:  # costly blocks (threaded, last chunk split) on a machine of any speed
    probe = SuspensionProblem("{variant}")
    x = np.tile(0.5 * (probe.lower + probe.upper), (probe.lanes, 1))
    probe.evaluate(x)
    block = min(timed(probe.evaluate, x) for _ in range(5))  # a busy moment reads longer
    repeat = max(10, math.ceil(4 * THREAD_SECONDS / block))
p = SuspensionProblem("{variant}", repeat=comm.bcast(repeat))
if comm.rank == 0:
    try:
        rng = np.random.default_rng(9)
        X = p.lower + (p.upper - p.lower) * rng.random((157, p.n_var))
        for chunking in ("dynamic", "static"):
            ev = MasterWorkerEvaluator(p, comm, chunking=chunking)
            if chunking == "dynamic":
                ev.warm_up()
            a = ev.analyse(X)
            b = p.evaluate(X)
            assert np.array_equal(a.objective, b.objective), chunking
            assert np.array_equal(a.constraints, b.constraints), chunking
            assert np.array_equal(a.peaks, b.peaks) and np.array_equal(a.diverged, b.diverged)
            assert ev.timing.designs.sum() == 157 and ev.timing.designs[1:].sum() > 0
            # the dynamic hand-out splits the last chunk by road profile: still bitwise equal
            assert (ev.split_chunks > 0) == (chunking == "dynamic"), (chunking, ev.split_chunks)
        ev.close(0)
        print("AGREE")
    except BaseException:  # the workers wait in serve: end them all, now
        traceback.print_exc()
        sys.stderr.flush()
        comm.Abort(1)
else:
    serve(p, comm)
"""


def test_costly_batches_with_the_masters_share_on_a_thread_change_nothing(tmp_path, job_file):
    # a block of 8 designs at repeat 40 takes several ms (on a kernel of 40,000 analyses a
    # second, 8 ms; the thread's threshold is 2 ms): from the second generation on the
    # master analyses its chunks on its helper thread while it serves the workers
    costly = {"seed": 3, "problem": {"repeat": 40}, "cache": {"scope": "none"}}
    costly["ga"] = {"population": 40, "max_generations": 5, "stop_share": 1.0}
    job = str(job_file(costly | {"parallel": {"min_parallel_seconds": 0}}))
    hist = {}
    for n in (None, 2, 3):
        out = tmp_path / f"c{n}.h5"
        r = run(["run", job, "--out", str(out), "--quiet"], n=n, timeout=240)
        assert r.returncode == 0, r.stderr
        hist[n] = _history(out)
    for n in (2, 3):
        h = hist[n]
        for k in ("genomes", "objective", "constraints", "fitness", "best"):
            assert np.array_equal(h[k], hist[None][k]), (n, k)
        assert (h["rank_designs"].sum(axis=1) == 40).all()
    # on 2 ranks (2 cores) the master takes chunks in the threaded generations; with
    # more ranks than cores whoever is free first takes them, the master included or not
    assert hist[2]["rank_designs"][1:, 0].sum() > 0
    assert hist[2]["rank_designs"][1:, 1].sum() > 0


@pytest.mark.parametrize("variant", ["active", "passive"])
def test_serial_and_mpi_evaluation_agree_bitwise(variant):
    r = run_python(SERIAL_VS_MPI.format(variant=variant), 3)
    assert r.returncode == 0, r.stderr
    assert "AGREE" in r.stdout


def test_exception_on_a_worker_ends_the_job(tmp_path, small_run):
    out = tmp_path / "f.h5"
    t0 = time.monotonic()
    r = run([*small_run, "--out", str(out)], n=2, timeout=60, env={"DISTGA_TEST_FAULT": "1:3"})
    assert time.monotonic() - t0 < 30
    assert r.returncode != 0
    assert "injected test fault on rank 1" in r.stderr and "Traceback" in r.stderr
    with h5py.File(out, "r", swmr=True) as f:
        assert f.attrs["status"] == "failed"
        # rank 1 fails in batch 3 (the 4th generation's analyses): the 3 before are kept
        assert f.attrs["generations"] == 3
        assert "rank 1" in f.attrs["stop_reason"]


def test_exception_on_the_master_ends_the_job(tmp_path, small_run):
    out = tmp_path / "m.h5"
    t0 = time.monotonic()
    env = {"DISTGA_TEST_FAULT": "0:3"}
    r = run([*small_run, "--out", str(out)], n=2, timeout=60, env=env)
    assert time.monotonic() - t0 < 30
    assert r.returncode == 1
    assert "injected test fault on rank 0 in batch 3" in r.stderr and "Traceback" in r.stderr
    wait_for_writer(out)
    with h5py.File(out, "r", swmr=True) as f:
        assert f.attrs["status"] == "failed" and f.attrs["generations"] == 3
        assert "rank 0" in f.attrs["stop_reason"]


THREAD_FAULT = """
import math, threading, time
import numpy as np
from mpi4py import MPI
from distga.problems import SuspensionProblem
from distga.parallel import MasterWorkerEvaluator, serve
from distga.parallel.protocol import THREAD_SECONDS

class Faulty(SuspensionProblem):  # fails in the master's own blocks, on its helper thread
    def evaluate(self, X):
        if threading.current_thread() is not threading.main_thread():
            raise FloatingPointError("injected fault in the master's block")
        return super().evaluate(X)

comm = MPI.COMM_WORLD
repeat = None
if comm.rank == 0:  # blocks well over the helper thread's threshold, on any machine
    probe = SuspensionProblem("active")
    x = np.tile(0.5 * (probe.lower + probe.upper), (probe.lanes, 1))
    probe.evaluate(x)
    block = []
    for _ in range(5):
        t0 = time.perf_counter()
        probe.evaluate(x)
        block.append(time.perf_counter() - t0)
    repeat = max(10, math.ceil(4 * THREAD_SECONDS / min(block)))
p = Faulty("active", repeat=comm.bcast(repeat))
if comm.rank == 0:
    ev = MasterWorkerEvaluator(p, comm)
    ev.warm_up()
    X = p.lower + (p.upper - p.lower) * np.random.default_rng(1).random((100, p.n_var))
    try:
        ev.analyse(X)
    except FloatingPointError as e:
        print("RAISED", e)
    ev.close(0)
else:
    serve(p, comm)
"""


def test_exception_in_the_masters_own_block_is_raised():
    r = run_python(THREAD_FAULT, 2, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "RAISED injected fault in the master's block" in r.stdout


def test_unwritable_out_path_fails_fast_on_every_rank(tmp_path, small_run):
    t0 = time.monotonic()
    r = run([*small_run, "--out", str(tmp_path / "missing" / "x.h5")], n=2, timeout=60)
    assert time.monotonic() - t0 < 30
    assert r.returncode == 2
    assert "does not exist" in r.stderr
    assert not (tmp_path / "missing").exists()


def test_worker_killed_mid_run_ends_the_job(tmp_path, small_run):
    out = tmp_path / "k.h5"
    t0 = time.monotonic()
    r = run([*small_run, "--out", str(out)], n=3, timeout=60, env={"DISTGA_TEST_KILL": "2:4"})
    assert time.monotonic() - t0 < 30
    assert r.returncode != 0
    wait_for_writer(out)
    with h5py.File(out, "r", swmr=True) as f:
        # rank 2 dies in batch 4 or later; the commit in flight may be lost
        assert f.attrs["generations"] >= 3
        # the launcher kills rank 0 too; its writer process closes the log
        assert f.attrs["status"] in ("failed", "interrupted"), f.attrs["status"]
        n = f.attrs["generations"]
        assert f["populations/0/objective"].shape[0] == n


def test_small_batches_stay_on_rank_0_and_change_nothing(tmp_path, job_file):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for out, seconds in ((a, 10), (b, 0)):
        changes = {"ga": {"population": 40, "max_generations": 8}}
        job = job_file(changes | {"parallel": {"min_parallel_seconds": seconds}})
        assert run(["run", str(job), "--out", str(out), "--quiet"], n=2).returncode == 0
    ha, hb = _history(a), _history(b)
    assert (ha["rank_designs"][1:, 1] == 0).all()  # after the first, measured, generation
    assert hb["rank_designs"][:, 1].sum() > 0
    for k in ("genomes", "objective", "fitness", "best"):
        assert np.array_equal(ha[k], hb[k])


COLD_CACHE = """
import numpy as np
from mpi4py import MPI
from distga.problems import SuspensionProblem
comm = MPI.COMM_WORLD
p = SuspensionProblem("active")
x = ((p.lower + p.upper) / 2)[None]
e = p.evaluate(x)
allf = comm.gather(e.objective[0], root=0)
if comm.rank == 0:
    assert allf[0] == allf[1] and np.isfinite(allf[0])
    print("COLD_OK", allf[0])
"""


def test_two_ranks_with_a_cold_numba_cache(tmp_path):
    r = run_python(COLD_CACHE, 2, env={"NUMBA_CACHE_DIR": str(tmp_path / "nc")}, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "COLD_OK" in r.stdout
    assert any((tmp_path / "nc").rglob("*.nbi"))  # the cache was written


def test_info_under_mpiexec_prints_once(tmp_path, small_run):
    out = tmp_path / "i.h5"
    assert run([*small_run, "--out", str(out)]).returncode == 0
    r = run(["info", str(out)], n=2, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("best f =") == 1


def test_a_failed_batch_leaves_no_send_unmatched(tmp_path, job_file):
    """A worker fails while large tasks for it are on their way: it takes and drops them
    before its stop, and rank 0 lets them finish, so MPI finalises cleanly (no internal
    error or 'pending references' from MPICH) and the job exits 1 with the fault."""
    big = {"problem": {"kind": "analytic"}, "ga": {"population": 4000, "max_generations": 4}}
    job = job_file(big | {"parallel": {"min_parallel_seconds": 0}}, base=None)
    r = run(
        ["run", str(job), "--out", str(tmp_path / "b.h5"), "--quiet"],
        n=2,
        timeout=120,
        env={"DISTGA_TEST_FAULT": "1:2"},
    )
    assert r.returncode == 1 and "injected test fault on rank 1" in r.stderr
    said = _outside_tracebacks(r.stdout + r.stderr)  # MPICH's words, not quoted source
    for sign in ("Assertion", "pending", "Internal error"):
        assert sign not in said, r.stdout + r.stderr


def _outside_tracebacks(text: str) -> str:
    """``text`` without the source lines that Python's tracebacks quote under each frame."""
    out, quoting = [], False
    for line in text.splitlines():
        if line.startswith('  File "'):
            quoting = True
        elif not (quoting and line.startswith("    ")):
            quoting = False
            out.append(line)
    return "\n".join(out)


def test_every_rank_of_a_finished_job_ends_with_code_0(tmp_path, small_run):
    """A run's processes skip Python's teardown at exit, but through the C library's
    exit(): MPICH tells its process manager that a rank has finalised from a C exit
    handler, and a rank gone without it made the manager kill the ranks still ending
    (exit 9, 'BAD TERMINATION'; seen in 2 of 10 paper runs and 6 of 8 resumes of a
    finished log on 4 ranks)."""
    out = tmp_path / "done.h5"
    r = run([*small_run, "--out", str(out)], n=2)
    assert r.returncode == 0, r.stdout + r.stderr
    for _ in range(4):
        r = run(["resume", str(out)], n=4)  # finished: nothing to do, so all exit together
        assert r.returncode == 0, r.stdout + r.stderr
        assert "nothing to do" in r.stdout and "BAD TERMINATION" not in r.stdout
