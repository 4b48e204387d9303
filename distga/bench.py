"""``distga bench``: analyses per second per core of the half-car kernel.

Prints, for each batch size, the fast kernel's analyses per second (both
profiles, every constraint) beside the plain stepping RK4 reference measured
in the same process, and their ratio; then the cold (empty numba cache) and
warm (cache filled) process start to first result. Figures are the best of
several repeats, so a noisy machine shows its quiet moments.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

_FIRST_RESULT = (
    "import time, numpy as np; t0 = time.perf_counter();"
    "from distga.problems import SuspensionProblem;"
    "p = SuspensionProblem('active'); p.evaluate(((p.lower + p.upper) / 2)[None]);"
    "print(time.perf_counter() - t0)"
)


def _rate(fn, n_designs: int, min_seconds: float) -> float:
    """Best designs-per-second of ``fn`` over repeats lasting ``min_seconds`` in all."""
    best = 0.0
    spent = 0.0
    reps = 0
    while spent < min_seconds or reps < 3:
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        spent += dt
        reps += 1
        best = max(best, n_designs / dt)
    return best


def _start_time(cache_dir: str) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", _FIRST_RESULT], env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def measure(batches=(1, 64, 1024), min_seconds: float = 1.0, starts: bool = True) -> dict:
    from .model import params, reference_peaks
    from .problems import SuspensionProblem

    p = SuspensionProblem("active")
    rng = np.random.default_rng(0)
    n_ref = 16  # designs the reference is timed on
    X = p.lower + (p.upper - p.lower) * rng.random((max(*batches, n_ref), p.n_var))
    p.evaluate(X[:1])
    wl = params.LAMBDAS

    def reference(x):
        for lam in wl:
            reference_peaks(x, lam, p.dt, p.n_steps)

    reference(X[0])
    ref = _rate(lambda: [reference(x) for x in X[:n_ref]], n_ref, min_seconds)
    out = {"reference": ref, "fast": {}}
    for b in batches:
        out["fast"][b] = _rate(lambda b=b: p.evaluate(X[:b]), b, min_seconds)
    if starts:
        with tempfile.TemporaryDirectory() as d:
            out["cold_start"] = _start_time(d)
            out["warm_start"] = _start_time(d)
    return out


class TimedProblem:
    """A problem whose ``evaluate`` calls are timed (``seconds``): the analyses of every
    phase of a run, the hybrid's refinement included."""

    def __init__(self, problem) -> None:
        self.problem = problem
        self.seconds = 0.0

    def __getattr__(self, name):
        return getattr(self.problem, name)

    def evaluate(self, X):
        t0 = time.perf_counter()
        try:
            return self.problem.evaluate(X)
        finally:
            self.seconds += time.perf_counter() - t0


