"""Write a run log: made complete, then appended to a generation at a time.

File safety. The file is created with ``libver="latest"``, every dataset made up front, then
switched to SWMR (single writer, multiple readers) mode, all under a temporary name beside
it (``.NAME.XXXXXXXX.creating``) that is then renamed to the log's: the log appears complete
or not at all. After a generation is appended, every dataset is flushed and only then the
root ``generations`` attribute is bumped and the file flushed again: SWMR orders the writes
so that the file on disk is consistent at every moment, and readers trust only the first
``generations`` rows. Readers open with ``swmr=True``, so ``distga info`` reads a running or
a killed run. A killed writer leaves the superblock marked "open for writing"; ``repair``
(used by ``--resume``) copies the committed generations into a fresh file and renames it
over the old one.

A writer holds the log's lock (``lock``) from its creation or reopening to its close, and
``repair`` holds it while it works: no two processes write one log. Readers bound HDF5's
retries of a damaged metadata block (``SWMR_READ_ATTEMPTS``), so a damaged file is an error,
not a hang; ``RunReader.check_sums`` finds rows whose bytes changed after they were written.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

import h5py
import numpy as np

from . import checksums, datasets, refinement
from .checksums import CHECKSUMS
from .datasets import Rows
from .files import exists_error, file_identity, new_sibling, put_in_place
from .layout import (
    PACKED_ORDER,
    PER_GENERATION,
    RNG_BYTES,
    STATUSES,
    RunLogError,
    Shapes,
    in_use,
    rng_state_text,
)
from .lock import LogLock


class RunWriter:
    """Create a run log and append generations to it (one writer process).

    Parameters
    ----------
    path : output file; must not exist unless ``overwrite``
    attrs : root attributes (job, seed, n_ranks, ...) written at creation
    shapes : n_islands, population, genome_length, n_var, n_constraints, n_peaks and
        n_ranks (``layout.Shapes``), the fixed shapes of every dataset
    """

    def __init__(
        self,
        path: str | os.PathLike,
        attrs: dict,
        *,
        overwrite: bool = False,
        refinement_phases: tuple[str, ...] = (),
        **shapes: int,
    ) -> None:
        self.path = Path(path)
        try:
            shapes = Shapes(**shapes)
        except TypeError as e:  # a missing or unknown size
            raise TypeError(f"RunWriter: {e}; the sizes are {', '.join(Shapes._fields)}") from None
        if self.path.exists() and not self.path.is_file():
            raise RunLogError(f"{self.path}: not a regular file (a folder, device, pipe or socket)")
        if not overwrite and self.path.exists():
            raise exists_error(self.path)
        # made complete under a temporary name, then put in place: a process killed while it
        # makes the datasets (about 1 s for 200 islands) leaves no half-made log behind
        final = Path(os.path.realpath(self.path))  # through a link, its target, as "w" did
        self._lock = LogLock(final)  # held until the close: no other run replaces it
        if not self._lock.acquire():  # another run holds it: for a new log, it makes it now
            raise in_use(self.path) if overwrite else exists_error(self.path)
        try:
            self._make(final, attrs, overwrite, shapes, refinement_phases)
        except BaseException:
            self._lock.release()
            raise
        self.generations = 0

    def _make(self, final: Path, attrs: dict, overwrite: bool, shapes: Shapes, phases=()) -> None:
        """Make the log complete under a temporary name, then put it in place (with the
        hybrid's refinement datasets where ``phases`` names its phases)."""
        tmp = new_sibling(final, ".creating")
        try:
            self.f = h5py.File(tmp, "w", libver="latest")
            try:
                if phases:  # the hybrid's rows, made before the switch to SWMR
                    refinement.create(
                        self.f, phases, shapes.n_var, shapes.n_constraints, shapes.n_peaks
                    )
                self._create(attrs, shapes)
                put_in_place(tmp, final, overwrite)
                self._identity = file_identity(final)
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
            raise in_use(self.path)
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
        datasets.fit_timing(self.f, self.path, n_ranks)
        self._bind()
        self.f.swmr_mode = True
        self._identity = file_identity(self.path)

    def _create(self, attrs: dict, shapes: Shapes) -> None:
        datasets.create(self.f, attrs, shapes)
        self._bind()
        self.f.flush()
        self.f.swmr_mode = True

    def _bind(self):
        f = self.f
        self.pops = [f[f"populations/{i}"] for i in range(int(f.attrs["n_islands"]))]
        self.timing = f["timing"]
        self.best = f["best"]
        self.migrations = f["migrations"]
        # opened after the switch to SWMR, which refuses open attributes
        self._counts = refinement.Counts(f)
        self._refinement = refinement.Columns(f, self._counts) if refinement.GROUP in f else None
        self._pop_rows = [{name: Rows(g[name]) for name in PER_GENERATION} for g in self.pops]
        self._timing_rows = {name: Rows(ds) for name, ds in self.timing.items()}
        if "migration_rng_state" in f:
            self._timing_rows["migration_rng_state"] = Rows(f["migration_rng_state"])
        self._best = {name: (ds, h5py.h5t.py_create(ds.dtype)) for name, ds in self.best.items()}
        self._last_rows: dict[int, dict] = {}  # island -> its last appended row's fields
        self._bind_sums()

    def _bind_sums(self) -> None:
        """The checksum rows (a log of an earlier version has none: none are written)."""
        f = self.f
        self._sums = Rows(f[CHECKSUMS]) if CHECKSUMS in f else None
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
            self._sum_row(row)[island] = checksums.row_crc(stored[n] for n in PER_GENERATION)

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
            found_by=0,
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
        if "found_by" not in self._best:  # a log of an earlier version has no such field
            values.pop("found_by", None)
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
        self._counts.set("generations", generations)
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
        datasets.set_text(self.f, "status", status)
        datasets.set_text(self.f, "stop_reason", stop_reason)
        if flush:
            self.f.flush()

    def set_attr(self, key: str, value) -> None:
        self.f.attrs[key] = value

    def append_refinement(self, rows: dict, analyses: int) -> None:
        self._refinement.append(rows, analyses)  # a batch committed (``Columns.append``)

    def set_refined(self, design, objective, constraints, feasible) -> None:
        self._refinement.set_refined(design, objective, constraints, feasible)

    def set_analyses(self, analyses: int) -> None:
        """The root attribute ``analyses``: the run's analyses over every phase."""
        self._counts.set("analyses", analyses)

    def check_in_place(self) -> None:
        """Raise unless the log's path still names this file (not deleted, not replaced
        by another run's ``--overwrite``): the generations written since would be lost."""
        if file_identity(self.path) != self._identity:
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

    def trim_generations(self) -> None:
        """Cut the generations' datasets to the committed generations (at close or before)."""
        for rows in [*self._pop_rows, self._timing_rows]:
            for r in rows.values():
                r.trim(self.generations)
        if self._sums is not None:
            self._sums.trim(self.generations)

    def end_generations(self) -> None:
        """The last generation is committed: cut the generations' datasets to length and
        let go of them now, so the close has fewer objects to close (a generation written
        after this fails)."""
        self.trim_generations()
        self._pop_rows, self._timing_rows, self._sums, self._last_rows = [], {}, None, {}
        self.pops, self.timing = [], None

    def close(self) -> None:
        """Cut every dataset to the committed generations and close the file (then raise
        if its path no longer names it)."""
        if self.f.id.valid:
            try:
                self.trim_generations()
                if self._refinement is not None:
                    self._refinement.trim()
            finally:
                self._counts.handles.clear()
                self.f.close()
                self._lock.release()
            self.check_in_place()
