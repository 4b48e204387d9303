"""Where a run log's files are made and put: a temporary name beside the log, then a
rename (or a hard link) that makes the new file appear whole or not at all."""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

from .layout import LogInUse


def file_identity(path) -> tuple[int, int] | None:
    """The device and inode that ``path`` names, None if it names nothing."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def new_sibling(path: Path, suffix: str) -> str:
    """A new empty file ``.NAME.XXXXXXXX<suffix>`` beside ``path``, with the permissions a
    file made there gets (the umask's, where ``mkstemp`` would give 0600)."""
    while True:
        # the log's name cut short, so that a long one (up to 255 bytes) still leaves room
        name = os.path.join(path.parent, f".{path.name[:32]}.{secrets.token_hex(4)}{suffix}")
        try:
            os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return name
        except FileExistsError:
            continue


def put_in_place(tmp: str, final: Path, overwrite: bool) -> None:
    """Rename the made log ``tmp`` to ``final``: with ``overwrite`` over it, with its
    permissions; else only if ``final`` does not exist (a hard link, which fails if it
    does, then the name dropped)."""
    if overwrite:
        try:  # the replaced log's permissions (a group's shared log stays the group's)
            os.chmod(tmp, stat.S_IMODE(os.stat(final).st_mode))
        except OSError:  # none there: the umask's
            pass
        os.replace(tmp, final)
        return
    try:
        os.link(tmp, final)
    except FileExistsError:
        raise exists_error(final) from None
    except OSError:  # a file system without hard links: check, then rename
        if final.exists():
            raise exists_error(final) from None
        os.replace(tmp, final)
        return
    os.unlink(tmp)


def exists_error(path) -> LogInUse:
    return LogInUse(
        f"{path}: the run log exists: another run made it first (that run goes on); this "
        "one did not start"
    )
