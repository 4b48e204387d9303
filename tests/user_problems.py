"""Problem classes for the tests of a user's own problem (``problem.class``): one that
works with every optional field, and one bad class for each way a class can be wrong."""

import os
from types import SimpleNamespace

import numpy as np


def _rank() -> int:
    return int(os.environ.get("PMI_RANK", os.environ.get("OMPI_COMM_WORLD_RANK", "0")))


class Bowl:
    """f = sum((x - centre)^2) on [0, 1]^n_var, feasible where x1 <= 0.7; with peaks
    (two columns) and diverged (none). ``fail_above``: evaluate raises for a design with
    x1 above it; ``fail_on_rank``: it raises on that rank only (``build``: when built)."""

    def __init__(self, n_var=3, centre=0.25, fail_above=None, fail_on_rank=None, build=False):
        if build and fail_on_rank == _rank():
            raise RuntimeError(f"Bowl cannot be built on rank {fail_on_rank}")
        self.names = tuple(f"x{i}" for i in range(1, n_var + 1))
        self.lower, self.upper = np.zeros(n_var), np.ones(n_var)
        self.centre, self.fail_above, self.fail_on_rank = centre, fail_above, fail_on_rank

    def evaluate(self, X):
        if self.fail_above is not None and (X[:, 0] > self.fail_above).any():
            if self.fail_on_rank is None or self.fail_on_rank == _rank():
                raise FloatingPointError(f"Bowl: x1 above {self.fail_above}")
        f = ((X - self.centre) ** 2).sum(axis=1)
        g = (X[:, :1] - 0.7).copy()
        return SimpleNamespace(
            objective=f, constraints=g, peaks=np.column_stack([f, 2 * f]), diverged=f > 99
        )


class NoEvaluate:
    names, lower, upper = ("a",), np.zeros(1), np.ones(1)


class BadShapes(Bowl):
    def evaluate(self, X):
        r = super().evaluate(X)
        r.constraints = r.constraints[:, 0]  # (n,), not (n, m)
        return r


class RaisesInInit:
    def __init__(self, **params):
        raise KeyError("mass")


class RaisesInEvaluate(Bowl):
    def evaluate(self, X):
        raise ZeroDivisionError("no way")
