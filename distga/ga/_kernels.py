"""Compiled inner loops of the GA operators (numpy and numba only).

The random numbers are always drawn by the caller from its ``numpy.random.Generator``
with the same calls as before; these loops only apply them, so the stream, and with it
every run, is the same as with the plain numpy version.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def apply_crossover(parents, cross, cuts):
    """Children of consecutive parent pairs: pair p swaps its tails from ``cuts[p]`` on."""
    children = parents.copy()
    n_pairs = cross.shape[0]
    length = parents.shape[1]
    for p in range(n_pairs):
        if cross[p]:
            a, b = 2 * p, 2 * p + 1
            for s in range(cuts[p], length):
                children[a, s] = parents[b, s]
                children[b, s] = parents[a, s]
    return children


@njit(cache=True)
def apply_mutation(genomes, draws, rate):
    """Flip every site whose uniform draw is below ``rate``."""
    out = genomes.copy()
    n, length = genomes.shape
    for i in range(n):
        for s in range(length):
            if draws[i, s] < rate:
                out[i, s] ^= 1
    return out


@njit(cache=True)
def decode_levels(genomes, n_var, bits, gray):
    """(n, n_var) integer levels of (n, n_var * bits) genomes, most significant bit first."""
    n = genomes.shape[0]
    levels = np.empty((n, n_var), dtype=np.int64)
    for i in range(n):
        for v in range(n_var):
            value = 0
            bit = 0
            for b in range(bits):
                site = genomes[i, v * bits + b]
                bit = (bit ^ site) if gray else site
                value = (value << 1) | bit
            levels[i, v] = value
    return levels


@njit(cache=True)
def genome_integers(genomes):
    """Each genome of at most 64 sites as one unsigned integer (its bits, first site highest)."""
    n, length = genomes.shape
    out = np.empty(n, dtype=np.uint64)
    for i in range(n):
        value = np.uint64(0)
        for s in range(length):
            value = (value << np.uint64(1)) | np.uint64(genomes[i, s])
        out[i] = value
    return out


@njit(cache=True)
def penalised(objective, constraints, diverged, fmax, alpha, eta):
    """``fmax - alpha f - eta sum(max(0, g))``, summed left to right; -inf where unusable."""
    n, m = constraints.shape
    y = np.empty(n)
    for i in range(n):
        penalty = 0.0
        for j in range(m):
            g = constraints[i, j]
            penalty += g if g > 0.0 else 0.0
        v = fmax - alpha * objective[i] - eta * penalty
        if diverged[i] or not np.isfinite(v):
            v = -np.inf
        y[i] = v
    return y


@njit(cache=True)
def share_of(genomes, row):
    """Fraction of the rows of ``genomes`` equal to ``genomes[row]``."""
    n, length = genomes.shape
    same = 0
    for i in range(n):
        equal = True
        for s in range(length):
            if genomes[i, s] != genomes[row, s]:
                equal = False
                break
        if equal:
            same += 1
    return same / n
