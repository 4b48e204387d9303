"""A run log's datasets: made from the layout (``create``), widened for more ranks
(``fit_timing``), and written a row at a time (``Rows``)."""

from __future__ import annotations

import os
import time

import h5py
import numpy as np

from . import checksums, refinement
from .checksums import CHECKSUMS, TIMING_ORDER
from .layout import (
    FORMAT,
    FORMAT_VERSION,
    PER_GENERATION,
    RANK_TIMING,
    RNG_BYTES,
    Shapes,
    chunk_rows,
)
from .reader import read_rows


class Rows:
    """Fast row writes to a dataset whose first axis is the generation (low-level h5py).

    The extent grows in blocks of ``BLOCK`` rows (an extent change is a metadata
    update, as costly as the write itself); rows past the commit marker are not
    part of the run, and ``trim`` cuts the extent to the committed rows at close.
    A row that is a whole unfiltered chunk is written as that chunk (no selection,
    no chunk cache, so the commit's flush has nothing of it left to write); the
    others go through a selection with the memory type made once.
    """

    BLOCK = 64
    __slots__ = ("ds", "tail", "dtype", "mtype", "mspace", "fspace", "length", "zeros", "count")

    def __init__(self, ds: h5py.Dataset) -> None:
        self.ds = ds
        self.tail = ds.shape[1:]
        self.dtype = ds.dtype
        self.mtype = h5py.h5t.py_create(self.dtype)
        whole = ds.chunks == (1, *self.tail) and ds.id.get_create_plist().get_nfilters() == 0
        self.mspace = None if whole else h5py.h5s.create_simple((1, *self.tail))
        self.length = ds.shape[0]
        self.fspace = ds.id.get_space()
        self.zeros = (0,) * len(self.tail)
        self.count = int(np.prod(self.tail, dtype=np.int64))

    def put(self, row: int, value) -> None:
        dsid = self.ds.id
        if row >= self.length:
            self.length = (row // self.BLOCK + 1) * self.BLOCK
            dsid.set_extent((self.length, *self.tail))
            self.fspace = dsid.get_space()
        arr = np.ascontiguousarray(value, dtype=self.dtype).reshape((1, *self.tail))
        if self.mspace is None:
            dsid.write_direct_chunk((row, *self.zeros), arr)
            return
        self.fspace.select_hyperslab((row, *self.zeros), (1, *self.tail))
        dsid.write(self.mspace, self.fspace, arr, mtype=self.mtype)

    def trim(self, rows: int) -> None:
        if self.length != rows:
            self.ds.id.set_extent((rows, *self.tail))
            self.length = rows
            self.fspace = self.ds.id.get_space()


def create(f: h5py.File, attrs: dict, shapes: Shapes) -> None:
    """Make a new log's root attributes and every dataset of ``layout`` in ``f``."""
    n_islands, n_var, genome_length = shapes.n_islands, shapes.n_var, shapes.genome_length
    n_constraints, n_peaks = shapes.n_constraints, shapes.n_peaks
    f.attrs["format"] = FORMAT
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["status"] = "running"
    f.attrs["stop_reason"] = ""
    f.attrs["generations"] = 0
    f.attrs["n_islands"] = n_islands
    f.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    refinement.ensure_analyses(f)
    for k, v in attrs.items():
        f.attrs[k] = v
    dims = dict(P=shapes.population, L=genome_length, V=n_var, M=n_constraints, K=n_peaks)
    for i in range(n_islands):
        _population(f.create_group(f"populations/{i}"), dims, n_islands)
    _timing(f.create_group("timing"), shapes.n_ranks)
    _best(f.create_group("best"), n_var, genome_length, n_constraints, n_peaks)
    _tables(f, n_islands, genome_length)


def _population(g: h5py.Group, dims: dict, n_islands: int) -> None:
    """A population's per-generation datasets: rows of the shapes their keys say."""
    for name, (key, dtype, comp) in PER_GENERATION.items():
        tail = tuple(dims[c] for c in key)
        g.create_dataset(
            name,
            shape=(0, *tail),
            maxshape=(None, *tail),
            chunks=(chunk_rows(tail, dtype, comp is not None, n_islands), *tail),
            dtype=dtype,
            compression=comp,
        )


def _timing(t: h5py.Group, n_ranks: int) -> None:
    for name in RANK_TIMING:
        t.create_dataset(
            name,
            shape=(0, n_ranks),
            maxshape=(None, n_ranks),
            chunks=(chunk_rows((n_ranks,), np.float64), n_ranks),
            dtype=np.int64 if name == "rank_designs" else np.float64,
        )
    for name, dtype in (("master_overhead", np.float64), ("n_ranks", np.int64)):
        t.create_dataset(
            name, shape=(0,), maxshape=(None,), chunks=(chunk_rows((), dtype),), dtype=dtype
        )


def _best(b: h5py.Group, n_var: int, genome_length: int, n_constraints: int, n_peaks: int):
    b.create_dataset("design", data=np.full(n_var, np.nan))
    b.create_dataset("genome", data=np.zeros(genome_length, np.uint8))
    b.create_dataset("constraints", data=np.full(n_constraints, np.nan))
    b.create_dataset("peaks", data=np.full(n_peaks, np.nan))
    for name, dtype in (
        ("objective", np.float64),
        ("fitness", np.float64),
        ("generation", np.int64),
        ("population", np.int64),
        ("feasible", np.bool_),
        ("found_by", np.uint8),  # 0: the GA found it, 1: the refinement's grid search
    ):
        b.create_dataset(name, data=np.zeros((), dtype))


def _tables(f: h5py.File, n_islands: int, genome_length: int) -> None:
    """The migrations (and in island runs their RNG states) and the checksums."""
    if n_islands > 1:  # the migrations' own random stream, for resuming island runs
        f.create_dataset(
            "migration_rng_state",
            shape=(0,),
            maxshape=(None,),
            chunks=(64,),
            dtype=f"S{RNG_BYTES}",
        )
    mig = np.dtype(
        [
            ("generation", np.int64),
            ("source", np.int64),
            ("target", np.int64),
            ("objective", np.float64),
            ("genome", np.uint8, (genome_length,)),
        ]
    )
    f.create_dataset("migrations", shape=(0,), maxshape=(None,), chunks=(256,), dtype=mig)
    k = checksums.width(n_islands)
    f.create_dataset(
        CHECKSUMS,
        shape=(0, k),
        maxshape=(None, k),
        chunks=(chunk_rows((k,), np.uint32), k),
        dtype=np.uint32,
    )


def fit_timing(f: h5py.File, path, n_ranks: int | None) -> None:
    """Make room in ``timing/`` of the log ``f`` (at ``path``) for ``n_ranks`` ranks: new
    datasets, so before the switch to SWMR mode. Earlier rows are widened with zeros."""
    t = f["timing"]
    if "n_ranks" not in t:  # a log from before the per-generation rank count
        before = int(f.attrs["n_ranks"])
        rows = t["master_overhead"].shape[0]
        t.create_dataset(
            "n_ranks", data=np.full(rows, before, np.int64), maxshape=(None,), chunks=(1,)
        )
    width = t["rank_busy"].shape[1]
    if n_ranks is None or n_ranks <= width:
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        olds = {name: read_rows(t[name], t[name].shape[0], fd) for name in RANK_TIMING}
    finally:
        os.close(fd)
    for name, old in olds.items():
        del t[name]
        new = np.zeros((old.shape[0], n_ranks), old.dtype)
        new[:, :width] = old
        # runs of rows: one chunk a row would be written one at a time (seconds for a
        # long log); appends go through a selection, as fast
        chunks = (chunk_rows((n_ranks,), old.dtype), n_ranks)
        t.create_dataset(name, data=new, maxshape=(None, n_ranks), chunks=chunks)
    if CHECKSUMS in f:  # the timing rows' checksums, of their widened rows
        sums = f[CHECKSUMS]
        n = min(sums.shape[0], t["rank_busy"].shape[0])
        sums[:n, len(f["populations"])] = checksums.rows_crc([t[k] for k in TIMING_ORDER], n)


def set_text(f: h5py.File, key: str, value: str) -> None:
    """Overwrite the text attribute ``key`` of ``f`` in place (a new one through
    ``attrs``, which deletes and writes it again: several times the metadata work)."""
    name = key.encode()
    if h5py.h5a.exists(f.id, name):
        attr = h5py.h5a.open(f.id, name)
        ftype = attr.get_type()
        if isinstance(ftype, h5py.h5t.TypeStringID) and ftype.is_variable_str():
            attr.write(np.array(value, dtype=h5py.string_dtype()))
            return
    f.attrs[key] = value
