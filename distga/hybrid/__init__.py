"""The hybrid GA: local refinement of the GA's best designs, on the grid and off it.

Pure code: every search here calls ``evaluate(designs, phase, step)`` for a batch of
designs and gets back an object with ``objective`` (n,) and ``constraints`` (n, m). It
knows nothing of MPI, caches or files; the driver routes the batches through the cache
and the evaluator and logs each one, so a resumed run replays them exactly.
"""

from .elites import EliteArchive, better
from .plan import PHASES, HybridConfig, HybridResult, refine

__all__ = ["PHASES", "EliteArchive", "HybridConfig", "HybridResult", "better", "refine"]
