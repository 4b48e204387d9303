"""distga: a distributed parallel genetic algorithm over MPI.

Layers, inside out: ``model`` (half-car physics, numba kernels) -> ``problems``
-> ``ga`` (pure operators and loop) -> ``cache`` -> ``evaluators`` (serial, MPI)
-> ``runlog`` (HDF5) -> ``config`` and ``cli``.
"""

from ._numba_cache import ensure_cache_dir as _ensure_cache_dir
from ._vector_width import prefer_wide_vectors as _prefer_wide_vectors

_ensure_cache_dir()
_prefer_wide_vectors()

__version__ = "0.1.0"
