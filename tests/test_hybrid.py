"""The hybrid GA: grid search, SLSQP off the grid, the log, resume and rank invariance."""

import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from mpi_util import REPO, mpiexec, run, wait_for_writer

from distga.cli import main
from distga.config import load_job
from distga.driver import Runner
from distga.evaluators import SerialEvaluator
from distga.ga import Encoding
from distga.hybrid import PHASES, EliteArchive, HybridConfig, refine
from distga.hybrid.continuous import slsqp_refine
from distga.hybrid.elites import first_rows
from distga.hybrid.grid import grid_search, neighbourhood
from distga.outcome import summary_lines
from distga.problems import Evaluation, make_problem
from distga.runlog import RunReader
from distga.stage_rows import BatchRows, log_rows

JOB = REPO / "jobs" / "hybrid-active.toml"
FIELDS = ("designs", "objective", "constraints", "peaks", "phase", "step", "feasible", "island")
FIELDS += ("generation",)


def _bowl(target, limit=None):
    """evaluate(levels) of sum (L - target)^2, feasible where L[0] <= limit."""

    def ev(L):
        L = np.asarray(L, float)
        g = np.zeros((len(L), 1)) - 1 if limit is None else (L[:, :1] - limit)
        return SimpleNamespace(objective=((L - target) ** 2).sum(axis=1), constraints=g)

    return ev


def test_grid_search_reaches_the_grid_optimum_and_puts_feasibility_first():
    target = np.array([30, 5, 60])
    start = np.array([[0, 40, 10]])
    e = _bowl(target)(start)
    out = grid_search([start[0]], [(e.objective[0], e.constraints[0])], 64, 3, 100, _bowl(target))
    assert out[0][0].tolist() == target.tolist() and out[0][1] == 0
    ev = _bowl(target, limit=20)
    e = ev(start)
    out = grid_search([start[0]], [(e.objective[0], e.constraints[0])], 64, 3, 100, ev)
    assert out[0][0].tolist() == [20, 5, 60]  # the best feasible, not the unconstrained one
    assert (out[0][2] <= 0).all()


def _ridge(L):
    """A valley across the axes: f falls along L1 = 2 L0 + 28, and every single-variable
    move off it costs more than the valley gains (only a pair move (1, 2) pays)."""
    L = np.asarray(L, float)
    f = 10 * np.abs(L[:, 1] - 2 * L[:, 0] - 28) - L[:, 0]
    return SimpleNamespace(objective=f, constraints=np.zeros((len(L), 1)) - 1)


def test_pattern_moves_follow_a_valley_across_the_axes():
    start = np.array([1, 30])
    e = _ridge(start[None])
    value = [(e.objective[0], e.constraints[0])]
    batches = []

    def counted(L):
        batches.append(len(L))
        return _ridge(L)

    singles = grid_search([start], value, 64, 3, 50, _ridge)
    assert singles[0][0].tolist() == [1, 30]  # no single move pays
    slow = grid_search([start], value, 64, 1, 50, counted, pairs=2)
    steps_without = len(batches)
    batches.clear()
    fast = grid_search([start], value, 64, 1, 50, counted, pairs=2, pattern=True)
    assert slow[0][0].tolist() == fast[0][0].tolist() == [17, 62]  # the valley's end
    assert len(batches) < steps_without / 2
    assert 4 in batches  # a pattern sweep: the four multiples of the last move


def test_neighbourhood_stays_on_the_grid_and_pairs_move_two_variables():
    n = neighbourhood(np.array([0, 63]), 64, 2)
    assert n.tolist() == [[1, 63], [2, 63], [0, 61], [0, 62]]
    p = neighbourhood(np.array([5, 5]), 64, 1, pairs=1)
    assert len(p) == 4 + 4 and ((np.abs(p - 5) > 0).sum(axis=1) == 2).sum() == 4


def _neighbourhood_by_hand(levels, n_levels, radius, pairs):
    """Every single move, then every pair move, one vector at a time."""
    out = []
    for v in range(len(levels)):
        for d in [d for d in range(-radius, radius + 1) if d]:
            q = levels.copy()
            q[v] += d
            out.append(q)
    steps = [d for d in range(-pairs, pairs + 1) if d]
    for a in range(len(levels)):
        for b in range(a + 1, len(levels)):
            for da in steps:
                for db in steps:
                    q = levels.copy()
                    q[a] += da
                    q[b] += db
                    out.append(q)
    return [q.tolist() for q in out if ((q >= 0) & (q < n_levels)).all()]


@pytest.mark.parametrize("radius, pairs", [(1, 0), (3, 0), (3, 2), (2, 1)])
def test_the_neighbourhood_is_every_move_in_its_fixed_order(radius, pairs):
    rng = np.random.default_rng(radius * 10 + pairs)
    for levels in [np.array([0, 63, 5]), *rng.integers(0, 64, (5, 8))]:
        got = neighbourhood(levels, 64, radius, pairs)
        assert got.tolist() == _neighbourhood_by_hand(levels, 64, radius, pairs)


