"""The half-car model of the seed paper: parameters and numba kernels (SI units).

Imports only numpy and numba. See ``kernels`` for the response channels and the
fast integrator, ``reference`` for the plain one it is tested against, ``params`` for
the constants.
"""

from . import params
from .kernels import (
    DIVERGENCE_LIMIT,
    NCHAN,
    analyse_batch,
    analyse_batch_on,
    assemble_mck,
    road,
    road_table,
    system_matrix,
)
from .reference import reference_peaks, reference_response

__all__ = [
    "DIVERGENCE_LIMIT",
    "NCHAN",
    "analyse_batch",
    "analyse_batch_on",
    "road_table",
    "assemble_mck",
    "params",
    "reference_peaks",
    "reference_response",
    "road",
    "system_matrix",
]
