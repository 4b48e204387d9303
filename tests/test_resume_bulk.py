"""A resume reads its log in bulk and once: the same rows as HDF5 gives, the same
resumed history as the uninterrupted run (the cache rebuilt many generations a call)."""

import collections

import h5py
import numpy as np
import pytest
from mpi_util import REPO

from distga.cli import main
from distga.config import job_from_text
from distga.runlog import RunReader, RunWriter, reader
from distga.runlog.reader import read_rows

pytestmark = pytest.mark.slow  # real processes: the whole suite runs these, the fast tier not

JOB = str(REPO / "jobs" / "paper-active.toml")
# long enough that the cache is rebuilt in several blocks (records.RESTORE_BLOCK = 256)
TOTAL, CUT = 600, 520
ARGS = [
    "--set",
    "ga.population=12",
    "--set",
    "ga.stop_share=1.0",
    "--set",
    "ga.mutation_probability=0.05",
]
ARGS += ["--seed", "3", "--quiet"]


def _run(out, generations: int) -> None:
    args = ["run", JOB, "--out", str(out), *ARGS, "--set", f"ga.max_generations={generations}"]
    assert main(args) == 0


def _interrupt_with_room(path, generations: int) -> None:
    """Make a finished log of ``CUT`` generations one interrupted on its way to
    ``generations`` (its stored job's limit raised): a resume then goes on with it."""
    with RunReader(path) as r:
        text = r.job
    longer = job_from_text(text, [f"ga.max_generations={generations}"], stored=True)
    w = RunWriter.reopen(path, attrs={"job": longer.text()})
    w.set_status("interrupted", "signal")
    w.close()


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bulk")
    whole, cut = folder / "whole.h5", folder / "cut.h5"
    _run(whole, TOTAL)
    _run(cut, CUT)
    return whole, cut


def test_bulk_rows_are_hdf5s_rows(logs):
    whole, _ = logs
    with RunReader(whole) as r, h5py.File(whole, "r", locking=False) as f:
        n = r.generations
        got = {**r.population(0), **{f"timing/{k}": v for k, v in r.timing().items()}}
        for name, value in got.items():
            ds = f[name if "/" in name else f"populations/0/{name}"]
            want = ds[:n]
            assert value.dtype == want.dtype and np.array_equal(value, want), name
        # a part of the rows, and rows past those written (zeros, as HDF5 gives them)
        ds = f["populations/0/objective"]
        assert np.array_equal(r.dataset(0, "objective", upto=7), ds[:7])
        with open(whole, "rb") as fh:
            assert np.array_equal(read_rows(ds, n - 3, fh.fileno()), ds[: n - 3])


def test_resume_reads_each_row_once_and_gives_the_uninterrupted_history(logs, monkeypatch):
    whole, cut = logs
    _interrupt_with_room(cut, TOTAL)
    through_hdf5, bulk = collections.Counter(), collections.Counter()
    original, bulk_read = h5py.Dataset.__getitem__, reader.read_rows

    def counted(self, key):
        if self.ndim and self.shape[0] >= CUT and isinstance(key, slice):
            through_hdf5[self.name] += 1  # (about) every row, one chunk at a time
        return original(self, key)

    def counted_bulk(ds, stop, fd=None):
        bulk[ds.name] += 1
        return bulk_read(ds, stop, fd)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", counted)
    monkeypatch.setattr(reader, "read_rows", counted_bulk)
    assert main(["resume", str(cut), "--quiet"]) == 0
    monkeypatch.undo()
    # every row once in bulk (the check before the warm-up reads the whole log to test its
    # checksums, and keeps the rows for the resume); nothing a chunk at a time
    assert not through_hdf5, through_hdf5
    assert set(bulk.values()) == {1}, bulk
    names = ("genomes", "objective", "constraints", "peaks", "diverged", "new_analyses")
    assert {f"/populations/0/{k}" for k in names} <= set(bulk), bulk
    with RunReader(whole) as a, RunReader(cut) as b:
        assert a.generations == b.generations == TOTAL and a.status == b.status
        pa, pb = a.population(0), b.population(0)
        for k in pa:
            if k != "wall_time":
                assert np.array_equal(pa[k], pb[k]), k
        for k, v in a.best().items():
            assert np.array_equal(v, b.best()[k]), k


def test_rows_kept_for_a_resume_are_not_used_for_a_changed_file(logs, tmp_path):
    _, cut = logs
    path = tmp_path / "c.h5"
    path.write_bytes(cut.read_bytes())
    with RunReader(path) as r:
        r.verify(keep=True)
    (kept,) = reader._kept.values()
    kept["objective"][:] = np.nan  # what a stale copy would give
    w = RunWriter.reopen(path)
    w.set_status("interrupted", "changed")
    w.close()
    with RunReader(path) as r, h5py.File(path, "r", locking=False) as f:
        rows = r.resume_rows(0)
        assert np.array_equal(rows["objective"], f["populations/0/objective"][: r.generations])


def _one_row_copy(src, dst) -> None:
    """A copy of the log ``src`` whose per-generation datasets have one chunk a row."""
    with h5py.File(src, "r", locking=False) as a, h5py.File(dst, "w", libver="latest") as b:
        for k, v in a.attrs.items():
            b.attrs[k] = v

        def copy(name, obj):
            if isinstance(obj, h5py.Group):
                b.require_group(name)
            elif obj.ndim and obj.maxshape[0] is None and name != "migrations":
                b.create_dataset(
                    name,
                    data=obj[()],
                    maxshape=obj.maxshape,
                    chunks=(1, *obj.shape[1:]),
                    compression=obj.compression,
                )
            else:
                a.copy(obj, b, name=name)

        a.visititems(copy)


def test_logs_are_chunked_in_runs_of_rows_and_one_row_logs_still_resume(logs, tmp_path):
    whole, cut = logs
    with h5py.File(whole, "r", locking=False) as f:
        rows = {ds.name: ds.chunks[0] for ds in f["populations/0"].values()}
        rows.update({ds.name: ds.chunks[0] for ds in f["timing"].values()})
    # every dataset of a generation a row in runs of rows, but the compressed genomes
    assert rows.pop("/populations/0/genomes") == 1
    assert min(rows.values()) > 1, rows
    # a log of one chunk a row (as earlier versions wrote), resumed: the same history
    old = tmp_path / "old.h5"
    _one_row_copy(cut, old)
    with h5py.File(old, "r", locking=False) as f:
        assert f["populations/0/objective"].chunks[0] == 1
        assert f["timing/rank_busy"].chunks[0] == 1
    _interrupt_with_room(old, TOTAL)
    assert main(["resume", str(old), "--quiet"]) == 0
    with RunReader(whole) as a, RunReader(old) as b:
        b.check_sums()
        assert b.generations == TOTAL
        pa, pb = a.population(0), b.population(0)
        for k in pa:
            if k != "wall_time":
                assert np.array_equal(pa[k], pb[k]), k
