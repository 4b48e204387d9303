"""The run log's writer in a child process of its own.

The GA's process (rank 0) hands every write to a small child process that owns
the ``RunWriter``; the child does all the HDF5 work, so none of it holds the
GA's interpreter lock or its core, and a run log outlives the process that
feeds it:

* the child runs at a lower priority (``NICENESS``): on a machine whose cores are all
  analysing, it writes in the gaps instead of taking a rank's time;
* the child starts in a session of its own and ignores the signals a terminal,
  a scheduler or an MPI launcher sends (SIGINT, SIGTERM, SIGUSR1, SIGUSR2,
  SIGHUP); it stops when it is told to close, or when its input ends;
* input that ends without a ``close`` means rank 0 died (a SIGKILL, an MPI
  launcher cleaning up after a killed worker, the out-of-memory killer). The
  child then trims the file to its committed generations, sets ``status`` to
  ``failed`` (unless an ending status was already set), closes it and says so
  on standard error. The file is clean, readable and can be resumed.

Messages are length-prefixed frames of records, each a code and a length: a
population row (its fields' buffers in ``layout.PACKED_ORDER``), a timing row, the best design as
its index in a row, a commit, or a pickled ``(op, args, kwargs)`` for the rest;
the child answers each frame with ``ok``, a pickled traceback, or a pickled
``LogInUse`` (another run took the log first: raised as it is, one line). Writes are queued
and go with the next ``commit`` as one frame (one pipe write a generation).
``WriterProcess`` goes on while the child is behind by at most ``LAG`` frames, none
sent more than ``LAG_SECONDS`` ago, and waits beyond that; a child that fell behind
(fast generations, a late wake-up) writes the frames waiting for it together, with
one commit. A rank 0 that dies loses nothing it sent (the child reads its input to
the end); only if the child dies with it are the generations of those last frames
lost. The first error in the child is kept and returned at the next answered
call, where it is raised as ``RunLogError`` with the child's traceback; later
writes are skipped.
"""

from __future__ import annotations

import atexit
import functools
import os
import pickle
import select
import signal
import socket
import struct
import subprocess
import sys
import time
import traceback
from collections import deque
from types import SimpleNamespace

import numpy as np

from .layout import PACKED_ORDER, RNG_BYTES, LogInUse, RunLogError, disk_full, no_space

_FRAME = struct.Struct("<Q")  # a message's length
_RECORD = struct.Struct("<BQ")  # an operation's code and its body's length
# the fixed fields that open a record's body, and the record's head with them
_ROW_BODY = struct.Struct("<qq")  # a population row: island, row
_BEST_BODY = struct.Struct("<qqq?")  # island, index in the row, generation, feasible
_COMMIT_BODY = struct.Struct("<q")  # generations
_ROW, _BEST, _COMMIT = (
    struct.Struct(_RECORD.format + body.format[1:])
    for body in (_ROW_BODY, _BEST_BODY, _COMMIT_BODY)
)
PICKLED, POPULATION, TIMING, COMMIT, BEST = range(5)
# a population row's fields in ``PACKED_ORDER``: the float64 arrays, five scalars
# (three int64, two float64), the uint8 arrays (diverged as 0 or 1, genomes), the RNG state
_WIDE_ARRAYS = PACKED_ORDER[:5]
_ROW_SCALAR_KEYS = PACKED_ORDER[5:10]
_ROW_SCALARS = struct.Struct("<qqqdd")
_NARROW_ARRAYS = PACKED_ORDER[10:12]
_ROW_TAIL = _ROW_SCALARS.size + RNG_BYTES
_F8 = np.dtype(np.float64)
assert PACKED_ORDER[12:] == ("rng_state",)
_OK = b"ok"  # the answer to a message that went well; otherwise the pickled traceback
_IGNORED = ("SIGINT", "SIGTERM", "SIGUSR1", "SIGUSR2", "SIGHUP")
NICENESS = 5  # the writer yields the cores to busy ranks; it needs about 2 % of one
POSTMORTEM_SECONDS = 30  # the child's limit for closing a file whose feeder died
# a writer touches its log this often, so that a process on another host (which cannot
# look the writer up) sees the run alive: the log changes (``changed_at``)
HEARTBEAT_SECONDS = 5.0
STALE_SECONDS = 15.0  # a running log unchanged this long has no live writer anywhere
# rank 0 goes on while the writer is behind by at most LAG messages, none of them sent
# more than LAG_SECONDS ago; beyond that it waits (a run whose processes are all killed
# at once, the writer too, loses at most those)
LAG = 8
LAG_SECONDS = 0.1
# once ``watch``ed, a writer silent this long after a stop request is given up (ended):
# a SIGTERM to a run whose writer froze still ends it within a scheduler's grace
STOP_GRACE_SECONDS = 4.0
WATCH_SECONDS = 0.1  # how often a watched wait looks at the stop request
BATCH_FRAMES = 16  # at most this many waiting messages go with one commit
PIPE_BYTES = 1 << 20  # the pipe to the child (Linux's default limit for a user)
# the records that only add rows to the generation being committed
_ROW_OPS = (
    "append_population_packed",
    "set_best_from_row",
    "append_timing",
    "append_migration_rng",
    "append_migrations",
)


