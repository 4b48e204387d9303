"""The run log's writer lock: an operating-system lock held while a process writes a log.

A process that makes, replaces, repairs or appends to a run log holds an exclusive
``flock`` on a lock file beside it (``.NAME.lock``, beside a link's target), the writer
process for the log's whole life. ``--overwrite`` and ``--resume`` ask for it first,
so a log whose writer is alive is never replaced or written into, whatever a read of
the log says (a live log can be read wrongly for a moment). The kernel drops the lock
when its holder dies (SIGKILL included), so a killed run leaves no stale lock.

Its holder removes the lock file as it lets go; a process that then gets the lock of
a file so removed (it opened it just before) finds the name gone or naming another
file, and takes the lock of the file the name names now. So two processes never hold
"the" lock on two different files, and a log leaves no lock file behind, but where its
writer was killed (that file is then taken again by the next).

On a network file system ``flock`` holds across hosts where the client passes it to
the server: Linux NFS clients do (as a whole-file lock, NFSv3 through lockd, NFSv4
natively) unless mounted ``local_lock=flock`` or ``nolock``; Lustre does only when
mounted ``-o flock`` (``localflock`` locks on one node only; without either, ``flock``
fails). Where the file system refuses locks, the log is written without one and the
writer's heartbeat (``service.STALE_SECONDS``) is all that guards it.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
from pathlib import Path

# errors that mean "this file system has no locks", not "someone holds it"
_NO_LOCKS = (errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL)


def lock_path(log: str | os.PathLike) -> str:
    """The lock file of the run log ``log``: ``.NAME.lock`` beside the file it names."""
    final = Path(os.path.realpath(log))
    name = f".{final.name}.lock"
    if len(os.fsencode(name)) > 255:  # a long name: cut, with a hash of the whole
        digest = hashlib.sha1(os.fsencode(final.name)).hexdigest()[:12]
        name = f".{final.name[:64]}.{digest}.lock"
    return str(final.parent / name)


def _open(path: str, create: bool) -> int | None:
    """A descriptor of the lock file (read-only where it is not ours to write), or None
    where there is none to open."""
    for flags in ((os.O_RDWR | os.O_CREAT) if create else os.O_RDWR, os.O_RDONLY):
        try:
            return os.open(path, flags | os.O_CLOEXEC, 0o666)
        except FileNotFoundError:
            return None
        except PermissionError:
            continue
        except OSError:
            return None
    return None


class LogLock:
    """The exclusive lock on a run log; ``acquire`` never waits.

    Parameters
    ----------
    log : the run log's path (the lock file is ``lock_path(log)``)
    """

    def __init__(self, log: str | os.PathLike) -> None:
        self.path = lock_path(log)
        self.fd: int | None = None

    def acquire(self) -> bool:
        """Take the lock: False if another process holds it; True if taken, or where the
        file system (or a folder we cannot write) offers no lock to take."""
        while self.fd is None:
            fd = _open(self.path, create=True)
            if fd is None:
                return True
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                return e.errno in _NO_LOCKS
            if _names(self.path, fd):
                self.fd = fd
            else:  # removed by the holder it waited for: take the file there now
                os.close(fd)
        return True

    def release(self) -> None:
        """Remove the lock file and let go of the lock (in that order: see the module)."""
        if self.fd is not None:
            try:
                os.unlink(self.path)
            except OSError:
                pass
            os.close(self.fd)  # the lock goes with the last descriptor of it
            self.fd = None


def _names(path: str, fd: int) -> bool:
    """Whether ``path`` names the file open as ``fd``."""
    try:
        st, held = os.stat(path), os.fstat(fd)
    except OSError:
        return False
    return (st.st_dev, st.st_ino) == (held.st_dev, held.st_ino)


def locked(log: str | os.PathLike) -> bool:
    """Whether a live process holds the lock of the run log ``log`` (a shared lock
    taken and dropped at once: refused while a writer holds its exclusive one)."""
    fd = _open(lock_path(log), create=False)
    if fd is None:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as e:
        return e.errno not in _NO_LOCKS
    finally:
        os.close(fd)
    return False
