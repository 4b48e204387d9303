"""The ``distga`` command's entry point: for ``run`` and ``resume`` the signal handlers
go in first (``stopflag``), before the imports of numpy, numba and h5py (about half a
second), so that no signal between the process start and the run is lost."""

from __future__ import annotations

import sys


def main() -> int:
    stop = None
    if sys.argv[1:2] in (["run"], ["resume"]):
        from .stopflag import StopFlag

        stop = StopFlag()
        stop.install()
    from .cli import main as cli_main

    code = cli_main(stop=stop)
    if stop is not None:
        stop.ignore()  # the run is over: a late repeat must not kill the exit (MPI's too)
    return code
