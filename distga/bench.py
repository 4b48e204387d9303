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
    X = p.lower + (p.upper - p.lower) * rng.random((max(batches), p.n_var))
    p.evaluate(X[:1])
    wl = params.LAMBDAS

    def reference(x):
        for lam in wl:
            reference_peaks(x, lam, p.dt, p.n_steps)

    reference(X[0])
    n_ref = 16
    ref = _rate(lambda: [reference(x) for x in X[:n_ref]], n_ref, min_seconds)
    out = {"reference": ref, "fast": {}}
    for b in batches:
        out["fast"][b] = _rate(lambda b=b: p.evaluate(X[:b]), b, min_seconds)
    if starts:
        with tempfile.TemporaryDirectory() as d:
            out["cold_start"] = _start_time(d)
            out["warm_start"] = _start_time(d)
    return out


def run_overhead(job_path: str, runs: int = 9) -> dict:
    """The paper job's generation loop against its analyses: the non-analysis share.

    Runs the job ``runs`` times in this process (serial, warm, after one run that warms
    caches up). Each run's loop (from before its first generation to its log closed)
    and analyses (the kernel's time, ``rank_busy``) give its share of everything else;
    the median run's figures are returned, with the lowest and the highest share (a
    shared machine's noise lands in the loop, so single runs scatter).
    """
    from .config import load_job
    from .driver import Runner
    from .evaluators import SerialEvaluator
    from .problems import make_problem
    from .runlog import RunReader

    job = load_job(job_path)
    ev = SerialEvaluator(make_problem(job.problem_spec()))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for i in range(runs + 1):
            path = os.path.join(d, f"r{i}.h5")
            r = Runner(job, ev, path, quiet=True).run()
            with RunReader(path) as log:
                busy = float(log.timing()["rank_busy"].sum())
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
    job = os.path.join(os.path.dirname(os.path.dirname(__file__)), "jobs", "paper-active.toml")
    if os.path.exists(job):  # a source checkout: the GA, cache and log overhead too
        o = run_overhead(job)
        print(
            f"paper job, serial, median of {o['runs']} runs: generation loop {o['loop']:.3f} s, "
            f"analyses {o['analysis']:.3f} s, everything else {100 * o['share']:.1f} % "
            f"({1e6 * o['per_generation']:.0f} us a generation; "
            f"{100 * o['share_low']:.1f}-{100 * o['share_high']:.1f} % over the runs)"
        )
    return 0
