"""A cheap analytic problem with a configurable cost, for tests and scaling studies."""

from __future__ import annotations

import numpy as np

from ._analytic_kernel import analytic_batch
from .base import Evaluation, check_designs, is_integer

MAX_VARIABLES = 1000
MAX_WORK = 10**9  # about a second a design


class AnalyticProblem:
    """Rippled bowl in ``n_var`` variables on [0, 10] each, one linear constraint.

    Parameters
    ----------
    n_var : number of variables
    work : extra arithmetic iterations per design (about 1 ns each): a cost knob

    The optimum is x = 3 in every variable, f = 0; feasible where mean(x) <= 8.
    """

    n_constraints = 1
    n_peaks = 1
    constraint_names = ("g1_mean",)
    lanes = 1  # designs are analysed one at a time: any chunk size costs the same per design

    def __init__(self, n_var: int = 8, work: int = 0) -> None:
        if not (is_integer(n_var) and 1 <= n_var <= MAX_VARIABLES):
            raise ValueError(f"n_var must be an integer in 1..{MAX_VARIABLES}; got {n_var!r}")
        if not (is_integer(work) and 0 <= work <= MAX_WORK):
            raise ValueError(f"work must be an integer in 0..{MAX_WORK}; got {work!r}")
        n_var, work = int(n_var), int(work)
        self.names = tuple(f"x{i + 1}" for i in range(n_var))
        self.lower = np.zeros(n_var)
        self.upper = np.full(n_var, 10.0)
        self.work = work

    @property
    def n_var(self) -> int:
        return len(self.names)

    def describe(self) -> dict:
        return {"problem": "analytic", "n_var": self.n_var, "work": self.work}

    def evaluate(self, X: np.ndarray) -> Evaluation:
        X = check_designs(X, self.names, allow_negative=True)
        Z = (X - self.lower) / (self.upper - self.lower)
        f, g = analytic_batch(Z, self.work)
        return Evaluation(f, g[:, None], f[:, None].copy(), np.zeros(len(f), dtype=bool))