@functools.lru_cache(maxsize=16)
def _timing_row(n_ranks: int) -> struct.Struct:
    """A timing record's body: row and master overhead, then busy, comm and idle
    seconds (float64) and designs (int64) of each rank."""
    return struct.Struct(f"<{2 + 3 * n_ranks}d{n_ranks}q")


def _widen(fd: int) -> None:
    """Let the pipe hold ``PIPE_BYTES`` (Linux; elsewhere, or if refused, it keeps its
    size): ``LAG`` generations then fit in it, so a write waits only for the lag rule,
    never for a full pipe (the default 64 KiB holds three rows of the paper job)."""
    try:
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except (ImportError, AttributeError, OSError):
        pass


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _write_buffers(fd: int, buffers: list, size: int) -> None:
    """Write the buffers in order with one system call where the pipe takes them all."""
    done = os.writev(fd, buffers) if len(buffers) <= 256 else 0
    if done < size:  # a partial write: send the rest in order
        rest = b"".join(memoryview(b).cast("B") for b in buffers)[done:]
        _write_all(fd, rest)


def _read_exact(fd: int, n: int) -> bytes | None:
    """``n`` bytes, or None at end of input (a message cut short counts as none)."""
    parts, left = [], n
    while left:
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            return None
        parts.append(chunk)
        left -= len(chunk)
    return b"".join(parts)


def _read_frame(fd: int) -> bytes | None:
    head = _read_exact(fd, _FRAME.size)
    if head is None:
        return None
    return _read_exact(fd, _FRAME.unpack(head)[0])


def _records(frame: bytes):
    """The ``(code, body)`` records of a message."""
    view, at = memoryview(frame), 0
    while at < len(frame):
        code, n = _RECORD.unpack_from(frame, at)
        at += _RECORD.size
        yield code, view[at : at + n]
        at += n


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


def changed_at(path) -> float | None:
    """The modification time of ``path`` (None if it cannot be read). The file is opened
    first: on NFS an open fetches its attributes afresh."""
    try:
        os.close(os.open(path, os.O_RDONLY))
        return os.stat(path).st_mtime
    except OSError:
        return None


def writer_state(identity: str) -> str:
    """``alive``, ``gone`` or ``elsewhere`` (another host) for a ``writer`` attribute."""
    host, _, pid = identity.rpartition(":")
    if not pid.isdigit():
        return "gone"
    if host != socket.gethostname():
        return "elsewhere"
    try:  # the pid, and still our writer (pids are reused)
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return "alive" if b"distga.runlog" in fh.read() else "gone"
    except OSError:
        return "gone"


def _above_stdio(fd: int) -> int:
    """``fd``, moved above 0-2 where it took the number of a closed standard input, output
    or error (a run started from cron, or with ``<&- >&-``): the child's would replace it."""
    if fd > 2:
        return fd
    import fcntl

    moved = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 3)
    os.close(fd)
    return moved


# the writer child's program: the service of this very copy of distga, loaded from its
# folder, whatever the child's path would find first (another checkout in the working
# folder, an editable install, a copy rank 0 put on sys.path itself)
_CHILD = """
import importlib.util, os, runpy, sys
package = sys.argv.pop(1)
spec = importlib.util.spec_from_file_location(
    "distga", os.path.join(package, "__init__.py"), submodule_search_locations=[package]
)
sys.modules["distga"] = module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
runpy.run_module("distga.runlog", run_name="__main__", alter_sys=True)
"""


def _child_command(rfd: int, wfd: int, stopfd: int) -> list[str]:
    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    flags = ["-I"] if sys.flags.isolated else []
    return [sys.executable, *flags, "-c", _CHILD, package, str(rfd), str(wfd), str(stopfd)]


