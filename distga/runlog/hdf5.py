"""HDF5 run log writer and reader.

Layout (``format`` = "distga-run")::

    /                      attrs: format, format_version, job (TOML text as run), seed,
                           n_ranks, n_islands, status, stop_reason, generations (commit
                           marker, written last), versions (JSON), mpi_library,
                           problem (JSON), names (JSON), compile_seconds, created
    /populations/<i>/      genomes (G, P, L) uint8, designs (G, P, n_var), fitness,
                           objective, diverged (G, P), constraints (G, P, m),
                           peaks (G, P, p), new_analyses, cache_hits, best_index,
                           best_share, wall_time (G,), rng_state (G,) JSON bytes
    /timing/               rank_busy, rank_comm, rank_idle (G, n_ranks) [s],
                           rank_designs (G, n_ranks), master_overhead (G,) [s],
                           n_ranks (G,): the ranks each generation ran on (a run
                           resumed on more ranks widens the others; fewer: zeros)
    /best/                 design, genome, objective, constraints, peaks,
                           generation, population, feasible
    /migrations            (M,) table: generation, source, target, genome, objective
    /checksums             (G, n_islands + 4) uint32: each generation's CRC-32s
                           (``checksums``; absent from logs of earlier versions)

File safety. The file is created with ``libver="latest"``, every dataset made
up front, then switched to SWMR (single writer, multiple readers) mode, all under
a temporary name beside it (``.NAME.XXXXXXXX.creating``) that is then renamed to
the log's: the log appears complete or not at all. After
a generation is appended, every dataset is flushed and only then the root
``generations`` attribute is bumped and the file flushed again: SWMR orders the
writes so that the file on disk is consistent at every moment, and readers
trust only the first ``generations`` rows. Readers open with ``swmr=True``, so
``distga info`` reads a running or a killed run. A killed writer leaves the
superblock marked "open for writing"; ``repair`` (used by ``--resume``) copies
the committed generations into a fresh file and renames it over the old one.

A writer holds the log's lock (``lock``) from its creation or reopening to its close,
and ``repair`` holds it while it works: no two processes write one log. Readers
bound HDF5's retries of a damaged metadata block (``SWMR_READ_ATTEMPTS``), so a
damaged file is an error, not a hang; ``RunReader.check_sums`` finds rows whose
bytes changed after they were written.
"""

from __future__ import annotations

import ctypes
import errno
import functools
import json
import os
import secrets
import stat
import struct
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import h5py
import numpy as np

from . import checksums, refinement
from .checksums import CHECKSUMS, TIMING_ORDER
from .lock import LogLock, locked

T = TypeVar("T")
FORMAT = "distga-run"
FORMAT_VERSION = 1
STATUSES = ("running", "converged", "max_generations", "target_reached", "interrupted", "failed")
UNFINISHED = (
    "running",
    "interrupted",
    "failed",
)  # the statuses of a run that a resume goes on with
RNG_BYTES = 512

_PER_GENERATION = {
    # name: (trailing shape key, dtype, compression)
    "genomes": ("PL", np.uint8, "lzf"),
    "designs": ("PV", np.float64, None),
    "fitness": ("P", np.float64, None),
    "objective": ("P", np.float64, None),
    "diverged": ("P", np.bool_, None),
    "constraints": ("PM", np.float64, None),
    "peaks": ("PK", np.float64, None),
    "new_analyses": ("", np.int64, None),
    "cache_hits": ("", np.int64, None),
    "best_index": ("", np.int64, None),
    "best_share": ("", np.float64, None),
    "wall_time": ("", np.float64, None),
    "rng_state": ("", f"S{RNG_BYTES}", None),
}
_TIMING = ("rank_busy", "rank_comm", "rank_idle", "rank_designs")
# Per-generation datasets are chunked in runs of rows of about this many bytes (shared
# by the islands; at most CHUNK_ROWS rows): a resume reads a long log in few chunks. An
# unfiltered chunk is rewritten in place as rows are added, its committed rows with the
# same bytes, so a killed writer never changes them; a compressed one would move, so it
# keeps one row. A chunk is allocated whole: the budget bounds a short run's file.
CHUNK_BYTES = 16 * 1024
CHUNK_ROWS = 64