def test_first_rows_are_the_distinct_rows_at_their_first_occurrence_in_their_order():
    rng = np.random.default_rng(3)
    # 12 variables of 64 levels do not fit one integer key: numpy's row-wise unique then
    for n_var, n_levels in [(1, 2), (2, 4), (8, 64), (12, 64), (3, 1000)]:
        L = rng.integers(0, n_levels, (300, n_var))
        L = np.vstack([L, L[::3], L[:0]])
        want = np.unique(L, axis=0, return_index=True)[1]
        assert np.array_equal(first_rows(L), want)
    assert first_rows(np.zeros((0, 3), np.int64)).tolist() == []


def test_batch_rows_give_the_latest_row_of_a_design_by_its_bytes():
    def ev(objective):
        n = len(objective)
        return Evaluation(
            np.array(objective), np.zeros((n, 1)), np.zeros((n, 2)), np.zeros(n, bool)
        )

    rows = BatchRows()
    rows.add(np.array([[0.0, 1.0], [2.0, 3.0]]), ev([1.0, 2.0]))
    rows.add(np.array([[2.0, 3.0]]), ev([5.0]))
    assert rows.rows(np.array([[2.0, 3.0], [0.0, 1.0]])).objective.tolist() == [5.0, 1.0]
    with pytest.raises(KeyError):  # -0.0 == 0.0, but its bytes are another design's
        rows.rows(np.array([[-0.0, 1.0]]))


def test_the_logged_rows_of_queued_batches_repeat_each_batchs_step_and_phase():
    g = np.array([[-1.0, 0.0], [0.5, -1.0], [-1.0, -2.0]])
    e = Evaluation(np.arange(3.0), g, np.zeros((3, 2)), np.array([False, False, True]))
    a, b = e.take(np.array([0, 1])), e.take(np.array([2]))
    batches = [(4, "grid", 7, np.zeros((2, 2)), a, np.array([True, False]))]
    batches.append((5, "continuous", 7, np.ones((1, 2)), b, np.array([True])))
    rows = log_rows(batches, island=2)
    assert rows["step"].tolist() == [4, 4, 5] and rows["island"].tolist() == [2, 2, 2]
    assert rows["phase"].tolist() == [PHASES.index("grid")] * 2 + [PHASES.index("continuous")]
    assert rows["feasible"].tolist() == e.feasible.tolist() == [True, False, False]
    assert rows["analysed"].tolist() == [True, False, True]
    assert rows["designs"].shape == (3, 2) and rows["generation"].tolist() == [7, 7, 7]


def _quadratic(X):
    """min (x - 0.3)^2 + (y - 0.7)^2 s.t. x + y <= 0.8: the optimum is (0.2, 0.6)."""
    X = np.atleast_2d(X)
    f = (X[:, 0] - 0.3) ** 2 + (X[:, 1] - 0.7) ** 2
    return SimpleNamespace(objective=f, constraints=(X.sum(axis=1) - 0.8)[:, None])


def test_slsqp_refine_finds_the_constrained_optimum_off_the_grid():
    lo, hi = np.zeros(2), np.ones(2)
    (r,) = slsqp_refine(np.array([[0.9, 0.9]]), lo, hi, _quadratic, lambda: False)
    assert np.allclose(r[0], [0.2, 0.6], atol=1e-4) and r[2][0] <= 0


def _two_peaks(X):
    """f = max of two peaks that cross at the optimum; the epigraph form is smooth there."""
    X = np.atleast_2d(X)
    p1 = (X[:, 0] - 0.2) ** 2 + 0.5 * (X[:, 1] - 0.4) ** 2 + 0.3 * X[:, 0]
    p2 = (X[:, 0] - 0.9) ** 2 + 0.5 * (X[:, 1] - 0.4) ** 2
    peaks = np.column_stack([p1, p2])
    g = (0.3 - X[:, 1])[:, None]  # y >= 0.3
    return SimpleNamespace(objective=peaks.max(axis=1), constraints=g, peaks=peaks)


def test_the_epigraph_form_reaches_the_minimum_of_a_maximum():
    x = np.linspace(0, 1, 1001)
    X, Y = np.meshgrid(x, x)
    e = _two_peaks(np.column_stack([X.ravel(), Y.ravel()]))
    brute = e.objective[e.constraints[:, 0] <= 0].min()
    box = np.zeros(2), np.ones(2)
    (r,) = slsqp_refine(np.array([[0.05, 0.95]]), *box, _two_peaks, lambda: False)
    assert r[2][0] <= 0 and r[1] <= brute + 1e-7


