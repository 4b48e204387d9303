"""Migration between islands: pure functions over populations and a topology.

A population here is a ``Generation`` (genomes, designs, evaluation, fitness).
Migrants are plain data: the genome, the design and its evaluation travel
together, so a migrant is never analysed again. Emigrants are chosen *after*
the islands evolved a generation; all islands choose before any island merges,
and incoming migrants are merged *before* the next breeding.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..ga import Encoding, FitnessConfig, GAConfig, Generation, assess
from ..ga.operators import rank_order
from ..problems.base import Evaluation
from ..registry import Registry

# islands.topology: name -> edges(count, seed, generation, edges) -> [(source, target)]
TOPOLOGIES: Registry[Callable] = Registry("islands.topology")
# islands.emigrants: name -> choose(fitness, k, rng) -> indices of the k emigrants
EMIGRANTS: Registry[Callable] = Registry("islands.emigrants")
# islands.replacement: name -> slots(fitness, incoming, rng) -> (residents, migrants)
REPLACEMENTS: Registry[Callable] = Registry("islands.replacement")


def topology_edges(
    kind: str, count: int, seed: int = 0, generation: int = 0, edges: list | None = None
) -> list[tuple[int, int]]:
    """Directed edges ``(source, target)`` of one migration by the topology registered
    as ``kind`` (none for fewer than two islands)."""
    make = TOPOLOGIES.get(kind)
    if count < 2:
        return []
    return make(count, seed, generation, edges or [])


@TOPOLOGIES.register("ring")
def ring(count: int, seed: int, generation: int, edges: list) -> list[tuple[int, int]]:
    """i -> i+1, the last to the first."""
    return [(i, (i + 1) % count) for i in range(count)]


@TOPOLOGIES.register("fully_connected")
def fully_connected(count: int, seed: int, generation: int, edges: list) -> list[tuple[int, int]]:
    """Every ordered pair of distinct islands."""
    return [(i, j) for i in range(count) for j in range(count) if i != j]


@TOPOLOGIES.register("random")
def random_targets(count: int, seed: int, generation: int, edges: list) -> list[tuple[int, int]]:
    """Each island sends to one other island drawn from a generator seeded by
    ``(seed, generation)`` (the same on every process)."""
    rng = np.random.default_rng([seed, generation, 0x15])
    out = []
    for i in range(count):
        j = int(rng.integers(0, count - 1))
        out.append((i, j + (j >= i)))
    return out


@TOPOLOGIES.register("edges")
def given_edges(count: int, seed: int, generation: int, edges: list) -> list[tuple[int, int]]:
    """The job's ``islands.edges``, as given."""
    return [(int(a), int(b)) for a, b in edges]


@dataclass
class Migrants:
    """Emigrants of one island: genomes and their evaluation."""

    source: int
    genomes: np.ndarray
    evaluation: Evaluation
    fitness: np.ndarray


def choose_emigrants(
    island: int, gen: Generation, k: int, policy: str, rng: np.random.Generator
) -> Migrants:
    """The ``k`` emigrants of ``gen`` that the policy registered as ``policy`` chooses."""
    choose = EMIGRANTS.get(policy)
    idx = choose(gen.fitness, min(k, len(gen.fitness)), rng)
    return Migrants(
        island, gen.genomes[idx].copy(), gen.evaluation.take(idx), gen.fitness[idx].copy()
    )


