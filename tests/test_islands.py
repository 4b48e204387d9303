"""Island model: pure migration logic, and the same run on 1, 2 and 4 ranks."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from mpi_util import REPO, run

from distga.cli import main
from distga.ga import Encoding, FitnessConfig, GAConfig, assess
from distga.islands import merge, migrate, replacement_slots, topology_edges
from distga.islands.migration import choose_emigrants
from distga.problems import AnalyticProblem
from distga.runlog import RunReader

JOB = str(REPO / "jobs" / "islands-ring.toml")
QUICK = [
    "--set",
    "ga.population=24",
    "--set",
    "ga.max_generations=12",
    "--set",
    "islands.migration_interval=3",
    "--quiet",
]


def _islands(k=3, n=10, seed=0):
    prob = AnalyticProblem(4)
    enc = Encoding(prob.lower, prob.upper, 6)
    cfg = GAConfig(population=n)
    rng = np.random.default_rng(seed)
    gens = []
    for _ in range(k):
        g = enc.random(rng, n)
        gens.append(assess(1, g, enc, prob.evaluate(enc.decode(g)), cfg, FitnessConfig()))
    return gens, enc, cfg


def test_topologies():
    assert topology_edges("ring", 3) == [(0, 1), (1, 2), (2, 0)]
    assert len(topology_edges("fully_connected", 4)) == 12
    r1 = topology_edges("random", 5, seed=7, generation=10)
    assert r1 == topology_edges("random", 5, seed=7, generation=10)  # seed-derived
    assert all(a != b for a, b in r1) and sorted(a for a, _ in r1) == list(range(5))
    assert topology_edges("edges", 3, edges=[[0, 2]]) == [(0, 2)]
    assert topology_edges("ring", 1) == []


def test_ring_sends_each_islands_best_to_the_next():
    gens, enc, cfg = _islands()
    rng = np.random.default_rng(1)
    new, records = migrate(
        gens, topology_edges("ring", 3), 1, "best", "worst", rng, enc, cfg, FitnessConfig()
    )
    for i in range(3):
        src, dst = i, (i + 1) % 3
        best = gens[src].genomes[np.argmax(gens[src].fitness)]
        worst = int(np.argmin(gens[dst].fitness))
        assert np.array_equal(new[dst].genomes[worst], best)  # arrived intact, in the worst slot
        others = np.arange(10) != worst
        assert np.array_equal(new[dst].genomes[others], gens[dst].genomes[others])
    assert sorted((s, t) for s, t, _, _ in records) == [(0, 1), (1, 2), (2, 0)]


def test_migrants_carry_their_evaluation():
    gens, enc, cfg = _islands()
    m = choose_emigrants(0, gens[0], 3, "best", np.random.default_rng(0))
    merged, _ = merge(gens[1], [m], "worst", np.random.default_rng(0), enc, cfg, FitnessConfig())
    for j, g in enumerate(m.genomes):
        row = np.flatnonzero((merged.genomes == g).all(axis=1))[0]
        assert merged.evaluation.objective[row] == m.evaluation.objective[j]
        assert np.array_equal(merged.evaluation.constraints[row], m.evaluation.constraints[j])
        assert merged.fitness[row] == m.fitness[j]


def test_replacement_policies():
    rng = np.random.default_rng(0)
    fit = np.array([5.0, 1.0, 3.0, 0.0, 4.0])
    inc = np.array([2.0, 10.0])
    slots, chosen = replacement_slots(fit, inc, "worst", rng)
    assert list(slots) == [3, 1] and list(chosen) == [1, 0]  # best migrant -> worst resident
    slots, chosen = replacement_slots(fit, np.array([0.5, -1.0]), "if_better", rng)
    assert list(slots) == [3] and list(chosen) == [0]  # only 0.5 beats the worst (0.0)
    slots, _ = replacement_slots(fit, inc, "random", rng)
    assert len(set(slots.tolist())) == 2


def _hist(path):
    with h5py.File(path, "r") as f:
        return {
            f"{i}/{k}": f[f"populations/{i}/{k}"][()]
            for i in range(2)
            for k in ("genomes", "objective", "fitness", "best_index")
        } | {
            "mig": f["migrations"][()],
            "best": f["best/design"][()],
            "n_islands": f.attrs["n_islands"],
        }


@pytest.mark.mpi
def test_two_islands_same_history_on_1_2_and_4_ranks(tmp_path):
    hists = {}
    for n in (None, 2, 4):
        out = tmp_path / f"i{n}.h5"
        r = run(["run", JOB, "--out", str(out), "--seed", "3", *QUICK], n=n)
        assert r.returncode == 0, r.stderr
        hists[n] = _hist(out)
    ref = hists[None]
    assert ref["n_islands"] == 2 and len(ref["mig"]) > 0
    for n in (2, 4):
        for k, v in ref.items():
            assert np.array_equal(hists[n][k], v), (n, k)


def test_a_job_of_one_island_runs_as_the_single_population_run(tmp_path, job_file):
    """``islands.count = 1`` is the single-population run: the island job with one island
    gives the paper job's history bit for bit (its generator, its layout: no migrations)."""
    ga = {"population": 24, "max_generations": 12}
    one = job_file({"seed": 3, "ga": ga, "islands": {"count": 1}}, base="islands-ring")
    single = job_file({"seed": 3, "ga": ga}, base="paper-active")
    logs = tmp_path / "one.h5", tmp_path / "single.h5"
    for job, out in zip((one, single), logs):
        assert main(["run", str(job), "--out", str(out), "--quiet"]) == 0
    with h5py.File(logs[0], "r") as a, h5py.File(logs[1], "r") as b:
        assert a.attrs["n_islands"] == 1 and "island_stops" not in a.attrs
        assert "migration_rng_state" not in a and len(a["migrations"]) == 0
        for k in ("status", "stop_reason", "generations"):
            assert a.attrs[k] == b.attrs[k], k
        assert a.attrs["generations"] > 1
        for k in ("genomes", "fitness", "objective", "constraints", "best_index", "rng_state"):
            assert np.array_equal(a[f"populations/0/{k}"], b[f"populations/0/{k}"]), k
        for k in ("design", "objective", "generation"):
            assert np.array_equal(a[f"best/{k}"], b[f"best/{k}"]), k


