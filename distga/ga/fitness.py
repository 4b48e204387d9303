"""The paper's penalised fitness ``Y = fmax - alpha f - eta sum(max(0, g_i))``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    penalty = np.maximum(constraints, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        y = config.fmax - config.alpha * objective - config.eta * penalty
    bad = diverged | ~np.isfinite(y)
    y[bad] = -np.inf
    return y
