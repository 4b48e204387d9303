"""Evaluators: the single parallel seam. ``analyse(designs) -> Evaluation``.

``SerialEvaluator`` runs in this process; ``ExecutorEvaluator`` on any
``concurrent.futures.Executor`` (``parallel.backend = "threads"``); ``distga.parallel``
holds the MPI master/worker evaluator. All three are the ``Evaluator`` of
``distga.protocols``. ``BACKENDS`` names the one-process backends a job may choose
(``parallel.backend``); under mpiexec with two or more ranks the MPI one runs.
"""

from collections.abc import Callable

from ..registry import Registry
from .executor import ExecutorEvaluator, thread_evaluator, usable_cores
from .serial import Interrupted, RankTiming, SerialEvaluator

__all__ = [
    "BACKENDS",
    "ExecutorEvaluator",
    "Interrupted",
    "RankTiming",
    "SerialEvaluator",
    "make_evaluator",
    "thread_evaluator",
    "usable_cores",
]

# parallel.backend: name -> factory(problem, the job's [parallel] values) -> evaluator
BACKENDS: Registry[Callable] = Registry("parallel.backend")
BACKENDS.register("auto", lambda problem, par: SerialEvaluator(problem))
BACKENDS.register("serial", lambda problem, par: SerialEvaluator(problem))
BACKENDS.register("threads", lambda problem, par: thread_evaluator(problem, par["threads"]))


def make_evaluator(problem, parallel: dict):
    """The one-process evaluator of a job's ``[parallel]`` section (``backend``)."""
    return BACKENDS.get(parallel["backend"])(problem, parallel)