@pytest.mark.parametrize("cache", ["shared", "island"])
def test_a_shared_cache_analyses_each_design_once_across_islands(tmp_path, job_file, cache):
    """With ``islands.cache = "shared"`` (scope run) a design is analysed once in the whole
    run, whichever island meets it first, within a generation too: the run's analyses are
    the distinct designs its islands logged (no migration: every analysed design is
    logged). Per-island caches analyse a design once per island that meets it."""
    job = {
        "problem": {"kind": "analytic", "n_var": 3},
        "ga": {"population": 16, "bits_per_variable": 2, "max_generations": 5, "stop_share": 1},
        "islands": {"count": 3, "cache": cache, "migration_interval": 1000},
    }
    out = tmp_path / "s.h5"
    assert main(["run", str(job_file(job, base=None)), "--out", str(out), "--quiet"]) == 0
    with RunReader(out) as r:
        pops = [r.population(i) for i in range(3)]
    per_island = [
        {g.tobytes() for g in p["genomes"].reshape(-1, p["genomes"].shape[-1])} for p in pops
    ]
    analysed = [int(p["new_analyses"].sum()) for p in pops]
    if cache == "shared":
        assert sum(analysed) == len(set().union(*per_island)) < sum(map(len, per_island))
    else:
        assert analysed == [len(x) for x in per_island]


def test_island_stop_rules_are_recorded(tmp_path, job_file):
    out = tmp_path / "s.h5"
    job = job_file({"ga": {"population": 20}, "islands": {"stop": "any"}}, base="islands-ring")
    assert main(["run", str(job), "--out", str(out), "--quiet"]) == 0
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "converged"
        stops = json.loads(f.attrs["island_stops"])
        generations = int(f.attrs["generations"])
    # the run ends with the first island to meet its rule; the other has not met it
    met = [s for s in stops if s is not None]
    assert met and all(s == [generations, "converged"] for s in met), stops
    assert len(met) < len(stops), stops


