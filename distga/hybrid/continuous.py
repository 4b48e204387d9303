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

from collections.abc import Callable

import numpy as np

from .elites import beats, violation


class _Start:
    """One SLSQP run, driven a request at a time: ``X`` holds the designs it needs
    analysed next (None once it has ended) and ``receive`` takes their evaluation and
    runs the solver on to its next request. Keeps every evaluation it has seen (a design
    seen before is not asked for again) and the best design among them."""

    def __init__(self, u0, lower, width, options, path) -> None:
        self.lower, self.width, self.u0, self.n = lower, width, u0, len(u0)
        self.fd_step, self.max_iterations, self.patience, self.line_search = options
        self.path = path
        self.points = 0  # the points of the line search under way
        self.seen: dict[bytes, tuple[float, np.ndarray, np.ndarray]] = {}
        self.best: tuple[np.ndarray, float, np.ndarray] | None = None
        self.best_violation = 0.0
        self.improved = 0  # the iterations since the best design last improved
        self.slsqp = _slsqp()
        self.X = self.designs(u0[None])
        self.keys, self.kind = [self.X[0].tobytes()], "start"

    def designs(self, U: np.ndarray) -> np.ndarray:
        return self.lower + self.width * np.minimum(np.maximum(U, 0.0), 1.0)  # np.clip's

    def keep(self, x: np.ndarray, key: bytes, f: float, g, p, v: float) -> None:
        """Keep design ``x``'s evaluation (``v``: its total violation), and the best."""
        self.seen[key] = (f, g, p)
        if self.best is None or beats(f, v, self.best[1], self.best_violation):
            self.best = (x.copy(), f, g.copy())
            self.best_violation = v
            self.improved = 0

    def receive(self, f: list, G: np.ndarray, P: np.ndarray, v: list, at: int) -> None:
        """The evaluation of ``X``: rows ``at``.. of a round's (f, G, P, violations)."""
        X, keys, kind = self.X, self.keys, self.kind
        for j, key in enumerate(keys):
            self.keep(X[j], key, f[at + j], G[at + j], P[at + j], v[at + j])
        if kind == "start":
            self._begin(*self.seen[keys[0]])
            if self._ask_jacobian():
                return
        elif kind == "point":
            self.fx = self._values(*self.seen[keys[0]])
        elif kind == "jacobian":
            k = slice(at, at + len(keys))
            self._jacobian(np.asarray(f[k]), G[k], P[k], self.seen[self.base])
        else:  # a Jacobian some of whose designs were seen before
            self._jacobian_seen()
        self._solve()

    def _begin(self, f0, g0, p0) -> None:
        """The solver at the start's design (the epigraph form where it applies)."""
        n = self.n
        self.epigraph = is_minimax(f0, p0)
        self.top = top = len(p0) if self.epigraph else 0  # rows t - peak_j >= 0, then -g >= 0
        self.m = m = top + len(g0)  # SLSQP's arrays keep a row where m is 0
        self.s = s = _Solver(n + self.epigraph, m, self.max_iterations)
        if self.epigraph:  # z = (u, t): t unbounded
            s.xu[n] = s.xl[n] = np.nan
            s.x[:n], s.x[n] = self.u0, f0
            s.grad[n] = 1.0
        else:
            s.x[:] = self.u0
        self.d_peaks, self.d_g = s.d[:top], s.d[top:m]
        self.fx = self._values(f0, g0, p0)

    def _values(self, f, g, p) -> float:
        """Fill SLSQP's constraints c >= 0 at its point; its objective there."""
        np.negative(g, out=self.d_g)
        if self.epigraph:
            t = self.s.x[self.n]
            np.subtract(t, p, out=self.d_peaks)
            return float(t)
        return f

    def _solve(self) -> None:
        """Run the solver on until it needs designs not seen yet, or ends."""
        s, n, slsqp = self.s, self.n, self.slsqp
        while True:
            slsqp(s.state, self.fx, s.grad, s.C, s.d, s.x, s.mult, s.xl, s.xu, s.buffer, s.indices)
            mode = s.state["mode"]
            if mode == 1:  # its objective and constraints at s.x
                self.points += 1
                if self.line_search and self.points > self.line_search:
                    self.X = None  # a step that fails this often: at a kink, or converged
                    return
                x = self.designs(s.x[:n])
                key = x.tobytes()
                r = self.seen.get(key)
                if r is None:
                    self.X, self.keys, self.kind = x[None], [key], "point"
                    return
                self.fx = self._values(*r)
            elif mode != -1:  # converged, or out of iterations
                self.X = None
                return
            elif self._ask_jacobian():  # their Jacobians there (a line search ended)
                return

    def _ask_jacobian(self) -> bool:
        """Ask for the forward-difference designs at the solver's point; False where
        every one was seen (the Jacobian is in), True where asked or the run ended."""
        self.improved += 1
        self.points = 0
        if self.patience and self.improved > self.patience:
            self.X = None
            return True
        u = np.clip(self.s.x[: self.n], 0.0, 1.0)
        x0 = self.designs(u)
        if self.path is not None:
            self.path.append(x0)
        self.h = h = np.where(u + self.fd_step <= 1.0, self.fd_step, -self.fd_step)  # inside
        X = self.designs(u + np.diag(h))
        keys, seen = [x.tobytes() for x in X], self.seen
        self.base = x0.tobytes()
        if self.base in seen and len(set(keys)) == len(keys) and not any(k in seen for k in keys):
            self.X, self.keys, self.kind = X, keys, "jacobian"
            return True
        self.all_keys = [self.base, *keys]  # the general case, rare
        first: dict[bytes, int] = {}  # the first row of each design not seen yet
        for i, k in enumerate(self.all_keys):
            if k not in seen:
                first.setdefault(k, i)
        if not first:
            self._jacobian_seen()
            return False
        todo = list(first.values())
        self.X = np.vstack([x0[None], X])[todo]
        self.keys, self.kind = [self.all_keys[i] for i in todo], "seen"
        return True

    def _jacobian_seen(self) -> None:
        F, G, P = (np.array(c) for c in zip(*(self.seen[k] for k in self.all_keys)))
        self._jacobian(F[1:], G[1:], P[1:], (F[0], G[0], P[0]))

    def _jacobian(self, F, G, P, base) -> None:
        """Fill SLSQP's gradient and constraint Jacobian from the difference designs'
        (F, G, P) and the base design's (f, g, p)."""
        s, n, top, h = self.s, self.n, self.top, self.h[:, None]
        f0, g0, p0 = base
        s.C[top : self.m, :n] = -((G - g0) / h).T
        if self.epigraph:
            s.C[:top, :n], s.C[:top, n] = -((P - p0) / h).T, 1.0
        else:
            s.grad[:] = (F - f0) / h[:, 0]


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
    line_search: int = 0,
) -> list[tuple[np.ndarray, float, np.ndarray] | None]:
    """Refine each row of ``starts`` (designs) inside [lower, upper] subject to g <= 0,
    the runs in lockstep, a round of requests one call of ``evaluate``. Returns each
    start's best design seen (feasibility first) as (design, objective, constraints), or
    None where nothing was evaluated. A run stops when SLSQP ends (converged or
    ``max_iterations``) or, with ``patience``, after that many iterations without a
    better design, or (``line_search``) once a line search needs more than that many
    points; all stop once ``spent()`` turns true (checked before each round).
    ``path``, a list, gets the design of every iterate (where a Jacobian is taken)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    runs = [
        _Start(
            np.clip((np.asarray(s, float) - lower) / (upper - lower), 0.0, 1.0),
            lower,
            upper - lower,
            (fd_step, max_iterations, patience, line_search),
            path,
        )
        for s in starts
    ]
    live = runs
    while live and not spent():
        e = evaluate(np.vstack([r.X for r in live]))
        F = np.asarray(e.objective, np.float64)
        G = np.asarray(e.constraints, np.float64).reshape(len(F), -1)
        peaks = getattr(e, "peaks", None)
        P = F[:, None] if peaks is None else np.asarray(peaks, np.float64).reshape(len(F), -1)
        f, v = F.tolist(), violation(G).tolist()  # ``better``'s order, once a round
        at = 0
        for r in live:
            k = len(r.X)
            r.receive(f, G, P, v, at)
            at += k
        live = [r for r in live if r.X is not None]
    return [r.best for r in runs]


def _slsqp():
    """SciPy's SLSQP step (reverse communication), imported when first needed: SciPy
    takes most of a second, and most runs never refine."""
    try:
        from scipy.optimize._slsqplib import slsqp
    except ImportError as e:  # the C solver of SciPy 1.16 and later
        raise ImportError(f"the continuous refinement needs SciPy >= 1.16 ({e})") from None
    return slsqp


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