def test_slsqp_refine_takes_a_problem_without_constraints():
    def bowl(X):
        X = np.atleast_2d(X)
        peaks = np.column_stack([(X[:, 0] - 0.2) ** 2 + X[:, 1], (X[:, 0] - 0.8) ** 2 + X[:, 1]])
        return SimpleNamespace(objective=peaks.max(axis=1), constraints=X[:, :0], peaks=peaks)

    def plain(X):
        e = bowl(X)
        return SimpleNamespace(objective=e.peaks[:, 0], constraints=e.constraints)

    box = np.zeros(2), np.ones(2)
    (r,) = slsqp_refine(np.array([[0.9, 0.9]]), *box, plain, lambda: False)
    assert np.allclose(r[0], [0.2, 0.0], atol=1e-4) and r[2].shape == (0,)
    (r,) = slsqp_refine(np.array([[0.9, 0.9]]), *box, bowl, lambda: False)
    assert np.allclose(r[0], [0.5, 0.0], atol=1e-4) and abs(r[1] - 0.09) < 1e-7


def test_starts_in_lockstep_share_batches_and_each_ends_as_it_would_alone():
    starts = np.array([[0.05, 0.95], [0.9, 0.9], [0.5, 0.1]])
    sizes = []

    def counted(X):
        sizes.append(len(X))
        return _two_peaks(X)

    box = np.zeros(2), np.ones(2)
    together = slsqp_refine(starts, *box, counted, lambda: False)
    rounds, sizes = len(sizes), []
    alone = [slsqp_refine(s[None], *box, counted, lambda: False)[0] for s in starts]
    for a, b in zip(together, alone):
        assert np.array_equal(a[0], b[0]) and a[1] == b[1] and np.array_equal(a[2], b[2])
    assert rounds < len(sizes) and max(sizes) <= 3  # alone: one start's requests a batch


def test_a_start_ends_when_its_line_search_needs_more_than_line_search_points():
    def kinked(X):  # a kink at the optimum that no peak describes: line searches fail there
        X = np.atleast_2d(X)
        f = np.abs(X[:, 0] - 0.3) + np.abs(X[:, 1] - 0.6) + 0.1 * X[:, 0] ** 2
        return SimpleNamespace(objective=f, constraints=X[:, :0])

    def longest_line_search(cap):
        sizes = []

        def counted(X):
            sizes.append(len(X))
            return kinked(X)

        (r,) = slsqp_refine(np.array([[0.9, 0.1]]), *box, counted, lambda: False, line_search=cap)
        runs = "".join("p" if k == 1 else "j" for k in sizes[1:]).split("j")
        return max(len(run) for run in runs), len(sizes), r

    box = np.zeros(2), np.ones(2)
    free, free_batches, _ = longest_line_search(0)
    capped, capped_batches, r = longest_line_search(2)
    assert free > 2 and capped == 2 and capped_batches < free_batches
    assert kinked(r[0]).objective[0] == r[1] < kinked(np.array([0.9, 0.1])).objective[0]


def test_lockstep_starts_stop_together_once_the_evaluations_are_spent():
    asked = []

    def counted(X):
        asked.append(len(X))
        return _two_peaks(X)

    starts = np.array([[0.05, 0.95], [0.9, 0.9]])
    slsqp_refine(starts, np.zeros(2), np.ones(2), counted, lambda: sum(asked) >= 10)
    assert sum(asked[:-1]) < 10 <= sum(asked)  # the round that spends them is the last


def test_elite_archive_keeps_the_best_distinct_feasible_designs():
    a = EliteArchive(size=2, min_distance=3)
    L = np.array([[0, 0], [1, 0], [10, 10], [20, 20]])
    a.add(L, np.array([1.0, 0.5, 2.0, 0.1]), np.array([[-1.0], [-1.0], [-1.0], [1.0]]))
    got = a.elites()
    assert [e[0].tolist() for e in got] == [
        [1, 0],
        [10, 10],
    ]  # [0, 0] too near, [20, 20] infeasible


def test_elite_archive_picks_greedily_best_first_as_by_hand():
    rng = np.random.default_rng(3)
    a = EliteArchive(size=6, min_distance=5)
    first = {}  # each feasible design at its first evaluation
    for _ in range(4):  # generations with repeats, some infeasible
        L, f, g = rng.integers(0, 12, (300, 3)), rng.random(300), rng.normal(-0.5, 0.5, (300, 2))
        a.add(L, f, g)
        for x, fx, gx in zip(L, f, g):
            if (gx <= 0).all():
                first.setdefault(tuple(x), fx)
    got = a.elites()
    pool = sorted(first, key=first.get)  # best first
    pool_L, pool_f = np.array(pool), np.array([first[x] for x in pool])
    chosen = []  # the rule by hand: each row in turn, kept if far from every kept one
    for i in range(len(pool_f)):
        if len(chosen) < 6 and all(np.abs(pool_L[i] - pool_L[j]).max() >= 5 for j in chosen):
            chosen.append(i)
    assert [e[0].tolist() for e in got] == [pool_L[i].tolist() for i in chosen]
    assert [e[1] for e in got] == [float(pool_f[i]) for i in chosen]
    assert 1 < len(got) <= 6


