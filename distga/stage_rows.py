"""The hybrid stage's rows: evaluated designs kept without copying their batches, and
the run log's refinement rows built from queued batches."""

from __future__ import annotations

import itertools

import numpy as np

from .hybrid import PHASES
from .problems import Evaluation


class DesignCache:
    """Analyses of designs off the grid, by their bytes (scope ``none``: no memory);
    each kept as (its batch's evaluation, its row)."""

    def __init__(self, scope: str) -> None:
        self.keep = scope != "none"
        self.rows: dict[bytes, tuple[Evaluation, int]] = {}

    def split(self, designs: np.ndarray) -> tuple[list[int], list[bytes]]:
        """The rows of ``designs`` not held, and every row's key."""
        keys = [d.tobytes() for d in designs]
        if not (self.keep and self.rows):
            return list(range(len(keys))), keys
        return [i for i, k in enumerate(keys) if k not in self.rows], keys

    def add(self, keys: list[bytes], e: Evaluation, first: bool = False) -> None:
        """Keep the rows of ``e`` under ``keys``; ``first``: a key already held stays."""
        new = zip(keys, zip(itertools.repeat(e), range(len(keys))))
        if first:
            for k, row in new:
                self.rows.setdefault(k, row)
        else:
            self.rows.update(new)

    def evaluation(self, keys: list[bytes]) -> Evaluation:
        return stack_rows([self.rows[k] for k in keys])


class BatchRows:
    """Evaluated batches, searched by design (its bytes): the latest batch holding a
    design gives its row. Adding costs nothing; only a lookup searches."""

    def __init__(self) -> None:
        self.batches: list[tuple[np.ndarray, Evaluation]] = []

    def add(self, designs: np.ndarray, e: Evaluation) -> None:
        self.batches.append((_bits(designs), e))

    def find(self, design: np.ndarray) -> tuple[Evaluation, int]:
        x = _bits(np.asarray(design, np.float64)[None])[0]
        for bits, e in reversed(self.batches):
            hit = np.flatnonzero((bits == x).all(axis=1))
            if len(hit):
                return e, int(hit[-1])
        raise KeyError("a design this stage did not evaluate")

    def rows(self, designs: np.ndarray) -> Evaluation:
        return stack_rows([self.find(x) for x in designs])


def _bits(designs: np.ndarray) -> np.ndarray:
    """The designs' float64 bits as integers: equality is bytewise."""
    return np.ascontiguousarray(designs, np.float64).view(np.int64)


def stack_rows(rows: list[tuple[Evaluation, int]]) -> Evaluation:
    """One evaluation of the rows (evaluation, index)."""
    return Evaluation(
        np.array([e.objective[j] for e, j in rows], np.float64),
        np.array([e.constraints[j] for e, j in rows], np.float64),
        np.array([e.peaks[j] for e, j in rows], np.float64),
        np.array([e.diverged[j] for e, j in rows], bool),
    )


def evaluation_of(e) -> Evaluation:
    """``e`` with the dtypes of the log's rows."""
    return Evaluation(
        np.asarray(e.objective, np.float64),
        np.asarray(e.constraints, np.float64),
        np.asarray(e.peaks, np.float64),
        np.asarray(e.diverged, bool),
    )


def log_rows(batches: list[tuple], island: int) -> dict:
    """The run log's refinement rows of queued batches (step, phase, generation, designs,
    evaluation, analysed), committed together at a phase's end and every ``FLUSH_SECONDS``
    within one: a killed run loses at most those, which a resume analyses again (the same
    designs, the same result)."""
    n = [len(b[3]) for b in batches]
    es = [b[4] for b in batches]

    def each(values, dtype):
        return np.repeat(np.array(values, dtype), n)

    constraints = np.concatenate([e.constraints for e in es])
    diverged = np.concatenate([e.diverged for e in es])
    return {
        "designs": np.concatenate([b[3] for b in batches]),
        "objective": np.concatenate([e.objective for e in es]),
        "constraints": constraints,
        "peaks": np.concatenate([e.peaks for e in es]),
        "diverged": diverged,
        "feasible": np.all(constraints <= 0.0, axis=1) & ~diverged,  # ``Evaluation.feasible``
        "analysed": np.concatenate([b[5] for b in batches]),
        "phase": each([PHASES.index(b[1]) for b in batches], np.uint8),
        "step": each([b[0] for b in batches], np.int64),
        "island": np.full(sum(n), island, np.int32),
        "generation": each([b[2] for b in batches], np.int32),
    }
