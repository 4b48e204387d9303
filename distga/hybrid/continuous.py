"""A bounded, constrained local refinement off the grid: SLSQP on the unit box.

SciPy's SLSQP drives the search; its objective and constraint Jacobians are forward
differences, each a batch of n_var designs handed to ``evaluate`` in one call (spread
over the ranks). Where the objective is the largest of the problem's ``peaks`` (the
suspension's per-profile maxima), SLSQP works on the smooth epigraph form instead:
minimise t subject to peak_j(x) <= t and g(x) <= 0, since at the optimum several peaks
are equal and the maximum has a kink there. Everything is a pure function of the
evaluations: replaying the logged ones reproduces the search exactly.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np

from .elites import beats, violation


class BudgetSpent(Exception):
    """The refinement's evaluations are used up."""


class Stalled(Exception):
    """The local run has not improved its best design for ``patience`` iterations."""


class Point:
    """The evaluations of one local run, in the unit box, with the best design seen."""

    def __init__(self, lower, upper, evaluate: Callable[[np.ndarray], object], spent) -> None:
        self.lower, self.width = lower, upper - lower
        self.evaluate = evaluate
        self.spent = spent  # () -> bool: stop before the next batch
        self.seen: dict[bytes, tuple[float, np.ndarray, np.ndarray]] = {}
        self.best: tuple[np.ndarray, float, np.ndarray] | None = None
        self.best_violation = 0.0
        self.improved = 0  # the iterations since the best design last improved

    def designs(self, U: np.ndarray) -> np.ndarray:
        return self.lower + self.width * np.minimum(np.maximum(U, 0.0), 1.0)  # np.clip's

    def values(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Objective, constraints and peaks at the rows of ``U``; unseen rows in one batch."""
        X = self.designs(np.atleast_2d(U))
        keys = [x.tobytes() for x in X]
        first: dict[bytes, int] = {}  # the first row of each design not seen yet
        for i, k in enumerate(keys):
            if k not in self.seen:
                first.setdefault(k, i)
        if first:
            if self.spent():
                raise BudgetSpent
            self._add(X, keys, list(first.values()))
        if len(keys) == 1:
            f, g, p = self.seen[keys[0]]
            return np.array([f]), g[None], p[None]
        rows = [self.seen[k] for k in keys]
        return tuple(np.array(c) for c in zip(*rows))

    def _add(self, X: np.ndarray, keys: list[bytes], todo: list[int]) -> None:
        """Analyse rows ``todo`` of ``X`` in one batch; keep them and the best design."""
        e = self.evaluate(X[todo])
        F = np.asarray(e.objective, np.float64)
        G = np.asarray(e.constraints, np.float64).reshape(len(todo), -1)
        peaks = getattr(e, "peaks", None)
        P = F[:, None] if peaks is None else np.asarray(peaks, np.float64).reshape(len(todo), -1)
        V = violation(G).tolist()  # ``better``'s order, its violations taken once a batch
        for i, f, g, p, v in zip(todo, F.tolist(), G, P, V):
            self.seen[keys[i]] = (f, g, p)
            if self.best is None or beats(f, v, self.best[1], self.best_violation):
                self.best = (X[i].copy(), f, g.copy())
                self.best_violation = v
                self.improved = 0


def is_minimax(objective: float, peaks: np.ndarray | None) -> bool:
    """Whether ``objective`` is the largest of two or more ``peaks`` (the epigraph form
    applies)."""
    return peaks is not None and len(peaks) >= 2 and objective == float(np.max(peaks))


def slsqp_refine(
    start: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    evaluate: Callable[[np.ndarray], object],
    spent: Callable[[], bool],
    fd_step: float = 1e-5,
    max_iterations: int = 100,
    patience: int = 0,
    path: list | None = None,
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Refine ``start`` (a design) inside [lower, upper] subject to g <= 0; the best
    design seen (feasibility first) as (design, objective, constraints), or None if
    nothing was evaluated. Stops when SLSQP converges, ``spent()`` turns true, or (with
    ``patience``) after that many iterations without a better design. ``path``, a list,
    gets the design of every iterate (where a difference batch is taken)."""
    p = Point(np.asarray(lower, float), np.asarray(upper, float), evaluate, spent)
    n = len(start)
    u0 = np.clip((np.asarray(start, float) - p.lower) / p.width, 0.0, 1.0)

    def differences(u):
        """Forward-difference Jacobians of (objective, constraints, peaks) at ``u``."""
        p.improved += 1
        if patience and p.improved > patience:
            raise Stalled
        u = np.clip(u, 0.0, 1.0)
        if path is not None:
            path.append(p.designs(u))
        h = np.where(u + fd_step <= 1.0, fd_step, -fd_step)  # stay inside the box
        vals = p.values(np.vstack([u, u + np.diag(h)]))
        return [((v[1:] - v[0]).reshape(n, -1) / h[:, None]).T for v in vals]

    try:
        f0, _, peaks0 = p.values(u0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if is_minimax(float(f0[0]), peaks0[0]):
                _epigraph(p, u0, float(f0[0]), differences, max_iterations)
            else:
                _plain(p, u0, differences, max_iterations)
    except (BudgetSpent, Stalled):
        pass
    return p.best


def _plain(p: Point, u0, differences, max_iterations: int) -> None:
    """SLSQP on min f(u) s.t. g(u) <= 0, 0 <= u <= 1."""
    # imported here: SciPy takes most of a second, and most runs never refine
    from scipy.optimize import minimize

    n = len(u0)
    minimize(
        lambda u: float(p.values(u)[0][0]),
        u0,
        jac=lambda u: differences(u)[0][0],
        method="SLSQP",
        bounds=[(0.0, 1.0)] * n,
        constraints=[
            {
                "type": "ineq",
                "fun": lambda u: -p.values(u)[1][0],
                "jac": lambda u: -differences(u)[1],
            }
        ],
        options={"maxiter": max_iterations, "ftol": 1e-12},
    )


def _epigraph(p: Point, u0, t0: float, differences, max_iterations: int) -> None:
    """SLSQP on min t s.t. peak_j(u) <= t, g(u) <= 0, 0 <= u <= 1, over z = (u, t)."""
    from scipy.optimize import minimize

    n = len(u0)

    def cons(z):
        _, g, pk = p.values(z[:n])
        return np.concatenate([z[n] - pk[0], -g[0]])

    def cons_jac(z):
        _, jg, jp = differences(z[:n])
        top = np.hstack([-jp, np.ones((jp.shape[0], 1))])
        return np.vstack([top, np.hstack([-jg, np.zeros((jg.shape[0], 1))])])

    minimize(
        lambda z: float(z[n]),
        np.append(u0, t0),
        jac=lambda z: np.eye(n + 1)[n],
        method="SLSQP",
        bounds=[(0.0, 1.0)] * n + [(None, None)],
        constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
        options={"maxiter": max_iterations, "ftol": 1e-12},
    )
