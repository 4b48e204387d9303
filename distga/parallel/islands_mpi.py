"""Island groups over MPI: the world splits into one group of ranks per island.

World rank 0 runs every island's GA (``distga.driver.Runner``) and leads the first
group; the first rank of every other group leads it. Island ``i``'s designs
go from rank 0 to its group's leader, which spreads them over its group with the
same ``MasterWorkerEvaluator`` as a single-population run, and sends the results
and its group's timings back. Ranks go to groups in contiguous blocks of
near-equal size; with fewer ranks than islands there is one group a rank, and
islands go to groups in contiguous blocks too (a group analyses its islands in
turn). The result depends on the seed and the island count only.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from mpi4py import MPI

from ..evaluators.serial import Interrupted, RankTiming, Stalled
from ..problems.base import Evaluation, Problem
from .master_worker import MasterWorkerEvaluator
from .protocol import (
    MIN_PARALLEL_SECONDS,
    STALL_CHECK_SECONDS,
    STALL_FACTOR,
    STALL_SECONDS,
    STOP_GRACE_SECONDS,
    poll,
    raise_remote,
    unpack,
)

TAG_ITASK, TAG_ISTOP, TAG_IRESULT, TAG_IERROR = 21, 22, 23, 24


def group_of(index: int, n: int, groups: int) -> int:
    """The group of item ``index`` of ``n`` split into ``groups`` contiguous blocks."""
    return index * groups // n


def split_islands(world, count: int):
    """(this rank's group, its group communicator, world ranks of every island's group)."""
    size = world.Get_size()
    groups = min(count, size)
    mine = group_of(world.Get_rank(), size, groups)
    group = world.Split(color=mine, key=world.Get_rank())
    members = [[r for r in range(size) if group_of(r, size, groups) == j] for j in range(groups)]
    return mine, group, [members[group_of(i, count, groups)] for i in range(count)]


class MPIRouter:
    """Rank 0's router: island 0 on its own group, the others through their leaders."""

    def __init__(
        self,
        problem: Problem,
        world,
        group,
        island_ranks,
        master_share=1.0,
        chunking="dynamic",
        min_parallel_seconds=MIN_PARALLEL_SECONDS,
    ) -> None:
        self.world = world
        self.problem = problem
        self.island_ranks = island_ranks
        self.n_ranks = world.Get_size()
        self.local = MasterWorkerEvaluator(
            problem, group, master_share, chunking, min_parallel_seconds=min_parallel_seconds
        )
        self.library = self.local.library
        self._width = 1 + problem.n_constraints + problem.n_peaks + 1
        self._pending: dict[int, int] = {}  # island -> its leader, in the order sent
        self._local: list[tuple[int, np.ndarray]] = []  # the islands of rank 0's own group
        self._sends: list = []  # the task sends in flight
        self._timing = RankTiming.zeros(self.n_ranks)
        self.stop_requested = None
        # a leader silent this long on a batch is stalled (``parallel.stall_seconds``)
        self.stall_seconds = STALL_SECONDS
        self.stall_factor = STALL_FACTOR
        self.stalled: list[int] = []  # leaders found stalled: the close aborts the job
        self._asked: dict[int, tuple[float, int]] = {}  # island -> (sent at, designs)
        self._per_design: dict[int, float] = {}  # leader -> seconds a design, last batch

    def warm_up(self) -> float:
        return self.local.warm_up()

    def submit(self, island: int, designs: np.ndarray) -> None:
        leader = self.island_ranks[island][0]
        if leader == 0:
            self._local.append((island, designs))
            return
        msg = np.empty(1 + designs.size)
        msg[0] = len(designs)
        msg[1:] = designs.ravel()
        # not a blocking send: a leader over the eager limit away would wait for it while
        # its result for an earlier island waits for rank 0
        self._sends.append(self.world.Isend(msg, dest=leader, tag=TAG_ITASK))
        self._pending[island] = leader
        self._asked[island] = (time.perf_counter(), len(designs))

    def collect(self) -> dict[int, Evaluation]:
        out = {}
        for island, designs in self._local:
            out[island] = self.local.analyse(designs)
            t = self.local.take_timing()
            for j, r in enumerate(self.island_ranks[island]):
                self._add(r, t, j)
        self._local = []
        status = MPI.Status()
        for island, leader in self._pending.items():
            self._wait(island, leader, status)
            if status.Get_tag() == TAG_IERROR:
                raise_remote(self.world, status, TAG_IERROR)
            buf = np.empty(status.Get_count(MPI.DOUBLE))
            self.world.Recv(buf, source=leader, tag=TAG_IRESULT)
            n, gs = int(buf[0]), int(buf[1])
            t = RankTiming(
                buf[2 : 2 + gs],
                buf[2 + gs : 2 + 2 * gs],
                buf[2 + 2 * gs : 2 + 3 * gs],
                buf[2 + 3 * gs : 2 + 4 * gs].astype(np.int64),
            )
            for j, r in enumerate(self.island_ranks[island]):
                self._add(r, t, j)
            rows = buf[2 + 4 * gs :].reshape(n, self._width)
            self._per_design[leader] = (time.perf_counter() - self._asked[island][0]) / max(n, 1)
            out[island] = unpack(rows, self.problem.n_constraints, self.problem.n_peaks)
        self._pending = {}
        MPI.Request.Waitall(self._sends)  # every result is in: the sends are done
        self._sends.clear()
        return out

    def _add(self, world_rank: int, t: RankTiming, j: int) -> None:
        self._timing.busy[world_rank] += t.busy[j]
        self._timing.comm[world_rank] += t.comm[j]
        self._timing.idle[world_rank] += t.idle[j]
        self._timing.designs[world_rank] += t.designs[j]

    def take_timing(self) -> RankTiming:
        t, self._timing = self._timing, RankTiming.zeros(self.n_ranks)
        return t

    def _wait(self, island: int, leader: int, status) -> None:
        """Wait for ``leader``'s answer to island ``island``'s batch: ``Stalled`` once it is
        later than ``max(stall_seconds, stall_factor x`` the time its last batch gives
        ``)`` (no limit on a leader's first batch, which may compile), ``Interrupted``
        ``STOP_GRACE_SECONDS`` after a stop request (the close then aborts the job,
        which a frozen rank would hold in MPI_Finalize)."""
        start, n = self._asked[island]
        per = self._per_design.get(leader)
        limit = None if per is None else max(self.stall_seconds, self.stall_factor * per * n)
        stop_at = None
        group = f"rank {leader} (the leader of island {island}'s ranks {self.island_ranks[island]})"
        while True:
            at = time.perf_counter() + STALL_CHECK_SECONDS
            if poll(
                self.world, leader, MPI.ANY_TAG, status, lambda at=at: time.perf_counter() > at
            ):
                return
            now = time.perf_counter()
            if stop_at is None and self.stop_requested is not None and self.stop_requested():
                stop_at = now
            if stop_at is not None and now - stop_at > STOP_GRACE_SECONDS:
                self.stalled = [leader]
                raise Interrupted(f"stop requested; {group} did not answer (stalled?)")
            if limit is not None and now - start > limit:
                self.stalled = [leader]
                raise Stalled(
                    f"{group} has not answered its batch for {now - start:.1f} s (limit "
                    f"{limit:.3g} s: parallel.stall_seconds = {self.stall_seconds:g}, or "
                    f"parallel.stall_factor = {self.stall_factor:g} times its expected "
                    "time): stalled or frozen; the run ends with its last committed "
                    "generation kept (resume it)"
                )

    def close(self, exit_code: int = 0) -> None:
        if self.stalled:  # the log is closed by now: end every rank (exit code kept)
            sys.stdout.flush()
            sys.stderr.flush()
            self.world.Abort(exit_code or 1)
        self.local.close(exit_code)
        for leader in sorted({ranks[0] for ranks in self.island_ranks} - {0}):
            self.world.Send(np.array([float(exit_code)]), dest=leader, tag=TAG_ISTOP)


