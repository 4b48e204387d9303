"""distga: a distributed parallel genetic algorithm over MPI.

Layers, inside out: ``model`` (half-car physics, numba kernels) -> ``problems``
-> ``ga`` (pure operators and loop) -> ``cache`` -> ``evaluators`` (serial, MPI)
-> ``runlog`` (HDF5) -> ``config`` and ``cli``.
"""

from ._vector_width import prefer_wide_vectors as _prefer_wide_vectors

_prefer_wide_vectors()

__version__ = "0.1.0"
