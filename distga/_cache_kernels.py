"""Compiled loops of the fitness cache (numpy and numba only).

The store is one float64 array, a row per analysed design:
``objective, constraints (m), peaks (p), diverged (0 or 1)``.

Genomes of at most 64 sites are keyed by their integer (the first site the
highest bit) in an open-addressing hash table of two arrays, ``keys`` and
``rows`` (the store row, ``EMPTY`` for a free slot), with linear probing and
Fibonacci hashing; it is kept at most half full.
"""

from __future__ import annotations

import numpy as np
from numba import njit

EMPTY = -1
_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)  # 2**64 / golden ratio


def new_table(capacity: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """An empty table ``(keys, rows)`` of ``capacity`` slots (a power of two)."""
    if capacity < 2 or capacity & (capacity - 1):
        raise ValueError(f"capacity must be a power of two >= 2; got {capacity}")
    return np.zeros(capacity, dtype=np.uint64), np.full(capacity, EMPTY, dtype=np.int64)


@njit(cache=True)
def _slot(keys, rows, key):
    """The slot holding ``key``, else the free slot where it would go."""
    mask = keys.shape[0] - 1
    bits = 0
    while (1 << bits) < keys.shape[0]:
        bits += 1
    i = np.int64((key * _MULTIPLIER) >> np.uint64(64 - bits)) & mask
    while rows[i] != EMPTY and keys[i] != key:
        i = (i + 1) & mask
    return i


@njit(cache=True)
def _key(genomes, i):
    value = np.uint64(0)
    for s in range(genomes.shape[1]):
        value = (value << np.uint64(1)) | np.uint64(genomes[i, s])
    return value


@njit(cache=True)
def plan(keys, rows, genomes):
    """Each genome's key, and the genomes to analyse: the first of every key not in the
    table (a scratch table, twice the rows' size, finds the repeats)."""
    n = genomes.shape[0]
    out = np.empty(n, dtype=np.uint64)
    todo = np.empty(n, dtype=np.int64)
    size = 2
    while size < 2 * n:
        size *= 2
    seen_keys = np.zeros(size, dtype=np.uint64)
    seen_rows = np.full(size, EMPTY, dtype=np.int64)
    k = 0
    for i in range(n):
        key = _key(genomes, i)
        out[i] = key
        if rows[_slot(keys, rows, key)] == EMPTY:
            j = _slot(seen_keys, seen_rows, key)
            if seen_rows[j] == EMPTY:
                seen_keys[j] = key
                seen_rows[j] = i
                todo[k] = i
                k += 1
    return out, todo[:k]


@njit(cache=True)
def insert(keys, rows, new_keys, base):
    """Map ``new_keys[j]`` to store row ``base + j`` unless the key is in the table.

    Returns the number of keys added; the caller keeps the table at most half full.
    """
    added = 0
    for j in range(new_keys.shape[0]):
        i = _slot(keys, rows, new_keys[j])
        if rows[i] == EMPTY:
            keys[i] = new_keys[j]
            rows[i] = base + j
            added += 1
    return added


@njit(cache=True)
def lookup(keys, rows, wanted):
    """The store row of every key in ``wanted`` (``EMPTY`` where it is not in the table)."""
    out = np.empty(wanted.shape[0], dtype=np.int64)
    for i in range(wanted.shape[0]):
        out[i] = rows[_slot(keys, rows, wanted[i])]
    return out


@njit(cache=True)
def rehash(keys, rows, capacity):
    """The table's entries in a new table of ``capacity`` slots."""
    new_keys = np.zeros(capacity, dtype=np.uint64)
    new_rows = np.full(capacity, EMPTY, dtype=np.int64)
    for i in range(keys.shape[0]):
        if rows[i] != EMPTY:
            j = _slot(new_keys, new_rows, keys[i])
            new_keys[j] = keys[i]
            new_rows[j] = rows[i]
    return new_keys, new_rows


@njit(cache=True)
def put_rows(store, base, objective, constraints, peaks, diverged):
    """Write evaluations into store rows ``base, base + 1, ...``."""
    m, p = constraints.shape[1], peaks.shape[1]
    for j in range(objective.shape[0]):
        r = base + j
        store[r, 0] = objective[j]
        for c in range(m):
            store[r, 1 + c] = constraints[j, c]
        for c in range(p):
            store[r, 1 + m + c] = peaks[j, c]
        store[r, 1 + m + p] = 1.0 if diverged[j] else 0.0


@njit(cache=True)
def take_rows(store, rows, m, p):
    """The evaluations in store ``rows``: objective, constraints, peaks, diverged."""
    n = rows.shape[0]
    objective = np.empty(n)
    constraints = np.empty((n, m))
    peaks = np.empty((n, p))
    diverged = np.empty(n, dtype=np.bool_)
    for i in range(n):
        r = rows[i]
        objective[i] = store[r, 0]
        for c in range(m):
            constraints[i, c] = store[r, 1 + c]
        for c in range(p):
            peaks[i, c] = store[r, 1 + m + c]
        diverged[i] = store[r, 1 + m + p] != 0.0
    return objective, constraints, peaks, diverged


@njit(cache=True)
def complete(keys, rows, all_keys, todo, base, store, objective, constraints, peaks, diverged):
    """Store the analyses of genomes ``todo`` from row ``base`` on and map their keys,
    then read every genome's evaluation. Returns the keys added and the evaluation."""
    added = insert(keys, rows, all_keys[todo], base)
    put_rows(store, base, objective, constraints, peaks, diverged)
    found = lookup(keys, rows, all_keys)
    return added, take_rows(store, found, constraints.shape[1], peaks.shape[1])
