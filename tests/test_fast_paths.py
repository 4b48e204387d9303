"""The compiled fast paths equal the plain numpy definitions they replace, bitwise."""

import json

import numpy as np
import pytest

from distga.ga import Encoding, FitnessConfig, GAConfig, penalised_fitness
from distga.ga.engine import assess, breed
from distga.ga.operators import (
    bit_flip_mutation,
    one_point_crossover,
    rank_order,
    rank_selection,
    tournament_selection,
)
from distga.outcome import rng_json
from distga.problems.base import Evaluation


def _plain_breed(genomes, fitness, rng, config):
    """``breed`` as the composition of the documented operators."""
    n = config.population
    if config.selection == "rank":
        idx = rank_selection(fitness, n, rng, config.rank_pressure)
    else:
        idx = tournament_selection(fitness, n, rng, config.tournament_size)
    children = one_point_crossover(genomes[idx], rng, config.crossover_probability)
    children = bit_flip_mutation(children, rng, config.mutation_probability)
    if config.elitism:
        children[n - config.elitism :] = genomes[rank_order(fitness)[: config.elitism]]
    return children


@pytest.mark.parametrize(
    "n,length,selection,pc,pm,elitism",
    [
        (100, 48, "rank", 1.0, 0.002, 0),
        (37, 48, "rank", 0.6, 0.05, 2),
        (20, 70, "tournament", 0.9, 0.01, 0),
        (9, 2, "rank", 1.0, 0.1, 0),  # cuts need no draw (one possible cut)
        (8, 1, "tournament", 1.0, 0.3, 1),  # no cut at all
    ],
)
def test_breed_draws_and_children_equal_the_numpy_operators(n, length, selection, pc, pm, elitism):
    config = GAConfig(
        population=n,
        selection=selection,
        crossover_probability=pc,
        mutation_probability=pm,
        elitism=elitism,
    )
    for seed in range(6):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        if seed % 2:  # leave a half-used 32-bit draw in both generators
            a.integers(0, 5, 3)
            b.integers(0, 5, 3)
        genomes = a.integers(0, 2, size=(n, length), dtype=np.uint8)
        b.integers(0, 2, size=(n, length), dtype=np.uint8)
        fitness = a.random(n)
        b.random(n)
        fitness[seed % n] = -np.inf
        for _ in range(3):
            fast = breed(genomes, fitness, a, config)
            plain = _plain_breed(genomes, fitness, b, config)
            assert fast.dtype == plain.dtype and np.array_equal(fast, plain)
            assert a.bit_generator.state == b.bit_generator.state
            genomes = fast


@pytest.mark.parametrize("bits,gray", [(6, False), (6, True), (11, False)])
def test_compiled_decode_equals_values_of_levels(bits, gray):
    rng = np.random.default_rng(bits)
    enc = Encoding(rng.random(5) * 10, 10 + rng.random(5) * 1e5, bits, gray)
    g = rng.integers(0, 2, size=(200, enc.length), dtype=np.uint8)
    assert np.array_equal(enc.decode(g), enc.values(enc.levels(g)))


def test_assess_matches_the_plain_definitions():
    rng = np.random.default_rng(4)
    n = 60
    enc = Encoding(np.zeros(3), np.ones(3), 4)
    genomes = rng.integers(0, 2, size=(n, enc.length), dtype=np.uint8)
    genomes[10:20] = genomes[3]
    constraints = rng.normal(-0.01, 0.01, size=(n, 6))
    objective = rng.random(n)
    diverged = rng.random(n) < 0.1
    objective[diverged] = np.inf
    constraints[diverged] = np.inf
    e = Evaluation(objective, constraints, np.zeros((n, 2)), diverged)
    fc = FitnessConfig()
    g = assess(5, genomes, enc, e, GAConfig(population=n), fc)
    fitness = penalised_fitness(objective, constraints, diverged, fc)
    assert np.array_equal(g.fitness, fitness)
    best = int(rank_order(fitness)[0])
    assert g.best_index == best
    assert g.best_share == np.mean((genomes == genomes[best]).all(axis=1))
    feasible = np.all(constraints <= 0, axis=1) & ~diverged
    assert np.array_equal(e.feasible, feasible)
    idx = np.flatnonzero(feasible)
    assert g.best_feasible_index == idx[np.argmax(fitness[idx])]
    none = Evaluation(objective, np.ones((n, 6)), np.zeros((n, 2)), diverged)
    assert assess(5, genomes, enc, none, GAConfig(population=n), fc).best_feasible_index == -1


def test_rng_state_json_is_json_dumps_of_the_state():
    for bg in (np.random.PCG64(3), np.random.PCG64DXSM(3)):
        rng = np.random.Generator(bg)
        rng.integers(0, 9, 5)
        assert rng_json(rng) == json.dumps(rng.bit_generator.state).encode()
        assert json.loads(rng_json(rng)) == rng.bit_generator.state
