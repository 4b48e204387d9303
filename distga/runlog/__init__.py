"""The HDF5 run log: one file a run, one row a generation, readable while written.

Only this package imports h5py. ``layout`` gives the layout (``datasets`` makes it),
``writer`` the file-safety mechanism, ``reader`` the bulk reads, ``repair`` the mending
of a killed log; ``service`` runs the writer in a child process (``child``), fed through
``wire``.
"""

from .channel import WriterDied, WriterStalled
from .layout import (
    DAMAGED,
    FORMAT,
    FORMAT_VERSION,
    STATUSES,
    UNFINISHED,
    DiskFull,
    LogInUse,
    RunLogError,
    library_versions,
    refuse_in_use,
)
from .lock import lock_path, locked
from .reader import RunReader, read_retrying
from .repair import repair
from .service import (
    STALE_SECONDS,
    WriterProcess,
    changed_at,
    discard_ahead,
    start_ahead,
    writer_process,
    writer_state,
)
from .writer import RunWriter

__all__ = [
    "DAMAGED",
    "DiskFull",
    "FORMAT",
    "FORMAT_VERSION",
    "STATUSES",
    "UNFINISHED",
    "LogInUse",
    "RunLogError",
    "RunReader",
    "RunWriter",
    "library_versions",
    "lock_path",
    "locked",
    "read_retrying",
    "refuse_in_use",
    "repair",
    "STALE_SECONDS",
    "WriterProcess",
    "WriterDied",
    "WriterStalled",
    "changed_at",
    "discard_ahead",
    "start_ahead",
    "writer_process",
    "writer_state",
]
