"""Read a run log, finished, running or killed, in bulk and with bounded waits."""

from __future__ import annotations

import ctypes
import functools
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import h5py
import numpy as np

from . import checksums, refinement
from .checksums import CHECKSUMS
from .layout import (
    DAMAGED,
    FORMAT,
    FORMAT_VERSION,
    PER_GENERATION,
    RESUME_FIELDS,
    RunLogError,
    plain,
)
from .lock import locked

T = TypeVar("T")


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
            f"{p}: format_version {plain(version)!r} is not one this distga reads "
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
    """``_open_swmr``, tried again while the log's writer is alive (``read_retrying``):
    between its open and its switch to SWMR mode (milliseconds) a writer's log refuses
    SWMR readers."""
    try:
        return read_retrying(p, lambda: _open_swmr(p))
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
            self.attrs = {k: plain(v) for k, v in self.f.attrs.items()}
            self.generations = int(self.attrs["generations"])
            self.n_islands = int(self.attrs.get("n_islands", 1))
            for i in range(self.n_islands):
                g = self.f[f"populations/{i}"]
                for name in PER_GENERATION:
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
        return {name: self._rows(g[name], n) for name in PER_GENERATION}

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
        return {k: plain(v[()]) for k, v in self.f["best"].items()}

    def refinement(self) -> dict[str, np.ndarray] | None:
        """The hybrid's committed refinement rows (``runlog.refinement``), None if none."""
        return refinement.read(self.f)

    @property
    def refines(self) -> bool:
        """Whether the run refines its GA's designs (a hybrid run's log)."""
        return refinement.GROUP in self.f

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
        """Raise ``RunLogError`` naming the first committed generation (or refinement
        row) whose rows do not match their checksums (a log without checksums, of an
        earlier version, passes).
        ``pops``: the populations' rows, if already read (``population(i)``)."""
        n = self.generations
        if pops is None and CHECKSUMS in self.f and n:
            pops = [self.population(i) for i in range(self.n_islands)]
        bad = checksums.first_bad_part(
            self.f, n, [[p[k] for k in PER_GENERATION] for p in pops or []], self._rows
        )
        if bad is None:
            bad = refinement.first_bad_row(self.f)
        if bad is not None:
            raise RunLogError(
                f"{self.path}: corrupted: {bad} does not match its checksum "
                "(bytes changed after it was written)"
            )

    def rng_state(self, island: int, generation: int) -> dict:
        """The RNG state right after ``generation`` (1-based) of ``island``."""
        raw = self.f[f"populations/{island}/rng_state"][generation - 1]
        return json.loads(raw.rstrip(b"\0").decode())
