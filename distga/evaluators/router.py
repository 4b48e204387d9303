"""Island routers in one process: every island analysed by one local evaluator."""

from __future__ import annotations

import numpy as np

from ..problems.base import Evaluation


class LocalRouter:
    """``submit(island, designs)`` / ``collect()`` over one evaluator (serial runs)."""

    def __init__(self, evaluator, n_islands: int) -> None:
        self.evaluator = evaluator
        self.n_ranks = evaluator.n_ranks
        self.library = evaluator.library
        self.island_ranks = [[0]] * n_islands
        self._submitted: dict[int, np.ndarray] = {}

    @property
    def stop_requested(self):
        return self.evaluator.stop_requested

    @stop_requested.setter
    def stop_requested(self, stop) -> None:  # the run's stop flag reaches the evaluator
        self.evaluator.stop_requested = stop

    def warm_up(self) -> float:
        return self.evaluator.warm_up()

    def submit(self, island: int, designs: np.ndarray) -> None:
        self._submitted[island] = designs

    def collect(self) -> dict[int, Evaluation]:
        out = {i: self.evaluator.analyse(d) for i, d in self._submitted.items()}
        self._submitted = {}
        return out

    def take_timing(self):
        return self.evaluator.take_timing()

    def close(self, exit_code: int = 0) -> None:
        self.evaluator.close(exit_code)
