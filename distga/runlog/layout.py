"""The run log's layout: its datasets, its constants and its errors.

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
                           generation, population, feasible, found_by (0: the GA,
                           1: the refinement's grid search after generation; absent
                           from logs of earlier versions)
    /migrations            (M,) table: generation, source, target, genome, objective
    /checksums             (G, n_islands + 4) uint32: each generation's CRC-32s
                           (``checksums``; absent from logs of earlier versions)

The format's constants and the order of a row on its way to the writer process
(``PACKED_ORDER``); the writer is ``writer``, the reader ``reader``, the repair of a
killed log ``repair``.
"""

from __future__ import annotations

import errno
import json
import os
import struct
from typing import NamedTuple

import h5py
import numpy as np

from .lock import locked

FORMAT = "distga-run"
FORMAT_VERSION = 1
STATUSES = ("running", "converged", "max_generations", "target_reached", "interrupted", "failed")
UNFINISHED = (
    "running",
    "interrupted",
    "failed",
)  # the statuses of a run that a resume goes on with
RNG_BYTES = 512


class Shapes(NamedTuple):
    """The fixed sizes of a log's datasets (``RunWriter``'s keyword arguments)."""

    n_islands: int
    population: int
    genome_length: int
    n_var: int
    n_constraints: int
    n_peaks: int
    n_ranks: int


PER_GENERATION = {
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
RANK_TIMING = ("rank_busy", "rank_comm", "rank_idle", "rank_designs")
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


# how a population row's fields travel to the writer process, in this order, so that
# every field is aligned: the 8-byte arrays, the numbers (one a generation), the 1-byte
# arrays, then the RNG state
KINDS = ("wide", "scalar", "narrow", "rng")


def field_kind(name: str) -> str:
    """The kind (``KINDS``) of the per-generation dataset ``name``."""
    key, dtype, _ = PER_GENERATION[name]
    if name == "rng_state":
        return "rng"
    if not key:
        return "scalar"
    return "wide" if np.dtype(dtype).itemsize == 8 else "narrow"


# the order of a population row's fields on their way to the writer process
PACKED_ORDER = tuple(sorted(PER_GENERATION, key=lambda name: KINDS.index(field_kind(name))))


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


def in_use(path) -> LogInUse:
    """The refusal of a log whose lock another run's writer holds."""
    return LogInUse(
        f"{path}: the run log is in use: another run's writer holds its lock; "
        "a run in progress cannot be replaced or written into"
    )


def refuse_in_use(path: str | os.PathLike) -> None:
    """Raise ``LogInUse`` where another run's writer holds the lock of the log ``path``:
    a resume asks first, before it reads a log that another process may be writing."""
    if locked(path):
        raise in_use(path)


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


# what a resume reads of each population: every committed row of these (its cache is
# rebuilt from them) and the total of ``new_analyses``; of the rest only the last RNG state
RESUME_FIELDS = ("genomes", "objective", "constraints", "peaks", "diverged")


def plain(v):
    """An attribute's or a scalar dataset's value as a Python value (text, a number)."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v
