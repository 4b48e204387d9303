"""Problems: bounds, variable names and ``evaluate(X) -> Evaluation``.

``SuspensionProblem`` is the seed paper's half-car design problem;
``AnalyticProblem`` is a cheap stand-in with a cost knob.
"""

from __future__ import annotations

from .analytic import AnalyticProblem
from .base import Evaluation, Problem, check_designs
from .suspension import SuspensionProblem

__all__ = [
    "AnalyticProblem",
    "Evaluation",
    "Problem",
    "SuspensionProblem",
    "check_designs",
    "make_problem",
]


def make_problem(spec: dict) -> Problem:
    """Build a problem from the plain-data description that ``describe()`` returns."""
    spec = dict(spec)
    kind = spec.pop("problem", "suspension")
    if kind == "suspension":
        return SuspensionProblem(**spec)
    if kind == "analytic":
        return AnalyticProblem(**spec)
    raise ValueError(f"problem: unknown kind {kind!r}; allowed: suspension, analytic")
