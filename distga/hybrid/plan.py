"""The hybrid's refinement after the GA: its settings, its phases and its result.

Pseudocode of ``refine``::

    elites  <- the GA's best distinct designs (EliteArchive)
    grid    <- grid_search from each elite                        # phase "grid"
    refined <- slsqp_refine from the distinct grid results, in lockstep, while
               evaluations remain, off the grid                    # phase "continuous"
    grid    <- grid_search (moving pairs of variables too) from the best of the grid
               points nearest the SLSQP iterates and the corners of the refined
               design's cell (one batch)                                # phase "regrid"
    return the best grid design and the best refined design (feasibility first)
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..ga.encoding import Encoding
from .continuous import slsqp_refine
from .elites import better, rank
from .grid import grid_search

PHASES = ("grid", "continuous", "regrid", "memetic")  # memetic: during the GA


@dataclass(frozen=True)
class HybridConfig:
    """Settings of the refinement (job section ``[hybrid]``).

    ``evaluations`` caps the designs the refinement asks for (cache hits included, so
    that the run is the same with the cache on or off); a phase stops at its next batch
    once they are spent. The ``memetic_*`` keys and ``reentry`` set the memetic steps
    during the GA (``distga.hybrid.memetic``).
    """

    enabled: bool = False
    elites: int = 5
    min_distance: int = 16
    grid_radius: int = 3
    grid_pairs: int = 0
    grid_pattern: bool = False
    grid_steps: int = 50
    grid_evaluations: int = 1000
    continuous: bool = True
    starts: int = 5
    fd_step: float = 1e-5
    max_iterations: int = 100
    patience: int = 10
    line_search: int = 5
    evaluations: int = 2000
    regrid: bool = True
    regrid_steps: int = 10
    regrid_pairs: int = -1
    memetic_every: int = 0
    memetic_stagnation: int = 0
    memetic_elites: int = 2
    memetic_steps: int = 3
    memetic_evaluations: int = 100
    reentry: str = "lamarckian"

    REENTRIES: ClassVar[tuple[str, ...]] = ("lamarckian", "baldwinian")

    ALLOWED: ClassVar[dict[str, str]] = {
        "enabled": "true or false: refine the GA's best designs after it",
        "elites": "an integer >= 1: distinct elites of the GA's history refined",
        "min_distance": "an integer >= 0: levels apart, in some variable, for distinct elites",
        "grid_radius": "an integer >= 1: each variable moved by 1..radius levels",
        "grid_pairs": "an integer >= 0: pairs of variables moved by 1..pairs levels (0: none)",
        "grid_pattern": "true or false: after a move that pays, try it again 1, 2, 4 and 8 "
        "times over before the whole neighbourhood",
        "grid_steps": "an integer >= 0: sweeps of the grid search at most",
        "grid_evaluations": "an integer >= 0: designs the grid phase may ask for",
        "continuous": "true or false: refine off the grid with SLSQP",
        "starts": "an integer >= 0: distinct grid designs refined off the grid",
        "fd_step": "in (0, 0.5): the difference step, a share of each variable's range",
        "max_iterations": "an integer >= 1: SLSQP iterations a start at most",
        "patience": "an integer >= 0: iterations without a better design before a start ends",
        "line_search": "an integer >= 0: a start ends when a line search needs more than "
        "that many points (0: SLSQP's own limit, 11)",
        "evaluations": "an integer >= 0: designs the grid and continuous phases ask for in all",
        "regrid": "true or false: search the grid again near the refined designs",
        "regrid_steps": "an integer >= 0: sweeps of that search at most",
        "regrid_pairs": "an integer >= -1: pairs of variables moved by 1..pairs levels in "
        "that search (0: none; -1: as grid_pairs)",
        "memetic_every": "an integer >= 0: a memetic step every that many generations (0: none)",
        "memetic_stagnation": "an integer >= 0: a memetic step after that many generations "
        "without a better design (0: none)",
        "memetic_elites": "an integer >= 1: distinct elites of a generation a memetic step "
        "starts from",
        "memetic_steps": "an integer >= 0: grid sweeps of a memetic step at most",
        "memetic_evaluations": "an integer >= 0: designs a memetic step may ask for",
        "reentry": "lamarckian or baldwinian: improved designs replace the worst ones, or "
        "lend their fitness to their starts",
    }

    @classmethod
    def kinds(cls) -> dict[str, type]:
        """Each setting's type (bool, int, float or str), from the fields' annotations."""
        types = {"bool": bool, "int": int, "float": float, "str": str}
        return {f.name: types[str(f.type)] for f in dataclasses.fields(cls)}

    def __post_init__(self) -> None:
        def bad(key, allowed, value):
            raise ValueError(f"hybrid.{key} must be {allowed}; got {value!r}")

        kinds = self.kinds()
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kind = kinds[f.name]
            if kind is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
                bad(f.name, self.ALLOWED[f.name], v)
            if kind is int and v < _LEAST.get(f.name, 0):
                bad(f.name, self.ALLOWED[f.name], v)
        if self.reentry not in self.REENTRIES:
            bad("reentry", self.ALLOWED["reentry"], self.reentry)
        if not (math.isfinite(self.fd_step) and 0 < self.fd_step < 0.5):
            bad("fd_step", self.ALLOWED["fd_step"], self.fd_step)


# the integer settings' smallest values where not 0 (regrid_pairs -1: as grid_pairs)
_LEAST = {"elites": 1, "grid_radius": 1, "max_iterations": 1, "memetic_elites": 1}
_LEAST["regrid_pairs"] = -1


@dataclass
class HybridResult:
    """The best design on the grid and the best refined one (None where none)."""

    grid: tuple[np.ndarray, np.ndarray, float, np.ndarray] | None  # levels, design, f, g
    refined: tuple[np.ndarray, float, np.ndarray] | None  # design, f, g


def _fractional_levels(grid: Encoding, design: np.ndarray) -> np.ndarray:
    """``design``'s position on ``grid`` in levels, inside 0..n_levels-1 (not rounded)."""
    u = (design - grid.lower) / (grid.upper - grid.lower) * (grid.n_levels - 1)
    return np.clip(u, 0, grid.n_levels - 1)


