"""Repair a killed run log: copy its committed generations into a fresh, closed file."""

from __future__ import annotations

import os
from pathlib import Path

import h5py

from . import refinement
from .checksums import CHECKSUMS
from .files import new_sibling, put_in_place
from .layout import (
    DiskFull,
    disk_full,
    in_use,
    no_space,
)
from .lock import LogLock
from .reader import RunReader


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
        raise in_use(path)
    try:
        return _repair(path)
    finally:
        lock.release()


def _repair(path: Path) -> int:
    if _closed_clean(path):
        with RunReader(path) as r:
            return r.generations
    try:
        tmp = new_sibling(path, ".repair")
    except OSError as e:
        if no_space(e):
            raise _repair_full(path) from None
        raise
    try:
        n = _copy_committed(path, tmp)
        put_in_place(tmp, path, overwrite=True)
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
