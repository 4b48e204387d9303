"""The paper's penalised fitness ``Y = fmax - alpha f - eta sum(max(0, g_i))``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._kernels import penalised


@dataclass(frozen=True)
class FitnessConfig:
    fmax: float = 1000.0
    alpha: float = 100.0
    eta: float = 10000.0


def penalised_fitness(
    objective: np.ndarray,
    constraints: np.ndarray,
    diverged: np.ndarray,
    config: FitnessConfig | None = None,
) -> np.ndarray:
    """Fitness to maximise; ``-inf`` for diverged or non-finite analyses (ranked last)."""
    config = config or FitnessConfig()
    return penalised(
        np.ascontiguousarray(objective, dtype=np.float64),
        np.ascontiguousarray(constraints, dtype=np.float64),
        np.ascontiguousarray(diverged, dtype=np.bool_),
        float(config.fmax),
        float(config.alpha),
        float(config.eta),
    )
