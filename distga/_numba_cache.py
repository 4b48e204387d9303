"""Give numba a cache folder it can write, where it would find none.

numba keeps compiled kernels beside their sources (``__pycache__``) or, where that
folder cannot be written (a shared, read-only install), in the user's cache folder
(``$XDG_CACHE_HOME/numba`` or ``~/.cache/numba``). With neither writable (a read-only
home on a compute node), every ``cache=True`` function raises at import. Then, and
only then, this points ``NUMBA_CACHE_DIR`` at a folder of the user's under the temporary
folder (made 0700, and taken only if it is the user's and no one else may write in it;
else a new folder of its own). It must run before numba is first imported; it changes
nothing when the user has set ``NUMBA_CACHE_DIR`` or when numba is already loaded.
"""

from __future__ import annotations

import os
import stat
import sys
import tempfile


def _usable(folder: str) -> bool:
    """Whether a file can be made in ``folder`` (made if missing), as numba checks."""
    try:
        os.makedirs(folder, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError:
        return False
    return True


def _own_folder(folder: str) -> bool:
    """Make ``folder`` (mode 0700) or take it only if it is this user's and no one else
    may write in it: numba loads pickles from its cache, so a folder another user made
    first under a shared temporary folder must not be used."""
    try:
        os.mkdir(folder, 0o700)
    except FileExistsError:
        pass
    except OSError:
        return False
    try:
        st = os.lstat(folder)
    except OSError:
        return False
    return (
        stat.S_ISDIR(st.st_mode)
        and st.st_uid == os.getuid()
        and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)
        and _usable(folder)
    )


def ensure_cache_dir() -> None:
    if os.environ.get("NUMBA_CACHE_DIR") or "numba" in sys.modules:
        return
    package = os.path.dirname(os.path.abspath(__file__))
    kernels = [package] + [  # the folders whose modules have cached kernels
        os.path.join(package, d)
        for d in sorted(os.listdir(package))
        if os.path.isfile(os.path.join(package, d, "__init__.py"))
    ]
    if all(_usable(os.path.join(k, "__pycache__")) for k in kernels):
        return
    user = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    if _usable(os.path.join(user, "numba")):
        return
    try:
        shared = os.path.join(tempfile.gettempdir(), f"distga-numba-{os.getuid()}")
        folder = shared if _own_folder(shared) else tempfile.mkdtemp(prefix="distga-numba-")
    except (AttributeError, OSError):  # not POSIX, or no temporary folder: numba says why
        return
    os.environ["NUMBA_CACHE_DIR"] = folder
