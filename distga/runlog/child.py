"""The writer child's side: ``python -m distga.runlog`` owns the ``RunWriter`` (``service``
says why and how the run's process feeds it).

The child applies each message's records in order and answers each message. The
messages already waiting go together, with one commit for their generations, so a
writer that fell behind catches up. After a failure only ``set_status`` and ``close``
are still tried; the failure is answered once. Input that ends without a ``close``
means the run's process died: the child closes the log, ``interrupted`` if a signal
had asked the run to stop, else ``failed``.
"""

from __future__ import annotations

import os
import pickle
import signal
import socket
import sys
import time
import traceback

from .layout import LogInUse, disk_full, no_space
from .wire import FRAME, OK, ROW_OPS, decode, read_frame, readable, records, write_all

_IGNORED = ("SIGINT", "SIGTERM", "SIGUSR1", "SIGUSR2", "SIGHUP")
POSTMORTEM_SECONDS = 30  # the child's limit for closing a file whose feeder died
# a writer touches its log this often, so that a process on another host (which cannot
# look the writer up) sees the run alive: the log changes (``service.changed_at``)
HEARTBEAT_SECONDS = 5.0
BATCH_FRAMES = 16  # at most this many waiting messages go with one commit


def batch() -> None:
    """Run this process under ``SCHED_BATCH``: woken by a message, it never preempts the
    process that sent it, but waits for a free core or the next scheduler tick.

    A normal process woken from a long sleep is often run at once on the waker's own
    core, which then waits out the child's HDF5 writes inside its pipe write (0.4-1.2
    ms a generation measured here, with the other core idle).
    """
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux: keep the policy
        pass


def unbind() -> None:
    """Let this process run on any core it may use, not only its parent's.

    An MPI launcher (Open MPI by default, srun, a site's binding policy) binds each
    rank to a core, and a child inherits the binding: the writer would then take
    rank 0's own core. The kernel cuts the mask down to the cores the job may use
    (its cpuset), and the lower priority keeps the writer out of the ranks' way.
    """
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (AttributeError, OSError):  # not Linux, or no such core allowed: keep the mask
        pass


