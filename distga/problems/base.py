"""What every problem returns, and the checks every problem applies to its input."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Evaluation:
    """Result of evaluating ``n`` designs.

    Attributes
    ----------
    objective : (n,) objective f to minimise (+inf where diverged)
    constraints : (n, m) constraint values g, feasible where all g <= 0 (+inf where diverged)
    peaks : (n, p) per-scenario objective contributions (f is their maximum)
    diverged : (n,) True where the analysis failed numerically
    """

    objective: np.ndarray
    constraints: np.ndarray
    peaks: np.ndarray
    diverged: np.ndarray

    @cached_property
    def feasible(self) -> np.ndarray:
        """(n,) True where every constraint holds and the analysis did not diverge."""
        return np.all(self.constraints <= 0.0, axis=1) & ~self.diverged

    def know_feasible(self, feasible: np.ndarray) -> None:
        """Record ``feasible`` computed elsewhere (it must equal the property's value)."""
        self.__dict__["feasible"] = feasible

    def take(self, index: np.ndarray) -> Evaluation:
        """The evaluations at ``index`` (any integer index array or mask)."""
        return Evaluation(
            self.objective[index],
            self.constraints[index],
            self.peaks[index],
            self.diverged[index],
        )

    def replace_rows(self, index: np.ndarray, other: Evaluation) -> Evaluation:
        """A copy with the rows at ``index`` replaced by ``other``'s."""
        out = [a.copy() for a in (self.objective, self.constraints, self.peaks, self.diverged)]
        for a, b in zip(out, (other.objective, other.constraints, other.peaks, other.diverged)):
            a[index] = b
        return Evaluation(*out)

    @staticmethod
    def concatenate(parts: Sequence[Evaluation], n_constraints: int, n_peaks: int) -> Evaluation:
        if not parts:
            return Evaluation(
                np.zeros(0), np.zeros((0, n_constraints)), np.zeros((0, n_peaks)), np.zeros(0, bool)
            )
        return Evaluation(
            np.concatenate([p.objective for p in parts]),
            np.concatenate([p.constraints for p in parts]),
            np.concatenate([p.peaks for p in parts]),
            np.concatenate([p.diverged for p in parts]),
        )


@runtime_checkable
class EvaluationLike(Protocol):
    """What a user's ``evaluate(X)`` returns for ``n`` designs (``SimpleNamespace`` will do).

    ``objective`` (n,) to minimise and ``constraints`` (n, m), feasible where every
    constraint <= 0; optional: ``diverged`` (n,) and ``peaks`` (n, p) (``UserProblem``).
    """

    objective: np.ndarray
    constraints: np.ndarray


@runtime_checkable
class BasicProblem(Protocol):
    """The least a user's problem class has (``problem.class``; ``UserProblem`` adds the rest).

    ``names`` of the ``n_var`` variables, their ``lower`` and ``upper`` bounds, and
    ``evaluate(X)`` for designs ``X`` of shape (n, n_var).
    """

    names: Sequence[str]
    lower: np.ndarray
    upper: np.ndarray

    def evaluate(self, X: np.ndarray) -> EvaluationLike: ...


@runtime_checkable
class Problem(Protocol):
    """The full duck type the GA, the cache, the evaluators and the log use."""

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    n_constraints: int
    n_peaks: int

    @property
    def n_var(self) -> int: ...

    def evaluate(self, X: np.ndarray) -> Evaluation: ...


def is_integer(v) -> bool:
    """An integer (Python's or numpy's), not a bool."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def is_real(v) -> bool:
    """A real number (Python's or numpy's), not a bool."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(
        v, (bool, np.bool_)
    )


def check_designs(X: np.ndarray, names: Sequence[str], allow_negative: bool = False) -> np.ndarray:
    """Return ``X`` as a C-contiguous (n, n_var) float64 array, or raise ``ValueError``.

    The error names the first offending column (by variable name) and row.
    """
    X = np.asarray(X)
    n_var = len(names)
    if X.ndim != 2 or X.shape[1] != n_var:
        raise ValueError(
            f"designs must have shape (n, {n_var}) with columns {', '.join(names)}; got {X.shape}"
        )
    if not np.issubdtype(X.dtype, np.number) or np.iscomplexobj(X):
        raise ValueError(f"designs must be real numbers, got dtype {X.dtype}")
    X = np.ascontiguousarray(X, dtype=np.float64)
    for what, bad in (("NaN", np.isnan(X)), ("an infinity", np.isinf(X))):
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise ValueError(f"column {names[col]!r} holds {what} (row {row})")
    if not allow_negative and (X < 0).any():
        row, col = np.argwhere(X < 0)[0]
        raise ValueError(
            f"column {names[col]!r} is negative ({X[row, col]!r} in row {row}); "
            "physical parameters must be >= 0"
        )
    return X