def lead_island(
    problem: Problem,
    world,
    group,
    master_share=1.0,
    chunking="dynamic",
    min_parallel_seconds=MIN_PARALLEL_SECONDS,
) -> int:
    """A non-zero island leader's loop: analyse rank 0's batches on this group."""
    import traceback

    ev = MasterWorkerEvaluator(
        problem, group, master_share, chunking, min_parallel_seconds=min_parallel_seconds
    )
    ev.warm_up()
    status = MPI.Status()
    width = 1 + problem.n_constraints + problem.n_peaks + 1
    gs = group.Get_size()
    while True:
        poll(world, 0, MPI.ANY_TAG, status)
        tag = status.Get_tag()
        buf = np.empty(status.Get_count(MPI.DOUBLE))
        world.Recv(buf, source=0, tag=tag)
        if tag == TAG_ISTOP:
            ev.close(int(buf[0]))
            return int(buf[0])
        n = int(buf[0])
        try:
            e = ev.analyse(buf[1:].reshape(n, problem.n_var))
        except Exception:
            text = traceback.format_exc()
            world.Send(np.frombuffer(text.encode(), dtype=np.uint8), dest=0, tag=TAG_IERROR)
            continue
        t = ev.take_timing()
        out = np.empty(2 + 4 * gs + n * width)
        out[0], out[1] = n, gs
        out[2 : 2 + gs], out[2 + gs : 2 + 2 * gs] = t.busy, t.comm
        out[2 + 2 * gs : 2 + 3 * gs], out[2 + 3 * gs : 2 + 4 * gs] = t.idle, t.designs
        out[2 + 4 * gs :] = np.column_stack(
            [e.objective, e.constraints, e.peaks, e.diverged.astype(float)]
        ).ravel()
        world.Send(out, dest=0, tag=TAG_IRESULT)
