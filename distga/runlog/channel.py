"""Rank 0's end of the pipes to its writer child: records queued, sent a message at a
time, and the child's answers read with bounded waits (``WriterProcess`` builds on it)."""

from __future__ import annotations

import os
import pickle
import time
from collections import deque

from .layout import RunLogError
from .wire import FRAME, OK, PICKLED, RECORD, readable, write_buffers

# rank 0 goes on while the writer is behind by at most LAG messages, none of them sent
# more than LAG_SECONDS ago; beyond that it waits (a run whose processes are all killed
# at once, the writer too, loses at most those)
LAG = 8
LAG_SECONDS = 0.1
# once ``watch``ed, a writer silent this long after a stop request is given up (ended):
# a SIGTERM to a run whose writer froze still ends it within a scheduler's grace
STOP_GRACE_SECONDS = 4.0
WATCH_SECONDS = 0.1  # how often a watched wait looks at the stop request


class WriterDied(RunLogError):
    """The writer process ended without being asked to (killed); its committed
    generations are kept."""


class WriterStalled(RunLogError):
    """The writer process has not answered in ``stall_seconds`` (or within the grace
    after a stop request: ``stopping``); it was ended, its committed generations kept."""

    def __init__(self, message: str, stopping: bool) -> None:
        super().__init__(message)
        self.stopping = stopping


class Channel:
    """The queue of records for the writer child and its answers. A subclass starts
    the child and sets ``_proc``, ``_out`` (to it), ``_in`` (from it) and ``_let_go``."""

    def __init__(self) -> None:
        self._queue: list = []  # records not yet sent (they go with the next commit)
        self._queued = 0  # their bytes
        self._waiting = 0  # answers not yet read
        self._sent: deque = deque()  # when each message not yet answered was sent
        self._inbox = bytearray()  # answer bytes read but not yet used
        self._closed = False
        self.path = None
        self.stall_seconds: float | None = None  # ``watch``: the longest wait for an answer
        self.stop_requested = lambda: False

    @property
    def closed(self) -> bool:
        """Closed, or its process found dead (its last committed generation is kept)."""
        return self._closed

    # -- the channel --------------------------------------------------------
    def _queue_head(self, head: bytes, *body, size: int) -> None:
        """Queue a record: ``head`` (its code and length first) and the buffers ``body``
        (bytes or contiguous arrays, ``size`` bytes in all)."""
        if self._closed:
            raise RunLogError(f"{self.path}: the run log is closed")
        self._queue.append(head)
        self._queue.extend(body)
        self._queued += len(head) + size

    def _call(self, op: str, *args, reply: bool = False, **kwargs) -> None:
        """Queue ``RunWriter.op(*args, **kwargs)``; an answered call sends the queue."""
        body = pickle.dumps((op, args, kwargs), pickle.HIGHEST_PROTOCOL)
        self._queue_head(RECORD.pack(PICKLED, len(body)), body, size=len(body))
        if reply:
            self._flush()

    def _flush(self) -> None:
        """Send the queued records as one message; its answer is read later."""
        buffers, size = self._queue, self._queued
        self._queue, self._queued = [], 0
        try:
            write_buffers(self._out, [FRAME.pack(size), *buffers], FRAME.size + size)
        except BrokenPipeError:
            self._dead()
        self._waiting += 1
        self._sent.append(time.perf_counter())

    def _answers(self, keep: int = 0) -> None:
        """Read answers until at most ``keep`` are outstanding; raise the child's error."""
        while self._waiting > keep:
            while (
                len(self._inbox) < FRAME.size
                or len(self._inbox) < FRAME.size + (FRAME.unpack_from(self._inbox)[0])
            ):
                chunk = self._receive()  # usually every pending answer at once
                if not chunk:
                    self._dead()
                self._inbox += chunk
            n = FRAME.size + FRAME.unpack_from(self._inbox)[0]
            answer, self._inbox = bytes(self._inbox[FRAME.size : n]), self._inbox[n:]
            self._waiting -= 1
            self._sent.popleft()
            if answer != OK:
                failure = pickle.loads(answer)
                if isinstance(failure, RunLogError):  # one line: a full device, a log in use
                    raise failure
                raise RunLogError(f"writing the run log {self.path} failed:\n{failure}")

    def watch(self, stop_requested, stall_seconds: float) -> None:
        """Bound every later wait for the writer: one silent for ``stall_seconds`` since
        the oldest message it has not answered, or for ``STOP_GRACE_SECONDS`` once
        ``stop_requested()``, is ended and ``WriterStalled`` raised (a frozen writer
        would otherwise hold the run, and a SIGTERM, for good)."""
        self.stop_requested = stop_requested
        self.stall_seconds = stall_seconds

    def _receive(self) -> bytes:
        """The answer bytes the child has written (at least one), waited for as ``watch``
        says."""
        if self.stall_seconds is not None:
            since = self._sent[0] if self._sent else time.perf_counter()
            stop_at = None
            while not readable(self._in, WATCH_SECONDS):
                now = time.perf_counter()
                if stop_at is None and self.stop_requested():
                    stop_at = now
                if stop_at is not None and now - stop_at > STOP_GRACE_SECONDS:
                    self._give_up(now - since, True)
                if now - since > self.stall_seconds:
                    self._give_up(now - since, False)
        return os.read(self._in, 1 << 16)

    def _give_up(self, silent: float, stopping: bool):
        """End a writer that does not answer (frozen, or stuck in the file system)."""
        pid = self._proc.pid
        try:
            self._proc.kill()
        except OSError:
            pass
        self._let_go()
        why = "after the stop request" if stopping else "(parallel.stall_seconds)"
        raise WriterStalled(
            f"{self.path}: the run log's writer process (pid {pid}) has not answered for "
            f"{silent:.1f} s {why}; it was ended, and the log keeps its committed "
            "generations (resume it)",
            stopping,
        )

    def _dead(self):
        code = self._proc.poll()
        self._closed = True
        raise WriterDied(
            f"{self.path}: the run log's writer process ended unexpectedly "
            f"(exit {code}); the log keeps its committed generations (resume it)"
        ) from None

    def _keep_up(self) -> None:
        """Wait only while the writer is behind by more than ``LAG`` messages or by one
        sent over ``LAG_SECONDS`` ago."""
        now = time.perf_counter()
        while self._waiting > LAG or (self._waiting and now - self._sent[0] > LAG_SECONDS):
            self._answers(keep=self._waiting - 1)
