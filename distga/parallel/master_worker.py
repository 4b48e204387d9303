"""Master/worker evaluation over MPI with numpy buffers (upper-case mpi4py methods).

Protocol (all messages float64 arrays except errors):

* task, master -> worker, tag TASK: ``[batch, start, count, part, designs (count x n_var)
  ...]`` (``batch``: the master's ``analyse`` call it belongs to; ``part`` -1: the whole
  analysis, else one part of it, see below)
* result, worker -> master, tag RESULT: ``[start, count, busy_s, comm_s, part, rows ...]``
  with one row ``(objective, g_1..g_m, peak_1..peak_p, diverged)`` per design, or for a
  part the rows of ``problem.evaluate_part``
* stop, master -> worker, tag STOP: ``[exit_code]``
* error, worker -> master, tag ERROR: the traceback as UTF-8 bytes (uint8)

Load balance: *dynamic hand-out* by default, with guided chunk sizes (about
the remaining designs over twice the ranks, in whole multiples of the
kernel's lane count: large chunks first for few messages, small ones last for
an even finish). Each worker holds ``PREFETCH`` chunks, so it never waits for
the master while the master analyses, and is topped up whenever a result comes
back (to one chunk only near the end, so no worker is left holding a backlog);
the master analyses one lane-block at a time itself (``master_share > 0``). When a
block takes a few milliseconds or more, the master's block runs on a helper thread
(the kernel releases the GIL) while the master's own thread keeps answering the
workers, so a worker never waits for the master to finish a block; cheaper blocks
run on the master's thread, between probes. Chunks go to whoever is free, so a slow or
oversubscribed rank simply takes fewer. A problem whose analysis falls into
independent parts (``n_parts``, ``evaluate_part``, ``combine``: the suspension's two
road profiles) has the generation's last chunks (one a rank) handed out one part a
task, so the end of a generation waits for half a block instead of a whole one. While
the master's block runs, its thread sleeps until shortly before the first worker is
due to run out of tasks (estimated from each worker's measured seconds a design and
the tasks it holds), looking for results ever more often as that time nears and every
0.2 ms once it is close, and every 20 ms when there is nothing left to hand out: each
look wakes a thread on the master's core and takes time from the block. ``chunking =
"static"`` gives each rank one balanced slice instead (the master ``master_share`` of a
worker's), the cheapest in messages when ranks are equal. Results are placed by
index and the kernel's result does not depend on its batch, so any split gives
bitwise the same evaluation.

Idle waits poll with short sleeps instead of blocking in MPI, so an idle rank
does not steal a core from a busy one when ranks are oversubscribed, and the
master notices a stop request while it waits.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections.abc import Callable

import numpy as np
from mpi4py import MPI

from ..evaluators.serial import RankTiming
from ..problems.base import Evaluation, Problem
from .batch import Batch
from .protocol import (
    LANES,
    MIN_PARALLEL_SECONDS,
    PREFETCH,
    SENDS_SECONDS,
    STALL_FACTOR,
    STALL_SECONDS,
    TAG_ERROR,
    TAG_RESULT,
    TAG_STOP,
    poll,
    timed_task,
    unpack,
)


def mpi_library() -> str:
    """The MPI library's name and version: the first line of its own words, spaces
    collapsed (MPICH pads its fields)."""
    text = MPI.Get_library_version().replace("\x00", "").strip()
    return " ".join(text.splitlines()[0].split())


class MasterWorkerEvaluator:
    """Rank 0's evaluator: ``analyse(designs)`` spread over every rank of ``comm``."""

    def __init__(
        self,
        problem: Problem,
        comm,
        master_share: float = 1.0,
        chunking: str = "dynamic",
        stop_requested: Callable[[], bool] | None = None,
        min_parallel_seconds: float = MIN_PARALLEL_SECONDS,
    ):
        self.problem = problem
        self.comm = comm
        self.n_ranks = comm.Get_size()
        self.master_share = master_share
        self.chunking = chunking
        self.stop_requested = stop_requested or (lambda: False)
        self.library = mpi_library()
        self.timing = RankTiming.zeros(self.n_ranks)
        self._m, self._p = problem.n_constraints, problem.n_peaks
        self._width = 1 + self._m + self._p + 1
        # the designs the kernel analyses together: chunks are whole multiples of it
        self._lanes = int(getattr(problem, "lanes", LANES))
        self.sent = 0  # designs sent to workers, over the run
        self.split_chunks = 0  # chunks handed out one part a task, over the run
        self.batches = 0  # analyse() calls so far; each task carries its batch's number
        # a batch whose analyses would take less than this runs on the master alone:
        # messages and waking the workers would cost more than they save
        self.min_parallel_seconds = min_parallel_seconds
        self._seconds_per_design: float | None = None
        # each worker's last measured seconds a design (nan: none yet), for its due times
        self._worker_seconds = np.full(self.n_ranks, np.nan)
        self._helper = None  # the thread that runs the master's chunks of costly batches
        # the task sends in flight (each request keeps its message alive until it is done)
        self._sends: list = []
        # held while a chunk runs on the helper, released by it at the end: waiting on it
        # costs a few microseconds (concurrent.futures.wait cost some 40 a call, and the
        # master waits on its block a hundred times a generation)
        self._block_done = threading.Lock()
        self._closed = False
        self.stall_seconds = STALL_SECONDS
        self.stall_factor = STALL_FACTOR
        self.stalled: list[int] = []  # ranks found stalled: the close aborts the job

    def warm_up(self) -> float:
        """Compile or load the kernel on every rank; the slowest rank's seconds."""
        t0 = time.perf_counter()
        middle = 0.5 * (self.problem.lower + self.problem.upper)
        self.problem.evaluate(middle[None, :])
        mine = np.array([time.perf_counter() - t0])
        worst = np.zeros(1)
        self.comm.Reduce(mine, worst, op=MPI.MAX, root=0)
        # one block's time, so that the first generation is already split the right way
        t0 = time.perf_counter()
        self.problem.evaluate(np.repeat(middle[None, :], self._lanes, axis=0))
        self._seconds_per_design = (time.perf_counter() - t0) / self._lanes
        return float(worst[0])

    def take_timing(self) -> RankTiming:
        t, self.timing = self.timing, RankTiming.zeros(self.n_ranks)
        return t

    # -- splitting ---------------------------------------------------------
    def _static_chunks(self, n: int) -> list[tuple[int, int]]:
        w = np.array([self.master_share] + [1.0] * (self.n_ranks - 1))
        ends = np.rint(np.cumsum(w) / w.sum() * n).astype(int)
        starts = np.concatenate([[0], ends[:-1]])
        return [(int(s), int(e - s)) for s, e in zip(starts, ends)]

    def _guided(self, remaining: int, cap: int | None = None) -> int:
        """Guided self-scheduling: about remaining / (2 x ranks x PREFETCH), whole lanes.

        Rounded down to a multiple of the lane count (at least one lane), so the
        chunks that workers hold in advance never add up to more than their share.
        """
        lanes = self._lanes
        size = remaining // (2 * self.n_ranks * PREFETCH) // lanes * lanes
        size = max(lanes, size)
        if cap is not None:
            size = min(size, cap)
        return min(size, remaining)

    # -- the evaluation ----------------------------------------------------
    def analyse(self, designs: np.ndarray) -> Evaluation:
        designs = np.ascontiguousarray(designs, dtype=np.float64)
        number = self.batches
        self.batches += 1
        spd = self._seconds_per_design
        if self.n_ranks == 1 or (
            spd is not None and len(designs) * spd < self.min_parallel_seconds
        ):
            return self._analyse_here(designs)
        return unpack(Batch(self, designs, number).run(), self._m, self._p)

    def _analyse_here(self, designs: np.ndarray) -> Evaluation:
        """A batch too small to be worth spreading (or a job of one rank): analysed on
        this rank alone, as the serial evaluator does (messages and waking the workers
        would cost more than they save), so such a job does on N ranks what it does on 1."""
        t0 = time.perf_counter()
        result = self.problem.evaluate(designs)
        seconds = time.perf_counter() - t0
        if len(designs):
            self._seconds_per_design = seconds / len(designs)
        t = RankTiming.zeros(self.n_ranks)
        t.busy[0] = seconds
        t.designs[0] = len(designs)
        self.timing.add(t)
        return result

    def close(self, exit_code: int = 0) -> None:
        """Tell every worker to stop (they exit with ``exit_code``)."""
        if self._closed:
            return
        self._closed = True
        if self._helper is not None:
            self._helper.shutdown(wait=True)
        if self.stalled:
            # a frozen rank never takes its stop, and MPI_Finalize would wait for it for
            # good: the run log is closed by now, so end every rank (exit code kept)
            sys.stdout.flush()
            sys.stderr.flush()
            self.comm.Abort(exit_code or 1)
        msg = np.array([float(exit_code)])
        for w in range(1, self.n_ranks):
            self.comm.Send(msg, dest=w, tag=TAG_STOP)
        # tasks still in flight after a failed batch: a worker takes and drops them before
        # its stop; let them finish (bounded: a dead worker never takes its own)
        deadline = time.perf_counter() + SENDS_SECONDS
        while self._sends and not MPI.Request.Testall(self._sends):
            if time.perf_counter() > deadline:
                break
            time.sleep(1e-3)
        self._sends.clear()