_exiting: list[subprocess.Popen] = []  # closed writers, reaped at the next start or at exit


def _reap(wait: bool = False) -> None:
    for proc in list(_exiting):
        try:
            code = proc.wait(timeout=POSTMORTEM_SECONDS) if wait else proc.poll()
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        if code is not None:
            _exiting.remove(proc)


atexit.register(_reap, wait=True)

_ahead: list[WriterProcess] = []  # a writer started ahead (``start_ahead``), not yet taken


def start_ahead() -> None:
    """Start the writer process that this process's run will take (``writer_process``)
    now, so that its start (an interpreter with numpy and h5py: some 0.2 s of a core)
    overlaps the job's checks and numba's start instead of delaying the run log's
    creation. One not taken is killed at exit: it has opened no file. A writer that
    cannot be started now is not an error here: the run starts one when it needs it,
    and reports why that fails."""
    if not _ahead:
        try:
            _ahead.append(WriterProcess())
        except OSError:
            pass


def writer_process() -> WriterProcess:
    """The writer started ahead, if there is one and it lives, else a new one."""
    if _ahead and _ahead[-1]._proc.poll() is None:
        return _ahead.pop()
    discard_ahead()  # one that died before it was taken
    return WriterProcess()


def discard_ahead() -> None:
    """Kill a writer started ahead and not taken (a job that failed its checks, a rank
    that is not rank 0)."""
    while _ahead:
        _ahead.pop().discard()


atexit.register(discard_ahead)  # runs before _reap (exit handlers run last first)


class WriterStalled(RunLogError):
    """The writer process has not answered in ``stall_seconds`` (or within the grace
    after a stop request: ``stopping``); it was ended, its committed generations kept."""

    def __init__(self, message: str, stopping: bool) -> None:
        super().__init__(message)
        self.stopping = stopping


