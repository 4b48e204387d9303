"""Evaluation on any ``concurrent.futures.Executor``: a thread pool serves laptops and tests.

A batch is split into contiguous chunks, one or more a worker, mapped on the executor
and put back in order. A design's evaluation does not depend on the batch it is in, so
the result is bitwise that of ``SerialEvaluator`` for any executor and chunking. The
suspension and analytic kernels release the GIL, so threads run them in parallel; a
``ProcessPoolExecutor`` needs a problem that pickles (it is sent with every chunk).
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import os
import time
from collections.abc import Callable

import numpy as np

from ..problems.base import Evaluation, Problem
from .serial import Interrupted, RankTiming

WAIT_SECONDS = 0.05  # how often a stop request is looked at while chunks run


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _timed(evaluate: Callable, designs: np.ndarray) -> tuple[Evaluation, float]:
    t0 = time.perf_counter()
    result = evaluate(designs)
    return result, time.perf_counter() - t0


class ExecutorEvaluator:
    """Analyse designs with ``problem.evaluate`` on ``executor`` (one process: one rank).

    Parameters
    ----------
    problem : the full ``Problem``
    executor : any ``concurrent.futures.Executor``
    workers : the executor's workers: a batch goes out in this many chunks at least
    chunk : the most designs a chunk (None: a batch over ``workers``)
    owns : shut the executor down at ``close``
    """

    n_ranks = 1

    def __init__(
        self,
        problem: Problem,
        executor: cf.Executor,
        workers: int,
        chunk: int | None = None,
        owns: bool = False,
        stop_requested: Callable[[], bool] | None = None,
    ) -> None:
        if not (isinstance(workers, int) and workers >= 1):
            raise ValueError(f"workers must be an integer >= 1; got {workers!r}")
        self.problem = problem
        self.executor = executor
        self.workers = workers
        self.chunk = chunk
        self.owns = owns
        self.stop_requested = stop_requested or (lambda: False)
        self.library = f"none ({type(executor).__name__}, {workers} workers)"
        self._busy = 0.0
        self._designs = 0

    def warm_up(self) -> float:
        """Compile or load the kernels (on a worker of the executor); seconds taken."""
        t0 = time.perf_counter()
        middle = 0.5 * (self.problem.lower + self.problem.upper)
        self.executor.submit(self.problem.evaluate, middle[None, :]).result()
        return time.perf_counter() - t0

    def _chunks(self, n: int) -> list[tuple[int, int]]:
        size = math.ceil(n / self.workers)
        if self.chunk is not None:
            size = min(size, self.chunk)
        size = max(size, 1)
        return [(s, min(s + size, n)) for s in range(0, n, size)]

    def analyse(self, designs: np.ndarray) -> Evaluation:
        """The evaluation of every row of ``designs``; a stop request while the chunks run
        drops the batch (``Interrupted``), as the other evaluators do."""
        self._designs += len(designs)
        if len(designs) <= 1:
            result, seconds = _timed(self.problem.evaluate, designs)
            self._busy += seconds
            return result
        evaluate = self.problem.evaluate
        futures = [
            self.executor.submit(_timed, evaluate, designs[a:b])
            for a, b in self._chunks(len(designs))
        ]
        pending = set(futures)
        while pending:
            _, pending = cf.wait(pending, timeout=WAIT_SECONDS, return_when=cf.FIRST_EXCEPTION)
            failed = [f for f in futures if f.done() and f.exception() is not None]
            if failed or (pending and self.stop_requested()):
                for f in pending:
                    f.cancel()
                cf.wait(pending)  # none of the batch's chunks outlives it
                if failed:
                    raise failed[0].exception()
                raise Interrupted("stop requested during a generation")
        parts = [f.result() for f in futures]
        self._busy += sum(seconds for _, seconds in parts)
        p = self.problem
        return Evaluation.concatenate([e for e, _ in parts], p.n_constraints, p.n_peaks)

    def take_timing(self) -> RankTiming:
        """The timings since the last call (busy: the chunks' seconds added up), then reset."""
        t = RankTiming(np.array([self._busy]), np.zeros(1), np.zeros(1), np.array([self._designs]))
        self._busy, self._designs = 0.0, 0
        return t

    def close(self, exit_code: int = 0) -> None:
        if self.owns:
            self.executor.shutdown(wait=True, cancel_futures=True)


def thread_evaluator(problem: Problem, threads: int = 0) -> ExecutorEvaluator:
    """An ``ExecutorEvaluator`` on a pool of ``threads`` threads of its own (0: one a
    usable core)."""
    workers = threads or usable_cores()
    pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="distga-eval")
    return ExecutorEvaluator(problem, pool, workers, owns=True)
