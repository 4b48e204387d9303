"""A bounded, constrained local refinement off the grid: SLSQP on the unit box, from
several starts in lockstep.

Each start is one SLSQP run (SciPy's solver, driven by reverse communication: it says
whether it needs the objective and constraints at its point, or their Jacobians there).
A round gathers what every live start needs, a line-search point or the n_var designs
of a forward-difference Jacobian, into one batch for ``evaluate`` (spread over the
ranks), so the batches are as large as the starts together make them. Where the
objective is the largest of the problem's ``peaks`` (the suspension's per-profile
maxima), a run works on the smooth epigraph form instead: minimise t subject to
peak_j(x) <= t and g(x) <= 0, since at the optimum several peaks are equal and the
maximum has a kink there. Everything is a pure function of the evaluations: replaying
the logged ones reproduces the search exactly.
"""

from __future__ import annotations

from collections.abc import Callable, Generator

import numpy as np

from .elites import beats, violation

# a run's request: the designs it needs analysed; it is sent back their (F, G, P, V)
Request = Generator[np.ndarray, tuple, object]


class Point:
    """The evaluations of one local run, in the unit box, with the best design seen."""

    def __init__(self, lower, upper) -> None:
        self.lower, self.width = lower, upper - lower
        self.seen: dict[bytes, tuple[float, np.ndarray, np.ndarray]] = {}
        self.best: tuple[np.ndarray, float, np.ndarray] | None = None
        self.best_violation = 0.0
        self.improved = 0  # the iterations since the best design last improved

    def designs(self, U: np.ndarray) -> np.ndarray:
        return self.lower + self.width * np.minimum(np.maximum(U, 0.0), 1.0)  # np.clip's

    def ask_one(self, u: np.ndarray) -> Request:
        """(f, g, peaks) at the point ``u``; a request if it is not seen yet."""
        x = self.designs(u)
        k = x.tobytes()
        r = self.seen.get(k)
        if r is None:
            F, G, P, V = yield x[None]
            self.keep(x, k, F[0], G[0], P[0], V[0])
            r = self.seen[k]
        return r

    def ask(self, U: np.ndarray) -> Request:
        """Objective, constraints and peaks at the rows of ``U`` (2-D); the rows not seen
        yet are yielded as one request."""
        X = self.designs(U)
        keys = [x.tobytes() for x in X]
        first: dict[bytes, int] = {}  # the first row of each design not seen yet
        for i, k in enumerate(keys):
            if k not in self.seen:
                first.setdefault(k, i)
        if first:
            todo = list(first.values())
            F, G, P, V = yield X[todo]
            for j, i in enumerate(todo):
                self.keep(X[i], keys[i], F[j], G[j], P[j], V[j])
        rows = [self.seen[k] for k in keys]
        return tuple(np.array(c) for c in zip(*rows))

    def differences(self, u: np.ndarray, x0: np.ndarray, h: np.ndarray) -> Request:
        """Forward-difference Jacobians of (f, g, peaks) at ``u`` (design ``x0``), steps
        ``h``: a request for the n designs u + h_i e_i, as ``ask`` would make it."""
        U = u + np.diag(h)
        X = self.designs(U)
        keys = [x.tobytes() for x in X]
        base, seen = self.seen.get(x0.tobytes()), self.seen
        if base is None or len(set(keys)) < len(keys) or any(k in seen for k in keys):
            V = yield from self.ask(np.vstack([u, U]))  # the general case, rare
            base, (F, G, P) = tuple(v[0] for v in V), (v[1:] for v in V)
        else:
            F, G, P, V = yield X
            for j, k in enumerate(keys):
                self.keep(X[j], k, F[j], G[j], P[j], V[j])
        f0, g0, p0 = base
        h = h[:, None]
        return ((np.asarray(F) - f0)[:, None] / h).T, ((G - g0) / h).T, ((P - p0) / h).T

    def keep(self, x: np.ndarray, key: bytes, f: float, g, p, v: float) -> None:
        """Keep design ``x``'s evaluation (``v``: its total violation), and the best."""
        self.seen[key] = (f, g, p)
        if self.best is None or beats(f, v, self.best[1], self.best_violation):
            self.best = (x.copy(), f, g.copy())
            self.best_violation = v
            self.improved = 0


def is_minimax(objective: float, peaks: np.ndarray | None) -> bool:
    """Whether ``objective`` is the largest of two or more ``peaks`` (the epigraph form
    applies)."""
    return peaks is not None and len(peaks) >= 2 and objective == float(np.max(peaks))