class WriterProcess:
    """A ``RunWriter`` in a child process, with the ``RunWriter`` methods the runners use.

    ``create(path, attrs, **shapes)`` or ``reopen(path)`` opens the file (and
    raises the child's error there, before any generation); then
    ``append_population``, ``append_timing``, ``append_migrations``,
    ``append_migration_rng``, ``set_best_from_row`` and ``set_attr`` queue writes,
    ``commit(g)`` makes them generation ``g``, ``set_status`` and ``close``
    wait for everything before them.
    """

    def __init__(self) -> None:
        _reap()
        to_child, self._out = (_above_stdio(fd) for fd in os.pipe())
        _widen(self._out)
        self._in, from_child = (_above_stdio(fd) for fd in os.pipe())
        # a byte on this pipe: a signal asked the run to stop (``note_stop``)
        stop_child, self._stop = (_above_stdio(fd) for fd in os.pipe())
        os.set_blocking(self._stop, False)  # written from a signal handler
        try:
            self._proc = subprocess.Popen(
                _child_command(to_child, from_child, stop_child),
                pass_fds=(to_child, from_child, stop_child),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                start_new_session=True,
            )
        finally:
            os.close(to_child)
            os.close(from_child)
            os.close(stop_child)
        try:  # at once, before its imports: a writer started ahead yields the cores
            os.setpriority(
                os.PRIO_PROCESS, self._proc.pid, os.getpriority(os.PRIO_PROCESS, 0) + NICENESS
            )
        except OSError:
            pass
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
        self._queue_head(_RECORD.pack(PICKLED, len(body)), body, size=len(body))
        if reply:
            self._flush()

    def _flush(self) -> None:
        """Send the queued records as one message; its answer is read later."""
        buffers, size = self._queue, self._queued
        self._queue, self._queued = [], 0
        try:
            _write_buffers(self._out, [_FRAME.pack(size), *buffers], _FRAME.size + size)
        except BrokenPipeError:
            self._dead()
        self._waiting += 1
        self._sent.append(time.perf_counter())

    def _answers(self, keep: int = 0) -> None:
        """Read answers until at most ``keep`` are outstanding; raise the child's error."""
        while self._waiting > keep:
            while (
                len(self._inbox) < _FRAME.size
                or len(self._inbox) < _FRAME.size + (_FRAME.unpack_from(self._inbox)[0])
            ):
                chunk = self._receive()  # usually every pending answer at once
                if not chunk:
                    self._dead()
                self._inbox += chunk
            n = _FRAME.size + _FRAME.unpack_from(self._inbox)[0]
            answer, self._inbox = bytes(self._inbox[_FRAME.size : n]), self._inbox[n:]
            self._waiting -= 1
            self._sent.popleft()
            if answer != _OK:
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
            while not _readable(self._in, WATCH_SECONDS):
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
        raise RunLogError(
            f"the run log's writer process for {self.path} ended unexpectedly "
            f"(exit {code}); its last committed generation is kept"
        )

    # -- opening ------------------------------------------------------------
    def create(self, path, attrs: dict, **shapes) -> WriterProcess:
        self.path = path
        self._call("create", str(path), attrs, reply=True, **shapes)
        self._answers()
        return self

    def reopen(self, path, attrs: dict | None = None, n_ranks: int | None = None) -> WriterProcess:
        """Open a closed run log to go on with it (``RunWriter.reopen``)."""
        self.path = path
        self._call("reopen", str(path), attrs or {}, n_ranks, reply=True)
        self._answers()
        return self

    # -- the RunWriter interface ---------------------------------------------
    def append_population(self, island: int, row: int, data: dict) -> None:
        """Queue a row of population ``island`` (the per-generation datasets' values).

        The fields go as they are, each array one buffer (no copy before the pipe), in
        ``PACKED_ORDER``: the 8-byte fields first, so every field in the record is
        aligned; the child checks the size against its datasets' shapes.
        """
        body, size = [], _ROW_TAIL
        for k in _WIDE_ARRAYS:
            a = data[k]
            if type(a) is not np.ndarray or a.dtype != _F8 or not a.flags.c_contiguous:
                a = np.ascontiguousarray(a, dtype=_F8)
            body.append(a)
            size += a.nbytes
        body.append(_ROW_SCALARS.pack(*[data[k] for k in _ROW_SCALAR_KEYS]))
        for k in _NARROW_ARRAYS:
            a = np.ascontiguousarray(data[k])
            a = a.view(np.uint8) if a.dtype == np.bool_ else a.astype(np.uint8, copy=False)
            body.append(a)
            size += a.nbytes
        state = data["rng_state"]
        if len(state) > RNG_BYTES:
            raise RunLogError(f"rng_state: {len(state)} bytes, more than the {RNG_BYTES} it holds")
        body.append(state.ljust(RNG_BYTES, b"\0"))
        n = _ROW_BODY.size + size
        self._queue_head(_ROW.pack(POPULATION, n, island, row), *body, size=size)

    def append_timing(self, row: int, timing, master_overhead: float) -> None:
        """Queue a timing row (``RankTiming``: busy, comm, idle, designs a rank)."""
        n_ranks = len(timing.busy)
        body = _timing_row(n_ranks).pack(
            row,
            master_overhead,
            *timing.busy.tolist(),
            *timing.comm.tolist(),
            *timing.idle.tolist(),
            *timing.designs.tolist(),
        )
        self._queue_head(_RECORD.pack(TIMING, len(body)), body, size=len(body))

    def append_migration_rng(self, row: int, state: bytes) -> None:
        self._call("append_migration_rng", row, state)

    def append_migrations(self, records: list[tuple]) -> None:
        if records:
            self._call("append_migrations", records)

    def set_best_from_row(self, island: int, index: int, generation: int, feasible: bool) -> None:
        """The best design: design ``index`` of the row last queued for ``island``."""
        n = _BEST_BODY.size
        self._queue_head(_BEST.pack(BEST, n, island, index, generation, feasible), size=0)

    def set_attr(self, key: str, value) -> None:
        self._call("set_attr", key, value)

    def append_refinement(self, rows: dict, analyses: int) -> None:
        """Commit a batch of the hybrid's refinement rows (sent at once)."""
        self._call("append_refinement", rows, analyses, reply=True)
        self._keep_up()

    def set_best(self, **values) -> None:
        """Overwrite the ``best`` record's fields (``RunWriter.set_best``)."""
        self._call("set_best", **values)

    def set_refined(self, design, objective, constraints, feasible) -> None:
        self._call("set_refined", design, objective, constraints, feasible)

    def set_analyses(self, analyses: int) -> None:
        self._call("set_analyses", analyses)

    def commit(self, generations: int, last: bool = False) -> None:
        """Commit generation ``generations``; waits only while the writer is behind by
        more than ``LAG`` messages or by one sent over ``LAG_SECONDS`` ago.

        ``last``: the run's final generation, which goes with the status and the close
        that follow it (one message, one wake-up of the writer, instead of two).
        """
        self._queue_head(_COMMIT.pack(COMMIT, _COMMIT_BODY.size, generations), size=0)
        if last:
            return
        self._flush()
        self._keep_up()

    def _keep_up(self) -> None:
        """Wait only while the writer is behind by more than ``LAG`` messages or by one
        sent over ``LAG_SECONDS`` ago."""
        now = time.perf_counter()
        while self._waiting > LAG or (self._waiting and now - self._sent[0] > LAG_SECONDS):
            self._answers(keep=self._waiting - 1)

    def set_status(self, status: str, stop_reason: str = "") -> None:
        """Set the run's status; it goes with the next commit or ``close``."""
        self._call("set_status", status, stop_reason)

    def note_stop(self) -> None:
        """Tell the child that a signal asked the run to stop (safe in a signal handler):
        if this process then dies before it closes the log (a launcher that kills the
        ranks shortly after its SIGTERM, as Open MPI's does), the child closes the
        log as ``interrupted``, not ``failed``: its committed generations resume alike."""
        if self._closed:  # its descriptor may be another file's by now
            return
        try:
            os.write(self._stop, b"s")
        except OSError:  # a byte is there already
            pass

    def abandon(self) -> None:
        """Close on an error path: never raises (the child closes the file itself)."""
        try:
            self.close()
        except BaseException:
            pass

    def discard(self) -> None:
        """End a child that was never given a file (``start_ahead``'s, not taken)."""
        if self._closed:
            return
        self._proc.kill()
        self._let_go()

    def _let_go(self) -> None:
        """Close this end of the pipes; the child's exit (unmapping its libraries takes a
        few milliseconds) is reaped later instead of waited for here."""
        self._closed = True
        if self._proc in _exiting:  # let go already (a writer given up, then closed)
            return
        os.close(self._out)
        os.close(self._in)
        os.close(self._stop)
        _exiting.append(self._proc)

    def close(self) -> None:
        """Close the file and end the child; raises a write error not yet raised."""
        if self._closed:
            return
        try:
            self._call("close", reply=True)
            # every answer, the close's too, even after an error: when this returns or
            # raises, the file is closed (a reader right after sees the final status)
            error = None
            while self._waiting and not self._closed:  # _dead() sets _closed
                try:
                    self._answers(keep=self._waiting - 1)
                except RunLogError as e:
                    error = error or e
            if error is not None:
                raise error
        finally:
            self._let_go()  # the file is closed


