"""Per-generation checksums of a run log: a CRC-32 of every row as stored.

The writer computes them from the values it writes and stores them at each commit,
before the commit marker, in the dataset ``checksums`` (G, n_islands + 4) uint32:

    column i < n_islands    population i's row: its datasets' bytes in the order of
                            ``layout.PER_GENERATION``
    column n_islands        the timing row: ``TIMING_ORDER``
    column n_islands + 1    the ``migration_rng_state`` row (island runs; else 0)
    column n_islands + 2    the number of migration records committed so far
    column n_islands + 3    the CRC-32 of those records, in order

A reader recomputes them from what it reads: a row that HDF5 returns without an error
but with other bytes than were written (a bit flip, bytes written over the file) is
found, with its generation. Logs of earlier versions have no ``checksums`` and are
read as before. HDF5 guards its own metadata with checksums (``libver="latest"``).
"""

from __future__ import annotations

import zlib

import numpy as np

CHECKSUMS = "checksums"
ROWS_BYTES = 4 << 20  # rows are joined to be summed this many bytes at a time
TIMING_ORDER = ("rank_busy", "rank_comm", "rank_idle", "rank_designs", "master_overhead", "n_ranks")


def width(n_islands: int) -> int:
    """The number of columns of ``checksums`` for ``n_islands`` populations."""
    return n_islands + 4


def row_crc(values) -> int:
    """The CRC-32 of one row: each value's bytes (contiguous arrays as stored), in order."""
    crc = 0
    for v in values:
        if not (type(v) is np.ndarray and v.flags.c_contiguous):  # most are: no copy
            v = np.ascontiguousarray(v)
        crc = zlib.crc32(v, crc)
    return crc


def rows_crc(arrays: list[np.ndarray], n: int) -> np.ndarray:
    """The CRC-32 of each of the first ``n`` rows of ``arrays`` taken together (the row
    ``r`` of each, in order): what ``row_crc`` gave each row as it was written."""
    out = np.zeros(n, np.uint32)
    if n == 0:
        return out
    parts = [np.ascontiguousarray(a[:n]).view(np.uint8).reshape(n, -1) for a in arrays]
    width = sum(p.shape[1] for p in parts)
    step = max(1, ROWS_BYTES // max(width, 1))
    buf = np.empty((min(step, n), width), np.uint8)  # a few rows joined at a time, reused
    for start in range(0, n, step):
        m = min(step, n - start)
        np.concatenate([p[start : start + m] for p in parts], axis=1, out=buf[:m])
        out[start : start + m] = [zlib.crc32(r) for r in buf[:m]]
    return out


def first_bad_part(f, n: int, pops: list[list[np.ndarray]], read=None) -> str | None:
    """The first part of the open run log ``f`` whose checksum fails, in words, or None
    (none does, or the log has no checksums). ``n``: its committed generations;
    ``pops``: each population's first ``n`` rows, its datasets in the checksums' order;
    ``read(ds, n)``: the first ``n`` rows of a dataset (the reader's bulk read)."""
    if CHECKSUMS not in f or n == 0:
        return None
    read = read or (lambda ds, n: ds[:n])
    sums = read(f[CHECKSUMS], n)
    if sums.shape[0] < n:
        return f"the checksums of generations {sums.shape[0] + 1}..{n} (missing)"
    k = len(pops)
    for i, arrays in enumerate(pops):
        row = first_bad_row(arrays, sums[:, i])
        if row is not None:
            return f"generation {row + 1} of population {i}"
    t = f["timing"]
    row = first_bad_row([read(t[name], n) for name in TIMING_ORDER], sums[:, k])
    if row is not None:
        return f"the timing of generation {row + 1}"
    if "migration_rng_state" in f:
        row = first_bad_row([f["migration_rng_state"][:n]], sums[:, k + 1])
        if row is not None:
            return f"the migration RNG state of generation {row + 1}"
    count, crc = int(sums[n - 1, k + 2]), int(sums[n - 1, k + 3])
    records = f["migrations"][:count] if count else np.zeros(0, np.uint8)
    if len(records) < count or zlib.crc32(np.ascontiguousarray(records)) != crc:
        return "the migrations table"
    return None


def first_bad_row(arrays: list[np.ndarray], sums: np.ndarray) -> int | None:
    """The first row (0-based) whose CRC-32 differs from ``sums``, None if none does."""
    bad = np.flatnonzero(rows_crc(arrays, len(sums)) != sums)
    return int(bad[0]) if bad.size else None
