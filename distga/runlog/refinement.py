"""The hybrid's refinement in the run log: one row an evaluated design, committed a batch
at a time, and the refined design.

Layout::

    /refinement/   designs (R, n_var), objective (R,), constraints (R, m), peaks (R, p),
                   diverged, feasible, analysed (R,) bool (False: a cache hit),
                   phase (R,) uint8 (index into the attribute ``phases``),
                   step (R,) int64 (the batch: rows of one step were asked for together),
                   island (R,) int32 (the population whose elites the batch refines),
                   generation (R,) int32 (the GA's generation the batch came after),
                   checksum (R,) uint32 (the CRC-32 of the row's values as stored, in
                   ``COLUMNS``' order; absent from logs of earlier versions)
    /refined/      design (n_var), objective, constraints (m), feasible: the best design
                   off the grid (NaN until the refinement ends)
    / attrs        refinement_rows (the commit marker: readers trust that many rows),
                   analyses (the run's analyses over every phase)

The rows are written, flushed, and only then ``refinement_rows`` is raised, as the
generations' marker is.
"""

from __future__ import annotations

import h5py
import numpy as np

from . import checksums

GROUP = "refinement"
REFINED = "refined"
MARKER = "refinement_rows"
CHECKSUM = "checksum"
COLUMNS = {
    # name: (tail shape key, dtype)
    "designs": ("V", np.float64),
    "objective": ("", np.float64),
    "constraints": ("M", np.float64),
    "peaks": ("K", np.float64),
    "diverged": ("", np.bool_),
    "feasible": ("", np.bool_),
    "analysed": ("", np.bool_),
    "phase": ("", np.uint8),
    "step": ("", np.int64),
    "island": ("", np.int32),
    "generation": ("", np.int32),
}


def create(f: h5py.File, phases: tuple[str, ...], n_var: int, n_constraints: int, n_peaks: int):
    """Make the refinement's datasets and markers (before the switch to SWMR)."""
    dims = {"V": n_var, "M": n_constraints, "K": n_peaks, "": None}
    g = f.create_group(GROUP)
    g.attrs["phases"] = ",".join(phases)
    for name, (key, dtype) in COLUMNS.items():
        tail = tuple(dims[c] for c in key if dims[c] is not None)
        g.create_dataset(
            name, shape=(0, *tail), maxshape=(None, *tail), chunks=(256, *tail), dtype=dtype
        )
    g.create_dataset(CHECKSUM, shape=(0,), maxshape=(None,), chunks=(256,), dtype=np.uint32)
    r = f.create_group(REFINED)
    r.create_dataset("design", data=np.full(n_var, np.nan))
    r.create_dataset("objective", data=np.array(np.nan))
    r.create_dataset("constraints", data=np.full(n_constraints, np.nan))
    r.create_dataset("feasible", data=np.zeros((), np.bool_))
    f.attrs[MARKER] = 0


def ensure_analyses(f: h5py.File) -> None:
    """The root attribute ``analyses`` (before SWMR: a log of an earlier version lacks it)."""
    if "analyses" not in f.attrs:
        f.attrs["analyses"] = np.int64(0)


class Counts:
    """The integer root attributes of an open log (the markers, ``analyses``), each
    overwritten in place (allowed under SWMR) through a handle opened at its first
    write: SWMR refuses to start while attributes are open, and an attribute's lookup
    costs as much as a batch's rows."""

    def __init__(self, f: h5py.File) -> None:
        self.f = f
        self.handles: dict[str, h5py.h5a.AttrID] = {}

    def set(self, name: str, value: int) -> None:
        attr = self.handles.get(name)
        if attr is None:
            attr = self.handles[name] = h5py.h5a.open(self.f.id, name.encode())
        attr.write(np.array(value, dtype=np.int64))


