"""The written extension points: what a problem, an evaluator and a recorder must have.

* ``BasicProblem``: the least a user's problem class has (``problem.class``);
  ``Problem``: the full one the GA, the cache, the evaluators and the log use
  (``UserProblem`` makes one of a ``BasicProblem``).
* ``Evaluator``: what the runners call on an evaluation backend; ``SerialEvaluator``,
  ``ExecutorEvaluator`` (any ``concurrent.futures.Executor``) and the MPI
  ``MasterWorkerEvaluator`` are three.
* ``Recorder``: what the runners call on the run log's writer (``WriterProcess``).

The registries of named parts are ``distga.ga.SELECTIONS``, ``distga.problems.PROBLEMS``,
``distga.islands.TOPOLOGIES``, ``EMIGRANTS`` and ``REPLACEMENTS``, and
``distga.evaluators.BACKENDS``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from .evaluators.serial import RankTiming
from .problems.base import BasicProblem, Evaluation, EvaluationLike, Problem

__all__ = ["BasicProblem", "EvaluationLike", "Evaluator", "Problem", "Recorder"]


@runtime_checkable
class Evaluator(Protocol):
    """An evaluation backend, as the runners use it.

    Attributes
    ----------
    n_ranks : the processes it analyses on (the run log's timing has a column each)
    library : the MPI library's name, or what it runs on instead (the log's mpi_library)
    stop_requested : called between pieces of work; true drops the batch in flight with
        ``distga.evaluators.Interrupted`` (the runner sets it to the run's stop flag)
    """

    n_ranks: int
    library: str
    stop_requested: Callable[[], bool]

    def warm_up(self) -> float:
        """Compile or load the problem's kernels everywhere; the seconds it took."""
        ...

    def analyse(self, designs: np.ndarray) -> Evaluation:
        """The ``Evaluation`` of every row of ``designs`` (n, n_var), in their order, bitwise
        the same whatever the backend or its split of the batch."""
        ...

    def take_timing(self) -> RankTiming:
        """The per-rank seconds and designs since the last call, then reset."""
        ...

    def close(self, exit_code: int = 0) -> None:
        """Let go of the workers (MPI: they exit with ``exit_code``); called once, at the end."""
        ...


@runtime_checkable
class Recorder(Protocol):
    """The run log's writer, as the runners use it (rows are 0-based generations)."""

    @property
    def closed(self) -> bool: ...

    def create(self, path: Path, attrs: dict, **shapes: int) -> Recorder:
        """Make a new log with root ``attrs`` and datasets of ``shapes`` (n_islands,
        population, genome_length, n_var, n_constraints, n_peaks, n_ranks, overwrite)."""
        ...

    def reopen(self, path: Path, attrs: dict | None = None, n_ranks: int | None = None) -> Recorder:
        """Go on with an existing log (a resume), setting ``attrs``."""
        ...

    def append_population(self, island: int, row: int, data: dict) -> None: ...

    def set_best_from_row(self, island: int, index: int, generation: int, feasible: bool) -> None:
        """The best design so far is ``index`` of the row just appended for ``island``."""
        ...

    def append_timing(self, row: int, timing: RankTiming, master_overhead: float) -> None: ...

    def append_migrations(self, records: list[tuple]) -> None: ...

    def append_migration_rng(self, row: int, state: bytes) -> None: ...

    def set_attr(self, key: str, value) -> None: ...

    def commit(self, generations: int, last: bool = False) -> None:
        """Generations up to ``generations`` are complete: readers may trust them."""
        ...

    def set_status(self, status: str, stop_reason: str = "") -> None: ...

    def abandon(self) -> None:
        """End after an error: the log is closed as it is (``failed`` unless set)."""
        ...

    def close(self) -> None: ...
