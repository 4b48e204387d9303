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

import os
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable

import numpy as np
from mpi4py import MPI

from ..evaluators.serial import Interrupted, RankTiming, Stalled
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


def _poll(comm, source: int, tag: int, status, give_up: Callable[[], bool] | None = None) -> bool:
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


def _analyse_task(problem: Problem, designs: np.ndarray, part: int) -> np.ndarray:
    """A task's result rows: the packed evaluation, or the rows of one part."""
    if part < 0:
        return _pack(problem.evaluate(designs))
    return problem.evaluate_part(designs, part)


def _timed_task(problem: Problem, designs: np.ndarray, part: int) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    result = _analyse_task(problem, designs, part)
    return result, time.perf_counter() - t0


def _signalled_task(done, problem: Problem, designs: np.ndarray, part: int):
    """``_timed_task`` on the helper thread, releasing the lock ``done`` at its end."""
    try:
        return _timed_task(problem, designs, part)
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


def _pack(ev: Evaluation) -> np.ndarray:
    return np.column_stack([ev.objective, ev.constraints, ev.peaks, ev.diverged.astype(float)])


def _unpack(rows: np.ndarray, m: int, p: int) -> Evaluation:
    return Evaluation(
        rows[:, 0].copy(),
        rows[:, 1 : 1 + m].copy(),
        rows[:, 1 + m : 1 + m + p].copy(),
        rows[:, 1 + m + p] != 0.0,
    )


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
        self.library = MPI.Get_library_version().replace("\x00", "").strip().splitlines()[0]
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
        n = len(designs)
        batch = self.batches
        self.batches += 1
        spd = self._seconds_per_design
        if self.n_ranks == 1 or (spd is not None and n * spd < self.min_parallel_seconds):
            return self._analyse_here(designs)
        rows = np.empty((n, self._width))
        t_start = time.perf_counter()
        busy = np.zeros(self.n_ranks)
        comm_s = np.zeros(self.n_ranks)
        counts = np.zeros(self.n_ranks, dtype=np.int64)
        outstanding: dict[int, deque] = {w: deque() for w in range(1, self.n_ranks)}
        # when each worker is expected to have finished every task it holds
        due = dict.fromkeys(outstanding, 0.0)
        # when each worker's oldest task could start at the latest: it is stalled when it
        # has not answered that task in far longer than expected (``_check_stalls``)
        since = dict.fromkeys(outstanding, 0.0)
        stop_at = None  # when a stop was requested during this batch
        check_at = time.perf_counter() + STALL_CHECK_SECONDS
        next_row = 0  # dynamic hand-out: designs [next_row, n) are not yet assigned
        static = self.chunking == "static"
        mine: deque = deque()

        parts = getattr(self.problem, "n_parts", 1)
        # a block that takes a few ms: worth a helper thread (below) and a split tail; on
        # cheaper ones the hand-off, the extra task and the merge cost more than they save
        costly = spd is not None and spd * self._lanes >= THREAD_SECONDS
        split = parts > 1 and not static and costly
        pending: deque = deque()  # a split chunk's part tasks not yet handed out
        partials: dict[int, dict[int, np.ndarray]] = {}  # start -> part -> rows

        def take(cap: int | None = None) -> tuple[int, int, int]:
            nonlocal next_row
            if pending:
                return pending.popleft()
            c = self._guided(n - next_row, cap)
            # the last chunks, one a rank: one task a part, so that no rank is left with
            # a whole block when the others are done
            if split and n - next_row <= self._lanes * self.n_ranks:
                self.split_chunks += 1
                pending.extend((next_row, c, part) for part in range(1, parts))
                chunk = (next_row, c, 0)
            else:
                chunk = (next_row, c, -1)
            next_row += c
            return chunk

        def share(c: int, part: int) -> int:
            """The designs a part task counts for (the parts of c designs add up to c)."""
            return c if part < 0 else c * (part + 1) // parts - c * part // parts

        def expected(worker: int, chunk: tuple[int, int, int]) -> float:
            """The seconds ``worker`` is expected to take for ``chunk``."""
            spd = self._worker_seconds[worker]
            if spd != spd:  # nan: nothing measured on this worker yet
                spd = self._seconds_per_design or 0.0
            return spd * share(chunk[1], chunk[2])

        def place(s: int, c: int, part: int, result: np.ndarray) -> None:
            if part < 0:
                rows[s : s + c] = result
                return
            got = partials.setdefault(s, {})
            got[part] = result
            if len(got) == parts:
                del partials[s]
                ev = self.problem.combine([got[k] for k in range(parts)])
                rows[s : s + c] = _pack(ev)

        def send(worker: int, chunk: tuple[int, int, int]) -> None:
            s, c, part = chunk
            msg = np.empty(4 + c * designs.shape[1])
            msg[0], msg[1], msg[2], msg[3] = batch, s, c, part
            msg[4:] = designs[s : s + c].ravel()
            t0 = time.perf_counter()
            # never a blocking send: a task over the MPI's eager limit would wait for the
            # worker's receive while the worker waits to hand in its last result
            self._sends.append(self.comm.Isend(msg, dest=worker, tag=TAG_TASK))
            t1 = time.perf_counter()
            comm_s[0] += t1 - t0
            due[worker] = max(due[worker], t1) + expected(worker, chunk)
            if not outstanding[worker]:
                since[worker] = t1
            outstanding[worker].append(chunk)
            self.sent += share(c, part)

        def finish(chunk: tuple[int, int, int], result: np.ndarray, seconds: float) -> None:
            s, c, part = chunk
            busy[0] += seconds
            place(s, c, part, result)
            counts[0] += share(c, part)

        # Costly batches: the master's own chunks run on a helper thread (the kernel
        # releases the GIL), so this thread answers every worker at once instead of
        # after its chunk; cheap ones stay on this thread (a hand-off costs ~0.1 ms).
        threaded = costly
        running: list = []  # at most one (chunk, future) on the helper thread

        def start(chunk: tuple[int, int, int]) -> None:
            if not threaded:
                s, c, part = chunk
                finish(chunk, *_timed_task(self.problem, designs[s : s + c], part))
                return
            if self._helper is None:
                from concurrent.futures import ThreadPoolExecutor

                self._helper = ThreadPoolExecutor(1, thread_name_prefix="distga-master")
            s, c, part = chunk
            self._block_done.acquire()
            future = self._helper.submit(
                _signalled_task, self._block_done, self.problem, designs[s : s + c], part
            )
            running.append((chunk, future))

        def collect() -> None:
            chunk, future = running.pop()
            finish(chunk, *future.result())

        status = MPI.Status()

        def receive() -> int:
            t0 = time.perf_counter()
            src, tag = status.Get_source(), status.Get_tag()
            if tag == TAG_ERROR:
                raise_remote(self.comm, status, TAG_ERROR)
            buf = np.empty(status.Get_count(MPI.DOUBLE))
            self.comm.Recv(buf, source=src, tag=TAG_RESULT)
            s, c, part = int(buf[0]), int(buf[1]), int(buf[4])
            busy[src] += buf[2]
            comm_s[src] += buf[3]
            k = share(c, part)
            counts[src] += k
            if k:
                self._worker_seconds[src] = buf[2] / k
            place(s, c, part, buf[5:].reshape(c, -1))
            outstanding[src].popleft()
            t1 = time.perf_counter()
            since[src] = t1
            comm_s[0] += t1 - t0
            # the worker went on with its next task when it sent this result, which may
            # be well before now (this thread sleeps while its block runs): keep the
            # due time of the sends unless the worker is behind it
            due[src] = min(due[src], t1 + sum(expected(src, ch) for ch in outstanding[src]))
            return src

        if static:
            parts = self._static_chunks(n)
            if parts[0][1]:
                mine.append((*parts[0], -1))
            for w in range(1, self.n_ranks):
                if parts[w][1]:
                    send(w, (*parts[w], -1))
            next_row = n
        else:
            for _ in range(PREFETCH):  # each worker holds a spare chunk while it works
                for w in range(1, self.n_ranks):
                    if next_row < n or pending:
                        send(w, take())
        dropping = False
        while next_row < n or pending or mine or running or any(outstanding.values()):
            # twice: one probe can merely make MPI progress a message that the next sees
            if self.comm.Iprobe(
                source=MPI.ANY_SOURCE, tag=MPI.ANY_TAG, status=status
            ) or self.comm.Iprobe(source=MPI.ANY_SOURCE, tag=MPI.ANY_TAG, status=status):
                src = receive()
                # top the worker up; near the end one chunk each, for an even finish
                depth = PREFETCH if n - next_row > 2 * self._lanes * self.n_ranks else 1
                while (next_row < n or pending) and not dropping and len(outstanding[src]) < depth:
                    send(src, take())
                continue
            if running and self._block_done.acquire(blocking=False):  # the block is done
                self._block_done.release()
                collect()
                continue
            if not dropping and self.stop_requested():
                dropping = True
                stop_at = time.perf_counter()
                next_row = n
                mine.clear()
                pending.clear()
            now = time.perf_counter()
            if now >= check_at:
                check_at = now + STALL_CHECK_SECONDS
                self._check_stalls(outstanding, since, expected, now, stop_at)
            if not running:
                if mine:
                    start(mine.popleft())
                    continue
                if (next_row < n or pending) and (self.master_share > 0 or self.n_ranks == 1):
                    start(take(cap=self._lanes))
                    continue
            if running:
                # the master's core runs its block: look at the workers when one may be
                # about to run dry and there is work to give it; each look wakes this
                # thread on the block's core and takes time from the block
                if next_row < n or pending:
                    ahead = min(due.values()) - time.perf_counter()
                    timeout = min(
                        LAST_POLL_SECONDS, max(THREAD_POLL_SECONDS, WAKE_FRACTION * ahead)
                    )
                else:
                    timeout = LAST_POLL_SECONDS  # nothing to hand out: wait for the block
                if self._block_done.acquire(timeout=timeout):  # the block is done
                    self._block_done.release()
                    collect()
            elif any(outstanding.values()):
                # bounded: the loop looks for a stop request and for stalled workers
                _poll(
                    self.comm,
                    MPI.ANY_SOURCE,
                    MPI.ANY_TAG,
                    status,
                    give_up=lambda at=check_at, d=dropping: (
                        time.perf_counter() >= at or (not d and self.stop_requested())
                    ),
                )
        # every task's result is in, so every task arrived: this only frees the requests
        MPI.Request.Waitall(self._sends)
        self._sends.clear()
        if dropping:
            raise Interrupted("stop requested during a generation")
        wall = time.perf_counter() - t_start
        if counts[0]:
            self._seconds_per_design = busy[0] / counts[0]
        t = RankTiming(busy, comm_s, np.maximum(wall - busy - comm_s, 0.0), counts)
        self.timing.add(t)
        return _unpack(rows, self._m, self._p)

    def _check_stalls(self, outstanding, since, expected, now: float, stop_at) -> None:
        """Raise ``Stalled`` if a worker holding tasks has not answered its oldest in
        ``max(stall_seconds, stall_factor x`` its expected seconds``)``; after a stop
        request (at ``stop_at``), ``Interrupted`` once ``STOP_GRACE_SECONDS`` have passed
        with tasks still out. Either way the close then aborts the job (``stalled``)."""
        late = []
        for w, held in outstanding.items():
            if not held:
                continue
            waited = now - since[w]
            limit = max(self.stall_seconds, self.stall_factor * expected(w, held[0]))
            if waited > limit or (stop_at is not None and now - stop_at > STOP_GRACE_SECONDS):
                late.append((world_rank(self.comm, w), waited, limit))
        if not late:
            return
        self.stalled = [rank for rank, _, _ in late]
        names = ", ".join(f"{rank} (silent for {waited:.1f} s)" for rank, waited, _ in late)
        if stop_at is not None:
            raise Interrupted(f"stop requested; rank(s) {names} did not answer (stalled?)")
        rank, waited, limit = late[0]
        raise Stalled(
            f"rank {rank} has not answered its task for {waited:.1f} s (limit {limit:.3g} s: "
            f"parallel.stall_seconds = {self.stall_seconds:g}, or parallel.stall_factor = "
            f"{self.stall_factor:g} times its expected time): stalled or frozen; the run "
            "ends with its last committed generation kept (resume it)"
        )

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
        _poll(comm, 0, MPI.ANY_TAG, status)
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
            result, busy = _timed_task(problem, buf[4:].reshape(c, n_var), part)
            out = np.empty(5 + result.size)
            out[0], out[1], out[2], out[3], out[4] = s, c, busy, comm_s, part
            out[5:] = result.ravel()
        except Exception:
            text = traceback.format_exc()
            comm.Send(np.frombuffer(text.encode(), dtype=np.uint8), dest=0, tag=TAG_ERROR)
            # wait (bounded) for the master's stop; it ends the job. Tasks sent before it
            # are taken and dropped, so that none of rank 0's sends is left unmatched
            deadline = time.perf_counter() + 30.0
            while _poll(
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