def _suspension_refine(config, seed_designs):
    p = make_problem({"problem": "suspension", "variant": "active"})
    grid = Encoding(p.lower, p.upper, bits=6)  # the 64-level grid
    asked = []

    def ev(X, phase, levels):
        asked.append(len(X))
        return p.evaluate(X)

    elites = []
    for L in seed_designs:
        e = p.evaluate(grid.values(np.array([L])))
        elites.append((np.array(L), float(e.objective[0]), e.constraints[0]))
    return refine(elites, grid, config, ev), asked


def test_refine_keeps_to_its_evaluations_and_is_deterministic():
    cfg = HybridConfig(enabled=True, elites=2, evaluations=300, grid_evaluations=150)
    starts = [[3, 0, 17, 0, 35, 16, 0, 60], [0, 1, 40, 0, 62, 2, 0, 32]]
    a, asked = _suspension_refine(cfg, starts)
    b, _ = _suspension_refine(cfg, starts)
    assert np.array_equal(a.refined[0], b.refined[0]) and a.grid[0].tolist() == b.grid[0].tolist()
    assert a.refined[1] <= a.grid[2] + 1e-12 or not (a.grid[3] <= 0).all()
    # the grid phase and the continuous phase stop at their caps (the regrid is apart:
    # its first batch, 2^8 cell corners and 9 iterates at most, then its sweeps)
    pairs = cfg.grid_pairs if cfg.regrid_pairs < 0 else cfg.regrid_pairs
    sweep = 8 * 2 * cfg.grid_radius + 28 * (2 * pairs) ** 2
    assert sum(asked) <= cfg.evaluations + 2**8 + 9 + cfg.regrid_steps * sweep


def test_evaluations_caps_the_grid_phase_too_and_leaves_the_continuous_phase_its_rest():
    p = make_problem({"problem": "suspension", "variant": "active"})
    grid = Encoding(p.lower, p.upper, bits=6)
    by_phase = {}

    def ev(X, phase, levels):
        by_phase[phase] = by_phase.get(phase, 0) + len(X)
        return p.evaluate(X)

    starts = [[3, 0, 17, 0, 35, 16, 0, 60], [0, 1, 40, 0, 62, 2, 0, 32]]
    elites = []
    for L in starts:
        e = p.evaluate(grid.values(np.array([L])))
        elites.append((np.array(L), float(e.objective[0]), e.constraints[0]))
    cfg = HybridConfig(enabled=True, elites=2, evaluations=60, grid_evaluations=1000, regrid=False)
    r = refine(elites, grid, cfg, ev)
    assert by_phase.get("grid", 0) <= 60  # a sweep from both starts is 96: none fits
    assert by_phase["continuous"] > 0 and r.refined is not None


def test_a_job_without_the_pattern_keys_refines_as_before_them():
    """Logs made before ``grid_pattern`` and ``regrid_pairs`` existed resume with their
    stored jobs: by default there are no pattern moves and the regrid moves pairs as
    ``grid_pairs`` says; ``regrid_pairs`` below -1 is refused, naming the key."""
    starts = [[10, 8, 17, 6, 35, 16, 5, 40], [0, 1, 40, 0, 62, 2, 0, 32]]  # the first improves
    base = dict(enabled=True, elites=2, evaluations=400, grid_evaluations=300, grid_pairs=0)
    default, asked = _suspension_refine(HybridConfig(**base), starts)
    explicit, asked_explicit = _suspension_refine(
        HybridConfig(**base, grid_pattern=False, regrid_pairs=0), starts
    )
    assert asked == asked_explicit and default.grid[0].tolist() == explicit.grid[0].tolist()
    _, asked_pattern = _suspension_refine(HybridConfig(**base, grid_pattern=True), starts)
    assert asked_pattern != asked
    with pytest.raises(ValueError, match="hybrid.regrid_pairs"):
        HybridConfig(regrid_pairs=-2)