def writer_identity() -> str:
    """``host:pid`` of this writer process (root attribute ``writer`` of the log)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def failure(exc: BaseException, op: str, args: tuple, writer):
    """The child's answer to a failed ``op``: its traceback; the error itself where it is
    another run's log (``LogInUse``), and for a full device the one-line ``DiskFull`` (a
    40-line HDF5 traceback says less)."""
    if isinstance(exc, LogInUse):
        return exc
    if not no_space(exc):
        return traceback.format_exc()
    if op == "create":
        return disk_full(args[0], "to create the run log (nothing was left behind)")
    path = writer.path if writer is not None else args[0] if op == "reopen" else "run log"
    return disk_full(
        path,
        "to write the run log; it keeps its committed generations: free some space and resume it",
    )


def _quiet_when_full(unraisable) -> None:
    """``sys.unraisablehook`` of the child: h5py's objects freed after a full device each
    fail to write their metadata (dozens of tracebacks on standard error); the failure
    itself has been answered in one line. Anything else goes to the default hook."""
    if unraisable.exc_value is not None and no_space(unraisable.exc_value):
        return
    sys.__unraisablehook__(unraisable)


def _quiet_hook(kind, value, tb) -> None:
    """``sys.excepthook`` of the child: Cython prints the same freed objects' errors
    through it first (``_quiet_when_full``)."""
    if not no_space(value):
        sys.__excepthook__(kind, value, tb)


def _stop_noted(stopfd: int) -> bool:
    """Whether rank 0 wrote its byte on the stop pipe (an end of file: it did not)."""
    os.set_blocking(stopfd, False)
    try:
        return os.read(stopfd, 1) == b"s"
    except OSError:  # nothing there, and a writer end still open somewhere
        return False


def ended_status(stopfd: int | None) -> tuple[str, str]:
    """The status of a log whose run's process died before it closed it: interrupted if
    a signal had asked the run to stop (``WriterProcess.note_stop``), else failed."""
    if stopfd is not None and _stop_noted(stopfd):
        return "interrupted", (
            "signal; the run's process ended before it closed the log (killed while it "
            "stopped: Open MPI's launcher kills the ranks shortly after its SIGTERM)"
        )
    return "failed", "the run's process ended without closing the log (killed?)"


def serve(rfd: int, wfd: int, stopfd: int | None = None) -> int:
    """The child's loop: apply each message's records, answer each message."""
    sys.unraisablehook = _quiet_when_full
    sys.excepthook = _quiet_hook
    for name in _IGNORED:
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    # the parent lowered this process's priority (NICENESS) as it started it: the log
    # can wait a little; the ranks' analyses should not
    batch()
    unbind()
    return Server(rfd, wfd, stopfd).run()


class Server:
    """The state of the child's loop (``serve``) between messages."""

    def __init__(self, rfd: int, wfd: int, stopfd: int | None) -> None:
        self.rfd, self.wfd, self.stopfd = rfd, wfd, stopfd
        self.writer = None
        self.error = None  # the first failure's answer, until it is answered
        self.failed = False  # after a failure only set_status and close are still tried
        self.status = "running"
        self.ended = False  # the feeding process closed, or died without closing
        self.answering = True  # until rank 0 is found gone
        self.commit = None  # the last generation committed in the messages, not yet made
        self.beat_at = time.monotonic() + HEARTBEAT_SECONDS

    def run(self) -> int:
        while not self.ended:
            self._wait_beating()
            frames = self._frames()
            if not frames:
                break
            self.commit = None
            answers = [self._apply(frame) for frame in frames]
            self._commit_last(answers)
            if self.answering:
                try:
                    write_all(self.wfd, b"".join(FRAME.pack(len(a)) + a for a in answers))
                except BrokenPipeError:  # rank 0 died: read its input to the end, then close
                    self.answering = False
            if self.writer is None and self.ended:
                return 0
        return self._postmortem() if self.writer is not None else 0

    def _wait_beating(self) -> None:
        """Wait for the next message, touching the log on time meanwhile: it is seen
        alive from other hosts, and a log deleted or replaced is found within the period."""
        while self.writer is not None and not self.failed:
            left = self.beat_at - time.monotonic()
            if left > 0 and readable(self.rfd, left):
                return
            if left <= 0:
                self.beat_at = time.monotonic() + HEARTBEAT_SECONDS
                try:
                    self.writer.heartbeat()
                except BaseException:
                    self.error, self.failed = traceback.format_exc(), True

    def _frames(self) -> list[bytes]:
        """The next message and those already waiting after it (none at end of input)."""
        frame = read_frame(self.rfd)
        if frame is None:
            return []
        frames = [frame]
        while len(frames) < BATCH_FRAMES and readable(self.rfd):
            frame = read_frame(self.rfd)
            if frame is None:
                self.ended = True
                break
            frames.append(frame)
        return frames

    def _apply(self, frame: bytes) -> bytes:
        """Apply a message's records; its answer."""
        ops = [decode(code, body) for code, body in records(frame)]
        for i, (op, args, kwargs) in enumerate(ops):
            if self.failed and (self.writer is None or op not in ("set_status", "close")):
                continue
            # a status right before the close: the last commit goes with both
            closing = op == "set_status" and i + 1 < len(ops) and ops[i + 1][0] == "close"
            try:
                self._apply_op(op, args, kwargs, closing)
            except BaseException as exc:
                if not self.failed:
                    self.error, self.failed = failure(exc, op, args, self.writer), True
                if self.commit is not None and self.writer is not None:  # keep what was whole
                    w, self.commit = self.commit, None
                    try:
                        self.writer.commit(w)
                    except BaseException:
                        pass
        answer = OK if self.error is None else pickle.dumps(self.error)
        self.error = None  # each failure is answered once, at the first answer after it
        if ops and ops[-1][0] == "close":
            self.ended = True
        return answer

    def _apply_op(self, op: str, args: tuple, kwargs: dict, closing: bool) -> None:
        if op == "commit":
            self.commit = args[0]
            return
        if self.commit is not None and op not in ROW_OPS and not closing:
            w, self.commit = self.commit, None
            self.writer.commit(w)
        if op in ("create", "reopen"):
            self.writer = _open(op, args, kwargs)
        elif op == "set_status":
            self.status = args[0]
            if closing:
                w, self.writer, last = self.writer, None, self.commit
                self.commit = None
                w.finish(last, *args)
            else:
                self.writer.set_status(*args)
        elif op == "close":
            if self.writer is not None:
                w, self.writer = self.writer, None
                w.close()
        else:
            getattr(self.writer, op)(*args, **kwargs)

    def _commit_last(self, answers: list[bytes]) -> None:
        """Make the last generation the messages committed (one pair of flushes)."""
        if self.commit is not None and self.writer is not None:
            try:
                self.writer.commit(self.commit)
            except BaseException as exc:
                self.failed = True
                answers[-1] = pickle.dumps(failure(exc, "commit", (), self.writer))

    def _postmortem(self) -> int:
        """Close the log of a run's process that died without closing it; say so."""
        writer = self.writer
        signal.alarm(POSTMORTEM_SECONDS)
        committed = writer.generations
        try:
            if self.status == "running":
                self.status, reason = ended_status(self.stopfd)
                writer.set_status(self.status, reason)
        finally:
            writer.close()
        print(
            f"distga: {writer.path}: the run's process ended unexpectedly; the log is closed "
            f"with status {self.status} after {committed} committed generation(s) "
            f"at {time.strftime('%H:%M:%S')}",
            file=sys.stderr,
            flush=True,
        )
        return 0


def _open(op: str, args: tuple, kwargs: dict):
    """The ``RunWriter`` of a ``create`` or ``reopen`` record, with this child's name."""
    from .writer import RunWriter

    path, attrs = args[0], {**args[1], "writer": writer_identity()}
    if op == "create":
        return RunWriter(path, attrs, **kwargs)
    return RunWriter.reopen(path, attrs=attrs, n_ranks=args[2])
