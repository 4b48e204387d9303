"""A generation in the run log and back: the row a population's generation writes, the
best design it may improve, and the state a resume restores from the logged rows (the
cache rebuilt, the RNG stream, the hybrid's archive)."""

from __future__ import annotations

import numpy as np

from .cache import CachedEvaluation
from .ga import Encoding, Generation, assess
from .hybrid_stage import HybridStage
from .problems import Evaluation
from .runlog import RunReader, refuse_in_use
from .runlog.layout import pack_rng_state

# a resume rebuilds its cache from this many logged generations a call
RESTORE_BLOCK = 256


def restore_population(
    reader: RunReader,
    island: int,
    cached: CachedEvaluation,
    encoding: Encoding,
    config,
    fitness_config,
    rng,
    data: dict | None = None,
) -> Generation:
    """One population's state after the last logged generation: its cache rebuilt from the
    log (every generation for scope ``run``, the last for ``generation``), its analysis
    count, its RNG stream, and the last generation assessed again. ``data``: the rows of
    ``reader.resume_rows(island)``, if already read."""
    g = reader.generations
    data = reader.resume_rows(island) if data is None else data
    scope = cached.cache.scope
    if scope != "none":
        # generations together (the cache keeps each genome's first row, as one at a time)
        first = 0 if scope == "run" else g - 1
        for start in range(first, g, RESTORE_BLOCK):
            rows = slice(start, min(start + RESTORE_BLOCK, g))
            cached.cache.add_generation(_flat(data["genomes"][rows]), _evaluations(data, rows))
    cached.total_new = int(data["new_analyses"].sum())
    rng.bit_generator.state = reader.rng_state(island, g)
    return assess(
        g, data["genomes"][g - 1], encoding, logged_evaluation(data, g - 1), config, fitness_config
    )


def restore_stage(stage: HybridStage, reader: RunReader, data: dict) -> None:
    """A population's hybrid stage as the run left it: its archive from every logged
    generation (``data``: the population's ``resume_rows``), as the run fed it, and
    the refinement batches the log holds, to replay."""
    stage.add_generation(_flat(data["genomes"]), _evaluations(data, slice(None)))
    stage.restore(reader.refinement(), data)


def _flat(a: np.ndarray) -> np.ndarray:
    """Generations x designs x ... as one row a design."""
    return a.reshape(-1, *a.shape[2:])


def _evaluations(data: dict, rows: slice) -> Evaluation:
    """Generations ``rows`` of a population read from a run log, one row a design."""
    return Evaluation(
        *(_flat(data[k][rows]) for k in ("objective", "constraints", "peaks", "diverged"))
    )


def logged_evaluation(data: dict, i: int) -> Evaluation:
    """Generation ``i`` (0-based) of a population read from a run log."""
    return Evaluation(
        data["objective"][i], data["constraints"][i], data["peaks"][i], data["diverged"][i]
    )


def generation_row(gen: Generation, cached: CachedEvaluation, seconds: float, rng) -> dict:
    """One generation's row of the run log's per-population datasets."""
    e = gen.evaluation
    return {
        "genomes": gen.genomes,
        "designs": gen.designs,
        "fitness": gen.fitness,
        "objective": e.objective,
        "diverged": e.diverged,
        "constraints": e.constraints,
        "peaks": e.peaks,
        "new_analyses": cached.last_new,
        "cache_hits": cached.last_hits,
        "best_index": gen.best_index,
        "best_share": gen.best_share,
        "wall_time": seconds,
        "rng_state": pack_rng_state(rng.bit_generator.state),
    }


def record_population(
    writer, island: int, gen: Generation, cached: CachedEvaluation, seconds: float, rng, best
) -> dict | None:
    """Queue generation ``gen`` of population ``island``, and its best design where it
    beats ``best`` (which the writer takes from the row); the best record after it."""
    writer.append_population(island, gen.generation - 1, generation_row(gen, cached, seconds, rng))
    improved = improved_best(gen, best, island)
    if improved is None:
        return best
    writer.set_best_from_row(island, best_candidate(gen), gen.generation, improved["feasible"])
    return improved


def improved_best(gen: Generation, best: dict | None, island: int) -> dict | None:
    """The ``best`` record of ``gen``'s best design if it beats ``best``, else None.

    Feasible beats infeasible, then higher fitness wins; a tie keeps the earlier design.
    """
    feasible = gen.best_feasible_index >= 0
    b = best_candidate(gen)
    if best is not None:
        if feasible != bool(best["feasible"]):
            if not feasible:
                return None
        elif not gen.fitness[b] > best["fitness"]:
            return None
    e = gen.evaluation
    return {
        "design": gen.designs[b].copy(),
        "genome": gen.genomes[b].copy(),
        "objective": float(e.objective[b]),
        "fitness": float(gen.fitness[b]),
        "constraints": e.constraints[b].copy(),
        "peaks": e.peaks[b].copy(),
        "generation": gen.generation,
        "population": island,
        "feasible": feasible,
    }


def best_candidate(gen: Generation) -> int:
    """The generation's best design: the fittest feasible one, else the fittest."""
    return gen.best_feasible_index if gen.best_feasible_index >= 0 else gen.best_index


def resumed_attrs(n_ranks: int, library: str) -> dict:
    """The root attributes a resumed run sets: the ranks and the MPI it goes on with."""
    return {"n_ranks": n_ranks, "mpi_library": library}


def has_generations(path) -> bool:
    """Whether the run log at ``path`` holds a complete generation to resume from; a log
    that another run writes is refused (``LogInUse``) before it is read."""
    refuse_in_use(path)
    with RunReader(path) as reader:
        return reader.generations > 0
