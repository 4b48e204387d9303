"""The benchmark functions run and return sane figures (timings are printed, not judged)."""

import pytest
from mpi_util import REPO

from distga.bench import core_ceiling, measure, run_overhead


def test_kernel_benchmark_figures():
    r = measure(batches=(1, 8), min_seconds=0.01, starts=False)
    assert r["reference"] > 0 and set(r["fast"]) == {1, 8}
    assert all(v > 0 for v in r["fast"].values())


def test_the_reference_is_timed_on_16_designs_whatever_the_batches(monkeypatch):
    """Its rate divides by 16 designs: with batches under 16 it must still run 16."""
    import distga.model

    seen = set()
    plain = distga.model.reference_peaks

    def counted(x, *args):
        seen.add(tuple(x))
        return plain(x, *args)

    monkeypatch.setattr(distga.model, "reference_peaks", counted)
    measure(batches=(1,), min_seconds=0.0, starts=False)
    assert len(seen) == 16


def test_overhead_figures_add_up():
    o = run_overhead(str(REPO / "jobs" / "paper-active.toml"), runs=1)
    assert 0 < o["analysis"] < o["loop"] and 0 < o["share"] < 1 and o["generations"] >= 2


@pytest.mark.slow
def test_core_ceiling_runs_the_jobs_analyses_alone_and_together():
    c = core_ceiling(
        str(REPO / "jobs" / "paper-active.toml"),
        2,
        ["problem.t_end=0.5"],
        designs=4,
        seconds=0.02,
        pairs=1,
    )
    assert c["ranks"] == 2 and c["repeats"] >= 1
    assert c["alone"] > 0 and c["together"] > 0 and c["analysis_ms"] > 0
    assert c["ceiling_low"] <= c["ceiling"] <= c["ceiling_high"]
    # n x alone over the mean time together: at least n x alone over the slowest
    assert c["ceiling"] >= 2 * c["alone"] / c["together"] - 1e-12


def test_core_ceiling_reports_a_worker_that_fails():
    with pytest.raises(RuntimeError, match="did not start.*nope"):
        core_ceiling(str(REPO / "jobs" / "paper-active.toml"), 1, ["problem.nope=1"])
