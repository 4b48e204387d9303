"""A user's own problem class, named in a job by import path.

A job's ``[problem] class = "mypkg.quarter:QuarterCar"`` and its ``[problem.params]``
table build ``QuarterCar(**params)``. The class needs only what ``BasicProblem`` lists:
``names``, ``lower``, ``upper`` and ``evaluate(X)`` returning an object with
``objective`` (n,) and ``constraints`` (n, m) arrays (``types.SimpleNamespace`` will
do; feasible where every constraint <= 0). ``diverged`` (n,) and ``peaks`` (n, p) are
optional: without ``diverged`` a design diverged where its objective or a constraint
is not finite (it always is, besides); without ``peaks`` the log's peaks are one
column, the objective (the log's datasets cannot be zero columns wide), and so are
the constraints of an unconstrained problem (m = 0: one column of zeros).

``UserProblem`` wraps such a class into the full ``Problem`` the GA, the cache, the
evaluators and the log use. It is built on every rank from the same description, so
the class must be importable on every rank (``PYTHONPATH``, or an installed package).
Everything that can be checked is checked when it is built, on two probe designs (the
lower bounds and the middle of the box), with one-line ``ValueError``s naming the class;
each later ``evaluate`` checks the shapes of what it gets.
"""

from __future__ import annotations

import importlib
import math

import numpy as np

from .base import Evaluation, check_designs

MAX_VARIABLES = 10_000


def load_class(path: str) -> type:
    """The class named ``"module.sub:Class"``, or a ``ValueError`` saying what is wrong."""
    where = f"problem.class {path!r}"
    module, sep, name = path.partition(":") if isinstance(path, str) else ("", "", "")
    if not (sep and name and all(p.isidentifier() for p in [*module.split("."), *name.split(".")])):
        raise ValueError(f'{where}: expected "module.path:ClassName"')
    try:
        obj = importlib.import_module(module)
    except Exception as e:  # ImportError, or an error raised by the module itself
        raise ValueError(
            f"{where}: cannot import module {module!r} ({type(e).__name__}: {e}); "
            "it must be importable on every rank (PYTHONPATH or an installed package)"
        ) from None
    for part in name.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ValueError(f"{where}: module {module!r} has no {name!r}")
    if not callable(obj):
        raise ValueError(f"{where}: {name!r} is not a class")
    return obj


class UserProblem:
    """The full ``Problem`` of a user's class (module docstring).

    Parameters
    ----------
    path : ``"module.path:ClassName"``
    params : keyword arguments of the class
    """

    def __init__(self, path: str, params: dict | None = None) -> None:
        self.path = path
        self.params = dict(params or {})
        self.where = f"problem.class {path!r}"
        cls = load_class(path)
        try:
            self.inner = cls(**self.params)
        except Exception as e:
            raise ValueError(
                f"{self.where}: building it with problem.params raised {type(e).__name__}: {e}"
            ) from None
        self.names, self.lower, self.upper = self._box()
        probe = np.vstack([self.lower, 0.5 * (self.lower + self.upper)])
        self.n_constraints, self.n_peaks = self._probe(probe)

    @property
    def n_var(self) -> int:
        return len(self.names)

    def describe(self) -> dict:
        """Plain data from which ``make_problem`` builds this problem again."""
        return {"problem": "class", "class": self.path, "params": dict(self.params)}

    def _member(self, name: str):
        try:
            return getattr(self.inner, name)
        except AttributeError:
            raise ValueError(f"{self.where}: has no member {name!r}") from None
        except Exception as e:
            raise ValueError(f"{self.where}: {name} raised {type(e).__name__}: {e}") from None

    def _box(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        names = self._member("names")
        if isinstance(names, str) or not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"{self.where}: names must be a sequence of non-empty strings")
        names = tuple(names)
        if not 1 <= len(names) <= MAX_VARIABLES or len(set(names)) != len(names):
            raise ValueError(f"{self.where}: names must be 1..{MAX_VARIABLES} distinct strings")
        bounds = []
        for key in ("lower", "upper"):
            try:
                b = np.array(self._member(key), dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{self.where}: {key} must be numbers") from None
            if b.shape != (len(names),) or not np.isfinite(b).all():
                raise ValueError(
                    f"{self.where}: {key} must be {len(names)} finite numbers (one a name); "
                    f"got shape {b.shape}"
                )
            bounds.append(b)
        if not (bounds[0] < bounds[1]).all():
            i = int(np.argmin(bounds[0] < bounds[1]))
            raise ValueError(f"{self.where}: lower must be below upper ({names[i]!r})")
        return names, bounds[0], bounds[1]

    def _probe(self, X: np.ndarray) -> tuple[int, int]:
        """Evaluate ``X``; the constraint and peak columns the log and the cache get."""
        result = self._call(X)
        self._m_given = self._array(result, "constraints", len(X), ndim=2).shape[1]
        has_peaks = getattr(result, "peaks", None) is not None
        self._p_given = self._array(result, "peaks", len(X), 2).shape[1] if has_peaks else 0
        self._convert(result, len(X))  # the objective and diverged too
        return max(self._m_given, 1), max(self._p_given, 1)

    def _call(self, X: np.ndarray):
        evaluate = self._member("evaluate")
        if not callable(evaluate):
            raise ValueError(f"{self.where}: evaluate is not a method")
        try:
            return evaluate(X)
        except Exception as e:
            raise ValueError(
                f"{self.where}: evaluate raised {type(e).__name__}: {e}"
                + ("" if len(X) == 1 else f" (on {len(X)} designs)")
            ) from None

    def _array(self, result, name: str, n: int, ndim: int, width: int | None = None):
        try:
            a = np.asarray(getattr(result, name), dtype=np.float64)
        except AttributeError:
            raise ValueError(f"{self.where}: evaluate's result has no {name!r}") from None
        except (TypeError, ValueError):
            raise ValueError(f"{self.where}: evaluate's {name} must be numbers") from None
        want = "(n,)" if ndim == 1 else "(n, m)" if width is None else f"(n, {width})"
        if a.ndim != ndim or a.shape[0] != n or (width is not None and a.shape[1] != width):
            raise ValueError(
                f"{self.where}: evaluate's {name} has shape {a.shape}; expected {want} "
                f"for n = {n} designs"
            )
        return a

    def evaluate(self, X: np.ndarray) -> Evaluation:
        """The ``Evaluation`` of the class's ``evaluate(X)``, checked (module docstring)."""
        # a copy: a class that writes into its designs must not change the logged ones
        X = check_designs(X, self.names, allow_negative=True).copy()
        return self._convert(self._call(X), len(X))

    def _convert(self, result, n: int) -> Evaluation:
        f = self._array(result, "objective", n, ndim=1).copy()
        g = self._array(result, "constraints", n, ndim=2, width=self._m_given).copy()
        if self._m_given == 0:  # unconstrained: one column of zeros
            g = np.zeros((n, 1))
        if self._p_given:
            peaks = self._array(result, "peaks", n, ndim=2, width=self._p_given).copy()
        else:  # no peaks of its own: the objective
            peaks = f[:, None].copy()
        diverged = ~np.isfinite(f) | ~np.isfinite(g).all(axis=1)
        if getattr(result, "diverged", None) is not None:
            d = np.asarray(result.diverged)
            if d.shape != (n,):
                raise ValueError(
                    f"{self.where}: evaluate's diverged has shape {d.shape}; expected ({n},)"
                )
            diverged |= d.astype(bool)
        f[diverged], g[diverged], peaks[diverged] = math.inf, math.inf, math.inf
        return Evaluation(f, g, peaks, diverged)