def run_overhead(job_path: str, runs: int = 9) -> dict:
    """A job's run (the generation loop, and the hybrid's refinement where it has one)
    against its analyses: the non-analysis share.

    Runs the job ``runs`` times in this process (serial, warm, after one run that warms
    caches up). Each run's loop (from before its first generation to its log closed)
    and analyses (the kernel's time, every ``evaluate`` of the problem) give its share of
    everything else; the median run's figures are returned, with the lowest and the
    highest share (a shared machine's noise lands in the loop, so single runs scatter).
    """
    from .config import load_job
    from .driver import Runner
    from .evaluators import SerialEvaluator
    from .problems import make_problem

    job = load_job(job_path)
    problem = TimedProblem(make_problem(job.problem_spec()))
    ev = SerialEvaluator(problem)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for i in range(runs + 1):
            path = os.path.join(d, f"r{i}.h5")
            problem.seconds = 0.0
            r = Runner(job, ev, path, quiet=True).run()
            busy = problem.seconds
            if i:
                rows.append((1.0 - busy / r.seconds, r.seconds, busy, r.generations))
    rows.sort()
    share, loop, busy, gens = rows[len(rows) // 2]
    return {
        "loop": loop,
        "analysis": busy,
        "generations": gens,
        "share": share,
        "share_low": rows[0][0],
        "share_high": rows[-1][0],
        "runs": len(rows),
        "per_generation": (loop - busy) / gens,
    }


# A process that analyses one fixed batch of the job's designs on request: it prints
# "ready" once warm, then for each line "N" on its input runs N batches and prints the
# seconds they took (``core_ceiling``).
_BATCH_WORKER = """
import sys, time, numpy as np
from distga.config import load_job
from distga.problems import make_problem
job = load_job(sys.argv[1], sys.argv[3:])
p = make_problem(job.problem_spec())
rng = np.random.default_rng(0)
X = p.lower + (p.upper - p.lower) * rng.random((int(sys.argv[2]), p.n_var))
p.evaluate(X)
print("ready", flush=True)
for line in sys.stdin:
    t0 = time.perf_counter()
    for _ in range(int(line)):
        p.evaluate(X)
    print(time.perf_counter() - t0, flush=True)
"""


def _batch_workers(cmd: list[str], n: int, job_path) -> list[subprocess.Popen]:
    """``n`` batch workers, each ready (its kernels loaded)."""
    procs = [
        subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(n)
    ]
    for p in procs:
        if p.stdout.readline().strip() != "ready":
            for q in procs:
                q.stdin.close()
            error = p.stderr.read().strip().splitlines()[-1:]
            for q in procs:
                q.wait()
            raise RuntimeError(f"the batch worker for {job_path} did not start: {''.join(error)}")
    return procs


def _timed(group: list[subprocess.Popen], reps: int) -> list[float]:
    """Each worker's seconds for ``reps`` repeats of its batch, all started at once."""
    for p in group:
        p.stdin.write(f"{reps}\n")
        p.stdin.flush()
    return [float(p.stdout.readline()) for p in group]


def core_ceiling(
    job_path: str,
    n: int,
    overrides=(),
    designs: int = 64,
    seconds: float = 0.5,
    pairs: int = 3,
) -> dict:
    """What ``n`` cores of this machine give at most: the job's analyses in ``n``
    independent processes at once against one process alone.

    No MPI and no GA: each process analyses the same batch of ``designs`` random designs
    over and over, about ``seconds`` of work. One alone and then ``n`` together, ``pairs``
    times in turn; the ceiling of each pair is ``n x (alone time) / (mean time together)``,
    the speedup that perfect parallel code would get. Cores that slow each other (shared
    caches, memory bandwidth, a virtual machine's busy neighbours) keep it under ``n``;
    an MPI run's speedup over this ceiling is what the parallel layer achieves.
    """
    cmd = [sys.executable, "-c", _BATCH_WORKER, str(job_path), str(designs), *overrides]
    procs = _batch_workers(cmd, n, job_path)
    try:
        one = _timed(procs[:1], 1)[0]
        reps = max(1, round(seconds / max(one, 1e-9)))
        rows = []
        for _ in range(pairs):
            alone = _timed(procs[:1], reps)[0]
            together = _timed(procs, reps)
            rows.append((n * alone / (sum(together) / n), alone, max(together)))
    finally:
        for p in procs:
            p.stdin.close()
        for p in procs:
            p.wait()
    rows.sort()
    ceiling, alone, together = rows[len(rows) // 2]
    return {
        "ranks": n,
        "ceiling": ceiling,
        "ceiling_low": rows[0][0],
        "ceiling_high": rows[-1][0],
        "alone": alone,
        "together": together,
        "analysis_ms": 1e3 * alone / (reps * designs),
        "repeats": reps,
    }


def run_bench(batches, min_seconds: float) -> int:
    r = measure(tuple(batches), min_seconds)
    print(f"plain reference RK4: {r['reference']:10.0f} analyses/s/core")
    for b, v in r["fast"].items():
        print(
            f"fast kernel, batch {b:5d}: {v:10.0f} analyses/s/core   "
            f"{v / r['reference']:6.1f}x the reference"
        )
    print(
        f"process start to first result: cold {r['cold_start']:.2f} s (empty numba cache), "
        f"warm {r['warm_start']:.2f} s"
    )
    jobs = os.path.join(os.path.dirname(os.path.dirname(__file__)), "jobs")
    for name in ("paper-active", "hybrid-active"):
        job = os.path.join(jobs, f"{name}.toml")
        if not os.path.exists(job):  # a source checkout: the GA, cache and log overhead too
            continue
        o = run_overhead(job)
        print(
            f"{name} job, serial, median of {o['runs']} runs: run {o['loop']:.3f} s, "
            f"analyses {o['analysis']:.3f} s, everything else {100 * o['share']:.1f} % "
            f"({1e6 * o['per_generation']:.0f} us a generation; "
            f"{100 * o['share_low']:.1f}-{100 * o['share_high']:.1f} % over the runs)"
        )
    return 0