def nearest_levels(grid: Encoding, design: np.ndarray) -> np.ndarray:
    """The levels nearest to ``design``."""
    return np.rint(_fractional_levels(grid, design)).astype(np.int64)


def cell_corners(grid: Encoding, design: np.ndarray) -> np.ndarray:
    """(k, n_var) the levels of every corner of the grid cell holding ``design``
    (each variable's level below and above it; one where it is on a level)."""
    u = _fractional_levels(grid, design)
    options = [sorted({int(np.floor(x)), int(np.ceil(x))}) for x in u]
    return np.array(list(itertools.product(*options)), dtype=np.int64)


def refine(
    elites: list[tuple[np.ndarray, float, np.ndarray]],
    grid: Encoding,
    config: HybridConfig,
    evaluate: Callable[[np.ndarray, str, np.ndarray | None], object],
) -> HybridResult:
    """Run the phases of the module docstring from ``elites`` (levels, objective,
    constraints), best first. ``evaluate(designs, phase, levels)`` analyses one batch
    (``levels`` given for designs on the grid)."""
    asked = [0]

    def spent() -> bool:
        return asked[0] >= config.evaluations

    def batch(phase):
        def ev(designs, levels=None):
            asked[0] += len(designs)
            return evaluate(designs, phase, levels)

        return ev

    def on_grid(phase):
        ev = batch(phase)
        return lambda L: ev(grid.values(L), L)

    def search(starts, values, phase, steps, cap=None, pairs=config.grid_pairs):
        fits = None if cap is None else (lambda k: asked[0] + k <= cap)
        return grid_search(
            starts,
            values,
            grid.n_levels,
            config.grid_radius,
            steps,
            on_grid(phase),
            pairs,
            fits,
            config.grid_pattern,
        )

    found = search(
        [e[0] for e in elites],
        [(e[1], e[2]) for e in elites],
        "grid",
        config.grid_steps,
        min(config.grid_evaluations, config.evaluations),  # both caps hold
    )
    refined, path = None, []
    if config.continuous:
        refined = _continuous(found, grid, config, batch("continuous"), lambda: asked[0], path)
    if refined is not None and config.regrid:  # outside the evaluations
        start, value = _regrid_start(grid, refined[0], path, on_grid("regrid"))
        pairs = config.grid_pairs if config.regrid_pairs < 0 else config.regrid_pairs
        found += search([start], [value], "regrid", config.regrid_steps, None, pairs)
    best = None
    for L, f, g in found:
        if best is None or better(f, g, best[2], best[3]):
            best = (L, grid.values(L), f, g)
    return HybridResult(best, refined)


def _regrid_start(grid: Encoding, design: np.ndarray, path: list, evaluate_levels):
    """Where the grid search starts again: the best of the grid points nearest the SLSQP
    iterates ``path`` and the corners of the refined ``design``'s cell (one batch), with
    its (objective, constraints)."""
    near = cell_corners(grid, design)
    if path:
        near = np.vstack([near, nearest_levels(grid, np.array(path))])
    _, first = np.unique(near, axis=0, return_index=True)
    near = near[np.sort(first)]
    e = evaluate_levels(near)
    f, g = np.asarray(e.objective), np.asarray(e.constraints)
    b = int(rank(f, g)[0])
    return near[b], (float(f[b]), g[b])


def _continuous(found, grid: Encoding, config: HybridConfig, ev, asked, path: list):
    """SLSQP from the distinct grid results, best first, in lockstep (a round of all
    live starts one batch) until they end or the evaluations are spent (``asked()``:
    those asked for so far); the best refined design."""
    starts, seen = [], set()
    order = rank(np.array([f for _, f, _ in found]), np.array([g for _, _, g in found]))
    for i in order:
        key = found[i][0].tobytes()
        if key not in seen:
            seen.add(key)
            starts.append(found[i])
    starts = starts[: config.starts]
    if not starts or asked() >= config.evaluations:
        return None
    results = slsqp_refine(
        np.array([grid.values(L) for L, _, _ in starts]),
        grid.lower,
        grid.upper,
        ev,
        lambda: asked() >= config.evaluations,
        config.fd_step,
        config.max_iterations,
        config.patience,
        path,
        config.line_search,
    )
    refined = None
    for r in results:
        if r is not None and (refined is None or better(r[1], r[2], refined[1], refined[2])):
            refined = r
    return refined
