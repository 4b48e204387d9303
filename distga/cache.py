"""The fitness cache: the paper's look-up table of analysed designs, keyed by genome.

Scopes:

* ``none``: nothing is kept; every row of every generation is analysed
  (the paper's "no table" column: generations x population analyses);
* ``generation``: the paper's table, the unique designs of the previous and the
  current generation;
* ``run``: every design analysed in the run (the default).

Within one generation a design that appears several times is analysed once
for the ``generation`` and ``run`` scopes. The cache only saves analyses: the
analysis of a design does not depend on its batch, so the history is the same
for every scope.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .ga._kernels import genome_integers
from .problems.base import Evaluation

SCOPES = ("none", "generation", "run")


def genome_keys(genomes: np.ndarray) -> list:
    """One hashable key per genome row: the genome as an integer (up to 64 sites),
    else its packed bits."""
    if genomes.shape[1] <= 64:
        return genome_integers(np.ascontiguousarray(genomes, dtype=np.uint8)).tolist()
    packed = np.packbits(genomes, axis=1)
    return [row.tobytes() for row in packed]


class FitnessCache:
    """Look-up table from genome key to the row of an ``Evaluation``."""

    def __init__(self, scope: str, n_constraints: int, n_peaks: int) -> None:
        if scope not in SCOPES:
            raise ValueError(f"cache.scope must be one of {', '.join(SCOPES)}; got {scope!r}")
        self.scope = scope
        self.n_constraints = n_constraints
        self.n_peaks = n_peaks
        self._index: dict[bytes, int] = {}
        self._previous: dict[bytes, int] = {}
        self._rows: list[Evaluation] = []
        self._size = 0
        self._store = Evaluation.concatenate([], n_constraints, n_peaks)

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, key: bytes) -> bool:
        return key in self._index

    def _flat(self) -> Evaluation:
        if self._rows:
            self._store = Evaluation.concatenate(
                [self._store, *self._rows], self.n_constraints, self.n_peaks
            )
            self._rows = []
        return self._store

    def add(self, keys: list[bytes], evaluation: Evaluation) -> None:
        """Remember the evaluations of ``keys`` (ignored for scope ``none``)."""
        if self.scope == "none" or not keys:
            return
        base = self._size
        for i, k in enumerate(keys):
            self._index.setdefault(k, base + i)
        self._rows.append(evaluation)
        self._size += len(keys)

    def add_generation(self, genomes: np.ndarray, evaluation: Evaluation) -> None:
        """Remember a recorded generation's designs not yet known (resume, warm start,
        migrants); with scope ``generation`` the table then holds exactly this generation."""
        keys = genome_keys(genomes)
        first: dict[bytes, int] = {}
        for i, k in enumerate(keys):
            if k not in self._index and k not in first:
                first[k] = i
        if first:
            rows = np.fromiter(first.values(), dtype=np.int64, count=len(first))
            self.add(list(first), evaluation.take(rows))
        self.end_generation(keys)

    def get(self, keys: list[bytes]) -> Evaluation:
        """Evaluations of ``keys``, all of which must be present."""
        return self._flat().take(np.array([self._index[k] for k in keys], dtype=np.int64))

    def end_generation(self, keys: list[bytes]) -> None:
        """Close a generation; scope ``generation`` then keeps only these designs."""
        if self.scope != "generation":
            return
        flat = self._flat()
        unique = list(dict.fromkeys(keys))
        kept = flat.take(np.array([self._index[k] for k in unique], dtype=np.int64))
        self._index = {k: i for i, k in enumerate(unique)}
        self._store, self._rows, self._size = kept, [], len(unique)


class CachedEvaluation:
    """``evaluate(genomes, designs)`` for the GA: deduplicate, look up, analyse the rest.

    ``analyse(designs) -> Evaluation`` is the backend (serial or MPI). After each
    call ``last_new`` is the number of designs sent to the backend and
    ``last_hits`` the number of rows served without an analysis.
    """

    def __init__(self, cache: FitnessCache, analyse: Callable[[np.ndarray], Evaluation]) -> None:
        self.cache = cache
        self.analyse = analyse
        self.last_new = 0
        self.last_hits = 0
        self.total_new = 0

    def plan(self, genomes: np.ndarray, designs: np.ndarray) -> tuple:
        """First half of a call: the designs that need an analysis, and how to assemble."""
        if self.cache.scope == "none":
            return (None, None), designs
        keys = genome_keys(genomes)
        first: dict[bytes, int] = {}
        for i, k in enumerate(keys):
            if k not in self.cache and k not in first:
                first[k] = i
        rows = np.fromiter(first.values(), dtype=np.int64, count=len(first))
        return (keys, list(first)), designs[rows]

    def complete(self, plan: tuple, analysed: Evaluation) -> Evaluation:
        """Second half: merge the analyses of ``plan``'s designs with the cache hits."""
        keys, new_keys = plan
        if keys is None:
            result = analysed
            self.last_new, self.last_hits = len(analysed.objective), 0
        else:
            if new_keys:
                self.cache.add(new_keys, analysed)
            result = self.cache.get(keys)
            self.cache.end_generation(keys)
            self.last_new, self.last_hits = len(new_keys), len(keys) - len(new_keys)
        self.total_new += self.last_new
        return result

    def __call__(self, genomes: np.ndarray, designs: np.ndarray) -> Evaluation:
        plan, todo = self.plan(genomes, designs)
        analysed = self.analyse(todo) if len(todo) or plan[0] is None else None
        if analysed is None:
            c = self.cache
            analysed = Evaluation.concatenate([], c.n_constraints, c.n_peaks)
        return self.complete(plan, analysed)