def slsqp_refine(
    starts: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    evaluate: Callable[[np.ndarray], object],
    spent: Callable[[], bool],
    fd_step: float = 1e-5,
    max_iterations: int = 100,
    patience: int = 0,
    path: list | None = None,
) -> list[tuple[np.ndarray, float, np.ndarray] | None]:
    """Refine each row of ``starts`` (designs) inside [lower, upper] subject to g <= 0,
    the runs in lockstep, a round of requests one call of ``evaluate``. Returns each
    start's best design seen (feasibility first) as (design, objective, constraints), or
    None where nothing was evaluated. A run stops when SLSQP ends (converged or
    ``max_iterations``) or, with ``patience``, after that many iterations without a
    better design; all stop once ``spent()`` turns true (checked before each round).
    ``path``, a list, gets the design of every iterate (where a Jacobian is taken)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    points = [Point(lower, upper) for _ in starts]
    runs = [
        _run(
            p,
            np.clip((np.asarray(s, float) - lower) / (upper - lower), 0.0, 1.0),
            fd_step,
            max_iterations,
            patience,
            path,
        )
        for p, s in zip(points, starts)
    ]
    asks = {}
    for i in range(len(runs)):
        _advance(runs, asks, i, None)
    while asks and not spent():
        order = sorted(asks)
        e = evaluate(np.vstack([asks[i] for i in order]))
        F = np.asarray(e.objective, np.float64)
        G = np.asarray(e.constraints, np.float64).reshape(len(F), -1)
        peaks = getattr(e, "peaks", None)
        P = F[:, None] if peaks is None else np.asarray(peaks, np.float64).reshape(len(F), -1)
        f, v = F.tolist(), violation(G).tolist()  # ``better``'s order, once a round
        at = 0
        for i in order:
            k = len(asks[i])
            got = (f[at : at + k], G[at : at + k], P[at : at + k], v[at : at + k])
            _advance(runs, asks, i, got)
            at += k
    return [p.best for p in points]


def _advance(runs, asks: dict, i: int, got) -> None:
    """Send run ``i`` its evaluations (None: start it); keep its next request."""
    try:
        asks[i] = runs[i].send(got)
    except StopIteration:
        asks.pop(i, None)


def _slsqp():
    """SciPy's SLSQP step (reverse communication), imported when first needed: SciPy
    takes most of a second, and most runs never refine."""
    try:
        from scipy.optimize._slsqplib import slsqp
    except ImportError as e:  # the C solver of SciPy 1.16 and later
        raise ImportError(f"the continuous refinement needs SciPy >= 1.16 ({e})") from None
    return slsqp


def _run(p: Point, u0, fd_step, max_iterations, patience, path) -> Request:
    """One SLSQP run from ``u0`` (unit box), as a generator of requests (``Point.ask_one``
    for a point, ``Point.differences`` for a Jacobian)."""
    slsqp = _slsqp()
    n = len(u0)
    f0, g0, peaks0 = yield from p.ask_one(u0)
    epigraph = is_minimax(f0, peaks0)
    top = len(peaks0) if epigraph else 0  # rows t - peak_j >= 0 first, then -g >= 0
    m = top + len(g0)  # SLSQP's arrays keep a row where m is 0
    s = _Solver(n + epigraph, m, max_iterations)
    if epigraph:  # z = (u, t): t unbounded
        s.xu[n] = s.xl[n] = np.nan
        s.x[:n], s.x[n] = u0, f0
        s.grad[n] = 1.0
    else:
        s.x[:] = u0

    def values(z):
        f, g, pk = yield from p.ask_one(z[:n])
        s.d[top:m] = -g
        if epigraph:
            s.d[:top] = z[n] - pk
            return float(z[n])
        return f

    def jacobians(z):
        p.improved += 1
        if patience and p.improved > patience:
            return False
        u = np.clip(z[:n], 0.0, 1.0)
        x0 = p.designs(u)
        if path is not None:
            path.append(x0)
        h = np.where(u + fd_step <= 1.0, fd_step, -fd_step)  # stay inside the box
        jf, jg, jp = yield from p.differences(u, x0, h)
        s.C[top:m, :n] = -jg
        if epigraph:
            s.C[:top, :n], s.C[:top, n] = -jp, 1.0
        else:
            s.grad[:] = jf[0]
        return True

    fx = yield from values(s.x)
    if not (yield from jacobians(s.x)):
        return
    while True:
        slsqp(s.state, fx, s.grad, s.C, s.d, s.x, s.mult, s.xl, s.xu, s.buffer, s.indices)
        mode = s.state["mode"]
        if mode == 1:
            fx = yield from values(s.x)
        elif mode == -1:
            if not (yield from jacobians(s.x)):
                return
        else:
            return


class _Solver:
    """SLSQP's state and work arrays for n variables in [0, 1] and m inequalities
    c(z) >= 0 (as SciPy's ``minimize`` sets them up, with ftol 1e-12)."""

    def __init__(self, n: int, m: int, max_iterations: int) -> None:
        acc = 1e-12
        self.state = dict.fromkeys(("alpha", "f0", "gs", "h1", "h2", "h3", "h4", "t", "t0"), 0.0)
        self.state.update(acc=acc, tol=10.0 * acc, itermax=int(max_iterations), m=m, n=n)
        self.state.update(dict.fromkeys(("exact", "inconsistent", "reset", "iter", "line"), 0))
        self.state.update(meq=0, mode=0)
        size = n * (n + 1) // 2 + 3 * m * n + 9 * m + 8 * n * n + 35 * n + 28  # SciPy's, meq 0
        if m == 0:
            size += 2 * n * (n + 1)
        self.buffer = np.zeros(max(size, 1))
        self.indices = np.zeros(max(m + 2 * n + 2, 1), dtype=np.int32)
        self.mult = np.zeros(max(1, m + 2 * n + 2))
        self.C = np.zeros((max(1, m), n), order="F")
        self.d = np.zeros(max(1, m))
        self.x = np.zeros(n)
        self.grad = np.zeros(n)
        self.xl, self.xu = np.zeros(n), np.ones(n)
