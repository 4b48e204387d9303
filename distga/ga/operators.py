"""GA operators: pure functions of numpy arrays and an explicit ``numpy.random.Generator``.

Fitness is maximised. Every operator draws from ``rng`` in a fixed order, so the
same generator state gives the same result.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ._kernels import apply_crossover, apply_mutation


def rank_order(fitness: np.ndarray) -> np.ndarray:
    """Indices from best to worst; ties keep their population order (stable)."""
    return np.argsort(-fitness, kind="stable")


def linear_rank_probabilities(n: int, pressure: float) -> np.ndarray:
    """Whitley's linear ranking: selection probability by rank (0 = best).

    ``p_i = (pressure - 2 (pressure - 1) i / (n - 1)) / n`` for ``1 <= pressure <= 2``:
    the best design expects ``pressure`` copies in the parent pool, the worst
    ``2 - pressure``, and the expected copies fall linearly with rank between.
    """
    if not 1.0 <= pressure <= 2.0:
        raise ValueError(f"rank pressure must be in [1, 2]; got {pressure}")
    if n == 1:
        return np.ones(1)
    i = np.arange(n)
    return (pressure - 2.0 * (pressure - 1.0) * i / (n - 1)) / n


def rank_selection(
    fitness: np.ndarray, n_select: int, rng: np.random.Generator, pressure: float = 2.0
) -> np.ndarray:
    """Rank-based roulette wheel: ``n_select`` indices into ``fitness``.

    Each spin lands on rank ``i`` with ``linear_rank_probabilities``; the pool
    comes out in spin order, which is random.
    """
    order = rank_order(fitness)
    cum = cumulative_rank_probabilities(len(fitness), pressure)
    spins = rng.random(n_select) * cum[-1]
    ranks = np.minimum(np.searchsorted(cum, spins, side="right"), len(fitness) - 1)
    return order[ranks]


@lru_cache(maxsize=64)
def cumulative_rank_probabilities(n: int, pressure: float) -> np.ndarray:
    cum = np.cumsum(linear_rank_probabilities(n, pressure))
    cum.flags.writeable = False
    return cum


def tournament_selection(
    fitness: np.ndarray, n_select: int, rng: np.random.Generator, size: int = 2
) -> np.ndarray:
    """``n_select`` winners of tournaments of ``size`` drawn with replacement.

    Ties go to the contestant drawn first.
    """
    contestants = rng.integers(0, len(fitness), size=(n_select, size))
    best = np.argmax(fitness[contestants], axis=1)
    return contestants[np.arange(n_select), best]


def one_point_crossover(
    parents: np.ndarray, rng: np.random.Generator, probability: float = 1.0
) -> np.ndarray:
    """Pair rows (0, 1), (2, 3), ... and swap their tails after a random cut.

    With probability ``probability`` a pair is crossed at a cut point drawn
    uniformly from 1 .. L-1 (the children exchange every site from the cut on);
    otherwise the pair is copied. An odd last row has no partner and is copied.
    """
    n, length = parents.shape
    n_pairs = n // 2
    cross = rng.random(n_pairs) < probability
    cuts = rng.integers(1, length, size=n_pairs) if length > 1 else np.zeros(n_pairs, int)
    return apply_crossover(parents, cross, cuts.astype(np.int64))


def bit_flip_mutation(genomes: np.ndarray, rng: np.random.Generator, rate: float) -> np.ndarray:
    """Flip each site independently with probability ``rate``."""
    return apply_mutation(genomes, rng.random(genomes.shape), rate)