def _decode(code: int, body: memoryview) -> tuple:
    """A record as ``(op, args, kwargs)`` of a ``RunWriter`` method."""
    if code == PICKLED:
        return pickle.loads(body)
    if code == POPULATION:
        island, row = _ROW_BODY.unpack_from(body)
        return "append_population_packed", (island, row, body[_ROW_BODY.size :]), {}
    if code == BEST:
        return "set_best_from_row", _BEST_BODY.unpack_from(body), {}
    if code == TIMING:
        n = (len(body) - 16) // 32  # row and overhead, then busy, comm, idle and designs
        f = np.frombuffer(body, np.float64, count=2 + 3 * n)
        designs = np.frombuffer(body, np.int64, count=n, offset=8 * (2 + 3 * n))
        timing = SimpleNamespace(busy=f[2 : 2 + n], comm=f[2 + n : 2 + 2 * n], idle=f[2 + 2 * n :])
        timing.designs = designs
        return "append_timing", (int(f[0]), timing, float(f[1])), {}
    if code == COMMIT:
        return "commit", _COMMIT_BODY.unpack_from(body), {}
    raise RunLogError(f"unknown record {code} from the run's process")


def _readable(fd: int, seconds: float = 0.0) -> bool:
    """Whether ``fd`` has input waiting (or its end), waiting up to ``seconds`` for it
    (``poll``, which takes any descriptor number, where ``select`` stops at 1024)."""
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return bool(poller.poll(max(0, int(seconds * 1000))))


def _failure(exc: BaseException, op: str, args: tuple, writer):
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


def _ended_status(stopfd: int | None) -> tuple[str, str]:
    """The status of a log whose run's process died before it closed it: interrupted if
    a signal had asked the run to stop (``WriterProcess.note_stop``), else failed."""
    if stopfd is not None and _stop_noted(stopfd):
        return "interrupted", (
            "signal; the run's process ended before it closed the log (killed while it "
            "stopped: Open MPI's launcher kills the ranks shortly after its SIGTERM)"
        )
    return "failed", "the run's process ended without closing the log (killed?)"


