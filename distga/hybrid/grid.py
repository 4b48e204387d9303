"""A discrete local search on the GA's grid of levels, a whole neighbourhood a batch.

Pseudocode of ``grid_search``::

    current <- the starts (distinct level vectors)
    repeat up to max_steps times, while some start still improves:
        batch <- for every active start, each variable moved by -radius..+radius levels
                 (with pattern: a start whose last sweep moved it by d tries only
                 current + m d, m = 1, 2, 4, 8, and its whole neighbourhood again
                 once that fails)
        evaluate the batch (one call: spread over the ranks, through the cache)
        each start moves to its best candidate if that beats it (feasibility first,
        then objective), else it stops

The pattern moves follow a valley that runs across the grid's axes (two variables that
must move together, at a ratio no single move has) in a few small batches.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable

import numpy as np

from .elites import better, order_key


def neighbourhood(levels: np.ndarray, n_levels: int, radius: int, pairs: int = 0) -> np.ndarray:
    """(k, n_var) every vector that differs from ``levels`` in one variable by 1..radius
    levels, then (``pairs`` > 0) in two variables by 1..pairs levels each, inside
    0..n_levels-1 (in a fixed order)."""
    return on_grid(np.asarray(levels, np.int64)[None] + moves(len(levels), radius, pairs), n_levels)


def on_grid(points: np.ndarray, n_levels: int) -> np.ndarray:
    """The rows of ``points`` (level vectors) inside 0..n_levels-1."""
    return points[((points >= 0) & (points < n_levels)).all(axis=1)]


@functools.lru_cache(maxsize=32)
def moves(n_var: int, radius: int, pairs: int) -> np.ndarray:
    """(k, n_var) the neighbourhood's moves, in ``neighbourhood``'s order (read-only)."""
    single = [d for d in range(-radius, radius + 1) if d]
    out = []
    for v in range(n_var):
        for d in single:
            q = np.zeros(n_var, np.int64)
            q[v] = d
            out.append(q)
    steps = [d for d in range(-pairs, pairs + 1) if d]
    for a, b in itertools.combinations(range(n_var), 2):
        for da, db in itertools.product(steps, steps):
            q = np.zeros(n_var, np.int64)
            q[a], q[b] = da, db
            out.append(q)
    m = np.array(out, dtype=np.int64).reshape(-1, n_var)
    m.flags.writeable = False
    return m


def grid_search(
    starts: list[np.ndarray],
    start_values: list[tuple[float, np.ndarray]],
    n_levels: int,
    radius: int,
    max_steps: int,
    evaluate: Callable[[np.ndarray], object],
    pairs: int = 0,
    fits: Callable[[int], bool] | None = None,
    pattern: bool = False,
) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Descend from each start (level vectors) to a local optimum of the grid
    (module docstring); ``start_values`` are the starts' (objective, constraints);
    ``evaluate(levels)`` gives a batch's evaluation; ``fits(k)``, where given, says
    whether a batch of k designs may still be asked for (else the search ends there).
    Returns each start's final (levels, objective, constraints)."""
    cur = [
        (np.asarray(s, np.int64), float(f), np.asarray(g))
        for s, (f, g) in zip(starts, start_values)
    ]
    moves: list[np.ndarray | None] = [None] * len(cur)  # a start's paying pattern move
    active = list(range(len(cur)))
    for _ in range(max_steps):
        if not active:
            break
        parts = [
            pattern_points(cur[c][0], moves[c], n_levels)
            if moves[c] is not None
            else neighbourhood(cur[c][0], n_levels, radius, pairs)
            for c in active
        ]
        batch = np.vstack(parts)
        if fits is not None and not fits(len(batch)):
            break
        f = g = None
        if len(batch):
            e = evaluate(batch)
            f, g = np.asarray(e.objective), np.asarray(e.constraints)
        still = []
        tops = best_of_parts(f, g, [len(p) for p in parts]) if len(batch) else [None] * len(parts)
        for c, b in zip(active, tops):
            if b is not None and better(f[b], g[b], cur[c][1], cur[c][2]):
                if pattern and moves[c] is None:
                    moves[c] = batch[b] - cur[c][0]
                cur[c] = (batch[b].copy(), float(f[b]), g[b].copy())
                still.append(c)
            elif moves[c] is not None:  # the pattern stopped paying: the neighbourhood again
                moves[c] = None
                still.append(c)
        active = still
    return cur


def best_of_parts(f: np.ndarray, g: np.ndarray, sizes: list[int]) -> list[int | None]:
    """The row of the best design (``rank``'s order) of each consecutive part of a
    batch of ``sizes`` rows (None for an empty part), the parts ranked in one sort."""
    k = order_key(f, g)
    part = np.repeat(np.arange(len(sizes)), sizes)
    order = np.lexsort((np.arange(len(f)), k[:, 1], k[:, 0], part))
    firsts = np.cumsum([0, *sizes[:-1]])
    return [int(order[at]) if size else None for at, size in zip(firsts.tolist(), sizes)]


PATTERN_STEPS = (1, 2, 4, 8)


def pattern_points(levels: np.ndarray, move: np.ndarray, n_levels: int) -> np.ndarray:
    """``levels + m * move`` for m in ``PATTERN_STEPS``, those inside 0..n_levels-1."""
    return on_grid(levels[None] + np.array(PATTERN_STEPS)[:, None] * move[None], n_levels)