def serve(problem: Problem, comm, fault: Callable[[int], None] | None = None) -> int:
    """A worker's loop: analyse tasks from rank 0 until told to stop; the exit code.

    ``fault(batch)`` is a test hook called before each analysis with the number of
    the master's batch (generation) the task belongs to; it may raise.
    An exception is sent to the master with its traceback and the worker then
    waits for the master's stop (the master ends the job).
    """
    status = MPI.Status()
    n_var = problem.n_var
    t0 = time.perf_counter()
    problem.evaluate(0.5 * (problem.lower + problem.upper)[None, :])
    warm = np.array([time.perf_counter() - t0])
    comm.Reduce(warm, None, op=MPI.MAX, root=0)
    comm_s = 0.0
    while True:
        poll(comm, 0, MPI.ANY_TAG, status)
        t0 = time.perf_counter()
        tag = status.Get_tag()
        buf = np.empty(status.Get_count(MPI.DOUBLE))
        comm.Recv(buf, source=0, tag=tag)
        comm_s += time.perf_counter() - t0
        if tag == TAG_STOP:
            return int(buf[0])
        batch, s, c, part = int(buf[0]), int(buf[1]), int(buf[2]), int(buf[3])
        try:
            if fault is not None:
                fault(batch)
            result, busy = timed_task(problem, buf[4:].reshape(c, n_var), part)
            out = np.empty(5 + result.size)
            out[0], out[1], out[2], out[3], out[4] = s, c, busy, comm_s, part
            out[5:] = result.ravel()
        except Exception:
            text = traceback.format_exc()
            comm.Send(np.frombuffer(text.encode(), dtype=np.uint8), dest=0, tag=TAG_ERROR)
            # wait (bounded) for the master's stop; it ends the job. Tasks sent before it
            # are taken and dropped, so that none of rank 0's sends is left unmatched
            deadline = time.perf_counter() + 30.0
            while poll(
                comm, 0, MPI.ANY_TAG, status, give_up=lambda d=deadline: time.perf_counter() > d
            ):
                tag = status.Get_tag()
                buf = np.empty(status.Get_count(MPI.DOUBLE))
                comm.Recv(buf, source=0, tag=tag)
                if tag == TAG_STOP:
                    return int(buf[0]) or 1
            comm.Abort(1)
            return 1
        t0 = time.perf_counter()
        comm.Send(out, dest=0, tag=TAG_RESULT)
        comm_s = time.perf_counter() - t0
