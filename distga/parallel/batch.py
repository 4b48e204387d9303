"""One batch of rank 0's ``MasterWorkerEvaluator.analyse`` spread over the ranks: the
chunks handed out and their results placed (``master_worker`` describes the scheme)."""

from __future__ import annotations

import time
from collections import deque

import numpy as np
from mpi4py import MPI

from ..evaluators.serial import Interrupted, RankTiming, Stalled
from .protocol import (
    LAST_POLL_SECONDS,
    PREFETCH,
    STALL_CHECK_SECONDS,
    STOP_GRACE_SECONDS,
    TAG_ERROR,
    TAG_RESULT,
    TAG_TASK,
    THREAD_POLL_SECONDS,
    THREAD_SECONDS,
    WAKE_FRACTION,
    pack,
    poll,
    raise_remote,
    signalled_task,
    timed_task,
    world_rank,
)

Chunk = tuple[int, int, int]  # first design, designs, part (-1: the whole analysis)


class Batch:
    """The state of one ``analyse`` call across the ranks of ``ev.comm``: ``run()``."""

    def __init__(self, ev, designs: np.ndarray, number: int) -> None:
        self.ev, self.designs, self.number = ev, designs, number
        self.n = n = len(designs)
        ranks = ev.n_ranks
        self.rows = np.empty((n, ev._width))
        self.t_start = time.perf_counter()
        self.busy, self.comm_s = np.zeros(ranks), np.zeros(ranks)
        self.counts = np.zeros(ranks, dtype=np.int64)
        self.outstanding: dict[int, deque] = {w: deque() for w in range(1, ranks)}
        # when each worker is expected to have finished every task it holds
        self.due = dict.fromkeys(self.outstanding, 0.0)
        # when each worker's oldest task could start at the latest: it is stalled when it
        # has not answered that task in far longer than expected (``check_stalls``)
        self.since = dict.fromkeys(self.outstanding, 0.0)
        self.stop_at = None  # when a stop was requested during this batch
        self.check_at = time.perf_counter() + STALL_CHECK_SECONDS
        self.next_row = 0  # dynamic hand-out: designs [next_row, n) are not yet assigned
        self.static = ev.chunking == "static"
        self.mine: deque = deque()  # the master's own chunks of a static split
        self.parts = getattr(ev.problem, "n_parts", 1)
        spd = ev._seconds_per_design
        # a block that takes a few ms: worth a helper thread (below) and a split tail; on
        # cheaper ones the hand-off, the extra task and the merge cost more than they save
        self.threaded = spd is not None and spd * ev._lanes >= THREAD_SECONDS
        self.split = self.parts > 1 and not self.static and self.threaded
        self.pending: deque = deque()  # a split chunk's part tasks not yet handed out
        self.partials: dict[int, dict[int, np.ndarray]] = {}  # start -> part -> rows
        self.running: list = []  # at most one (chunk, future) on the helper thread
        self.dropping = False  # a stop was requested: nothing more is handed out
        self.status = MPI.Status()
        # a probe for any worker's message (the same arguments every turn of the loop)
        self.any_message = dict(source=MPI.ANY_SOURCE, tag=MPI.ANY_TAG, status=self.status)

    # -- chunks ---------------------------------------------------------------
    def left(self) -> bool:
        """Whether designs remain to be handed out."""
        return self.next_row < self.n or bool(self.pending)

    def take(self, cap: int | None = None) -> Chunk:
        if self.pending:
            return self.pending.popleft()
        ev, start = self.ev, self.next_row
        c = ev._guided(self.n - start, cap)
        # the last chunks, one a rank: one task a part, so that no rank is left with a
        # whole block when the others are done
        if self.split and self.n - start <= ev._lanes * ev.n_ranks:
            ev.split_chunks += 1
            self.pending.extend((start, c, part) for part in range(1, self.parts))
            chunk = (start, c, 0)
        else:
            chunk = (start, c, -1)
        self.next_row += c
        return chunk

    def share(self, c: int, part: int) -> int:
        """The designs a part task counts for (the parts of c designs add up to c)."""
        parts = self.parts
        return c if part < 0 else c * (part + 1) // parts - c * part // parts

    def expected(self, worker: int, chunk: Chunk) -> float:
        """The seconds ``worker`` is expected to take for ``chunk``."""
        spd = self.ev._worker_seconds[worker]
        if spd != spd:  # nan: nothing measured on this worker yet
            spd = self.ev._seconds_per_design or 0.0
        return spd * self.share(chunk[1], chunk[2])

    def place(self, s: int, c: int, part: int, result: np.ndarray) -> None:
        if part < 0:
            self.rows[s : s + c] = result
            return
        got = self.partials.setdefault(s, {})
        got[part] = result
        if len(got) == self.parts:
            del self.partials[s]
            self.rows[s : s + c] = pack(
                self.ev.problem.combine([got[k] for k in range(self.parts)])
            )

    # -- the workers' tasks ----------------------------------------------------
    def send(self, worker: int, chunk: Chunk) -> None:
        s, c, part = chunk
        ev = self.ev
        msg = np.empty(4 + c * self.designs.shape[1])
        msg[0], msg[1], msg[2], msg[3] = self.number, s, c, part
        msg[4:] = self.designs[s : s + c].ravel()
        t0 = time.perf_counter()
        # never a blocking send: a task over the MPI's eager limit would wait for the
        # worker's receive while the worker waits to hand in its last result
        ev._sends.append(ev.comm.Isend(msg, dest=worker, tag=TAG_TASK))
        t1 = time.perf_counter()
        self.comm_s[0] += t1 - t0
        self.due[worker] = max(self.due[worker], t1) + self.expected(worker, chunk)
        if not self.outstanding[worker]:
            self.since[worker] = t1
        self.outstanding[worker].append(chunk)
        ev.sent += self.share(c, part)

    def receive(self) -> int:
        """Take the result the last probe found; the worker it came from."""
        t0 = time.perf_counter()
        ev, status = self.ev, self.status
        src, tag = status.Get_source(), status.Get_tag()
        if tag == TAG_ERROR:
            raise_remote(ev.comm, status, TAG_ERROR)
        buf = np.empty(status.Get_count(MPI.DOUBLE))
        ev.comm.Recv(buf, source=src, tag=TAG_RESULT)
        s, c, part = int(buf[0]), int(buf[1]), int(buf[4])
        self.busy[src] += buf[2]
        self.comm_s[src] += buf[3]
        k = self.share(c, part)
        self.counts[src] += k
        if k:
            ev._worker_seconds[src] = buf[2] / k
        self.place(s, c, part, buf[5:].reshape(c, -1))
        self.outstanding[src].popleft()
        t1 = time.perf_counter()
        self.since[src] = t1
        self.comm_s[0] += t1 - t0
        # the worker went on with its next task when it sent this result, which may be
        # well before now (this thread sleeps while its block runs): keep the due time of
        # the sends unless the worker is behind it
        held = sum(self.expected(src, ch) for ch in self.outstanding[src])
        self.due[src] = min(self.due[src], t1 + held)
        return src

    def top_up(self, src: int) -> None:
        """Top the worker up; near the end one chunk each, for an even finish."""
        ev = self.ev
        depth = PREFETCH if self.n - self.next_row > 2 * ev._lanes * ev.n_ranks else 1
        while self.left() and not self.dropping and len(self.outstanding[src]) < depth:
            self.send(src, self.take())

    # -- the master's own chunks --------------------------------------------
    def finish(self, chunk: Chunk, result: np.ndarray, seconds: float) -> None:
        s, c, part = chunk
        self.busy[0] += seconds
        self.place(s, c, part, result)
        self.counts[0] += self.share(c, part)

    def start(self, chunk: Chunk) -> None:
        """Analyse a chunk here: costly ones on the helper thread (the kernel releases the
        GIL), so this thread answers every worker at once instead of after its chunk;
        cheap ones on this thread (a hand-off costs some 0.1 ms)."""
        ev, (s, c, part) = self.ev, chunk
        if not self.threaded:
            self.finish(chunk, *timed_task(ev.problem, self.designs[s : s + c], part))
            return
        if ev._helper is None:
            from concurrent.futures import ThreadPoolExecutor

            ev._helper = ThreadPoolExecutor(1, thread_name_prefix="distga-master")
        ev._block_done.acquire()
        future = ev._helper.submit(
            signalled_task, ev._block_done, ev.problem, self.designs[s : s + c], part
        )
        self.running.append((chunk, future))

    def collect(self) -> None:
        chunk, future = self.running.pop()
        self.finish(chunk, *future.result())

    # -- the batch -------------------------------------------------------------
    def run(self):
        """Hand out every chunk, analyse the master's, gather every result; the rows."""
        self.hand_out_first()
        while self.left() or self.mine or self.running or any(self.outstanding.values()):
            self.step()
        ev = self.ev
        # every task's result is in, so every task arrived: this only frees the requests
        MPI.Request.Waitall(ev._sends)
        ev._sends.clear()
        if self.dropping:
            raise Interrupted("stop requested during a generation")
        wall = time.perf_counter() - self.t_start
        if self.counts[0]:
            ev._seconds_per_design = self.busy[0] / self.counts[0]
        idle = np.maximum(wall - self.busy - self.comm_s, 0.0)
        ev.timing.add(RankTiming(self.busy, self.comm_s, idle, self.counts))
        return self.rows

    def hand_out_first(self) -> None:
        ev = self.ev
        if self.static:
            split = ev._static_chunks(self.n)
            if split[0][1]:
                self.mine.append((*split[0], -1))
            for w in range(1, ev.n_ranks):
                if split[w][1]:
                    self.send(w, (*split[w], -1))
            self.next_row = self.n
            return
        for _ in range(PREFETCH):  # each worker holds a spare chunk while it works
            for w in range(1, ev.n_ranks):
                if self.left():
                    self.send(w, self.take())

    def step(self) -> None:
        """One turn of the loop: a result taken, the block collected, a stop or a stall
        seen, a chunk started here, or a bounded wait."""
        ev = self.ev
        # twice: one probe can merely make MPI progress a message that the next sees
        if ev.comm.Iprobe(**self.any_message) or ev.comm.Iprobe(**self.any_message):
            self.top_up(self.receive())
            return
        if self.running and ev._block_done.acquire(blocking=False):  # the block is done
            ev._block_done.release()
            self.collect()
            return
        if not self.dropping and ev.stop_requested():
            self.dropping, self.stop_at = True, time.perf_counter()
            self.next_row = self.n
            self.mine.clear()
            self.pending.clear()
        now = time.perf_counter()
        if now >= self.check_at:
            self.check_at = now + STALL_CHECK_SECONDS
            self.check_stalls(now)
        if not self.running:
            if self.mine:
                self.start(self.mine.popleft())
                return
            if self.left() and (ev.master_share > 0 or ev.n_ranks == 1):
                self.start(self.take(cap=ev._lanes))
                return
        self.wait()

    def wait(self) -> None:
        """Wait for the master's block, or for a worker, bounded either way."""
        ev = self.ev
        if self.running:
            # the master's core runs its block: look at the workers when one may be about
            # to run dry and there is work to give it; each look wakes this thread on the
            # block's core and takes time from the block
            if self.left():
                ahead = min(self.due.values()) - time.perf_counter()
                timeout = min(LAST_POLL_SECONDS, max(THREAD_POLL_SECONDS, WAKE_FRACTION * ahead))
            else:
                timeout = LAST_POLL_SECONDS  # nothing to hand out: wait for the block
            if ev._block_done.acquire(timeout=timeout):  # the block is done
                ev._block_done.release()
                self.collect()
        elif any(self.outstanding.values()):
            # bounded: the loop looks for a stop request and for stalled workers
            at, dropping = self.check_at, self.dropping
            poll(
                ev.comm,
                MPI.ANY_SOURCE,
                MPI.ANY_TAG,
                self.status,
                give_up=lambda: time.perf_counter() >= at or (not dropping and ev.stop_requested()),
            )

    def check_stalls(self, now: float) -> None:
        """Raise ``Stalled`` if a worker holding tasks has not answered its oldest in
        ``max(stall_seconds, stall_factor x`` its expected seconds``)``; after a stop
        request, ``Interrupted`` once ``STOP_GRACE_SECONDS`` have passed with tasks still
        out. Either way the close then aborts the job (``ev.stalled``)."""
        ev, stop_at, late = self.ev, self.stop_at, []
        for w, held in self.outstanding.items():
            if not held:
                continue
            waited = now - self.since[w]
            limit = max(ev.stall_seconds, ev.stall_factor * self.expected(w, held[0]))
            if waited > limit or (stop_at is not None and now - stop_at > STOP_GRACE_SECONDS):
                late.append((world_rank(ev.comm, w), waited, limit))
        if not late:
            return
        ev.stalled = [rank for rank, _, _ in late]
        names = ", ".join(f"{rank} (silent for {waited:.1f} s)" for rank, waited, _ in late)
        if stop_at is not None:
            raise Interrupted(f"stop requested; rank(s) {names} did not answer (stalled?)")
        rank, waited, limit = late[0]
        raise Stalled(
            f"rank {rank} has not answered its task for {waited:.1f} s (limit {limit:.3g} s: "
            f"parallel.stall_seconds = {ev.stall_seconds:g}, or parallel.stall_factor = "
            f"{ev.stall_factor:g} times its expected time): stalled or frozen; the run "
            "ends with its last committed generation kept (resume it)"
        )
