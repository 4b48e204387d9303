"""Evaluators: the single parallel seam. ``analyse(designs) -> Evaluation``.

``SerialEvaluator`` runs in this process; ``distga.parallel`` holds the MPI
master/worker evaluator with the same interface.
"""

from .serial import Interrupted, RankTiming, SerialEvaluator

__all__ = ["Interrupted", "RankTiming", "SerialEvaluator"]
