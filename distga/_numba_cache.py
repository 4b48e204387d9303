"""Give numba a cache folder it can write, where it would find none.

numba keeps compiled kernels beside their sources (``__pycache__``) or, where that
folder cannot be written (a shared, read-only install), in the user's cache folder
(``$XDG_CACHE_HOME/numba`` or ``~/.cache/numba``). With neither writable (a read-only
home on a compute node), every ``cache=True`` function raises at import. Then, and
only then, this points ``NUMBA_CACHE_DIR`` at a folder of the user's under the temporary
folder. It must run before numba is first imported; it changes nothing when the user
has set ``NUMBA_CACHE_DIR`` or when numba is already loaded.
"""

from __future__ import annotations

import os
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


def ensure_cache_dir() -> None:
    if os.environ.get("NUMBA_CACHE_DIR") or "numba" in sys.modules:
        return
    if _usable(os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__")):
        return
    user = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    if _usable(os.path.join(user, "numba")):
        return
    try:
        uid = os.getuid()
    except AttributeError:  # pragma: no cover - not POSIX
        uid = "user"
    try:
        os.environ["NUMBA_CACHE_DIR"] = os.path.join(tempfile.gettempdir(), f"distga-numba-{uid}")
    except FileNotFoundError:  # no temporary folder at all: numba says what it finds
        pass
