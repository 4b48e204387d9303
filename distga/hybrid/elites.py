"""Distinct elites of a GA run: the best designs seen, at least a few levels apart."""

from __future__ import annotations

import numpy as np


def violation(constraints: np.ndarray) -> np.ndarray:
    """(n,) total constraint violation: the sum of the positive parts of g (0: feasible)."""
    return np.maximum(np.asarray(constraints, dtype=np.float64), 0.0).sum(axis=-1)


def better(f_a: float, g_a: np.ndarray, f_b: float, g_b: np.ndarray) -> bool:
    """Whether design a beats design b: feasibility first, then the objective (for two
    infeasible designs, the smaller total violation). NaN never wins."""
    return beats(f_a, float(violation(g_a)), f_b, float(violation(g_b)))


def beats(f_a: float, v_a: float, f_b: float, v_b: float) -> bool:
    """``better`` on objectives and total violations already taken."""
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


def first_rows(L: np.ndarray) -> np.ndarray:
    """The index of each distinct row of ``L`` (non-negative levels) at its first
    occurrence, in the rows' lexicographic order (``np.unique(L, axis=0)``'s)."""
    bits = int(L.max(initial=0)).bit_length()
    if L.ndim != 2 or L.shape[1] * bits > 62 or (len(L) and L.min() < 0):
        return np.unique(L, axis=0, return_index=True)[1]
    shifts = bits * np.arange(L.shape[1] - 1, -1, -1, dtype=np.int64)
    key = (L.astype(np.int64) << shifts).sum(axis=1)  # lexicographic order as integers
    return np.unique(key, return_index=True)[1]


class EliteArchive:
    """The ``size`` best feasible designs seen, each at least ``min_distance`` levels
    from every better one in some variable (Chebyshev distance on the grid).

    ``add(levels, objective, constraints)`` takes a generation; ``elites()`` gives the
    archive best first as (levels, objective, constraints), chosen from every feasible
    design seen (a narrower pool would hold only the neighbours of the best).
    """

    def __init__(self, size: int, min_distance: int) -> None:
        self.size = size
        self.min_distance = min_distance
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, levels: np.ndarray, objective: np.ndarray, constraints: np.ndarray) -> None:
        """Take a generation's designs (the feasible ones are kept)."""
        feasible = violation(constraints) <= 0
        self.parts.append(
            (
                np.asarray(levels, np.int64)[feasible],
                np.asarray(objective, np.float64)[feasible],
                np.asarray(constraints, np.float64)[feasible],
            )
        )

    def _pool(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every feasible design seen once (its first evaluation), best first."""
        L = np.vstack([p[0] for p in self.parts])
        f = np.concatenate([p[1] for p in self.parts])
        g = np.vstack([p[2] for p in self.parts])
        first = first_rows(L)
        keep = first[rank(f[first], g[first])]  # equals in the levels' order: any order of adding
        return L[keep], f[keep], g[keep]

    def elites(self) -> list[tuple[np.ndarray, float, np.ndarray]]:
        """The archive, best first, as (levels, objective, constraints)."""
        if not self.parts or not sum(len(p[1]) for p in self.parts):
            return []
        L, f, g = self._pool()
        chosen: list[int] = []
        far = np.ones(len(f), bool)  # rows far enough from every chosen one
        while len(chosen) < self.size and far.any():
            i = int(np.argmax(far))  # greedy: the best row far from those chosen so far
            chosen.append(i)
            far &= np.abs(L - L[i]).max(axis=1) >= self.min_distance
        return [(L[i].copy(), float(f[i]), g[i].copy()) for i in chosen]
