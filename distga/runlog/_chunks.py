"""Compiled loops of the run log's bulk reads (numpy and numba only).

A dataset of one chunk a generation is read as the chunks' bytes where the chunk
index says they are (``hdf5.read_rows``): each chunk copied as it is, or for h5py's
LZF filter, decompressed (the LZF format of liblzf, which h5py's filter stores without
a header). Imported only by a bulk read, so that the writer process never loads numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _lzf_into(src, at, size, out):
    """Decompress ``src[at:at + size]`` into ``out``; False unless it fills ``out``
    exactly with every reference inside what was written."""
    ip, end, op, width = at, at + size, 0, out.shape[0]
    while ip < end:
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:  # a run of ctrl + 1 literal bytes
            n = ctrl + 1
            if ip + n > end or op + n > width:
                return False
            out[op : op + n] = src[ip : ip + n]
            ip += n
            op += n
            continue
        n = ctrl >> 5  # a back reference: length, then distance
        if n == 7:
            if ip >= end:
                return False
            n += np.int64(src[ip])
            ip += 1
        if ip >= end:
            return False
        ref = op - ((ctrl & 31) << 8) - 1 - np.int64(src[ip])
        ip += 1
        n += 2
        if ref < 0 or op + n > width:
            return False
        for k in range(n):  # byte by byte: the source may overlap what is written
            out[op + k] = out[ref + k]
        op += n
    return op == width


@njit(cache=True)
def gather_rows(src, rows, offsets, sizes, compressed, out):
    """Fill ``out[rows[k]]`` (uint8 rows) from chunk ``k`` at ``src[offsets[k]:][:sizes[k]]``,
    LZF-decompressed where ``compressed[k]``; the first chunk that does not fit, else -1."""
    width = out.shape[1]
    for k in range(len(rows)):
        at, size, row = offsets[k], sizes[k], rows[k]
        if at < 0 or at + size > len(src):
            return k
        if compressed[k]:
            if not _lzf_into(src, at, size, out[row]):
                return k
        elif size != width:
            return k
        else:
            out[row, :] = src[at : at + size]
    return -1