@pytest.mark.slow
def test_island_run_interrupted_and_resumed_is_the_uninterrupted_run(tmp_path, job_file):
    changes = {"seed": 2, "problem": {"repeat": 40}, "ga": {"max_generations": 20}}
    job = str(job_file(changes | {"islands": {"migration_interval": 3}}, base="islands-ring"))
    ref, cut = tmp_path / "ref.h5", tmp_path / "cut.h5"
    assert main(["run", job, "--out", str(ref), "--quiet"]) == 0
    p = subprocess.Popen(
        [sys.executable, "-m", "distga", "run", job, "--out", str(cut), "--quiet"],
        cwd=REPO,
        env=dict(os.environ),
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        if cut.exists():
            try:
                with RunReader(cut) as r:
                    if r.generations >= 4:
                        break
            except Exception:
                pass
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=60)
    assert p.returncode == 75
    with RunReader(cut) as r:
        assert r.status == "interrupted" and 4 <= r.generations < 20
    assert main(["resume", str(cut), "--quiet"]) == 0
    with RunReader(ref) as a, RunReader(cut) as b:
        assert a.generations == b.generations and a.status == b.status
        for i in range(2):
            pa, pb = a.population(i), b.population(i)
            for k in ("genomes", "fitness", "objective", "best_index"):
                assert np.array_equal(pa[k], pb[k]), (i, k)
        assert np.array_equal(a.migrations(), b.migrations())
        assert np.array_equal(a.best()["design"], b.best()["design"])


def test_run_stop_reason():
    from distga.islands import run_stop_reason

    # stop = "all": the cap decides when it ended any island; else the last island to stop
    cap = [(23, "converged"), (20, "converged"), (25, "max_generations")]
    assert run_stop_reason(cap, "all") == "max_generations"
    assert run_stop_reason([(9, "converged"), (12, "target_reached")], "all") == "target_reached"
    assert run_stop_reason([(12, "converged"), (12, "target_reached")], "all") == "converged"
    # stop = "any": the first island (in island order) of the first generation
    assert run_stop_reason([None, (7, "target_reached"), (7, "converged")], "any") == (
        "target_reached"
    )
    assert run_stop_reason([None, None], "any") == "max_generations"


@pytest.mark.parametrize("seed", [1, 4])
def test_stop_all_ended_by_the_cap_says_max_generations(tmp_path, job_file, seed):
    """Three islands, stop = "all": the cap ends an island (seed 1: one, after the other
    two converged; seed 4: two, the third converged), and so the run, whatever converged."""
    out = tmp_path / "c.h5"
    islands = {"count": 3, "migration_interval": 100, "migrants": 1, "stop": "all"}
    changes = {"seed": seed, "ga": {"population": 20, "max_generations": 25}, "islands": islands}
    job = job_file(changes, base="islands-ring")
    assert main(["run", str(job), "--out", str(out), "--quiet"]) == 0
    with h5py.File(out, "r") as f:
        stops = json.loads(f.attrs["island_stops"])
        assert all(s is not None for s in stops)
        assert [25, "max_generations"] in stops and [s[1] for s in stops].count("converged") > 0
        assert f.attrs["status"] == "max_generations" and f.attrs["generations"] == 25


def test_finished_island_run_marked_failed_resumes_without_a_generation_more(tmp_path):
    """A run that ended (its last generation committed) but whose status says failed, as
    when its output pipe broke at the last progress line, is only marked finished."""
    ref = tmp_path / "ref.h5"
    assert main(["run", JOB, "--out", str(ref), "--seed", "3", *QUICK]) == 0
    cut = tmp_path / "cut.h5"
    cut.write_bytes(ref.read_bytes())
    with h5py.File(cut, "r+") as f:
        status = f.attrs["status"]
        f.attrs["status"] = "failed"
    assert main(["resume", str(cut), "--quiet"]) == 0
    with h5py.File(ref, "r") as a, h5py.File(cut, "r") as b:
        assert b.attrs["status"] == status and b.attrs["generations"] == a.attrs["generations"]
        for i in range(2):
            for k in ("genomes", "objective"):
                assert np.array_equal(a[f"populations/{i}/{k}"], b[f"populations/{i}/{k}"])


