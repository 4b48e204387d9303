"""The ``distga`` command's entry point: for ``run`` and ``resume`` the signal handlers
go in first (``stopflag``), before the imports of numpy, numba and h5py (about half a
second), so that no signal between the process start and the run is lost. Rank 0 (or
the one process) then starts the run log's writer process at once, so that its start
overlaps the job's checks and numba's; and a run's process ends without Python's
teardown (``_end_now``)."""

from __future__ import annotations

import os
import sys


def main() -> int:
    stop = None
    if sys.argv[1:2] in (["run"], ["resume"]):
        from .stopflag import StopFlag, launcher_rank

        stop = StopFlag()
        stop.install()
        if launcher_rank() == 0:
            from .runlog import start_ahead

            start_ahead()
    from .cli import main as cli_main

    code = cli_main(stop=stop)
    if stop is not None:
        stop.ignore()  # the run is over: a late repeat must not kill the exit (MPI's too)
        _end_now(code)
    return code


def _end_now(code: int) -> None:
    """End a run's process now, with exit code ``code``.

    Python's teardown after numba has loaded the kernels takes some 0.15 s (garbage
    collection over numba's objects) and does nothing a finished run needs. What of it
    matters is done here: the exit handlers (the run log's writer process is reaped, one
    not taken is killed), MPI's finalisation (mpi4py's would come after the teardown)
    and the flush of the standard streams.
    """
    import atexit

    atexit._run_exitfuncs()
    mpi = sys.modules.get("mpi4py.MPI")
    finalised = mpi is not None and mpi.Is_initialized() and not mpi.Is_finalized()
    if finalised:
        mpi.Finalize()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:  # None: started with that descriptor closed
                stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more to say
            pass
    if finalised:
        # MPICH tells its process manager that a rank has finalised from a C exit
        # handler: without it the manager takes the exit for a crash and kills the ranks
        # still ending (exit 9). The C library's exit() runs the C handlers and still
        # skips Python's teardown.
        import ctypes

        ctypes.CDLL(None).exit(code)
    os._exit(code)