def chunk_rows(tail: tuple, dtype, compressed: bool = False, islands: int = 1) -> int:
    """The rows of a chunk of a per-generation dataset of rows of shape ``tail``."""
    if compressed:
        return 1
    row = int(np.prod(tail, dtype=np.int64)) * np.dtype(dtype).itemsize
    return max(1, min(CHUNK_ROWS, CHUNK_BYTES // islands // max(row, 1)))


_MIGRATION_FIELDS = ("generation", "source", "target", "objective")


# the order of a population row's fields on their way to the writer process: the 8-byte fields,
# then the 1-byte ones, then the RNG state, so that every field is aligned
PACKED_ORDER = (
    "designs",
    "fitness",
    "objective",
    "constraints",
    "peaks",
    "new_analyses",
    "cache_hits",
    "best_index",
    "best_share",
    "wall_time",
    "diverged",
    "genomes",
    "rng_state",
)
assert sorted(PACKED_ORDER) == sorted(_PER_GENERATION)


# a PCG64 state as the run's process sends it: the tag, then state and increment (128-bit,
# little-endian), has_uint32 and uinteger; the writer stores it as the JSON text of
# ``bit_generator.state`` (formatting two 128-bit integers is the costlier half of it)
PCG64_TAG = b"\x01"
_PCG64 = struct.Struct("<16s16sBI")


def pack_rng_state(state: dict) -> bytes:
    """A ``bit_generator.state`` for the run log's ``rng_state``: PCG64 packed, any
    other generator as its JSON text (``rng_state_text`` turns both into the JSON)."""
    if state.get("bit_generator") == "PCG64" and state.keys() == _PCG64_KEYS:
        s = state["state"]
        return PCG64_TAG + _PCG64.pack(
            s["state"].to_bytes(16, "little"),
            s["inc"].to_bytes(16, "little"),
            state["has_uint32"],
            state["uinteger"],
        )
    return json.dumps(state).encode()


_PCG64_KEYS = {"bit_generator", "state", "has_uint32", "uinteger"}


def rng_state_text(field: bytes) -> bytes:
    """The JSON text of a state from ``pack_rng_state`` (``json.loads`` gives the state)."""
    if field[:1] != PCG64_TAG:
        return field
    state, inc, has_uint32, uinteger = _PCG64.unpack_from(field, 1)
    return (
        f'{{"bit_generator": "PCG64", "state": {{"state": {int.from_bytes(state, "little")}, '
        f'"inc": {int.from_bytes(inc, "little")}}}, "has_uint32": {has_uint32}, '
        f'"uinteger": {uinteger}}}'
    ).encode()


def library_versions() -> dict[str, str]:
    return {"h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version}


class RunLogError(Exception):
    """A run log that cannot be used: missing, foreign, truncated or inconsistent."""


class LogInUse(RunLogError):
    """Another process took the run log first: it made the log that this run was to make,
    or it writes (or repairs) the log that this run was to resume. The other run goes
    on unharmed; this one is refused, in one line (the command exits 2)."""


def _in_use(path) -> LogInUse:
    """The refusal of a log whose lock another run's writer holds."""
    return LogInUse(
        f"{path}: the run log is in use: another run's writer holds its lock; "
        "a run in progress cannot be replaced or written into"
    )


def refuse_in_use(path: str | os.PathLike) -> None:
    """Raise ``LogInUse`` where another run's writer holds the lock of the log ``path``:
    a resume asks first, before it reads a log that another process may be writing."""
    if locked(path):
        raise _in_use(path)


class DiskFull(RunLogError):
    """A write to the run log found no space left on its device (or the quota used up)."""


_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


def no_space(exc: BaseException) -> bool:
    """Whether ``exc`` is a full device or quota (h5py passes the C errno on, and names
    it in its message)."""
    if isinstance(exc, OSError) and exc.errno in _NO_SPACE:
        return True
    text = str(exc)
    return "No space left on device" in text or "Disk quota exceeded" in text


def disk_full(path, doing: str) -> DiskFull:
    """The one-line error for a full device met while ``doing`` something to ``path``."""
    return DiskFull(f"{path}: no space left on the device {doing}")


# what h5py, json and the readers raise on a damaged log (a missing or short dataset or
# attribute, bytes that do not decode): readers report them as a damaged run log
DAMAGED = (LookupError, OSError, RuntimeError, ValueError, TypeError)


class _Rows:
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


class RunWriter:
    """Create a run log and append generations to it (one writer process).

    Parameters
    ----------
    path : output file; must not exist unless ``overwrite``
    attrs : root attributes (job, seed, n_ranks, ...) written at creation
    n_islands, population, genome_length, n_var, n_constraints, n_peaks, n_ranks :
        the fixed shapes of every dataset
    """

    def __init__(
        self,
        path: str | os.PathLike,
        attrs: dict,
        *,
        n_islands: int,
        population: int,
        genome_length: int,
        n_var: int,
        n_constraints: int,
        n_peaks: int,
        n_ranks: int,
        overwrite: bool = False,
        refinement_phases: tuple[str, ...] = (),
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_file():
            raise RunLogError(f"{self.path}: not a regular file (a folder, device, pipe or socket)")
        if not overwrite and self.path.exists():
            raise _exists(self.path)
        # made complete under a temporary name, then put in place: a process killed while it
        # makes the datasets (about 1 s for 200 islands) leaves no half-made log behind
        final = Path(os.path.realpath(self.path))  # through a link, its target, as "w" did
        self._lock = LogLock(final)  # held until the close: no other run replaces it
        if not self._lock.acquire():
            raise _in_use(self.path)
        shapes = (n_islands, population, genome_length, n_var, n_constraints, n_peaks, n_ranks)
        try:
            self._make(final, attrs, overwrite, shapes, refinement_phases)
        except BaseException:
            self._lock.release()
            raise
        self.generations = 0

    def _make(self, final: Path, attrs: dict, overwrite: bool, shapes: tuple, phases=()) -> None:
        """Make the log complete under a temporary name, then put it in place (with the
        hybrid's refinement datasets where ``phases`` names its phases)."""
        tmp = _new_sibling(final, ".creating")
        try:
            self.f = h5py.File(tmp, "w", libver="latest")
            try:
                if phases:  # the hybrid's rows, made before the switch to SWMR
                    refinement.create(self.f, phases, *shapes[3:6])
                self._create(attrs, *shapes)
                _put_in_place(tmp, final, overwrite)
                self._identity = _file_identity(final)
            except BaseException:
                try:
                    self.f.close()
                except Exception:  # a full disk can fail the close too; keep the first error
                    pass
                raise
        except BaseException:
            if os.path.isfile(tmp):  # nothing half-made left (and nothing else removed)
                os.unlink(tmp)
            raise

    @classmethod
    def reopen(
        cls, path: str | os.PathLike, attrs: dict | None = None, n_ranks: int | None = None
    ) -> RunWriter:
        """Open an existing, cleanly closed run log to append to it; ``attrs`` are set
        before the switch to SWMR mode (which allows no new attributes or datasets).

        ``n_ranks``: the rank count of the run that goes on, which may differ from the
        one before: the per-rank timing datasets grow to the larger of the two (earlier
        generations read zero for ranks they did not have; narrower rows are padded
        with zeros), and ``timing/n_ranks`` records each generation's count.
        """
        self = cls.__new__(cls)
        self.path = Path(path)
        self._lock = LogLock(self.path)
        if not self._lock.acquire():
            raise _in_use(self.path)
        try:
            self._reopen(attrs, n_ranks)
        except BaseException:
            self._lock.release()
            raise
        return self

    def _reopen(self, attrs: dict | None, n_ranks: int | None) -> None:
        self.f = h5py.File(self.path, "r+", libver="latest")
        self.generations = int(self.f.attrs["generations"])
        for k, v in (attrs or {}).items():
            self.f.attrs[k] = v
        # running from here on, on disk before the reopen is answered: a check made
        # meanwhile (another host's --resume) sees a run in progress
        self.set_status("running", flush=False)
        refinement.ensure_analyses(self.f)
        self._fit_timing(n_ranks)
        self._bind()
        self.f.swmr_mode = True
        self._identity = _file_identity(self.path)

    def _create(
        self, attrs, n_islands, population, genome_length, n_var, n_constraints, n_peaks, n_ranks
    ):
        f = self.f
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
        dims = {
            "P": population,
            "L": genome_length,
            "V": n_var,
            "M": n_constraints,
            "K": n_peaks,
            "": None,
        }
        for i in range(n_islands):
            g = f.create_group(f"populations/{i}")
            for name, (key, dtype, comp) in _PER_GENERATION.items():
                tail = tuple(dims[c] for c in key)
                g.create_dataset(
                    name,
                    shape=(0, *tail),
                    maxshape=(None, *tail),
                    chunks=(chunk_rows(tail, dtype, comp is not None, n_islands), *tail),
                    dtype=dtype,
                    compression=comp,
                )
        t = f.create_group("timing")
        for name in _TIMING:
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
        b = f.create_group("best")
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
        ):
            b.create_dataset(name, data=np.zeros((), dtype))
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
        self._bind()
        f.flush()
        f.swmr_mode = True

    def _fit_timing(self, n_ranks: int | None) -> None:
        """Make room in ``timing/`` for ``n_ranks`` ranks (before SWMR: new datasets)."""
        t = self.f["timing"]
        if "n_ranks" not in t:  # a log from before the per-generation rank count
            before = int(self.f.attrs["n_ranks"])
            rows = t["master_overhead"].shape[0]
            t.create_dataset(
                "n_ranks", data=np.full(rows, before, np.int64), maxshape=(None,), chunks=(1,)
            )
        width = t["rank_busy"].shape[1]
        if n_ranks is None or n_ranks <= width:
            return
        fd = os.open(self.path, os.O_RDONLY)
        try:
            olds = {name: read_rows(t[name], t[name].shape[0], fd) for name in _TIMING}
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
        self._sum_timing_again()

    def _sum_timing_again(self) -> None:
        """The timing rows' checksums, after their rows were widened with zeros."""
        if CHECKSUMS not in self.f:
            return
        sums, t = self.f[CHECKSUMS], self.f["timing"]
        n = min(sums.shape[0], t["rank_busy"].shape[0])
        col = len(self.f["populations"])
        sums[:n, col] = checksums.rows_crc([t[name] for name in TIMING_ORDER], n)

    def _bind(self):
        f = self.f
        self.pops = [f[f"populations/{i}"] for i in range(int(f.attrs["n_islands"]))]
        self.timing = f["timing"]
        self.best = f["best"]
        self.migrations = f["migrations"]
        self._pop_rows = [{name: _Rows(g[name]) for name in _PER_GENERATION} for g in self.pops]
        self._timing_rows = {name: _Rows(ds) for name, ds in self.timing.items()}
        if "migration_rng_state" in f:
            self._timing_rows["migration_rng_state"] = _Rows(f["migration_rng_state"])
        self._best = {name: (ds, h5py.h5t.py_create(ds.dtype)) for name, ds in self.best.items()}
        self._marker = None  # opened after the switch to SWMR, which refuses open attributes
        self._last_rows: dict[int, dict] = {}  # island -> its last appended row's fields
        self._bind_sums()

    def _bind_sums(self) -> None:
        """The checksum rows (a log of an earlier version has none: none are written)."""
        f = self.f
        self._sums = _Rows(f[CHECKSUMS]) if CHECKSUMS in f else None
        self._pending: dict[int, np.ndarray] = {}  # row -> its checksums, until committed
        self._mig_total = (0, 0)  # migration records committed, and their CRC-32
        n = int(f.attrs["generations"])
        if self._sums is not None and n:
            last = f[CHECKSUMS][n - 1]
            k = len(self.pops)
            self._mig_total = (int(last[k + 2]), int(last[k + 3]))

    def _sum_row(self, row: int) -> np.ndarray:
        if row not in self._pending:
            self._pending[row] = np.zeros(self._sums.tail[0], np.uint32)
        return self._pending[row]

    def _put_sums(self, generations: int) -> None:
        """Write the checksums of the rows that ``generations`` commits."""
        count, crc = self._mig_total
        k = len(self.pops)
        for row in sorted(r for r in self._pending if r < generations):
            sums = self._pending.pop(row)
            sums[k + 2], sums[k + 3] = count, crc
            self._sums.put(row, sums)

    def append_population_packed(self, island: int, row: int, payload: bytes) -> None:
        """Write generation ``row`` (0-based) of population ``island``, its fields packed
        in ``PACKED_ORDER``; not yet committed."""
        rows = self._pop_rows[island]
        need = sum(r.count * r.dtype.itemsize for r in rows.values())
        if need != len(payload):
            raise RunLogError(
                f"a packed row of population {island} holds {len(payload)} bytes, "
                f"not the {need} its datasets need"
            )
        offset, fields, stored = 0, {}, {}
        for name in PACKED_ORDER:
            r = rows[name]
            fields[name] = v = np.frombuffer(payload, r.dtype, count=r.count, offset=offset)
            if name == "rng_state":
                v = np.array([rng_state_text(v.tobytes())], dtype=r.dtype)  # all its bytes
            r.put(row, v)
            stored[name] = v
            offset += r.count * r.dtype.itemsize
        self._last_rows[island] = fields
        if self._sums is not None:
            self._sum_row(row)[island] = checksums.row_crc(stored[n] for n in _PER_GENERATION)

    def set_best_from_row(self, island: int, index: int, generation: int, feasible: bool) -> None:
        """``set_best`` with design ``index`` of the population row last appended to
        ``island``, found in generation ``generation``."""
        f = self._last_rows.get(island)
        if f is None:
            raise RunLogError(f"population {island} has no appended row to take the best from")

        def part(name, width):
            return f[name][index * width : (index + 1) * width]

        r = self._pop_rows[island]
        self.set_best(
            design=part("designs", r["designs"].tail[1]),
            genome=part("genomes", r["genomes"].tail[1]),
            objective=f["objective"][index],
            fitness=f["fitness"][index],
            constraints=part("constraints", r["constraints"].tail[1]),
            peaks=part("peaks", r["peaks"].tail[1]),
            generation=generation,
            population=island,
            feasible=feasible,
        )

    def append_timing(self, row: int, timing, master_overhead: float) -> None:
        t = self._timing_rows
        n = len(timing.busy)
        width = t["rank_busy"].tail[0]
        if n > width:
            raise RunLogError(
                f"timing of {n} ranks, but the log has room for {width} (reopen it with n_ranks)"
            )
        stored = []
        for name, v in (
            ("rank_busy", timing.busy),
            ("rank_comm", timing.comm),
            ("rank_idle", timing.idle),
            ("rank_designs", timing.designs),
        ):
            if n < width:  # a resumed run on fewer ranks than before
                v = np.concatenate([v, np.zeros(width - n, t[name].dtype)])
            t[name].put(row, v)
            stored.append(np.asarray(v, t[name].dtype))
        t["master_overhead"].put(row, master_overhead)
        t["n_ranks"].put(row, n)
        if self._sums is not None:
            stored += [np.float64(master_overhead), np.int64(n)]
            self._sum_row(row)[len(self.pops)] = checksums.row_crc(stored)

    def append_migration_rng(self, row: int, state: bytes) -> None:
        self._timing_rows["migration_rng_state"].put(row, state)
        if self._sums is not None:
            stored = np.array(state, dtype=f"S{RNG_BYTES}")
            self._sum_row(row)[len(self.pops) + 1] = checksums.row_crc([stored])

    def append_migrations(self, records: list[tuple]) -> None:
        """Append migrations ``(generation, source, target, objective, genome)``."""
        if not records:
            return
        m = self.migrations
        start = m.shape[0]
        m.resize(start + len(records), axis=0)
        arr = np.zeros(len(records), dtype=m.dtype)
        for i, (gen, src, dst, obj, genome) in enumerate(records):
            arr[i] = (gen, src, dst, obj, genome)
        m[start:] = arr
        count, crc = self._mig_total
        self._mig_total = (count + len(arr), zlib.crc32(arr, crc))

    def set_best(self, **values) -> None:
        for k, v in values.items():
            ds, mtype = self._best[k]
            arr = np.ascontiguousarray(v, dtype=ds.dtype)
            ds.id.write(h5py.h5s.ALL, h5py.h5s.ALL, arr, mtype=mtype)

    def commit(self, generations: int) -> None:
        """Flush the generation's data, then bump the ``generations`` marker and flush again.

        The first flush puts every row on disk before the marker that makes
        readers trust them; the second puts the marker on disk.
        """
        self._mark(generations)
        self.f.flush()

    def _mark(self, generations: int) -> None:
        """Flush the rows written so far, then set the marker (not yet flushed)."""
        if self._sums is not None:
            self._put_sums(generations)
        self.f.flush()
        if self._marker is None:
            self._marker = h5py.h5a.open(self.f.id, b"generations")
        self._marker.write(np.array(generations, dtype=np.int64))
        self.generations = generations

    def finish(self, generations: int | None, status: str, stop_reason: str = "") -> None:
        """``commit(generations)`` (unless None), ``set_status`` and ``close`` in one pass:
        the rows go to disk before the marker, as in ``commit``; the marker, the status
        and the datasets cut to length then go with the close's own flush (one flush
        fewer than the three calls)."""
        try:
            if generations is not None:
                self._mark(generations)
            self.set_status(status, stop_reason, flush=False)
        finally:
            self.close()

    def set_status(self, status: str, stop_reason: str = "", flush: bool = True) -> None:
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}")
        self._set_text("status", status)
        self._set_text("stop_reason", stop_reason)
        if flush:
            self.f.flush()

    def set_attr(self, key: str, value) -> None:
        self.f.attrs[key] = value

    def append_refinement(self, rows: dict, analyses: int) -> None:
        """Commit a batch of the hybrid's refinement (``refinement.append``)."""
        refinement.append(self.f, rows, analyses)

    def set_refined(self, design, objective, constraints, feasible) -> None:
        refinement.set_refined(self.f, design, objective, constraints, feasible)

    def set_analyses(self, analyses: int) -> None:
        """The root attribute ``analyses``: the run's analyses over every phase."""
        refinement.set_count(self.f, "analyses", analyses)

    def _set_text(self, key: str, value: str) -> None:
        """Overwrite the text attribute ``key`` in place (a new one through ``attrs``,
        which deletes and writes it again: several times the metadata work)."""
        name = key.encode()
        if h5py.h5a.exists(self.f.id, name):
            attr = h5py.h5a.open(self.f.id, name)
            ftype = attr.get_type()
            if isinstance(ftype, h5py.h5t.TypeStringID) and ftype.is_variable_str():
                attr.write(np.array(value, dtype=h5py.string_dtype()))
                return
        self.f.attrs[key] = value

    def check_in_place(self) -> None:
        """Raise unless the log's path still names this file (not deleted, not replaced
        by another run's ``--overwrite``): the generations written since would be lost."""
        if _file_identity(self.path) != self._identity:
            raise RunLogError(
                f"{self.path}: the run log was deleted or replaced by another process while "
                "this run wrote it; what this run wrote since is lost"
            )

    def heartbeat(self) -> None:
        """Touch the file (a writer on another host is alive while it changes), after
        ``check_in_place``."""
        self.check_in_place()
        try:
            os.utime(self.path)
        except OSError:  # read-only now: the next write says so
            pass

    def close(self) -> None:
        """Cut every dataset to the committed generations and close the file (then raise
        if its path no longer names it)."""
        if self.f.id.valid:
            try:
                for rows in [*self._pop_rows, self._timing_rows]:
                    for r in rows.values():
                        r.trim(self.generations)
                if self._sums is not None:
                    self._sums.trim(self.generations)
                refinement.trim(self.f)
            finally:
                self._marker = None
                self.f.close()
                self._lock.release()
            self.check_in_place()


def _file_identity(path) -> tuple[int, int] | None:
    """The device and inode that ``path`` names, None if it names nothing."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _new_sibling(path: Path, suffix: str) -> str:
    """A new empty file ``.NAME.XXXXXXXX<suffix>`` beside ``path``, with the permissions a
    file made there gets (the umask's, where ``mkstemp`` would give 0600)."""
    while True:
        # the log's name cut short, so that a long one (up to 255 bytes) still leaves room
        name = os.path.join(path.parent, f".{path.name[:32]}.{secrets.token_hex(4)}{suffix}")
        try:
            os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return name
        except FileExistsError:
            continue


def _put_in_place(tmp: str, final: Path, overwrite: bool) -> None:
    """Rename the made log ``tmp`` to ``final``: with ``overwrite`` over it, with its
    permissions; else only if ``final`` does not exist (a hard link, which fails if it
    does, then the name dropped)."""
    if overwrite:
        try:  # the replaced log's permissions (a group's shared log stays the group's)
            os.chmod(tmp, stat.S_IMODE(os.stat(final).st_mode))
        except OSError:  # none there: the umask's
            pass
        os.replace(tmp, final)
        return
    try:
        os.link(tmp, final)
    except FileExistsError:
        raise _exists(final) from None
    except OSError:  # a file system without hard links: check, then rename
        if final.exists():
            raise _exists(final) from None
        os.replace(tmp, final)
        return
    os.unlink(tmp)


def _exists(path) -> LogInUse:
    return LogInUse(
        f"{path}: the run log exists: another run made it first (that run goes on); this "
        "one did not start"
    )


# what a resume reads of each population: every committed row of these (its cache is
# rebuilt from them) and the total of ``new_analyses``; of the rest only the last RNG state
RESUME_FIELDS = ("genomes", "objective", "constraints", "peaks", "diverged")


def read_rows(ds: h5py.Dataset, stop: int, fd: int | None = None) -> np.ndarray:
    """Rows ``[0, stop)`` of a dataset whose first axis is the generation, in bulk.

    HDF5 reads a dataset one chunk at a time, some 10-150 us each (a 20,000 generation
    log of one chunk a row took seconds a dataset). Here the chunk index is walked once
    (``chunk_iter``), each chunk's bytes are read from the file ``fd`` as they are, and
    put in place together: unfiltered chunks of any number of rows, and LZF-compressed
    chunks of one row, decompressed by a compiled loop. Another filter or layout, or an
    h5py without ``chunk_iter``, goes through HDF5. Rows never written read as zeros,
    as HDF5 gives them.
    """
    tail = ds.shape[1:]
    plist = ds.id.get_create_plist()
    filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    rows_per = ds.chunks[0] if ds.chunks and ds.chunks[1:] == tail else 0
    if (
        fd is None
        or stop <= 0
        or not (rows_per == 1 or (rows_per > 1 and not filters))
        or filters not in ([], [h5py.h5z.FILTER_LZF])
        or not hasattr(ds.id, "chunk_iter")
    ):
        return ds[:stop]
    where: list[tuple[int, int, int, int]] = []
    ds.id.chunk_iter(
        lambda c: where.append((c.chunk_offset[0], c.byte_offset, c.size, c.filter_mask))
    )
    # row, file offset, size, filter mask of each chunk: contiguous columns (one compiled
    # version of the loop for every call)
    at = np.array(where, dtype=np.int64).reshape(-1, 4)
    rows, offsets, sizes, masks = (np.ascontiguousarray(c) for c in at[at[:, 0] < stop].T)
    out = np.zeros((stop, *tail), ds.dtype)
    raw = out.view(np.uint8).reshape(stop, -1)
    if filters:  # LZF: a compiled loop (numba, which the writer process never loads)
        from ._chunks import gather_rows

        # one read a chunk (a map of the file would fault a page in for each, slower)
        data = [os.pread(fd, n, at) for at, n in zip(offsets.tolist(), sizes.tolist())]
        got = np.fromiter(map(len, data), np.int64, len(data))
        src = np.frombuffer(b"".join(data), np.uint8)
        starts = np.concatenate([[0], np.cumsum(got)[:-1]]).astype(np.int64)
        bad = gather_rows(src, rows, starts, got, (masks & 1) == 0, raw)
    else:
        bad = _place_chunks(fd, raw, rows, offsets, sizes, rows_per)
    if bad >= 0:
        raise RunLogError(f"{ds.name}: the chunk of row {rows[bad]} cannot be read (damaged)")
    return out if out.dtype.isnative else out.astype(out.dtype.newbyteorder("="))


def _place_chunks(fd: int, raw: np.ndarray, rows, offsets, sizes, rows_per: int) -> int:
    """Read unfiltered chunks of ``rows_per`` rows each (first rows ``rows``, at
    ``offsets`` in the file ``fd``) straight into ``raw``'s rows; the index of the first
    chunk that is not whole, or -1."""
    width, stop = raw.shape[1], raw.shape[0]
    wrong = np.flatnonzero(sizes != rows_per * width)
    if len(wrong):
        return int(wrong[0])
    for i, (first, at) in enumerate(zip(rows.tolist(), offsets.tolist())):
        n = min(rows_per, stop - first)
        if os.preadv(fd, [raw[first : first + n]], at) != n * width:
            return i
    return -1


def _open_read(path) -> h5py.File:
    p = Path(path)
    if not p.exists():
        raise RunLogError(f"{p}: no such file")
    if p.is_dir():
        raise RunLogError(f"{p}: is a folder, not a run log")
    if not os.access(p, os.R_OK):
        raise RunLogError(f"{p}: cannot be read (permission denied)")
    if not h5py.is_hdf5(p):
        raise RunLogError(f"{p}: not an HDF5 file (or truncated)")
    _check_end(p)
    f = _open_swmr_live(p)
    try:
        fmt, version = f.attrs.get("format"), f.attrs.get("format_version")
    except DAMAGED as e:  # a damaged root group: a KeyError from h5py too
        f.close()
        raise RunLogError(f"{p}: truncated or corrupt HDF5 file ({e})") from None
    if fmt != FORMAT:
        f.close()
        raise RunLogError(f"{p}: not a distga run log (attribute 'format' is not {FORMAT!r})")
    if not (isinstance(version, (int, np.integer)) and 1 <= version <= FORMAT_VERSION):
        f.close()
        raise RunLogError(
            f"{p}: format_version {_plain(version)!r} is not one this distga reads "
            f"(1..{FORMAT_VERSION}); a newer distga wrote it?"
        )
    return f


# A SWMR reader reads a metadata block again while its checksum fails (a writer may be
# writing it), sleeping 1, 2, 4 ... ns between tries: HDF5's default of 100 tries sleeps
# for ever on a damaged block. 26 tries sleep 67 ms in all, far longer than a flush.
SWMR_READ_ATTEMPTS = 26
TRUNCATED_TRIES = 5  # a live log can look truncated for a moment: looked at this often
TRUNCATED_PAUSE = 0.02  # seconds between the looks


def _check_end(p: Path) -> None:
    """Raise for a truncated file. A plain open checks the file's end (a SWMR open does
    not); a live log, being written, can look truncated for a moment, so a log whose
    writer holds its lock is not judged, and another is looked at again before."""
    for attempt in range(TRUNCATED_TRIES):
        try:
            h5py.File(p, "r", locking=False).close()
            return
        except OSError as e:
            if "truncated" not in str(e):
                return  # marked open for writing: a live writer, or a killed one
            if locked(p):
                return
            if attempt + 1 == TRUNCATED_TRIES:
                raise RunLogError(f"{p}: truncated HDF5 file ({e})") from None
        time.sleep(TRUNCATED_PAUSE)


@functools.lru_cache(maxsize=1)
def _read_attempts_setter():
    """HDF5's ``H5Pset_metadata_read_attempts`` (h5py does not wrap it), looked up
    through h5py's own module, linked to the very library h5py uses; None if absent."""
    try:
        fn = ctypes.CDLL(h5py.h5p.__file__).H5Pset_metadata_read_attempts
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int64, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


LIVE_TRIES = 5  # a read of a live log that fails is tried this often
LIVE_PAUSE = 0.1  # seconds between the tries


def _open_swmr_live(p: Path) -> h5py.File:
    """``_open_swmr``, tried again while the log's writer is alive: between its open and
    its switch to SWMR mode (milliseconds) a writer's log refuses SWMR readers."""
    for _ in range(LIVE_TRIES - 1):
        try:
            return _open_swmr(p)
        except (OSError, RuntimeError, ValueError):
            if not locked(p):
                break
        time.sleep(LIVE_PAUSE)
    try:
        return _open_swmr(p)
    except (OSError, RuntimeError, ValueError) as e:
        raise RunLogError(
            f"{p}: cannot be opened as a run log, truncated or corrupt ({e})"
        ) from None


def _open_swmr(p: Path) -> h5py.File:
    """Open ``p`` read-only as a SWMR reader that gives up on a damaged metadata block
    within ``SWMR_READ_ATTEMPTS`` tries, instead of for ever."""
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_fclose_degree(h5py.h5f.CLOSE_WEAK)  # h5py's own: a second open must match
    fapl.set_file_locking(False, True)
    setter = _read_attempts_setter()
    if setter is not None:
        setter(fapl.id, SWMR_READ_ATTEMPTS)
    flags = h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ
    return h5py.File(h5py.h5f.open(os.fsencode(p), flags, fapl=fapl))


def read_retrying(path: str | os.PathLike, read: Callable[[], T]) -> T:
    """``read()``, tried again after a pause where it fails on a log whose writer is alive
    (holds its lock): a live log can be misread for a moment, so such a failure is not
    trusted until it repeats. A log with no live writer fails at once."""
    for _ in range(LIVE_TRIES - 1):
        try:
            return read()
        except (RunLogError, *DAMAGED):
            if not locked(path):
                raise
        time.sleep(LIVE_PAUSE)
    return read()


# the rows a ``verify(keep=True)`` read, for the resume that follows in this process:
# (file version, island) -> rows; ``resume_rows`` takes them (one resume's worth at most)
_kept: dict[tuple, dict[str, np.ndarray]] = {}


class RunReader:
    """Read a run log, finished, running or killed: only committed generations are shown.

    ``populations(i)`` and ``timing()`` return dicts of numpy arrays cut to the
    committed ``generations``.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.f = _open_read(self.path)
        self._fd = None  # the file for ``read_rows``, opened at the first bulk read
        try:
            self.attrs = {k: _plain(v) for k, v in self.f.attrs.items()}
            self.generations = int(self.attrs["generations"])
            self.n_islands = int(self.attrs.get("n_islands", 1))
            for i in range(self.n_islands):
                g = self.f[f"populations/{i}"]
                for name in _PER_GENERATION:
                    if g[name].shape[0] < self.generations:
                        raise RunLogError(
                            f"{self.path}: dataset {g[name].name} shorter than "
                            f"the {self.generations} committed generations"
                        )
        except RunLogError:
            self.f.close()
            raise
        except (KeyError, OSError, RuntimeError, ValueError) as e:
            self.f.close()
            raise RunLogError(f"{self.path}: truncated or inconsistent run log ({e})") from None

    def __enter__(self) -> RunReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self.f.id.valid:
            self.f.close()

    def _rows(self, ds: h5py.Dataset, n: int) -> np.ndarray:
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY)
        return read_rows(ds, n, self._fd)

    def refresh(self) -> int:
        """Re-open the file to see generations committed since; the new count."""
        self.close()
        self.__init__(self.path)
        return self.generations

    @property
    def job(self) -> str:
        return self.attrs["job"]

    @property
    def status(self) -> str:
        return self.attrs["status"]

    @property
    def names(self) -> list[str]:
        return json.loads(self.attrs["names"])

    def population(self, island: int = 0, upto: int | None = None) -> dict[str, np.ndarray]:
        g = self.f[f"populations/{island}"]
        n = self.generations if upto is None else min(upto, self.generations)
        return {name: self._rows(g[name], n) for name in _PER_GENERATION}

    def dataset(self, island: int, name: str, upto: int | None = None) -> np.ndarray:
        n = self.generations if upto is None else min(upto, self.generations)
        return self._rows(self.f[f"populations/{island}/{name}"], n)

    def timing(self) -> dict[str, np.ndarray]:
        n = self.generations
        return {name: self._rows(ds, n) for name, ds in self.f["timing"].items()}

    def resume_rows(self, island: int = 0) -> dict[str, np.ndarray]:
        """What a resume reads of population ``island``: every committed row of
        ``RESUME_FIELDS`` and ``new_analyses``, in bulk. Taken from ``verify(keep=True)``
        of the same unchanged file in this process if it read them (read once, not twice)."""
        kept = _kept.pop((self._version(), island), None)
        if kept is not None:
            return kept
        g = self.f[f"populations/{island}"]
        return {
            name: self._rows(g[name], self.generations) for name in (*RESUME_FIELDS, "new_analyses")
        }

    def _version(self) -> tuple:
        """The file's identity and state (an unchanged file keeps it)."""
        st = os.stat(self.path)
        return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, self.generations)

    def best(self) -> dict:
        return {k: _plain(v[()]) for k, v in self.f["best"].items()}

    def refinement(self) -> dict[str, np.ndarray] | None:
        """The hybrid's committed refinement rows (``runlog.refinement``), None if none."""
        return refinement.read(self.f)

    def refined(self) -> dict | None:
        """The refined design off the grid, None where there is none (yet)."""
        return refinement.read_refined(self.f)

    @property
    def analyses(self) -> int:
        """The run's analyses over every phase: the generations' and the refinement's."""
        n = sum(int(self.dataset(i, "new_analyses").sum()) for i in range(self.n_islands))
        rows = self.refinement()
        return n + (int(rows["analysed"].sum()) if rows is not None else 0)

    def migrations(self) -> np.ndarray:
        m = self.f["migrations"][()]
        return m[m["generation"] <= self.generations]

    def migration_rng_state(self, generation: int) -> dict:
        """The migrations' RNG state right after ``generation`` (island runs)."""
        raw = self.f["migration_rng_state"][generation - 1]
        return json.loads(raw.rstrip(b"\0").decode())

    def verify(self, keep: bool = False) -> None:
        """Read everything a resume reads (``resume_rows``, the best design, the RNG
        states): ``RunLogError`` names a part that a damaged file cannot give, or a
        generation that does not match its checksum. ``keep``:
        hold the rows read for this process's resume (``resume_rows`` takes them)."""
        _kept.clear()
        try:
            version = self._version()
            # a log with checksums is read whole, once: the resume's rows come from it
            full = CHECKSUMS in self.f and self.generations
            pops = []
            for i in range(self.n_islands):
                if full:
                    pops.append(self.population(i))
                    rows = {k: pops[-1][k] for k in (*RESUME_FIELDS, "new_analyses")}
                else:
                    rows = self.resume_rows(i)
                if keep:
                    _kept[version, i] = rows
                if self.generations:
                    self.rng_state(i, self.generations)
            self.best()
            self.migrations()
            if self.n_islands > 1 and self.generations:
                self.migration_rng_state(self.generations)
            json.loads(self.attrs["names"])
            self.check_sums(pops if full else None)
        except DAMAGED as e:
            _kept.clear()
            raise RunLogError(f"{self.path}: a damaged run log ({type(e).__name__}: {e})") from None

    def check_sums(self, pops: list[dict] | None = None) -> None:
        """Raise ``RunLogError`` naming the first committed generation whose rows do not
        match their checksums (a log without checksums, of an earlier version, passes).
        ``pops``: the populations' rows, if already read (``population(i)``)."""
        n = self.generations
        if pops is None and CHECKSUMS in self.f and n:
            pops = [self.population(i) for i in range(self.n_islands)]
        bad = checksums.first_bad_part(
            self.f, n, [[p[k] for k in _PER_GENERATION] for p in pops or []], self._rows
        )
        if bad is not None:
            raise RunLogError(
                f"{self.path}: corrupted: {bad} does not match its checksum "
                "(bytes changed after it was written)"
            )

    def rng_state(self, island: int, generation: int) -> dict:
        """The RNG state right after ``generation`` (1-based) of ``island``."""
        raw = self.f[f"populations/{island}/rng_state"][generation - 1]
        return json.loads(raw.rstrip(b"\0").decode())


def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def repair(path: str | os.PathLike) -> int:
    """Rewrite ``path`` with only its committed generations, clean and closed.

    Needed before appending to a file whose writer was killed (its superblock
    still says "open for writing"). Writes a sibling temporary file and renames
    it over the original (through a link, over the file it points to; with the
    original's permissions); returns the number of generations kept. A log that
    its writer closed, cut to its committed generations, is left as it is.
    """
    path = Path(os.path.realpath(path))
    lock = LogLock(path)  # no writer may reopen it while its copy is made and put in place
    if not lock.acquire():
        raise _in_use(path)
    try:
        return _repair(path)
    finally:
        lock.release()


def _repair(path: Path) -> int:
    if _closed_clean(path):
        with RunReader(path) as r:
            return r.generations
    try:
        tmp = _new_sibling(path, ".repair")
    except OSError as e:
        if no_space(e):
            raise _repair_full(path) from None
        raise
    try:
        n = _copy_committed(path, tmp)
        _put_in_place(tmp, path, overwrite=True)
    except BaseException as e:
        if os.path.isfile(tmp):  # a full disk: nothing half-written left beside the log
            os.unlink(tmp)
        if no_space(e):
            raise _repair_full(path) from None
        raise
    return n


def _repair_full(path) -> DiskFull:
    return disk_full(
        path,
        "for the repaired copy of the killed run's log (made beside it); the log is as it "
        "was: free some space and resume again",
    )


def _closed_clean(path: Path) -> bool:
    """Whether the log at ``path`` was closed by its writer (a plain open refuses a file
    still marked open for writing) with every row past its commit marker cut away."""
    try:
        f = h5py.File(path, "r", locking=False)
    except OSError:
        return False
    with f:
        n = int(f.attrs["generations"])
        groups = [f[f"populations/{i}"] for i in range(int(f.attrs.get("n_islands", 1)))]
        lengths = [ds.shape[0] for g in [*groups, f["timing"]] for ds in g.values()]
        for name in ("migration_rng_state", CHECKSUMS):
            if name in f:
                lengths.append(f[name].shape[0])
        m = f["migrations"]
        cut = set(refinement.rows_past_marker(f)) <= {0}
        return cut and set(lengths) <= {n} and (m.shape[0] == 0 or int(m["generation"].max()) <= n)


_COPIED = ("populations", "timing", "best", "migrations", "migration_rng_state")


def _copy_committed(path: Path, tmp: str) -> int:
    """Copy the log at ``path`` into the new file ``tmp``, cut to its committed
    generations; their number."""
    with RunReader(path) as r:
        n = r.generations
        with h5py.File(tmp, "w", libver="latest") as out:
            for k, v in r.f.attrs.items():
                out.attrs[k] = v
            for name in (*_COPIED, CHECKSUMS, refinement.GROUP, refinement.REFINED):
                if name in r.f:
                    r.f.copy(r.f[name], out, name=name)
            for i in range(r.n_islands):
                for ds in out[f"populations/{i}"].values():
                    ds.resize(n, axis=0)
            for ds in out["timing"].values():
                ds.resize(n, axis=0)
            for name in ("migration_rng_state", CHECKSUMS):
                if name in out:
                    out[name].resize(n, axis=0)
            m = out["migrations"]
            m.resize(int((m[()]["generation"] <= n).sum()), axis=0)
            refinement.trim(out)
    return n
