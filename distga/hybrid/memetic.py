"""The memetic step during the GA: a short grid search from a generation's elites, whose
improvements re-enter the population (Lamarckian) or only lend their fitness to the
designs they started from (Baldwinian).

Pseudocode, after generation ``g`` is recorded and before the next is bred::

    if schedule.due(g, its objective and constraints):
        starts <- the generation's best distinct feasible designs (EliteArchive)
        found  <- grid_search from them, at most memetic_steps sweeps and
                  memetic_evaluations designs                    # phase "memetic"
        lamarckian: the improved designs replace the worst designs not among them
        baldwinian: each start's fitness becomes its improved design's fitness
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from ..ga.encoding import Encoding
from ..ga.engine import Generation, assess
from ..ga.fitness import penalised_fitness
from .elites import EliteArchive, better, violation
from .grid import grid_search


class MemeticSchedule:
    """When the memetic step runs: every ``every`` generations (0: never), and when the
    best feasible objective has not fallen for ``stagnation`` generations (0: never;
    the count starts again after each step)."""

    def __init__(self, every: int, stagnation: int) -> None:
        self.every, self.stagnation = every, stagnation
        self.best = np.inf
        self.since = 0

    def due(self, generation: int, objective, constraints) -> bool:
        """Whether the step runs after ``generation`` (its designs' objective and
        constraints); call once a generation, in order."""
        feasible = violation(constraints) <= 0
        best = float(np.min(objective[feasible])) if feasible.any() else np.inf
        if best < self.best:
            self.best, self.since = best, 0
        else:
            self.since += 1
        run = (self.every > 0 and generation % self.every == 0) or (
            self.stagnation > 0 and self.since >= self.stagnation
        )
        if run:
            self.since = 0
        return run


def improve(
    gen: Generation,
    encoding: Encoding,
    config,
    ga_config,
    fitness_config,
    evaluate: Callable[[np.ndarray], object],
    rows_of: Callable[[np.ndarray], object],
) -> Generation:
    """``gen`` after one memetic step (module docstring). ``evaluate(levels)`` analyses a
    batch of grid designs; ``rows_of(designs)`` gives the evaluation of designs it
    analysed (the improved ones, for the Lamarckian re-entry)."""
    levels = encoding.levels(gen.genomes)
    e = gen.evaluation
    archive = EliteArchive(config.memetic_elites, config.min_distance)
    archive.add(levels, e.objective, e.constraints)
    elites = archive.elites()
    if not elites:
        return gen
    asked = [0]

    def fits(k: int) -> bool:
        return asked[0] + k <= config.memetic_evaluations

    def batch(L):
        asked[0] += len(L)
        return evaluate(L)

    found = grid_search(
        [x[0] for x in elites],
        [(x[1], x[2]) for x in elites],
        encoding.n_levels,
        config.grid_radius,
        config.memetic_steps,
        batch,
        config.grid_pairs,
        fits,
        config.grid_pattern,
    )
    won = [
        (start, new)
        for start, new in zip(elites, found)
        if better(new[1], new[2], start[1], start[2])
    ]
    if not won:
        return gen
    if config.reentry == "baldwinian":
        return _baldwinian(gen, levels, won, fitness_config)
    return _lamarckian(gen, levels, won, encoding, ga_config, fitness_config, rows_of)


def _first_row(levels: np.ndarray, L: np.ndarray) -> int:
    return int(np.flatnonzero((levels == L).all(axis=1))[0])


def _baldwinian(gen, levels, won, fitness_config) -> Generation:
    fitness = gen.fitness.copy()
    f = np.array([new[1] for _, new in won])
    g = np.array([new[2] for _, new in won])
    learned = penalised_fitness(f, g, ~np.isfinite(f), fitness_config)
    for (start, _), value in zip(won, learned):
        fitness[_first_row(levels, start[0])] = value
    return dataclasses.replace(gen, fitness=fitness)


def _lamarckian(gen, levels, won, encoding, ga_config, fitness_config, rows_of) -> Generation:
    """The improved designs not already in the population replace its worst ones
    (lowest fitness, the first of equals), never one of the starts."""
    present = {L.tobytes() for L in levels}
    new = []
    for _, (L, _, _) in won:
        if L.tobytes() not in present:
            present.add(L.tobytes())
            new.append(L)
    if not new:
        return gen
    keep = {_first_row(levels, start[0]) for start, _ in won}
    order = [i for i in np.argsort(gen.fitness, kind="stable") if i not in keep]
    slots = np.array(order[: len(new)], dtype=np.int64)
    new = np.array(new[: len(slots)], dtype=np.int64)
    genomes = gen.genomes.copy()
    genomes[slots] = encoding.genomes(new)
    designs = gen.designs.copy()
    designs[slots] = encoding.values(new)
    e = gen.evaluation.replace_rows(slots, rows_of(designs[slots]))
    out = assess(gen.generation, genomes, encoding, e, ga_config, fitness_config, designs)
    return dataclasses.replace(out, stop_reason=None)  # the GA goes on: the step ran
