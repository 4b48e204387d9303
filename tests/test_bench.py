"""The benchmark functions run and return sane figures (timings are printed, not judged)."""

from mpi_util import REPO

from distga.bench import measure, run_overhead


def test_kernel_benchmark_figures():
    r = measure(batches=(1, 8), min_seconds=0.01, starts=False)
    assert r["reference"] > 0 and set(r["fast"]) == {1, 8}
    assert all(v > 0 for v in r["fast"].values())


def test_overhead_figures_add_up():
    o = run_overhead(str(REPO / "jobs" / "paper-active.toml"), runs=1)
    assert 0 < o["analysis"] < o["loop"] and 0 < o["share"] < 1 and o["generations"] >= 2
