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

from . import _cache_kernels as K
from .problems.base import Evaluation

SCOPES = ("none", "generation", "run")


class _IntIndex:
    """Keys of genomes of at most 64 sites: their integers, in a compiled hash table."""

    def __init__(self) -> None:
        self.keys, self.rows = K.new_table()
        self.count = 0

    def __len__(self) -> int:
        return self.count

    def room(self, n: int) -> None:
        """Grow the table so that ``n`` more keys keep it at most half full."""
        capacity = len(self.keys)
        while 2 * (self.count + n) > capacity:
            capacity *= 2
        if capacity != len(self.keys):
            self.keys, self.rows = K.rehash(self.keys, self.rows, capacity)

    def plan(self, genomes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return K.plan(self.keys, self.rows, genomes)

    def insert(self, keys: np.ndarray, rows: np.ndarray, base: int) -> None:
        self.room(len(rows))
        self.count += K.insert(self.keys, self.rows, keys[rows], base)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        return K.lookup(self.keys, self.rows, keys)


class _BytesIndex:
    """Keys of longer genomes: their packed bits, in a dict."""

    def __init__(self) -> None:
        self.table: dict[bytes, int] = {}

    def __len__(self) -> int:
        return len(self.table)

    def plan(self, genomes: np.ndarray) -> tuple[list, np.ndarray]:
        keys = [row.tobytes() for row in np.packbits(genomes, axis=1)]
        table, first = self.table, {}
        for i, k in enumerate(keys):
            if k not in table and k not in first:
                first[k] = i
        return keys, np.fromiter(first.values(), dtype=np.int64, count=len(first))

    def insert(self, keys: list, rows: np.ndarray, base: int) -> None:
        table = self.table
        for j, r in enumerate(rows.tolist()):
            table.setdefault(keys[r], base + j)

    def lookup(self, keys: list) -> np.ndarray:
        table = self.table
        return np.fromiter([table[k] for k in keys], dtype=np.int64, count=len(keys))


class FitnessCache:
    """Look-up table from genome to its evaluation (``plan``, then ``complete``).

    The evaluations are rows of one growing store (``_cache_kernels``); the index
    maps a genome's key to its row: a compiled table of integers for genomes of at
    most 64 sites, a dict of packed bits for longer ones.
    """

    def __init__(self, scope: str, n_constraints: int, n_peaks: int) -> None:
        if scope not in SCOPES:
            raise ValueError(f"cache.scope must be one of {', '.join(SCOPES)}; got {scope!r}")
        self.scope = scope
        self.n_constraints = n_constraints
        self.n_peaks = n_peaks
        self._reset()

    def _reset(self, capacity: int = 256) -> None:
        self._index = None  # made for the genome length at the first plan
        self._store = np.empty((capacity, 2 + self.n_constraints + self.n_peaks))
        self._size = 0

    def __len__(self) -> int:
        return 0 if self._index is None else len(self._index)

    def _index_for(self, genomes: np.ndarray):
        if self._index is None:
            self._index = _IntIndex() if genomes.shape[1] <= 64 else _BytesIndex()
        return self._index

    def _room(self, n: int) -> int:
        """The first of ``n`` free store rows (the store doubles when full)."""
        if self._size + n > len(self._store):
            grown = np.empty((max(2 * len(self._store), self._size + n), self._store.shape[1]))
            grown[: self._size] = self._store[: self._size]
            self._store = grown
        base = self._size
        self._size += n
        return base

    def plan(self, genomes: np.ndarray) -> tuple:
        """``(keys, rows)``: every row's key and the rows to analyse (the first row of
        each genome not in the cache)."""
        genomes = np.ascontiguousarray(genomes, dtype=np.uint8)
        return self._index_for(genomes).plan(genomes)

    def complete(self, keys, todo: np.ndarray, analysed: Evaluation) -> Evaluation:
        """Store ``analysed`` (the evaluations of rows ``todo``) and return every row's."""
        e = analysed
        base = self._room(len(todo))
        index = self._index
        if isinstance(index, _IntIndex):
            index.room(len(todo))
            added, parts = K.complete(
                index.keys,
                index.rows,
                keys,
                todo,
                base,
                self._store,
                e.objective,
                e.constraints,
                e.peaks,
                e.diverged,
            )
            index.count += added
        else:
            self._index.insert(keys, todo, base)
            K.put_rows(self._store, base, e.objective, e.constraints, e.peaks, e.diverged)
            parts = self._take(self._index.lookup(keys))
        result = Evaluation(*parts)
        self.end_generation(keys)
        return result

    def _take(self, rows: np.ndarray):
        return K.take_rows(self._store, rows, self.n_constraints, self.n_peaks)

    def get(self, genomes: np.ndarray) -> Evaluation:
        """Evaluations of ``genomes``, all of which must be in the cache."""
        keys, todo = self.plan(genomes)
        if len(todo):
            raise KeyError(f"{len(todo)} of the genomes are not in the cache")
        return Evaluation(*self._take(self._index.lookup(keys)))

    def add_generation(self, genomes: np.ndarray, evaluation: Evaluation) -> None:
        """Remember a recorded generation's designs not yet known (resume, warm start,
        migrants); with scope ``generation`` the table then holds exactly this generation."""
        if self.scope == "none":
            return
        keys, todo = self.plan(genomes)
        self.complete(keys, todo, evaluation.take(todo))

    def end_generation(self, keys) -> None:
        """Close a generation; scope ``generation`` then keeps only these designs."""
        if self.scope != "generation":
            return
        kept = Evaluation(*self._take(self._index.lookup(keys)))
        index_type = type(self._index)
        self._reset()
        self._index = index_type()
        rows = np.arange(len(keys), dtype=np.int64)
        base = self._room(len(keys))
        self._index.insert(keys, rows, base)  # repeats keep their first row
        K.put_rows(self._store, base, kept.objective, kept.constraints, kept.peaks, kept.diverged)


def warm_up(n_constraints: int, n_peaks: int, genome_length: int) -> None:
    """Compile or load the cache's loops (a throwaway cache of two designs)."""
    cache = FitnessCache("generation", n_constraints, n_peaks)
    genomes = np.zeros((2, genome_length), np.uint8)
    genomes[1, 0] = 1
    e = Evaluation(
        np.ones(2), np.zeros((2, n_constraints)), np.zeros((2, n_peaks)), np.zeros(2, bool)
    )
    cache.add_generation(genomes, e)
    cache.get(genomes)
    keys, rows = K.new_table(2)
    K.rehash(keys, rows, 4)  # what a growing table calls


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
        self.nothing = Evaluation.concatenate([], cache.n_constraints, cache.n_peaks)

    def plan(self, genomes: np.ndarray, designs: np.ndarray) -> tuple:
        """First half of a call: the designs that need an analysis, and how to assemble."""
        if self.cache.scope == "none":
            return (None, None), designs
        keys, todo = self.cache.plan(genomes)
        return (keys, todo), designs[todo]

    @staticmethod
    def sends(plan: tuple, todo: np.ndarray) -> bool:
        """Whether a plan's designs ``todo`` go to the backend (not when every one is a
        hit; always with the cache off, whose plan is the batch itself)."""
        return len(todo) > 0 or plan[0] is None

    def complete(self, plan: tuple, analysed: Evaluation | None) -> Evaluation:
        """Second half: merge the analyses of ``plan``'s designs (None: none were sent)
        with the cache hits."""
        keys, todo = plan
        if analysed is None:
            analysed = self.nothing
        if keys is None:
            result = analysed
            self.last_new, self.last_hits = len(analysed.objective), 0
        else:
            result = self.cache.complete(keys, todo, analysed)
            self.last_new, self.last_hits = len(todo), len(keys) - len(todo)
        self.total_new += self.last_new
        return result

    def __call__(self, genomes: np.ndarray, designs: np.ndarray) -> Evaluation:
        plan, todo = self.plan(genomes, designs)
        return self.complete(plan, self.analyse(todo) if self.sends(plan, todo) else None)
