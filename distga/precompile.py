"""``distga compile``: fill numba's on-disk cache ahead of the runs.

A process that finds no cached kernels compiles them (some 20 s on an idle core, minutes
on a busy node) before its first generation. Run once after an install, or once a node
(type) with a node-local ``NUMBA_CACHE_DIR``, every later run loads them in about a second.
The kernels depend on the types a job uses, not on its values: the default jobs (the
paper's, with tournament selection, with local peaks as the hybrid jobs have them, and the
analytic problem) cover every job file the package ships; a job file of another kind can
be named.
"""

from __future__ import annotations

import os
import socket
import time
from types import SimpleNamespace

import numpy as np

from .config import Job, load_job, validate

#: what the default jobs change from the schema's defaults (the paper's active job)
DEFAULT_JOBS = {
    "paper (rank selection)": {},
    "tournament selection": {"ga": {"selection": "tournament"}},
    "local peaks": {"problem": {"peaks": "local"}},
    "analytic problem": {"problem": {"kind": "analytic"}},
}


def cache_location() -> str:
    """Where numba keeps this package's compiled kernels."""
    folder = os.environ.get("NUMBA_CACHE_DIR")
    if folder:
        return folder
    return f"beside the package's sources ({os.path.dirname(os.path.abspath(__file__))})"


def compile_job(job: Job) -> float:
    """Compile (or load) everything a run of ``job`` compiles; seconds taken."""
    from .evaluators import SerialEvaluator
    from .ga import Encoding
    from .lifecycle import warm_up_loops
    from .problems import make_problem

    t0 = time.perf_counter()
    problem = make_problem(job.problem_spec())
    config = job.ga_config()
    encoding = Encoding(problem.lower, problem.upper, config.bits_per_variable, config.gray)
    runner = SimpleNamespace(
        problem=problem, config=config, fitness_config=job.fitness_config(), encoding=encoding
    )
    warm_up_loops(runner)
    SerialEvaluator(problem).warm_up()  # one design: a narrow (4-lane) block
    middle = 0.5 * (problem.lower + problem.upper)
    problem.evaluate(np.repeat(middle[None, :], 9, axis=0))  # a whole block and a tail
    return time.perf_counter() - t0


def jobs_to_compile(paths: list[str]) -> dict[str, Job]:
    """The jobs named by ``paths`` (raises ``JobError``), or the default ones."""
    if paths:
        return {path: load_job(path) for path in paths}
    return {label: validate(raw) for label, raw in DEFAULT_JOBS.items()}


def run_compile(paths: list[str], say=print) -> int:
    """``distga compile``: compile each job's kernels into the cache; exit code 0."""
    jobs = jobs_to_compile(paths)  # every job checked before the first compile
    from ._numba_start import start

    t0 = time.perf_counter()
    start()
    host = socket.gethostname()
    say(f"distga compile on {host}: numba cache {cache_location()}")
    for label, job in jobs.items():
        say(f"  {label}: {compile_job(job):.2f} s")
    say(f"done in {time.perf_counter() - t0:.2f} s: later runs here load the kernels")
    return 0
