"""The MPI layer: the only package that imports mpi4py.

``world()`` gives ``COMM_WORLD`` when the process was started by an MPI
launcher (or ``DISTGA_MPI=1``), else None, so that a plain ``distga run``
never initialises MPI. ``MasterWorkerEvaluator`` is the evaluator of rank 0;
``serve`` is the loop of every other rank; ``main_mpi`` wires both to the CLI.
"""

from __future__ import annotations

from .launch import main_mpi, world

__all__ = ["MasterWorkerEvaluator", "RemoteError", "main_mpi", "serve", "world"]

# the module each lazy name is in
_LAZY = {
    "MasterWorkerEvaluator": "master_worker",
    "RemoteError": "protocol",
    "serve": "master_worker",
}


def __getattr__(name: str):
    # importing mpi4py.MPI initialises MPI: only the names that need it import it
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
