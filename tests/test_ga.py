"""GA operators, fitness and stopping: unit tests with statistical bounds."""

import numpy as np
import pytest

from distga.ga import (
    Encoding,
    FitnessConfig,
    GAConfig,
    Population,
    bit_flip_mutation,
    evolve,
    linear_rank_probabilities,
    one_point_crossover,
    penalised_fitness,
    rank_selection,
    stop_reason,
    tournament_selection,
)
from distga.problems import AnalyticProblem, SuspensionProblem


def test_decoding_levels_follow_model_md():
    p = SuspensionProblem("active")
    enc = Encoding(p.lower, p.upper, 6)
    levels = np.array([[3, 0, 0, 0, 60, 0, 0, 63]])
    x = enc.decode(enc.genomes(levels))
    # docs/model.md's examples, as the paper prints them (rounded to about four digits)
    assert abs(x[0, 0] - 12510) < 2 and abs(x[0, 4] - 133847) < 1
    assert x[0, 1] == p.lower[1] and x[0, 7] == p.upper[7]
    np.testing.assert_allclose(x[0], p.lower + (p.upper - p.lower) * levels[0] / 63)


@pytest.mark.parametrize("gray", [False, True])
def test_encoding_round_trips_every_level(gray):
    enc = Encoding(np.zeros(3), np.ones(3), 5, gray)
    levels = np.stack([np.arange(32)] * 3, axis=1)
    g = enc.genomes(levels)
    assert g.shape == (32, 15) and set(np.unique(g)) <= {0, 1}
    assert np.array_equal(enc.levels(g), levels)


def test_gray_code_neighbours_differ_in_one_bit():
    enc = Encoding(np.zeros(1), np.ones(1), 6, gray=True)
    g = enc.genomes(np.arange(64)[:, None])
    assert (np.abs(np.diff(g.astype(int), axis=0)).sum(axis=1) == 1).all()


def test_binary_msb_first():
    enc = Encoding(np.zeros(1), np.ones(1) * 63, 6)
    assert enc.decode(np.array([[0, 0, 0, 0, 1, 1]], np.uint8))[0, 0] == 3


def test_crossover_exchanges_exactly_the_tail_after_the_cut():
    rng = np.random.default_rng(0)
    a = np.zeros((1, 20), np.uint8)
    b = np.ones((1, 20), np.uint8)
    for _ in range(50):
        c = one_point_crossover(np.vstack([a, b]), rng, 1.0)
        cut = int(np.argmax(c[0]))  # first site taken from b
        assert 1 <= cut <= 19
        assert (c[0, :cut] == 0).all() and (c[0, cut:] == 1).all()
        assert (c[1, :cut] == 1).all() and (c[1, cut:] == 0).all()


def test_crossover_probability_zero_copies_and_odd_row_passes_through():
    rng = np.random.default_rng(1)
    p = rng.integers(0, 2, (5, 12), dtype=np.uint8)
    assert np.array_equal(one_point_crossover(p, rng, 0.0), p)
    c = one_point_crossover(p, rng, 1.0)
    assert np.array_equal(c[4], p[4])


def test_crossover_rate_is_respected():
    rng = np.random.default_rng(2)
    p = np.zeros((2000, 10), np.uint8)
    p[1::2] = 1  # every pair is (zeros, ones)
    c = one_point_crossover(p, rng, 0.6)
    crossed = (c[0::2] != p[0::2]).any(axis=1).mean()
    assert abs(crossed - 0.6) < 4 * np.sqrt(0.6 * 0.4 / 1000)


def test_mutation_flips_at_the_configured_rate():
    rng = np.random.default_rng(3)
    g = np.zeros((2000, 50), np.uint8)
    rate = 0.002
    m = bit_flip_mutation(g, rng, rate)
    n = g.size
    flips = int(m.sum())
    sd = np.sqrt(n * rate * (1 - rate))
    assert abs(flips - n * rate) < 4 * sd
    assert bit_flip_mutation(g, rng, 0.0).sum() == 0
    assert bit_flip_mutation(g, rng, 1.0).all()


def test_rank_probabilities_are_linear_and_sum_to_one():
    p = linear_rank_probabilities(100, 1.8)
    assert np.isclose(p.sum(), 1.0)
    assert np.isclose(p[0] * 100, 1.8) and np.isclose(p[-1] * 100, 0.2)
    assert np.allclose(np.diff(p), np.diff(p)[0])


def test_rank_selection_expected_copies_follow_the_ranking():
    rng = np.random.default_rng(4)
    n, trials = 20, 4000
    fitness = rng.permutation(n).astype(float)  # distinct, shuffled
    counts = np.zeros(n)
    for _ in range(trials):
        counts += np.bincount(rank_selection(fitness, n, rng, 1.8), minlength=n)
    expected = linear_rank_probabilities(n, 1.8) * n * trials
    order = np.argsort(-fitness)
    observed = counts[order]
    sd = np.sqrt(expected)
    assert (np.abs(observed - expected) < 5 * sd).all()
    assert np.corrcoef(observed, expected)[0, 1] > 0.99


