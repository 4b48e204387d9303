"""Evaluation in this process, with the same timing record as the MPI evaluator."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..problems.base import Evaluation, Problem


class Interrupted(Exception):
    """The work in flight (``dropped``: a generation, or a refinement batch) was dropped
    because a stop was requested."""

    def __init__(self, message: str = "", dropped: str = "generation") -> None:
        super().__init__(message)
        self.dropped = dropped


class Stalled(RuntimeError):
    """A rank the run waits for has not answered in far longer than expected (frozen,
    swapped out, its node gone): the run ends with its committed generations."""


@dataclass
class RankTiming:
    """Per-rank seconds analysing, communicating and idle, and designs analysed (n_ranks,)."""

    busy: np.ndarray
    comm: np.ndarray
    idle: np.ndarray
    designs: np.ndarray

    @classmethod
    def zeros(cls, n_ranks: int) -> RankTiming:
        z = np.zeros(n_ranks)
        return cls(z.copy(), z.copy(), z.copy(), np.zeros(n_ranks, dtype=np.int64))

    def add(self, other: RankTiming) -> None:
        self.busy += other.busy
        self.comm += other.comm
        self.idle += other.idle
        self.designs += other.designs


class SerialEvaluator:
    """Analyse designs with ``problem.evaluate`` in this process (one rank)."""

    n_ranks = 1
    library = "none (serial)"

    def __init__(self, problem: Problem, chunk: int = 256, stop_requested=None) -> None:
        self.problem = problem
        self.chunk = chunk
        self.stop_requested = stop_requested or (lambda: False)
        self._busy = 0.0
        self._designs = 0

    def warm_up(self) -> float:
        """Compile or load the kernels; seconds taken."""
        t0 = time.perf_counter()
        self.problem.evaluate(0.5 * (self.problem.lower + self.problem.upper)[None, :])
        return time.perf_counter() - t0

    def analyse(self, designs: np.ndarray) -> Evaluation:
        """Evaluate in chunks; a stop request between chunks drops the generation."""
        evaluate = self.problem.evaluate
        self._designs += len(designs)
        if len(designs) <= self.chunk:
            t0 = time.perf_counter()
            result = evaluate(designs)
            self._busy += time.perf_counter() - t0
            return result
        parts = []
        for s in range(0, len(designs), self.chunk):
            if s and self.stop_requested():
                raise Interrupted("stop requested during a generation")
            t0 = time.perf_counter()
            parts.append(evaluate(designs[s : s + self.chunk]))
            self._busy += time.perf_counter() - t0
        p = self.problem
        return Evaluation.concatenate(parts, p.n_constraints, p.n_peaks)

    def take_timing(self) -> RankTiming:
        """The timings accumulated since the last call, then reset."""
        t = RankTiming(np.array([self._busy]), np.zeros(1), np.zeros(1), np.array([self._designs]))
        self._busy, self._designs = 0.0, 0
        return t

    def close(self, exit_code: int = 0) -> None:
        """Nothing to let go (the ``Evaluator`` protocol's close)."""
