"""``--warm-cache``: a run's caches filled from earlier runs' logs of its problem."""

from __future__ import annotations

from .cache import FitnessCache
from .config import Job, job_from_text
from .records import logged_evaluation
from .runlog import RunReader

# problem keys that change what an analysis costs, not what it gives (``problem.repeat``)
COST_ONLY = ("repeat",)


def prefill(caches: list[FitnessCache], job: Job, paths) -> None:
    """Fill each of ``caches`` (one object listed twice is filled once) from earlier
    runs' logs of the same problem and encoding (``--warm-cache``): every design their
    logs hold, from every population (an island's design that a migrant displaced
    before it was logged is not among them)."""
    distinct = list({id(c): c for c in caches}.values())
    for path in paths:
        check_warm_log(job, path)
        with RunReader(path) as r:
            for isl in range(r.n_islands):
                d = r.population(isl)
                for i in range(r.generations):
                    for cache in distinct:
                        cache.add_generation(d["genomes"][i], logged_evaluation(d, i))


def check_warm_log(job: Job, path) -> None:
    """Raise ``ValueError`` unless the run log at ``path`` can warm ``job``'s cache: the
    same problem and encoding, and a cache of scope ``run``."""
    if job.section("cache")["scope"] != "run":
        raise ValueError('--warm-cache needs cache.scope = "run"')
    with RunReader(path) as r:
        other = job_from_text(r.job, stored=True)
        r.check_sums()  # a corrupted log would warm the cache with wrong results
    theirs, mine = _identity(other), _identity(job)
    if theirs != mine:
        raise ValueError(
            f"--warm-cache {path}: a different problem or encoding "
            f"({theirs[0]}, bits {theirs[1]}, gray {theirs[2]}; this job: {mine[0]}, "
            f"bits {mine[1]}, gray {mine[2]})"
        )


def _identity(job: Job) -> tuple:
    """What a log's analyses depend on: the problem (its cost keys aside) and the grid."""
    spec = {k: v for k, v in job.problem_spec().items() if k not in COST_ONLY}
    g = job.ga_config()
    return spec, g.bits_per_variable, g.gray
