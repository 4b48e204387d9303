"""One generation's population row packed for the writer process, in one compiled call.

The row travels as three buffers: the 8-byte fields (``float64``, with the
``int64`` ones stored bit for bit through an integer view of the same memory),
the 1-byte fields, and the RNG state; ``hdf5.PACKED_ORDER`` is their order and
``RunWriter.append_population_packed`` reads them. Only the run's process
imports this module (the writer process needs no numba).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .hdf5 import RNG_BYTES, RunLogError


@njit(cache=True)
def _put_matrix(out, k, a):
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[k] = a[i, j]
            k += 1
    return k


@njit(cache=True)
def _put_vector(out, k, a):
    for i in range(a.shape[0]):
        out[k] = a[i]
        k += 1
    return k


@njit(cache=True)
def _pack(
    wide,
    ints,
    narrow,
    designs,
    fitness,
    objective,
    constraints,
    peaks,
    new,
    hits,
    best_index,
    best_share,
    wall_time,
    diverged,
    genomes,
):
    """Fill ``wide`` (and ``ints``, its int64 view) and ``narrow`` in ``PACKED_ORDER``."""
    k = _put_matrix(wide, 0, designs)
    k = _put_vector(wide, k, fitness)
    k = _put_vector(wide, k, objective)
    k = _put_matrix(wide, k, constraints)
    k = _put_matrix(wide, k, peaks)
    ints[k], ints[k + 1], ints[k + 2] = new, hits, best_index
    wide[k + 3], wide[k + 4] = best_share, wall_time
    k = _put_vector(narrow, 0, diverged)
    _put_matrix(narrow, k, genomes)


class RowPacker:
    """Packs population rows into buffers kept from one generation to the next."""

    def __init__(self) -> None:
        self._buffers: dict[int, tuple] = {}

    def pack(self, island: int, data: dict) -> list:
        """The buffers of ``data`` (a row of the per-generation datasets, as
        ``driver.generation_row`` gives it); valid until ``island``'s next row."""
        designs, genomes = data["designs"], data["genomes"]
        fitness, objective = data["fitness"], data["objective"]
        constraints, peaks, diverged = data["constraints"], data["peaks"], data["diverged"]
        # sized by what is there (the loop writes every element): the writer process
        # checks the size against its datasets' shapes
        n_wide = designs.size + fitness.size + objective.size + constraints.size + peaks.size + 5
        n_narrow = diverged.size + genomes.size
        bufs = self._buffers.get(island)
        if bufs is None or bufs[0].size != n_wide or bufs[2].size != n_narrow:
            wide = np.empty(n_wide)
            bufs = self._buffers[island] = (wide, wide.view(np.int64), np.empty(n_narrow, np.uint8))
        wide, ints, narrow = bufs
        _pack(
            wide,
            ints,
            narrow,
            designs,
            fitness,
            objective,
            constraints,
            peaks,
            data["new_analyses"],
            data["cache_hits"],
            data["best_index"],
            data["best_share"],
            data["wall_time"],
            diverged,
            genomes,
        )
        state = data["rng_state"]
        if len(state) > RNG_BYTES:
            raise RunLogError(f"rng_state: {len(state)} bytes, more than the {RNG_BYTES} it holds")
        return [wide, narrow, state.ljust(RNG_BYTES, b"\0")]


def warm_up() -> None:
    """Compile or load the packing loop (a row of one design)."""
    one = np.zeros((1, 1))
    RowPacker().pack(
        0,
        {
            "designs": one,
            "fitness": np.zeros(1),
            "objective": np.zeros(1),
            "constraints": one,
            "peaks": one,
            "new_analyses": 0,
            "cache_hits": 0,
            "best_index": 0,
            "best_share": 0.0,
            "wall_time": 0.0,
            "diverged": np.zeros(1, np.bool_),
            "genomes": np.zeros((1, 1), np.uint8),
            "rng_state": b"{}",
        },
    )