def test_warm_cache_serves_an_island_run(tmp_path):
    first, second = tmp_path / "w1.h5", tmp_path / "w2.h5"
    assert main(["run", JOB, "--out", str(first), "--seed", "3", *QUICK]) == 0
    args = ["run", JOB, "--out", str(second), "--seed", "3", *QUICK]
    assert main([*args, "--warm-cache", str(first)]) == 0
    with h5py.File(first, "r") as a, h5py.File(second, "r") as b:
        # every logged design was known: only designs that a migrant displaced before the
        # record (never logged) are analysed again, at most one a migrant
        new = sum(b[f"populations/{i}/new_analyses"][()].sum() for i in range(2))
        before = sum(a[f"populations/{i}/new_analyses"][()].sum() for i in range(2))
        assert before > 100 and new <= len(a["migrations"])
        for i in range(2):
            assert np.array_equal(a[f"populations/{i}/genomes"], b[f"populations/{i}/genomes"])


@pytest.mark.mpi
def test_more_islands_than_ranks(tmp_path):
    """Five islands on 1, 2 and 3 ranks: the same history (groups serve islands in turn)."""
    hists = {}
    for n in (None, 2, 3):
        out = tmp_path / f"m{n}.h5"
        r = run(
            ["run", JOB, "--out", str(out), "--seed", "5", *QUICK, "--set", "islands.count=5"], n=n
        )
        assert r.returncode == 0, r.stderr
        with h5py.File(out, "r") as f:
            hists[n] = {k: f[f"populations/{i}/{k}"][()] for i in range(5) for k in ("genomes",)}
            hists[n]["mig"] = f["migrations"][()]
            designs = f["timing/rank_designs"][()].sum(axis=1)
            new = sum(f[f"populations/{i}/new_analyses"][()] for i in range(5))
            assert np.array_equal(designs, new)
    for n in (2, 3):
        for k, v in hists[None].items():
            assert np.array_equal(hists[n][k], v), (n, k)


@pytest.mark.mpi
def test_island_tasks_over_the_eager_limit_do_not_deadlock(tmp_path):
    """Four islands of 1000 on 2 ranks: rank 1 leads islands 2 and 3, whose tasks (64 kB
    each) and results are over the eager limit; rank 0 must not block sending island 3's
    task while rank 1 waits to return island 2's result."""
    big = [*QUICK, "--set", "islands.count=4", "--set", "ga.population=1000"]
    big += ["--set", "ga.max_generations=3"]
    hists = {}
    for n in (None, 2):
        out = tmp_path / f"big{n}.h5"
        r = run(["run", JOB, "--out", str(out), "--seed", "2", *big], n=n, timeout=120)
        assert r.returncode == 0, r.stderr
        with h5py.File(out, "r") as f:
            hists[n] = [f[f"populations/{i}/genomes"][()] for i in range(4)]
    for a, b in zip(hists[None], hists[2]):
        assert np.array_equal(a, b)


@pytest.mark.mpi
def test_a_fault_in_an_island_group_names_its_world_rank(tmp_path):
    """Two islands on 4 ranks: world rank 3 is rank 1 of island 1's group; its error
    names rank 3, the rank mpiexec and its output use."""
    out = tmp_path / "f.h5"
    args = [*QUICK, "--set", "problem.repeat=10", "--set", "parallel.min_parallel_seconds=0"]
    r = run(
        ["run", JOB, "--out", str(out), *args], n=4, timeout=120, env={"DISTGA_TEST_FAULT": "3:2"}
    )
    assert r.returncode != 0
    assert "injected test fault on rank 3" in r.stderr
    assert "exception on rank 3" in r.stderr and "exception on rank 1" not in r.stderr
