"""The HDF5 run log: one file a run, one row a generation, readable while written.

Only this package imports h5py. See ``hdf5`` for the layout and the file-safety
mechanism.
"""

from .hdf5 import (
    DAMAGED,
    FORMAT,
    FORMAT_VERSION,
    STATUSES,
    UNFINISHED,
    DiskFull,
    LogInUse,
    RunLogError,
    RunReader,
    RunWriter,
    library_versions,
    read_retrying,
    refuse_in_use,
    repair,
)
from .lock import lock_path, locked
from .service import (
    STALE_SECONDS,
    WriterProcess,
    WriterStalled,
    changed_at,
    discard_ahead,
    start_ahead,
    writer_process,
    writer_state,
)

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
    "WriterStalled",
    "changed_at",
    "discard_ahead",
    "start_ahead",
    "writer_process",
    "writer_state",
]
