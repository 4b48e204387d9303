"""The fitness cache: lookups, repeats, scopes and growth, for both key kinds."""

import numpy as np
import pytest

from distga.cache import CachedEvaluation, FitnessCache
from distga.problems.base import Evaluation


def _evaluate(genomes):
    """A deterministic stand-in analysis: every value a function of the genome."""
    w = np.arange(1, genomes.shape[1] + 1)
    s = (genomes * w).sum(axis=1).astype(float)
    return Evaluation(
        s,
        np.stack([s - k for k in range(6)], axis=1),
        np.stack([s, -s], axis=1),
        (s % 7) == 0,
    )


def _expected(genomes, e):
    assert np.array_equal(e.objective, _evaluate(genomes).objective)
    assert np.array_equal(e.constraints, _evaluate(genomes).constraints)
    assert np.array_equal(e.peaks, _evaluate(genomes).peaks)
    assert np.array_equal(e.diverged, _evaluate(genomes).diverged)


@pytest.mark.parametrize("length", [48, 64, 65, 90])
@pytest.mark.parametrize("scope", ["none", "generation", "run"])
def test_cached_evaluation_returns_every_rows_analysis(length, scope):
    rng = np.random.default_rng(length)
    sent = []

    def analyse(designs):
        sent[-1] += len(designs)
        return _evaluate(designs.astype(np.uint8))

    cached = CachedEvaluation(FitnessCache(scope, 6, 2), analyse)
    pool = rng.integers(0, 2, size=(150, length), dtype=np.uint8)
    seen = set()
    previous = set()
    for _ in range(12):
        sent.append(0)  # no call when every design is known
        genomes = pool[rng.integers(0, len(pool), 80)]
        e = cached(genomes, genomes.astype(float))
        _expected(genomes, e)
        rows = {r.tobytes() for r in genomes}
        known = {"none": set(), "generation": previous, "run": seen}[scope]
        new = len(genomes) if scope == "none" else len(rows - known)
        assert cached.last_new == sent[-1] == new
        assert cached.last_hits == len(genomes) - new
        seen |= rows
        previous = rows
    assert cached.total_new == sum(sent)


def test_the_table_grows_past_its_first_capacity():
    rng = np.random.default_rng(1)
    cache = FitnessCache("run", 6, 2)
    genomes = np.unique(rng.integers(0, 2, size=(5000, 40), dtype=np.uint8), axis=0)
    for part in np.array_split(genomes, 7):
        cache.add_generation(part, _evaluate(part))
    assert len(cache) == len(genomes)
    _expected(genomes, cache.get(genomes))
    keys, todo = cache.plan(genomes[::-1])
    assert len(todo) == 0


def test_get_refuses_unknown_genomes_and_plan_lists_each_new_one_once():
    cache = FitnessCache("run", 6, 2)
    g = np.array([[0, 1, 1], [1, 1, 1], [0, 1, 1], [0, 0, 0]], np.uint8)
    keys, todo = cache.plan(g)
    assert list(todo) == [0, 1, 3]  # the repeat of row 0 is not analysed again
    cache.add_generation(g[:2], _evaluate(g[:2]))
    with pytest.raises(KeyError):
        cache.get(g)
    _expected(g[:3], cache.get(g[:3]))
