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

This module is rank 0's side (``WriterProcess``); ``child`` is the child's and ``wire``
the messages between them. A ``LogInUse`` answer (another run took the log first) is
raised as it is, one line. Writes are queued and go with the next ``commit`` as one
frame (one pipe write a generation). ``WriterProcess`` goes on while the child is behind
by at most ``LAG`` frames, none sent more than ``LAG_SECONDS`` ago, and waits beyond
that; a child that fell behind (fast generations, a late wake-up) writes the frames
waiting for it together, with one commit. A rank 0 that dies loses nothing it sent (the
child reads its input to the end); only if the child dies with it are the generations of
those last frames lost. The first error in the child is kept and returned at the next
answered call, where it is raised as ``RunLogError`` with the child's traceback; later
writes are skipped.
"""

from __future__ import annotations

import atexit
import os
import socket
import subprocess
import sys

import numpy as np

from .channel import Channel
from .child import POSTMORTEM_SECONDS
from .layout import RNG_BYTES, RunLogError
from .wire import (
    BEST,
    BEST_BODY,
    BEST_ROW,
    COMMIT,
    COMMIT_BODY,
    COMMIT_ROW,
    NARROW_ARRAYS,
    PIPE_BYTES,
    POPULATION,
    RECORD,
    ROW,
    ROW_BODY,
    ROW_SCALAR_KEYS,
    ROW_SCALARS,
    ROW_TAIL,
    TIMING,
    WIDE_ARRAYS,
    timing_row,
    widen,
)

NICENESS = 5  # the writer yields the cores to busy ranks; it needs about 2 % of one
STALE_SECONDS = 15.0  # a running log unchanged this long has no live writer anywhere
_F8 = np.dtype(np.float64)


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


class WriterProcess(Channel):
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
        widen(self._out, PIPE_BYTES)  # LAG generations fit: a write waits for the lag rule only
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
        super().__init__()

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
        body, size = [], ROW_TAIL
        for k in WIDE_ARRAYS:
            a = data[k]
            if type(a) is not np.ndarray or a.dtype != _F8 or not a.flags.c_contiguous:
                a = np.ascontiguousarray(a, dtype=_F8)
            body.append(a)
            size += a.nbytes
        body.append(ROW_SCALARS.pack(*[data[k] for k in ROW_SCALAR_KEYS]))
        for k in NARROW_ARRAYS:
            a = np.ascontiguousarray(data[k])
            a = a.view(np.uint8) if a.dtype == np.bool_ else a.astype(np.uint8, copy=False)
            body.append(a)
            size += a.nbytes
        state = data["rng_state"]
        if len(state) > RNG_BYTES:
            raise RunLogError(f"rng_state: {len(state)} bytes, more than the {RNG_BYTES} it holds")
        body.append(state.ljust(RNG_BYTES, b"\0"))
        n = ROW_BODY.size + size
        self._queue_head(ROW.pack(POPULATION, n, island, row), *body, size=size)

    def append_timing(self, row: int, timing, master_overhead: float) -> None:
        """Queue a timing row (``RankTiming``: busy, comm, idle, designs a rank)."""
        n_ranks = len(timing.busy)
        body = timing_row(n_ranks).pack(
            row,
            master_overhead,
            *timing.busy.tolist(),
            *timing.comm.tolist(),
            *timing.idle.tolist(),
            *timing.designs.tolist(),
        )
        self._queue_head(RECORD.pack(TIMING, len(body)), body, size=len(body))

    def append_migration_rng(self, row: int, state: bytes) -> None:
        self._call("append_migration_rng", row, state)

    def append_migrations(self, records: list[tuple]) -> None:
        if records:
            self._call("append_migrations", records)

    def set_best_from_row(self, island: int, index: int, generation: int, feasible: bool) -> None:
        """The best design: design ``index`` of the row last queued for ``island``."""
        n = BEST_BODY.size
        self._queue_head(BEST_ROW.pack(BEST, n, island, index, generation, feasible), size=0)

    def set_attr(self, key: str, value) -> None:
        self._call("set_attr", key, value)

    def append_refinement(self, rows: dict, analyses: int) -> None:
        """Commit a batch of the hybrid's refinement rows (sent at once)."""
        self._call("append_refinement", rows, analyses, reply=True)
        self._keep_up()

    def end_generations(self) -> None:
        """The last generation is in: the writer cuts the generations' datasets to length
        now (sent at once), while this process goes on, not at the close."""
        self._call("end_generations", reply=True)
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
        self._queue_head(COMMIT_ROW.pack(COMMIT, COMMIT_BODY.size, generations), size=0)
        if last:
            return
        self._flush()
        self._keep_up()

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