def _run(tmp_path, name, *extra, ranks=None, seed=3):
    out = tmp_path / f"{name}.h5"
    args = ["run", str(JOB), "--out", str(out), "--seed", str(seed), "--quiet", *extra]
    r = run(args, n=ranks, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def _refinement(path):
    with RunReader(path) as r:
        rows = r.refinement()
        return (
            {k: rows[k] for k in FIELDS},
            r.refined(),
            r.best(),
            int(r.attrs["analyses"]),
            r.analyses,
        )


def _same(a, b):
    rows_a, ref_a, best_a = a[:3]
    rows_b, ref_b, best_b = b[:3]
    for k in FIELDS:
        assert np.array_equal(rows_a[k], rows_b[k]), k
    for k in ("design", "objective", "constraints", "feasible"):
        assert np.array_equal(ref_a[k], ref_b[k]), k
    for k in ("design", "objective", "genome", "generation"):
        assert np.array_equal(best_a[k], best_b[k]), k


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _refinement(_run(tmp_path_factory.mktemp("hybrid"), "ref"))


@pytest.mark.slow
def test_a_hybrid_run_logs_its_refinement_and_reports_both_designs(tmp_path, reference, capsys):
    rows, refined, best, analyses_attr, analyses = reference
    assert set(np.unique(rows["phase"])) == {0, 1, 2}  # grid, continuous, regrid
    assert np.all(np.diff(rows["step"]) >= 0)
    assert refined["feasible"] and np.all(refined["constraints"] <= 0)
    assert best["feasible"] and refined["objective"] < best["objective"]
    p = make_problem({"problem": "suspension", "variant": "active"})
    levels = (refined["design"] - p.lower) / (p.upper - p.lower) * 63
    assert np.abs(levels - np.rint(levels)).max() > 1e-3  # off the grid
    grid_levels = (best["design"] - p.lower) / (p.upper - p.lower) * 63
    assert np.allclose(grid_levels, np.rint(grid_levels))  # best/ stays on the grid
    assert analyses_attr == analyses > 0
    out = _run(tmp_path, "again")
    with RunReader(out) as r:  # best/ says whether the GA or the grid search after it found it
        pop = r.population()
    ga_best = pop["objective"][(pop["constraints"] <= 0).all(axis=-1)].min()
    assert best["found_by"] == (1 if best["objective"] < ga_best else 0)
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "refined f = " in text and "off the grid" in text and f"{analyses} analyses" in text
    found = "found after generation" if best["found_by"] else "found in generation"
    assert f"best f = {best['objective']:.6g} (feasible), {found}" in text


def test_the_summary_says_which_design_is_better_and_why_there_is_no_refined_one():
    best = {"generation": 9, "objective": 0.37, "feasible": True, "design": [1.0]}
    best["constraints"] = np.array([-0.1])
    worse = {"objective": 0.38, "feasible": True, "design": [1.2], "constraints": np.array([0.0])}
    lines = summary_lines(["x"], best, "converged", "", 9, 100, None, worse, True)
    assert "refined f = 0.38 (feasible), off the grid (not better than the grid design)" in lines
    better_one = dict(worse, objective=0.36)
    lines = summary_lines(["x"], best, "converged", "", 9, 100, None, better_one, True)
    assert "refined f = 0.36 (feasible), off the grid" in lines
    none = summary_lines(["x"], best, "converged", "", 9, 100, None, None, True)
    assert any(line.startswith("no refined design off the grid") for line in none)
    for status in ("interrupted", "running (no writer: killed? resume it)"):  # not yet
        assert not any(
            "refined" in line
            for line in summary_lines(["x"], best, status, "", 9, 100, None, None, True)
        )
    assert not any(
        "refined" in line for line in summary_lines(["x"], best, "converged", "", 9, 100)
    )


@pytest.mark.slow
def test_the_cache_only_saves_analyses(tmp_path, reference):
    off = _refinement(_run(tmp_path, "nocache", "--set", 'cache.scope="none"'))
    _same(off, reference)
    assert off[3] > reference[3]


@pytest.mark.mpi
@pytest.mark.parametrize("ranks", [2, 3])
def test_the_refinement_is_the_same_on_any_number_of_ranks(tmp_path, reference, ranks):
    _same(_refinement(_run(tmp_path, f"n{ranks}", ranks=ranks)), reference)


@pytest.mark.slow
def test_an_interrupted_refinement_resumes_to_the_uninterrupted_result(tmp_path, reference):
    job = load_job(JOB, seed=3)
    out = tmp_path / "cut.h5"
    calls = []
    rows = reference[0]
    continuous = rows["step"][rows["phase"] == PHASES.index("continuous")]
    cut = int(rows["generation"].max()) + 1 + int(np.median(continuous))

    def stop():  # once per generation, then once per refinement batch: stop mid-refinement
        calls.append(1)
        return len(calls) > cut

    ev = SerialEvaluator(make_problem(job.problem_spec()))
    r = Runner(job, ev, out, quiet=True, stop_requested=stop).run()
    assert r.status == "interrupted"
    with RunReader(out) as log:
        assert 0 < int(log.attrs["refinement_rows"]) and log.refined() is None
        phases = log.refinement()["phase"]
        assert PHASES.index("continuous") in phases and PHASES.index("regrid") not in phases
        assert log.attrs["stop_reason"] == "signal (refinement batch in flight dropped)"
    ev = SerialEvaluator(make_problem(job.problem_spec()))
    r = Runner(job, ev, out, quiet=True).run(resume=True)
    assert r.status == "converged"
    got = _refinement(out)
    _same(got, reference)
    assert got[3] == reference[3]  # the same analyses: nothing was analysed twice


@pytest.mark.mpi
def test_a_killed_hybrid_run_resumes_to_the_same_result_on_two_ranks(tmp_path):
    slow = ["--set", "problem.repeat=15", "--seed", "3", "--quiet"]
    ref = tmp_path / "ref.h5"
    r = run(["run", str(JOB), "--out", str(ref), *slow], n=2, timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "killed.h5"
    cmd = mpiexec() + ["-n", "2", sys.executable, "-m", "distga", "run", str(JOB)]
    proc = subprocess.Popen(
        [*cmd, "--out", str(out), *slow],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=REPO,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        start_new_session=True,
    )
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with RunReader(out) as log:
                if int(log.attrs.get("refinement_rows", 0)) > 300:
                    break
        except Exception:
            pass
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before its refinement could be cut"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    wait_for_writer(out)
    r = run(["resume", str(out), "--quiet"], n=2, timeout=300)
    assert r.returncode == 0, r.stderr
    _same(_refinement(out), _refinement(ref))


# islands-ring (2 islands, a ring) with a short GA and small refinement budgets
ISLANDS = {
    "seed": 2,
    "ga": {"max_generations": 12},
    "hybrid": {
        "enabled": True,
        "elites": 2,
        "starts": 2,
        "grid_evaluations": 150,
        "evaluations": 300,
        "regrid_steps": 3,
    },
}


@pytest.fixture(scope="module")
def island_job(job_file):
    return str(job_file(ISLANDS, base="islands-ring"))


@pytest.fixture(scope="module")
def island_reference(tmp_path_factory, island_job):
    out = tmp_path_factory.mktemp("islands") / "ref.h5"
    assert main(["run", island_job, "--out", str(out), "--quiet"]) == 0
    return _refinement(out)


def _island_runner(job, out, stop=lambda: False):
    from distga.evaluators.router import LocalRouter

    ev = SerialEvaluator(make_problem(job.problem_spec()))
    return Runner(job, LocalRouter(ev, 2), out, quiet=True, stop_requested=stop)


@pytest.mark.slow
def test_each_island_refines_its_own_elites_one_after_the_other(tmp_path, island_job):
    out = tmp_path / "r.h5"
    assert main(["run", island_job, "--out", str(out), "--quiet"]) == 0
    with RunReader(out) as r:
        rows, refined, best = r.refinement(), r.refined(), r.best()
        assert int(r.attrs["analyses"]) == r.analyses
        first = [r.population(i)["genomes"] for i in range(2)]
    island, step, phase = rows["island"], rows["step"], rows["phase"]
    assert np.all(np.diff(island) >= 0) and set(island) == {0, 1}  # island 0, then 1
    assert np.all(np.diff(step) >= 0) and step[island == 1].min() > step[island == 0].max()
    lower, upper = _bounds()
    enc = Encoding(lower, upper, 6, False)
    for i in range(2):  # island i's first sweep: one-variable moves from its own designs
        history = enc.levels(first[i].reshape(-1, first[i].shape[-1]))
        sweep = (island == i) & (step == step[island == i].min())
        L = np.rint((rows["designs"][sweep] - lower) / (upper - lower) * 63).astype(int)
        d = np.abs(L[:, None, :] - history[None, :, :])
        moves = ((d > 0).sum(axis=2) == 1) & (d.max(axis=2) <= 3)
        assert moves.any(axis=1).all()
        assert 0 < (phase[island == i] == 1).sum() <= 300  # its own continuous budget
    off = (phase == 1) & rows["feasible"]  # the refined design: the best of both islands'
    assert refined["objective"] == rows["objective"][off].min()
    assert refined["feasible"] and best["feasible"]


def _bounds():
    p = make_problem({"problem": "suspension", "variant": "active"})
    return p.lower, p.upper


@pytest.mark.slow
def test_an_island_refinement_stopped_in_its_second_island_resumes_to_the_same_result(
    tmp_path, island_job, island_reference
):
    job = load_job(island_job)
    out = tmp_path / "cut.h5"
    calls = []
    rows = island_reference[0]
    second = len(np.unique(rows["step"][rows["island"] == 1]))
    cut = 12 + len(np.unique(rows["step"][rows["island"] == 0])) + second // 2

    def stop():  # once a generation, then once a refinement batch: mid second island
        calls.append(1)
        return len(calls) > cut

    r = _island_runner(job, out, stop).run()
    assert r.status == "interrupted"
    with RunReader(out) as log:
        assert log.refined() is None and 1 in log.refinement()["island"]
    r = _island_runner(load_job(island_job), out).run(resume=True)
    assert r.status == "max_generations"
    got = _refinement(out)
    _same(got, island_reference)
    assert got[3] == island_reference[3]


@pytest.mark.mpi
def test_an_island_refinement_is_the_same_on_three_ranks(tmp_path, island_job, island_reference):
    out = tmp_path / "n3.h5"
    r = run(["run", island_job, "--out", str(out), "--quiet"], n=3, timeout=300)
    assert r.returncode == 0, r.stderr
    _same(_refinement(out), island_reference)


def test_the_memetic_schedule_runs_every_n_and_after_a_stagnation():
    from distga.hybrid.memetic import MemeticSchedule

    def due(schedule, g, best, infeasible=0.0):  # one feasible design, one not
        f, c = np.array([best, best - 1]), np.array([[0.0], [1.0]])
        return schedule.due(g, f, c)

    every = MemeticSchedule(4, 0)
    assert [g for g in range(1, 13) if due(every, g, 10.0 - g)] == [4, 8, 12]
    stuck = MemeticSchedule(0, 3)  # best 5, 4, then flat: due 3 flat generations later
    bests = [5, 4, 4, 4, 4, 4, 4, 4, 1, 1]
    assert [g for g, f in enumerate(bests, 1) if due(stuck, g, float(f))] == [5, 8]


def _memetic_generation(reentry):
    """A generation of a 2-variable bowl (min at levels (40, 20); feasible where L0 <= 50)
    and the memetic step's improvement of it."""
    from distga.ga import GAConfig, assess
    from distga.ga.fitness import FitnessConfig
    from distga.hybrid.memetic import improve
    from distga.problems import Evaluation

    enc = Encoding(np.zeros(2), np.full(2, 63.0), 6, False)

    def evaluation(L):
        L = np.asarray(L, float)
        f = (L[:, 0] - 40) ** 2 + (L[:, 1] - 20) ** 2 + 1.0
        g = (L[:, 0] - 50)[:, None]
        return Evaluation(f, g, f[:, None], np.zeros(len(L), bool))

    start = np.array([[30, 30], [60, 60], [0, 63], [10, 5], [45, 25], [63, 0]])
    ga, fc = GAConfig(population=6), FitnessConfig()
    gen = assess(4, enc.genomes(start), enc, evaluation(start), ga, fc)
    cfg = HybridConfig(
        enabled=True, memetic_elites=2, min_distance=8, memetic_steps=20,
        memetic_evaluations=400, reentry=reentry,
    )  # fmt: skip
    seen = {}

    def ev(L):
        e = evaluation(L)
        for x, row in zip(enc.values(L), zip(e.objective, e.constraints, e.peaks, e.diverged)):
            seen[x.tobytes()] = row
        return e

    def rows_of(X):
        rows = [seen[x.tobytes()] for x in X]
        return Evaluation(*(np.array([r[k] for r in rows]) for k in range(4)))

    return gen, improve(gen, enc, cfg, ga, fc, ev, rows_of), enc


def test_a_lamarckian_step_puts_the_improved_designs_in_place_of_the_worst():
    gen, out, enc = _memetic_generation("lamarckian")
    before, after = enc.levels(gen.genomes), enc.levels(out.genomes)
    # the starts (45, 25) and (30, 30) descend to the bowl's bottom region
    assert [40, 20] in after.tolist() and [45, 25] in after.tolist()
    replaced = np.flatnonzero((before != after).any(axis=1))
    worst = np.argsort(gen.fitness, kind="stable")[: len(replaced)]
    assert sorted(replaced) == sorted(worst)  # the worst ones, and only they
    L = after[replaced]  # their evaluations are the improved designs' own
    assert np.array_equal(out.evaluation.objective[replaced], ((L - [40, 20]) ** 2).sum(1) + 1.0)
    assert out.fitness.max() > gen.fitness.max() and out.stop_reason is None


def test_a_baldwinian_step_keeps_the_genomes_and_lends_the_starts_their_fitness():
    gen, out, enc = _memetic_generation("baldwinian")
    assert np.array_equal(out.genomes, gen.genomes)
    changed = np.flatnonzero(out.fitness != gen.fitness)
    assert {tuple(L) for L in enc.levels(gen.genomes)[changed]} <= {(45, 25), (30, 30)}
    assert len(changed) >= 1 and np.all(out.fitness[changed] > gen.fitness[changed])


# a short GA with a memetic step of two sweeps every 4 generations, a small refinement
MEMETIC = ["ga.max_generations=12", "hybrid.memetic_every=4", "hybrid.memetic_evaluations=200"]
MEMETIC += ["hybrid.grid_evaluations=150", "hybrid.evaluations=300", "hybrid.starts=2"]
HISTORY = ("genomes", "fitness", "objective", "new_analyses", "cache_hits")


def _memetic_run(out, reentry, *more, stop=lambda: False, resume=False):
    job = load_job(JOB, [*MEMETIC, f'hybrid.reentry="{reentry}"', *more], seed=3)
    ev = SerialEvaluator(make_problem(job.problem_spec()))
    return Runner(job, ev, out, quiet=True, stop_requested=stop).run(resume=resume)


def _history(path):
    with RunReader(path) as r:
        d = r.population()
        return {k: d[k] for k in HISTORY}, _refinement(path)


def _same_run(a, b):
    for k in HISTORY:
        assert np.array_equal(a[0][k], b[0][k]), k
    _same(a[1], b[1])
    assert a[1][3] == b[1][3]  # the same analyses


@pytest.fixture(scope="module", params=["lamarckian", "baldwinian"])
def memetic(request, tmp_path_factory):
    out = tmp_path_factory.mktemp("memetic") / f"{request.param}.h5"
    assert _memetic_run(out, request.param).status == "max_generations"
    return request.param, _history(out)


@pytest.mark.slow
def test_memetic_steps_run_on_schedule_and_change_the_ga(memetic, tmp_path):
    reentry, (history, refinement) = memetic
    rows = refinement[0]
    plain = tmp_path / "plain.h5"
    _memetic_run(plain, reentry, "hybrid.memetic_every=0")
    with RunReader(plain) as r:
        base = r.population()["genomes"]
        assert 3 not in r.refinement()["phase"]  # no memetic rows without the key
    after = np.unique(rows["generation"][rows["phase"] == 3])
    assert set(after) == {4, 8}  # every 4 generations, not after the last (12)
    assert refinement[3] == refinement[4]  # attribute analyses: the GA's, memetic's, refinement's
    assert np.array_equal(history["genomes"][:4], base[:4])  # the same GA up to the first step
    assert not np.array_equal(history["genomes"][4], base[4])  # then bred from its result


@pytest.mark.slow
# calls of stop (one a generation, one a memetic or refinement batch): between the first
# step's two batches, and in the generation after it
@pytest.mark.parametrize("cut", [6, 7])
def test_a_run_stopped_in_or_after_a_memetic_step_resumes_to_the_same_run(memetic, tmp_path, cut):
    reentry, reference = memetic
    out, calls = tmp_path / "cut.h5", []

    def stop():  # once a generation, once a memetic or refinement batch
        calls.append(1)
        return len(calls) >= cut

    assert _memetic_run(out, reentry, stop=stop).status == "interrupted"
    with RunReader(out) as r:
        rows = r.refinement()
        cut_mid_step = r.generations == 4 and set(rows["step"][rows["phase"] == 3]) == {0}
    assert cut_mid_step == (cut == 6)
    assert _memetic_run(out, reentry, resume=True).status == "max_generations"
    _same_run(_history(out), reference)


@pytest.mark.slow
def test_memetic_steps_with_the_cache_off_give_the_same_run(memetic, tmp_path):
    reentry, reference = memetic
    out = tmp_path / "off.h5"
    _memetic_run(out, reentry, 'cache.scope="none"')
    got = _history(out)
    for k in ("genomes", "fitness", "objective"):
        assert np.array_equal(got[0][k], reference[0][k]), k
    _same(got[1], reference[1])
    assert got[1][3] > reference[1][3]


@pytest.mark.mpi
def test_memetic_steps_are_the_same_on_two_ranks(memetic, tmp_path):
    reentry, reference = memetic
    out = tmp_path / "n2.h5"
    sets = [a for k in [*MEMETIC, f'hybrid.reentry="{reentry}"'] for a in ("--set", k)]
    args = ["run", str(JOB), "--out", str(out), "--seed", "3", "--quiet", *sets]
    r = run(args, n=2, timeout=300)
    assert r.returncode == 0, r.stderr
    _same_run(_history(out), reference)


@pytest.mark.slow
def test_island_memetic_steps_run_per_island_and_resume_mid_step(tmp_path, job_file):
    job = str(
        job_file(
            ISLANDS
            | {"hybrid": ISLANDS["hybrid"] | {"memetic_every": 4, "memetic_evaluations": 200}},
            base="islands-ring",
        )
    )
    ref, out, calls = tmp_path / "ref.h5", tmp_path / "cut.h5", []
    assert _island_runner(load_job(job), ref).run().status == "max_generations"
    rows = _refinement(ref)[0]
    mem = rows["phase"] == 3
    assert {(int(i), int(g)) for i, g in zip(rows["island"][mem], rows["generation"][mem])} == {
        (i, g) for i in (0, 1) for g in (4, 8)
    }

    first = mem & (rows["generation"] == 4)
    batches = [len(set(rows["step"][first & (rows["island"] == i)])) for i in (0, 1)]
    assert batches[1] >= 2  # so that a stop can come in the middle of island 1's step

    def stop():  # once a generation, once a batch: after island 1's first batch
        calls.append(1)
        return len(calls) >= 4 + batches[0] + 2

    assert _island_runner(load_job(job), out, stop).run().status == "interrupted"
    with RunReader(out) as r:
        cut = r.refinement()
        assert r.generations == 4 and set(cut["island"][cut["phase"] == 3]) == {0, 1}
    assert _island_runner(load_job(job), out).run(resume=True).status == "max_generations"
    _same(_refinement(out), _refinement(ref))
    with RunReader(ref) as a, RunReader(out) as b:
        for i in range(2):
            assert np.array_equal(a.population(i)["genomes"], b.population(i)["genomes"])
