"""The master/worker protocol's pieces that rank 0 and the workers share: the message
tags, the idle wait (``poll``), a task's analysis, a remote error, the packed result
rows, and the timing constants of the hand-out (``master_worker`` describes it)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np
from mpi4py import MPI

from ..problems.base import Evaluation, Problem

TAG_TASK, TAG_STOP, TAG_RESULT, TAG_ERROR = 11, 12, 13, 14
LANES = 8  # chunks are whole blocks of this many designs unless the problem says (``lanes``)
SPIN_SECONDS = 0.002
DOZE_AFTER_SECONDS = 0.2  # an idle rank polls every 1 ms, after this long every DOZE_SECONDS
DOZE_SECONDS = 0.02
PREFETCH = 2
# the master's chunks go to a helper thread when a block takes at least this long
THREAD_SECONDS = 0.002
# meanwhile the master looks for results at WAKE_FRACTION of the time until a worker is
# due to run dry, every THREAD_POLL_SECONDS at the least (and close to that time), and
# every LAST_POLL_SECONDS at the most (and when there is nothing left to hand out)
THREAD_POLL_SECONDS = 2e-4
WAKE_FRACTION = 0.75
LAST_POLL_SECONDS = 0.02
SENDS_SECONDS = 5.0  # at the close, the longest wait for tasks of a failed batch to go out
# a batch whose analyses would take less than this runs on the master alone (the job's
# parallel.min_parallel_seconds; its default)
MIN_PARALLEL_SECONDS = 0.002
# a worker that has not answered for max(STALL_SECONDS, STALL_FACTOR x its task's expected
# seconds) is stalled (frozen, swapped out, its node gone): the run ends (the job's
# parallel.stall_seconds and parallel.stall_factor; their defaults)
STALL_SECONDS = 30.0
STALL_FACTOR = 50.0
STALL_CHECK_SECONDS = 0.1  # how often the master looks for stalled workers while it waits
# after a stop request, the longest wait for the workers' tasks in flight: a SIGTERM to
# a run with a frozen worker still ends it (exit 75) within a scheduler's grace
STOP_GRACE_SECONDS = 4.0


class RemoteError(RuntimeError):
    """An exception raised on a worker rank; carries its traceback text."""

    def __init__(self, rank: int, text: str) -> None:
        super().__init__(f"exception on rank {rank}:\n{text}")
        self.rank = rank
        self.text = text


def poll(comm, source: int, tag: int, status, give_up: Callable[[], bool] | None = None) -> bool:
    """Wait for a message; False if ``give_up()`` turned true first.

    Spins with ``sched_yield`` for ``SPIN_SECONDS`` (a free core answers at once, an
    oversubscribed one runs its other ranks), then sleeps between probes with a
    back-off up to 1 ms, and up to ``DOZE_SECONDS`` once idle for
    ``DOZE_AFTER_SECONDS``, so a long-idle rank costs no CPU.
    """
    t0 = time.perf_counter()
    pause = 0.0
    while not comm.Iprobe(source=source, tag=tag, status=status):
        if give_up is not None and give_up():
            return False
        waited = time.perf_counter() - t0
        if waited < SPIN_SECONDS:
            os.sched_yield()
        else:
            # a rank idle for long (all batches on rank 0) wakes rarely, so that it does
            # not slow the busy one; one between tasks answers within a millisecond
            cap = 1e-3 if waited < DOZE_AFTER_SECONDS else DOZE_SECONDS
            pause = min(cap, pause * 2 if pause else 2e-5)
            time.sleep(pause)
    return True


def analyse_task(problem: Problem, designs: np.ndarray, part: int) -> np.ndarray:
    """A task's result rows: the packed evaluation, or the rows of one part."""
    if part < 0:
        return pack(problem.evaluate(designs))
    return problem.evaluate_part(designs, part)


def timed_task(problem: Problem, designs: np.ndarray, part: int) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    result = analyse_task(problem, designs, part)
    return result, time.perf_counter() - t0


def signalled_task(done, problem: Problem, designs: np.ndarray, part: int):
    """``timed_task`` on the helper thread, releasing the lock ``done`` at its end."""
    try:
        return timed_task(problem, designs, part)
    finally:
        done.release()


def world_rank(comm, rank: int) -> int:
    """Rank ``rank`` of ``comm`` (an island's group, say) as a rank of ``COMM_WORLD``."""
    if comm is MPI.COMM_WORLD:
        return rank
    mine, world = comm.Get_group(), MPI.COMM_WORLD.Get_group()
    try:
        return int(MPI.Group.Translate_ranks(mine, [rank], world)[0])
    finally:
        mine.Free()
        world.Free()


def raise_remote(comm, status, tag: int) -> None:
    """Receive the error message ``status`` announces and raise it as ``RemoteError``
    naming the rank of ``COMM_WORLD`` it came from (the rank mpiexec and its logs use)."""
    src = status.Get_source()
    buf = np.empty(status.Get_count(MPI.BYTE), dtype=np.uint8)
    comm.Recv(buf, source=src, tag=tag)
    raise RemoteError(world_rank(comm, src), buf.tobytes().decode(errors="replace"))


def pack(ev: Evaluation) -> np.ndarray:
    return np.column_stack([ev.objective, ev.constraints, ev.peaks, ev.diverged.astype(float)])


def unpack(rows: np.ndarray, m: int, p: int) -> Evaluation:
    return Evaluation(
        rows[:, 0].copy(),
        rows[:, 1 : 1 + m].copy(),
        rows[:, 1 + m : 1 + m + p].copy(),
        rows[:, 1 + m + p] != 0.0,
    )