def test_rank_selection_ignores_fitness_scale():
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    f = np.array([1.0, 5.0, 3.0, -2.0])
    assert np.array_equal(rank_selection(f, 50, rng1), rank_selection(f * 1e6 - 7, 50, rng2))


def test_tournament_selection_prefers_the_fitter():
    rng = np.random.default_rng(6)
    f = np.arange(10.0)
    picks = tournament_selection(f, 20000, rng, 2)
    share_best = (picks == 9).mean()
    assert abs(share_best - (1 - 0.9**2)) < 0.01  # best wins any tournament it is in
    assert (picks == 0).mean() < 0.015  # worst only wins against itself: 1 %


def test_fitness_formula_and_divergence_ranks_last():
    f = np.array([0.4, 0.4, 1.0, np.inf])
    g = np.array([[-1.0, -1], [0.01, -1], [-1, -1], [np.inf, np.inf]])
    div = np.array([False, False, False, True])
    y = penalised_fitness(f, g, div, FitnessConfig())
    assert y[0] == 1000 - 100 * 0.4
    assert np.isclose(y[1], 1000 - 40 - 10000 * 0.01)
    assert y[3] == -np.inf and not np.isnan(y).any()
    y0 = penalised_fitness(f, g, div, FitnessConfig(alpha=0.0))
    assert y0[3] == -np.inf and not np.isnan(y0).any()


def test_stop_rule():
    cfg = GAConfig(stop_share=0.3, max_generations=10, target_objective=0.5)
    assert stop_reason(2, 0.3, 1.0, True, cfg) == "converged"
    assert stop_reason(2, 0.29, 1.0, True, cfg) is None
    assert stop_reason(1, 1.0, 1.0, True, cfg) is None  # the random generation never converges
    assert stop_reason(3, 0.1, 0.4, True, cfg) == "target_reached"
    assert stop_reason(3, 0.1, 0.4, False, cfg) is None
    assert stop_reason(10, 0.1, 1.0, True, cfg) == "max_generations"


def test_evolve_is_reproducible_and_stops():
    prob = AnalyticProblem(4)
    enc = Encoding(prob.lower, prob.upper, 6)
    cfg = GAConfig(population=30, max_generations=40)

    def run(seed):
        ev = lambda g, x: prob.evaluate(x)  # noqa: E731
        return list(evolve(cfg, enc, ev, np.random.default_rng(seed)))

    a, b = run(3), run(3)
    assert len(a) == len(b) and a[-1].stop_reason is not None
    assert all(np.array_equal(x.genomes, y.genomes) for x, y in zip(a, b))
    assert not np.array_equal(run(4)[1].genomes, a[1].genomes)
    best = [g.evaluation.objective[g.best_index] for g in a]
    assert best[-1] < best[0]


def test_population_ask_tell_is_the_evolve_loop():
    """A ``Population`` stepped by hand (ask, evaluate, tell) draws and assesses exactly
    what ``evolve`` yields; a ``last`` replaced between steps is what the next ask breeds."""
    prob = AnalyticProblem(4)
    enc = Encoding(prob.lower, prob.upper, 6)
    cfg = GAConfig(population=16, max_generations=8, stop_share=1.0)
    ref = list(evolve(cfg, enc, lambda g, x: prob.evaluate(x), np.random.default_rng(5)))
    pop = Population(cfg, enc, np.random.default_rng(5))
    with pytest.raises(RuntimeError, match="before ask"):
        pop.tell(prob.evaluate(enc.decode(enc.random(np.random.default_rng(0), 16))))
    mine = []
    while not pop.stopped:
        genomes, designs = pop.ask()
        assert np.array_equal(designs, enc.decode(genomes))
        mine.append(pop.tell(prob.evaluate(designs)))
    assert [g.generation for g in mine] == list(range(1, 9)) and mine[-1].stop_reason
    for a, b in zip(ref, mine):
        assert np.array_equal(a.genomes, b.genomes) and np.array_equal(a.fitness, b.fitness)
    swapped = Population(cfg, enc, np.random.default_rng(1), last=ref[2])
    other = Population(cfg, enc, np.random.default_rng(1), last=ref[3])
    assert not np.array_equal(swapped.ask()[0], other.ask()[0])


def test_elitism_keeps_the_best():
    prob = AnalyticProblem(4)
    enc = Encoding(prob.lower, prob.upper, 6)
    cfg = GAConfig(population=20, max_generations=15, elitism=2, stop_share=1.0)
    gens = list(evolve(cfg, enc, lambda g, x: prob.evaluate(x), np.random.default_rng(0)))
    best = [g.fitness.max() for g in gens]
    assert all(b2 >= b1 for b1, b2 in zip(best, best[1:]))


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"population": 0}, "population"),
        ({"mutation_probability": 1.5}, "mutation_probability"),
        ({"crossover_probability": -0.1}, "crossover_probability"),
        ({"selection": "roulette"}, "selection"),
        ({"elitism": 100}, "elitism"),
    ],
)
def test_ga_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        GAConfig(**kw)
