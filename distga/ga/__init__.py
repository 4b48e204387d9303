"""The genetic algorithm: encoding, operators, fitness, stopping and the loop.

Pure code over numpy arrays and an explicit ``numpy.random.Generator``; it knows
nothing of MPI, HDF5 or the physical model.
"""

from .encoding import Encoding
from .engine import (
    SELECTIONS,
    STOP_REASONS,
    GAConfig,
    Generation,
    Population,
    assess,
    breed,
    evolve,
    stop_reason,
)
from .fitness import FitnessConfig, penalised_fitness
from .operators import (
    bit_flip_mutation,
    linear_rank_probabilities,
    one_point_crossover,
    rank_order,
    rank_selection,
    tournament_selection,
)

__all__ = [
    "SELECTIONS",
    "STOP_REASONS",
    "Encoding",
    "FitnessConfig",
    "GAConfig",
    "Generation",
    "Population",
    "assess",
    "bit_flip_mutation",
    "breed",
    "evolve",
    "linear_rank_probabilities",
    "one_point_crossover",
    "penalised_fitness",
    "rank_order",
    "rank_selection",
    "stop_reason",
    "tournament_selection",
]