class Columns:
    """The refinement's datasets of an open log, bound once, written through low-level
    h5py (a dataset looked up by name, and a high-level slice write, each cost as much
    as the rows)."""

    def __init__(self, f: h5py.File, counts: Counts) -> None:
        g = f[GROUP]
        self.f, self.counts = f, counts
        # a log of an earlier version has no island column, and no checksums (none written)
        self.columns = [(n, g[n], h5py.h5t.py_create(g[n].dtype)) for n in COLUMNS if n in g]
        self.sums = None
        if CHECKSUM in g:
            self.sums = (CHECKSUM, g[CHECKSUM], h5py.h5t.py_create(g[CHECKSUM].dtype))
        r = f[REFINED]
        self.refined = [
            (r[n], h5py.h5t.py_create(r[n].dtype))
            for n in ("design", "objective", "constraints", "feasible")
        ]
        self.rows = int(f.attrs[MARKER])  # kept here: its read costs as much as the rows

    def all(self):
        """The bound columns, the checksums' too."""
        return self.columns if self.sums is None else [*self.columns, self.sums]

    def append(self, rows: dict, analyses: int) -> int:
        """Write a batch of rows after the committed ones, flush, then raise the marker
        and the analyses count and flush again; the rows committed after it."""
        start, n = self.rows, len(rows["objective"])
        columns = self.all()
        arrays = [np.ascontiguousarray(rows[name], dtype=ds.dtype) for name, ds, _ in self.columns]
        if self.sums is not None:
            arrays.append(checksums.rows_crc(arrays, n))
        for (_, ds, mtype), arr in zip(columns, arrays):
            tail = ds.shape[1:]
            dsid = ds.id
            dsid.set_extent((start + n, *tail))
            if n:
                fspace = dsid.get_space()
                fspace.select_hyperslab((start, *(0,) * len(tail)), (n, *tail))
                dsid.write(h5py.h5s.create_simple(arr.shape), fspace, arr, mtype=mtype)
        self.f.flush()
        self.counts.set(MARKER, start + n)
        self.counts.set("analyses", analyses)
        self.f.flush()
        self.rows = start + n
        return self.rows

    def set_refined(self, design, objective, constraints, feasible) -> None:
        """Write the refined design; the next commit or the close puts it on disk (a
        run killed before then has not finished: its resume writes it again)."""
        values = (
            np.asarray(design, np.float64),
            np.array(objective, np.float64),
            np.asarray(constraints, np.float64),
            np.array(feasible, np.bool_),
        )
        for (ds, mtype), v in zip(self.refined, values):
            ds.id.write(h5py.h5s.ALL, h5py.h5s.ALL, np.ascontiguousarray(v), mtype=mtype)

    def trim(self) -> None:
        """Cut the rows past the marker (``trim``; only a failed append leaves any),
        through the bound datasets."""
        for _, ds, _ in self.all():
            if ds.shape[0] != self.rows:
                ds.id.set_extent((self.rows, *ds.shape[1:]))


def trim(f: h5py.File) -> None:
    """Cut the rows past the marker (at close, and in a repaired copy)."""
    if GROUP in f:
        n = int(f.attrs[MARKER])
        for ds in f[GROUP].values():
            if ds.shape[0] != n:
                ds.resize(n, axis=0)


def rows_past_marker(f: h5py.File) -> list[int]:
    """Each refinement dataset's rows past the commit marker (none in a cleanly closed log)."""
    if GROUP not in f:
        return []
    return [ds.shape[0] - int(f.attrs[MARKER]) for ds in f[GROUP].values()]


def read(f: h5py.File) -> dict[str, np.ndarray] | None:
    """The committed rows (None: a log without a refinement), with ``phases``."""
    if GROUP not in f:
        return None
    n = int(f.attrs[MARKER])
    g = f[GROUP]
    out = {name: g[name][:n] for name in COLUMNS if name in g}
    out.setdefault("island", np.zeros(n, np.int32))  # logs before these columns
    out.setdefault("generation", np.zeros(n, np.int32))
    out["phases"] = tuple(str(g.attrs["phases"]).split(","))
    return out


def read_refined(f: h5py.File) -> dict | None:
    """The refined design (None: no refinement in this log, or not finished)."""
    if REFINED not in f:
        return None
    r = f[REFINED]
    out = {k: r[k][()] for k in ("design", "objective", "constraints", "feasible")}
    if not np.isfinite(out["objective"]):
        return None
    out["objective"] = float(out["objective"])
    out["feasible"] = bool(out["feasible"])
    return out


def first_bad_row(f: h5py.File) -> str | None:
    """The first committed refinement row whose values do not match its checksum, in
    words, or None (none, or a log without refinement checksums)."""
    if GROUP not in f or CHECKSUM not in f[GROUP]:
        return None
    g, rows = f[GROUP], read(f)
    n = len(rows["objective"])
    sums = g[CHECKSUM][:n]
    if len(sums) < n:
        return f"the checksums of refinement rows {len(sums)}..{n - 1} (missing)"
    bad = checksums.first_bad_row([rows[name] for name in COLUMNS if name in g], sums)
    if bad is None:
        return None
    return f"refinement row {bad} (step {int(rows['step'][bad])})"