def _serve(rfd: int, wfd: int, stopfd: int | None = None) -> int:
    """The child's loop: apply each message's records, answer each message."""
    from .writer import RunWriter

    sys.unraisablehook = _quiet_when_full
    sys.excepthook = _quiet_hook

    for name in _IGNORED:
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    # the parent lowered this process's priority (NICENESS) as it started it: the log
    # can wait a little; the ranks' analyses should not
    batch()
    unbind()
    writer = None
    error = None  # the first failure's traceback, until it is answered
    failed = False  # after a failure only set_status and close are still tried
    status = "running"
    ended = False  # the feeding process died without closing
    answering = True  # until rank 0 is found gone
    beat_at = time.monotonic() + HEARTBEAT_SECONDS
    while not ended:
        # between messages and while they come, on time: the log is seen alive from other
        # hosts, and a log deleted or replaced meanwhile is found within the period
        while writer is not None and not failed:
            left = beat_at - time.monotonic()
            if left > 0 and _readable(rfd, left):
                break
            if left <= 0:
                beat_at = time.monotonic() + HEARTBEAT_SECONDS
                try:
                    writer.heartbeat()
                except BaseException:
                    error, failed = traceback.format_exc(), True
        frame = _read_frame(rfd)
        if frame is None:
            break
        # the messages already waiting go together, with one commit (one pair of
        # flushes) for their generations: a writer that fell behind catches up
        frames = [frame]
        while len(frames) < BATCH_FRAMES and _readable(rfd):
            frame = _read_frame(rfd)
            if frame is None:
                ended = True
                break
            frames.append(frame)
        commit = None  # the last generation committed in these messages, not yet made
        answers = []
        for frame in frames:
            ops = [_decode(code, body) for code, body in _records(frame)]
            for i, (op, args, kwargs) in enumerate(ops):
                if failed and (writer is None or op not in ("set_status", "close")):
                    continue
                # a status right before the close: the last commit goes with both
                closing = op == "set_status" and i + 1 < len(ops) and ops[i + 1][0] == "close"
                try:
                    if op == "commit":
                        commit = args[0]
                        continue
                    if commit is not None and op not in _ROW_OPS and not closing:
                        w, commit = commit, None
                        writer.commit(w)
                    if op == "create":
                        path, attrs = args
                        writer = RunWriter(path, {**attrs, "writer": writer_identity()}, **kwargs)
                    elif op == "reopen":
                        path, attrs, n_ranks = args
                        attrs = {**attrs, "writer": writer_identity()}
                        writer = RunWriter.reopen(path, attrs=attrs, n_ranks=n_ranks)
                    elif op == "set_status":
                        status = args[0]
                        if closing:
                            w, writer, last = writer, None, commit
                            commit = None
                            w.finish(last, *args)
                        else:
                            writer.set_status(*args)
                    elif op == "close":
                        if writer is not None:
                            w, writer = writer, None
                            w.close()
                    else:
                        getattr(writer, op)(*args, **kwargs)
                except BaseException as exc:
                    if not failed:
                        error, failed = _failure(exc, op, args, writer), True
                    if commit is not None and writer is not None:  # keep what was complete
                        w, commit = commit, None
                        try:
                            writer.commit(w)
                        except BaseException:
                            pass
            answers.append(_OK if error is None else pickle.dumps(error))
            error = None  # each failure is raised once, at the first answer after it
            if ops and ops[-1][0] == "close":
                ended = True
        if commit is not None and writer is not None:
            try:
                writer.commit(commit)
            except BaseException as exc:
                failed = True
                answers[-1] = pickle.dumps(_failure(exc, "commit", (), writer))
        if answering:
            try:
                _write_all(wfd, b"".join(_FRAME.pack(len(a)) + a for a in answers))
            except BrokenPipeError:  # rank 0 died: read its input to the end, then close
                answering = False
        if writer is None and ended:
            return 0
    if writer is None:
        return 0
    signal.alarm(POSTMORTEM_SECONDS)
    committed = writer.generations
    try:
        if status == "running":
            status, reason = _ended_status(stopfd)
            writer.set_status(status, reason)
    finally:
        writer.close()
    print(
        f"distga: {writer.path}: the run's process ended unexpectedly; the log is closed "
        f"with status {status} after {committed} committed generation(s) "
        f"at {time.strftime('%H:%M:%S')}",
        file=sys.stderr,
        flush=True,
    )
    return 0