@EMIGRANTS.register("best")
def best_emigrants(fitness: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """The ``k`` fittest (ties in population order)."""
    return rank_order(fitness)[:k]


@EMIGRANTS.register("random")
def random_emigrants(fitness: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """``k`` distinct designs drawn at random."""
    return rng.choice(len(fitness), size=k, replace=False)


def replacement_slots(
    fitness: np.ndarray, incoming: np.ndarray, policy: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Which residents are replaced by which incoming migrants, by the policy registered
    as ``policy``: ``(slots, chosen)``, resident indices and the migrant indices put there."""
    return REPLACEMENTS.get(policy)(fitness, incoming, rng)


@REPLACEMENTS.register("worst")
def replace_worst(fitness: np.ndarray, incoming: np.ndarray, rng: np.random.Generator):
    """The best migrants replace the worst residents."""
    k = min(len(incoming), len(fitness))
    return rank_order(fitness)[::-1][:k], rank_order(incoming)[:k]


@REPLACEMENTS.register("random")
def replace_random(fitness: np.ndarray, incoming: np.ndarray, rng: np.random.Generator):
    """The best migrants replace random distinct residents."""
    k = min(len(incoming), len(fitness))
    order_in = rank_order(incoming)[:k]
    return rng.choice(len(fitness), size=k, replace=False), order_in


@REPLACEMENTS.register("if_better")
def replace_if_better(fitness: np.ndarray, incoming: np.ndarray, rng: np.random.Generator):
    """The best migrants are paired with the worst residents and replace only the residents
    they beat."""
    k = min(len(incoming), len(fitness))
    order_in = rank_order(incoming)[:k]
    worst = rank_order(fitness)[::-1][:k]
    keep = incoming[order_in] > fitness[worst]
    return worst[keep], order_in[keep]


def merge(
    gen: Generation,
    arrivals: list[Migrants],
    policy: str,
    rng: np.random.Generator,
    encoding: Encoding,
    config: GAConfig,
    fitness_config: FitnessConfig,
) -> tuple[Generation, list[tuple]]:
    """``gen`` with ``arrivals`` merged in; and the records ``(source, genome, objective)``."""
    if not arrivals:
        return gen, []
    genomes = np.concatenate([m.genomes for m in arrivals])
    ev_in = Evaluation.concatenate(
        [m.evaluation for m in arrivals],
        gen.evaluation.constraints.shape[1],
        gen.evaluation.peaks.shape[1],
    )
    fit_in = np.concatenate([m.fitness for m in arrivals])
    sources = np.concatenate([[m.source] * len(m.genomes) for m in arrivals])
    slots, chosen = replacement_slots(gen.fitness, fit_in, policy, rng)
    new_genomes = gen.genomes.copy()
    new_genomes[slots] = genomes[chosen]
    e = gen.evaluation
    objective, constraints = e.objective.copy(), e.constraints.copy()
    peaks, diverged = e.peaks.copy(), e.diverged.copy()
    objective[slots] = ev_in.objective[chosen]
    constraints[slots] = ev_in.constraints[chosen]
    peaks[slots] = ev_in.peaks[chosen]
    diverged[slots] = ev_in.diverged[chosen]
    merged = assess(
        gen.generation,
        new_genomes,
        encoding,
        Evaluation(objective, constraints, peaks, diverged),
        config,
        fitness_config,
    )
    merged.stop_reason = gen.stop_reason
    records = [(int(sources[c]), genomes[c], float(ev_in.objective[c])) for c in chosen]
    return merged, records


def migrate(
    gens: list[Generation],
    edges: list[tuple[int, int]],
    k: int,
    emigrants: str,
    replacement: str,
    rng: np.random.Generator,
    encoding: Encoding,
    config: GAConfig,
    fitness_config: FitnessConfig,
) -> tuple[list[Generation], list[tuple]]:
    """One synchronous migration over all islands (``gens[i]`` is island i).

    Returns the new generations and records ``(source, target, genome, objective)``.
    """
    out = [choose_emigrants(i, g, k, emigrants, rng) for i, g in enumerate(gens)]
    new, records = [], []
    for j, g in enumerate(gens):
        arrivals = [out[i] for i, t in edges if t == j]
        merged, recs = merge(g, arrivals, replacement, rng, encoding, config, fitness_config)
        new.append(merged)
        records += [(src, j, genome, obj) for src, genome, obj in recs]
    return new, records
