"""Problems: bounds, variable names and ``evaluate(X) -> Evaluation``.

``SuspensionProblem`` is the seed paper's half-car design problem;
``AnalyticProblem`` is a cheap stand-in with a cost knob; ``UserProblem`` is a user's
own class named by import path (``problem.class``). ``PROBLEMS`` registers each kind
with the ``[problem]`` job keys it reads; ``make_problem`` builds one from the plain
data that ``describe()`` returns.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..registry import Registry
from .analytic import AnalyticProblem
from .base import BasicProblem, Evaluation, EvaluationLike, Problem, check_designs
from .suspension import SuspensionProblem
from .user import UserProblem

__all__ = [
    "PROBLEMS",
    "AnalyticProblem",
    "BasicProblem",
    "Evaluation",
    "EvaluationLike",
    "Problem",
    "ProblemKind",
    "SuspensionProblem",
    "UserProblem",
    "check_designs",
    "make_problem",
]


@dataclass(frozen=True)
class ProblemKind:
    """A registered ``problem.kind``.

    Attributes
    ----------
    build : the problem from the job's values of ``keys``, as keyword arguments
    keys : the ``[problem]`` keys it reads (a table key left out of the description
        while it is empty)
    """

    build: Callable[..., Problem]
    keys: tuple[str, ...]


def _user_problem(**spec) -> UserProblem:
    return UserProblem(spec["class"], spec.get("params", {}))


PROBLEMS: Registry[ProblemKind] = Registry("problem.kind")
PROBLEMS.register(
    "suspension",
    ProblemKind(SuspensionProblem, ("variant", "dt", "t_end", "repeat", "bounds", "peaks")),
)
PROBLEMS.register("analytic", ProblemKind(AnalyticProblem, ("n_var", "work")))
PROBLEMS.register("class", ProblemKind(_user_problem, ("class", "params")))


def make_problem(spec: dict) -> Problem:
    """Build a problem from the plain-data description that ``describe()`` returns."""
    spec = dict(spec)
    kind = spec.pop("problem", "suspension")
    return PROBLEMS.get(kind).build(**spec)
