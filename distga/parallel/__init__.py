"""The MPI layer: the only package that imports mpi4py.

``world()`` gives ``COMM_WORLD`` when the process was started by an MPI
launcher (or ``DISTGA_MPI=1``), else None, so that a plain ``distga run``
never initialises MPI. ``MasterWorkerEvaluator`` is the evaluator of rank 0;
``serve`` is the loop of every other rank; ``main_mpi`` wires both to the CLI.
"""

from __future__ import annotations

import os

from .launch import main_mpi, world
from .master_worker import MasterWorkerEvaluator, RemoteError, serve

__all__ = ["MasterWorkerEvaluator", "RemoteError", "main_mpi", "serve", "world"]

_ = os
