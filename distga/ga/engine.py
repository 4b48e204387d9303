"""The generational GA of the seed paper as a pure, resumable generator.

Pseudocode of ``evolve``::

    if starting:   P <- uniform random genomes;  evaluate P;  yield generation 1
    else:          P <- the last recorded generation (its rng state restored by the caller)
    while the last generation did not stop:
        pool     <- select(P, fitness)              # rank roulette or tournament
        children <- one_point_crossover(pool, pc)   # consecutive pool rows are random pairs
        children <- bit_flip_mutation(children, pm)
        children[-e:] <- the e best of P            # elitism, off by default
        evaluate children;  yield the new generation
    stop when the best-fitness design makes up >= stop_share of a generation,
    or its objective reaches target_objective (feasible), or max_generations

The GA knows nothing of MPI, caches or files. A ``Population`` is its ask/tell step;
``evolve`` loops it, calling ``evaluate(genomes, designs)``,
which returns the ``Evaluation`` of every row, and yields plain records.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from ..registry import Registry
from ._kernels import (
    assess_arrays,
    cross_and_mutate_drawing,
    function_address,
    rank_breed_drawing,
)
from .encoding import Encoding
from .fitness import FitnessConfig
from .operators import (
    cumulative_rank_probabilities,
    rank_order,
    rank_selection,
    tournament_selection,
)

# ga.selection: name -> select(fitness, n_select, rng, config) -> (n_select,) indices
# into the population (the parent pool, consecutive rows paired for crossover)
SELECTIONS: Registry[Callable] = Registry("ga.selection")
DEFAULT_FITNESS = FitnessConfig()
STOP_REASONS = ("converged", "target_reached", "max_generations")


@dataclass(frozen=True)
class GAConfig:
    """Parameters of the GA (defaults: the paper's, plus documented choices).

    ``rank_pressure`` is Whitley's bias: the best design expects that many
    copies in the parent pool (the paper does not state it).
    """

    population: int = 100
    bits_per_variable: int = 6
    gray: bool = False
    selection: str = "rank"
    rank_pressure: float = 1.8
    tournament_size: int = 2
    crossover_probability: float = 1.0
    mutation_probability: float = 0.002
    elitism: int = 0
    stop_share: float = 0.3
    max_generations: int = 500
    target_objective: float | None = None

    def __post_init__(self) -> None:
        def bad(key, allowed, value):
            raise ValueError(f"ga.{key} must be {allowed}; got {value!r}")

        if not (isinstance(self.population, int) and self.population >= 2):
            bad("population", "an integer >= 2", self.population)
        if not (isinstance(self.bits_per_variable, int) and 1 <= self.bits_per_variable <= 30):
            bad("bits_per_variable", "an integer in 1..30", self.bits_per_variable)
        if self.selection not in SELECTIONS:
            bad("selection", f"one of {', '.join(SELECTIONS)}", self.selection)
        if not 1.0 <= self.rank_pressure <= 2.0:
            bad("rank_pressure", "in [1, 2]", self.rank_pressure)
        if not (isinstance(self.tournament_size, int) and self.tournament_size >= 1):
            bad("tournament_size", "an integer >= 1", self.tournament_size)
        for key in ("crossover_probability", "mutation_probability"):
            v = getattr(self, key)
            if not 0.0 <= v <= 1.0:
                bad(key, "in [0, 1]", v)
        if not (isinstance(self.elitism, int) and 0 <= self.elitism < self.population):
            bad("elitism", f"an integer in 0..{self.population - 1}", self.elitism)
        if not 0.0 < self.stop_share <= 1.0:
            bad("stop_share", "in (0, 1]", self.stop_share)
        if not (isinstance(self.max_generations, int) and self.max_generations >= 1):
            bad("max_generations", "an integer >= 1", self.max_generations)
        t = self.target_objective
        if t is not None and not math.isfinite(t):
            bad("target_objective", "a finite number", t)


@dataclass
class Generation:
    """One evaluated generation. ``generation`` counts from 1 (the random one)."""

    generation: int
    genomes: np.ndarray  # (P, L) uint8
    designs: np.ndarray  # (P, n_var)
    evaluation: object  # problems.Evaluation
    fitness: np.ndarray  # (P,)
    best_index: int
    best_share: float
    stop_reason: str | None
    best_feasible_index: int = -1  # the fittest feasible design, -1 when none is


@SELECTIONS.register("rank")
def select_rank(
    fitness: np.ndarray, n_select: int, rng: np.random.Generator, config: GAConfig
) -> np.ndarray:
    """Whitley's linear ranking roulette with ``config.rank_pressure``."""
    return rank_selection(fitness, n_select, rng, config.rank_pressure)


@SELECTIONS.register("tournament")
def select_tournament(
    fitness: np.ndarray, n_select: int, rng: np.random.Generator, config: GAConfig
) -> np.ndarray:
    """Tournaments of ``config.tournament_size`` drawn with replacement."""
    return tournament_selection(fitness, n_select, rng, config.tournament_size)


def parent_pool(fitness: np.ndarray, rng: np.random.Generator, config: GAConfig) -> np.ndarray:
    """The ``config.population`` parent indices that ``config.selection`` draws, checked:
    a registered operator that returns anything else is a ``ValueError`` naming it."""
    n = config.population
    pool = np.asarray(SELECTIONS.get(config.selection)(fitness, n, rng, config))
    if pool.shape != (n,) or not np.issubdtype(pool.dtype, np.integer):
        raise ValueError(
            f"ga.selection {config.selection!r}: returned {pool.dtype} of shape {pool.shape}; "
            f"expected ({n},) integer indices"
        )
    if n and not (0 <= pool.min() and pool.max() < len(fitness)):
        raise ValueError(
            f"ga.selection {config.selection!r}: an index is outside 0..{len(fitness) - 1}"
        )
    return pool


def breed(
    genomes: np.ndarray, fitness: np.ndarray, rng: np.random.Generator, config: GAConfig
) -> np.ndarray:
    """The next generation's genomes from the current one (selection, crossover, mutation).

    The draws and the arithmetic are those of the selection operator registered as
    ``config.selection``, ``one_point_crossover`` and ``bit_flip_mutation`` applied in
    turn; the draws are made from ``rng``'s bit generator and the loops run compiled.
    """
    n = config.population
    bits = rng.bit_generator.ctypes
    draws = function_address(bits.next_double), function_address(bits.next_uint32)
    pc, pm = config.crossover_probability, config.mutation_probability
    if SELECTIONS.get(config.selection) is select_rank:
        # the same draws as select_rank and the crossover's, in one compiled call
        cum = cumulative_rank_probabilities(len(fitness), config.rank_pressure)
        children = rank_breed_drawing(*draws, bits.state_address, genomes, fitness, cum, n, pc, pm)
    else:
        pool = genomes[parent_pool(fitness, rng, config)]
        children = cross_and_mutate_drawing(*draws, bits.state_address, pool, pc, pm)
    if config.elitism:
        children[n - config.elitism :] = genomes[rank_order(fitness)[: config.elitism]]
    return children


def stop_reason(
    generation: int, best_share: float, best_objective: float, best_feasible: bool, config: GAConfig
) -> str | None:
    """Why the run stops after this generation, or None."""
    if generation > 1 and best_share >= config.stop_share:
        return "converged"
    t = config.target_objective
    if t is not None and best_feasible and best_objective <= t:
        return "target_reached"
    if generation >= config.max_generations:
        return "max_generations"
    return None


def assess(
    generation: int,
    genomes: np.ndarray,
    encoding: Encoding,
    evaluation,
    config: GAConfig,
    fitness_config: FitnessConfig,
    designs: np.ndarray | None = None,
) -> Generation:
    """Fitness, best design, its share and the stop decision of an evaluated generation."""
    fc = fitness_config
    fitness, best, share, feasible, best_feasible = assess_arrays(
        np.ascontiguousarray(evaluation.objective, dtype=np.float64),
        np.ascontiguousarray(evaluation.constraints, dtype=np.float64),
        np.ascontiguousarray(evaluation.diverged, dtype=np.bool_),
        np.ascontiguousarray(genomes, dtype=np.uint8),
        float(fc.fmax),
        float(fc.alpha),
        float(fc.eta),
    )
    reason = stop_reason(
        generation, share, float(evaluation.objective[best]), bool(feasible[best]), config
    )
    if designs is None:
        designs = encoding.decode(genomes)
    evaluation.know_feasible(feasible)
    return Generation(
        generation, genomes, designs, evaluation, fitness, best, share, reason, best_feasible
    )


def warm_up(config: GAConfig, encoding: Encoding, fitness_config: FitnessConfig) -> None:
    """Compile or load the GA's compiled loops (a throwaway generation of 4 designs)."""

    class _Evaluation:  # the fields ``assess`` reads
        objective, constraints, diverged = np.ones(4), np.zeros((4, 1)), np.zeros(4, bool)

        def know_feasible(self, feasible):
            pass

    rng = np.random.default_rng(0)
    small = GAConfig(population=4, selection=config.selection, tournament_size=1)
    g = assess(1, encoding.random(rng, 4), encoding, _Evaluation(), small, fitness_config)
    breed(g.genomes, g.fitness, rng, small)


class Population:
    """One population's GA as ask/tell steps: ``ask()`` gives the genomes (and their
    designs) to evaluate, ``tell(evaluation)`` assesses them as the next generation.

    The first ``ask`` draws a random population; every later one breeds from ``last``,
    which an orchestrator may replace between steps (a memetic step, migrants). ``rng``
    is the population's own stream: a resume restores it and passes ``last``.
    """

    def __init__(
        self,
        config: GAConfig,
        encoding: Encoding,
        rng: np.random.Generator,
        fitness_config: FitnessConfig = DEFAULT_FITNESS,
        last: Generation | None = None,
    ) -> None:
        self.config, self.encoding, self.rng = config, encoding, rng
        self.fitness_config = fitness_config
        self.last = last
        self.asked: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def stopped(self) -> bool:
        """Whether the last generation met the GA's stop rule."""
        return self.last is not None and self.last.stop_reason is not None

    def ask(self) -> tuple[np.ndarray, np.ndarray]:
        """The next generation's genomes (P, L) and their designs (P, n_var)."""
        c = self.config
        if self.last is None:
            genomes = self.encoding.random(self.rng, c.population)
        else:
            genomes = breed(self.last.genomes, self.last.fitness, self.rng, c)
        self.asked = genomes, self.encoding.decode(genomes)
        return self.asked

    def tell(self, evaluation) -> Generation:
        """The asked genomes with their ``evaluation``, assessed: the new ``last``."""
        if self.asked is None:
            raise RuntimeError("Population.tell before ask")
        (genomes, designs), self.asked = self.asked, None
        g = 1 if self.last is None else self.last.generation + 1
        self.last = assess(
            g, genomes, self.encoding, evaluation, self.config, self.fitness_config, designs
        )
        return self.last


def evolve(
    config: GAConfig,
    encoding: Encoding,
    evaluate: Callable[[np.ndarray, np.ndarray], object],
    rng: np.random.Generator,
    fitness_config: FitnessConfig = DEFAULT_FITNESS,
    last: Generation | None = None,
    improve: Callable[[Generation], Generation] | None = None,
) -> Iterator[Generation]:
    """Yield evaluated generations until a stop rule fires (module docstring): a
    ``Population``'s ask/tell steps in a loop.

    ``evaluate(genomes, designs)`` returns the ``Evaluation`` of every row.
    ``last`` resumes after a recorded generation; ``rng`` must then be in the
    state it had right after that generation was yielded. ``improve(generation)``,
    where given, is the population bred from, for each yielded generation that does
    not stop the run (a memetic step).
    """
    pop = Population(config, encoding, rng, fitness_config, last)
    if last is None:
        yield pop.tell(evaluate(*pop.ask()))
    while not pop.stopped:
        if improve is not None:
            pop.last = improve(pop.last)
        yield pop.tell(evaluate(*pop.ask()))
