"""Distinct elites of a GA run: the best designs seen, at least a few levels apart."""

from __future__ import annotations

import numpy as np


def violation(constraints: np.ndarray) -> np.ndarray:
    """(n,) total constraint violation: the sum of the positive parts of g (0: feasible)."""
    return np.maximum(np.asarray(constraints, dtype=np.float64), 0.0).sum(axis=-1)


def better(f_a: float, g_a: np.ndarray, f_b: float, g_b: np.ndarray) -> bool:
    """Whether design a beats design b: feasibility first, then the objective (for two
    infeasible designs, the smaller total violation). NaN never wins."""
    v_a, v_b = float(violation(g_a)), float(violation(g_b))
    if v_a > 0 or v_b > 0:
        return v_a < v_b
    return bool(f_a < f_b)


def order_key(objective: np.ndarray, constraints: np.ndarray) -> np.ndarray:
    """(n, 2) sort keys: (violation, objective) for infeasible rows, (0, objective) else;
    ``np.lexsort`` of its columns ranks designs as ``better`` does."""
    v = violation(constraints)
    f = np.where(v > 0, v, np.asarray(objective, dtype=np.float64))
    f = np.where(np.isnan(f), np.inf, f)
    return np.column_stack([(v > 0).astype(np.float64), f])


def rank(objective: np.ndarray, constraints: np.ndarray) -> np.ndarray:
    """Indices of the designs from best to worst (``better``'s order, ties kept stable)."""
    k = order_key(objective, constraints)
    return np.lexsort((np.arange(len(k)), k[:, 1], k[:, 0]))


class EliteArchive:
    """The ``size`` best feasible designs seen, each at least ``min_distance`` levels
    from every better one in some variable (Chebyshev distance on the grid).

    ``add(levels, objective, constraints)`` takes a generation; ``elites()`` gives the
    archive best first as (levels, objective, constraints). The archive keeps a wider
    pool (``size * 8``) so that distinctness is judged against the best seen.
    """

    def __init__(self, size: int, min_distance: int) -> None:
        self.size = size
        self.min_distance = min_distance
        self.pool = 4096
        self.levels = np.zeros((0, 0), np.int64)
        self.objective = np.zeros(0)
        self.constraints = np.zeros((0, 0))

    def add(self, levels: np.ndarray, objective: np.ndarray, constraints: np.ndarray) -> None:
        feasible = violation(constraints) <= 0
        if self.levels.size == 0:
            self.levels = np.zeros((0, levels.shape[1]), np.int64)
            self.constraints = np.zeros((0, constraints.shape[1]))
        L = np.vstack([self.levels, np.asarray(levels, np.int64)[feasible]])
        f = np.concatenate([self.objective, np.asarray(objective, np.float64)[feasible]])
        g = np.vstack([self.constraints, np.asarray(constraints, np.float64)[feasible]])
        _, first = np.unique(L, axis=0, return_index=True)  # one row a design
        keep = np.sort(first)
        keep = keep[rank(f[keep], g[keep])][: self.pool]
        self.levels, self.objective, self.constraints = L[keep], f[keep], g[keep]

    def elites(self) -> list[tuple[np.ndarray, float, np.ndarray]]:
        chosen: list[int] = []
        for i in range(len(self.objective)):
            far = all(
                np.abs(self.levels[i] - self.levels[j]).max() >= self.min_distance for j in chosen
            )
            if far:
                chosen.append(i)
            if len(chosen) == self.size:
                break
        return [
            (self.levels[i].copy(), float(self.objective[i]), self.constraints[i].copy())
            for i in chosen
        ]
