"""Every job key, defined once: its type, default, allowed values and check (``SCHEMA``
by section, ``TOP_LEVEL``). The ``[hybrid]`` keys come from ``HybridConfig``'s fields,
the registries' names from the registries (entries added after import included)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from .cache import SCOPES
from .evaluators import BACKENDS
from .ga import SELECTIONS
from .islands.migration import EMIGRANTS, REPLACEMENTS, TOPOLOGIES
from .problems import PROBLEMS
from .problems.analytic import MAX_VARIABLES, MAX_WORK
from .problems.suspension import MAX_REPEAT, PEAKS, VARIANTS
from .registry import Registry


class JobError(ValueError):
    """An invalid job file or override."""


@dataclass(frozen=True)
class Key:
    kind: type  # int, float, bool, str, list (of numbers, for edges / bounds)
    default: Any
    allowed: str  # human-readable range, shown in errors
    check: Any = None  # callable(value) -> bool, a tuple of allowed values, or a Registry

    def allowed_text(self) -> str:
        """``allowed``; for a registry, its names now (entries may be added after import)."""
        if isinstance(self.check, Registry):
            return " or ".join(self.check)
        return self.allowed


def _between(lo, hi, lo_open=False, hi_open=False):
    def ok(v):
        return (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)

    return ok


_POS = _between(0, math.inf, lo_open=True, hi_open=True)
# each island is some twenty datasets of the log: 1000 of them take the writer about 1.3 GB
# and 40 s to make (10000, which earlier versions took, 13 GB)
MAX_ISLANDS = 1024
ISLAND_CACHES = ("shared", "island")
ISLAND_STOPS = ("any", "all")
CHUNKING = ("dynamic", "static")
MAX_THREADS = 1024


def hybrid_keys() -> dict[str, Key]:
    """The ``[hybrid]`` keys, from ``HybridConfig``'s fields (their checks are its own,
    applied at job load)."""
    from .hybrid import HybridConfig

    kinds = HybridConfig.kinds()
    return {
        f.name: Key(kinds[f.name], f.default, HybridConfig.ALLOWED[f.name])
        for f in dataclasses.fields(HybridConfig)
    }


SCHEMA: dict[str, dict[str, Key]] = {
    "problem": {
        "kind": Key(str, "suspension", "a registered problem kind", PROBLEMS),
        "variant": Key(str, "active", "active or passive", VARIANTS),
        "dt": Key(float, 0.0025, "a step > 0 [s]", _POS),
        "t_end": Key(float, 5.0, "a horizon > 0 [s], a whole number of steps", _POS),
        "repeat": Key(int, 1, f"an integer in 1..{MAX_REPEAT}", _between(1, MAX_REPEAT)),
        "n_var": Key(
            int,
            8,
            f"an integer in 1..{MAX_VARIABLES} (analytic problem)",
            _between(1, MAX_VARIABLES),
        ),
        "work": Key(
            int, 0, f"an integer in 0..{MAX_WORK} (analytic problem cost)", _between(0, MAX_WORK)
        ),
        "bounds": Key(dict, {}, "a table {variable = [lower, upper]}"),
        "peaks": Key(str, "profiles", "profiles or local", PEAKS),
        # a user's problem: its class by import path and its keyword arguments
        "class": Key(str, None, 'an import path "module.path:ClassName"'),
        "params": Key(dict, {}, "a table of the class's keyword arguments"),
    },
    "ga": {
        "population": Key(int, 100, "an integer in 2..10000000", _between(2, 10**7)),
        "bits_per_variable": Key(int, 6, "an integer in 1..30", _between(1, 30)),
        "gray": Key(bool, False, "true or false"),
        "selection": Key(str, "rank", "a registered selection", SELECTIONS),
        "rank_pressure": Key(float, 1.8, "in [1, 2]", _between(1, 2)),
        "tournament_size": Key(int, 2, "an integer in 1..1000000", _between(1, 10**6)),
        "crossover_probability": Key(float, 1.0, "in [0, 1]", _between(0, 1)),
        "mutation_probability": Key(float, 0.002, "in [0, 1]", _between(0, 1)),
        "elitism": Key(int, 0, "an integer in 0..population-1", _between(0, 10**7)),
        "stop_share": Key(float, 0.3, "in (0, 1]", _between(0, 1, lo_open=True)),
        "max_generations": Key(int, 500, "an integer in 1..1000000000", _between(1, 10**9)),
        "target_objective": Key(float, None, "a finite number (omit for none)", math.isfinite),
    },
    "fitness": {
        "fmax": Key(float, 1000.0, "a finite number", math.isfinite),
        "alpha": Key(float, 100.0, "a finite number >= 0", _between(0, math.inf, hi_open=True)),
        "eta": Key(float, 10000.0, "a finite number >= 0", _between(0, math.inf, hi_open=True)),
    },
    "cache": {
        "scope": Key(str, "run", " or ".join(SCOPES), SCOPES),
    },
    "parallel": {
        "master_share": Key(
            float, 1.0, "in [0, 1]: the master's share of a worker's load", _between(0, 1)
        ),
        "chunking": Key(str, "dynamic", " or ".join(CHUNKING), CHUNKING),
        "min_parallel_seconds": Key(
            float,
            0.002,
            "seconds >= 0: smaller batches are analysed on rank 0 alone",
            _between(0, math.inf, hi_open=True),
        ),
        # in one process: "auto" and "serial" analyse in this thread, "threads" on a pool;
        # under mpiexec with 2+ ranks, "auto" is the MPI master/worker evaluator
        "backend": Key(str, "auto", "a registered backend", BACKENDS),
        "threads": Key(
            int,
            0,
            f"an integer in 0..{MAX_THREADS} (0: one a usable core; backend threads)",
            _between(0, MAX_THREADS),
        ),
        # a worker (or the log's writer) silent for longer than both ends the run
        "stall_seconds": Key(
            float,
            30.0,
            "seconds > 0: a worker silent this long (and stall_factor times its task's "
            "expected time) or a writer this long ends the run",
            _POS,
        ),
        "stall_factor": Key(
            float,
            50.0,
            "a number >= 1: times a worker's expected task time before it counts as stalled",
            _between(1, math.inf, hi_open=True),
        ),
    },
    "hybrid": hybrid_keys(),
    "islands": {
        # a new job may have at most MAX_ISLANDS (_cross_checks); stored ones, up to 10000
        "count": Key(int, 1, f"an integer in 1..{MAX_ISLANDS}", _between(1, 10**4)),
        "migration_interval": Key(
            int, 5, "an integer in 1..1000000000 (generations)", _between(1, 10**9)
        ),
        "migrants": Key(int, 2, "an integer in 0..ga.population", _between(0, 10**7)),
        "topology": Key(str, "ring", "a registered topology", TOPOLOGIES),
        "edges": Key(list, [], "a list of [source, target] island pairs (topology = edges)"),
        "emigrants": Key(str, "best", "a registered emigrant policy", EMIGRANTS),
        "replacement": Key(str, "worst", "a registered replacement policy", REPLACEMENTS),
        "cache": Key(str, "island", " or ".join(ISLAND_CACHES), ISLAND_CACHES),
        "stop": Key(str, "all", "any (all stop when one converges) or all", ISLAND_STOPS),
    },
}
TOP_LEVEL = {
    "seed": Key(int, 0, f"an integer in 0..{2**63 - 1}", _between(0, 2**63 - 1)),
    "name": Key(str, "", "a string"),
}


def _typename(kind: type) -> str:
    return {
        int: "an integer",
        float: "a number",
        bool: "true or false",
        str: "a string",
        list: "a list",
        dict: "a table",
    }[kind]


def coerce(where: str, key: Key, value: Any) -> Any:
    """``value`` of the key ``where`` as its ``Key`` takes it (an integer for a float
    key as a float), or a ``JobError`` naming the key and what is allowed."""
    if key.kind is float and isinstance(value, int) and not isinstance(value, bool):
        try:
            value = float(value)
        except OverflowError:
            digits = len(str(value))
            raise JobError(
                f"{where}: an integer of {digits} digits is out of range; allowed: {key.allowed}"
            ) from None
    ok_type = isinstance(value, key.kind) and not (key.kind is int and isinstance(value, bool))
    if not ok_type:
        raise JobError(
            f"{where}: expected {_typename(key.kind)} ({key.allowed_text()}); got {value!r}"
        )
    if isinstance(key.check, (tuple, Registry)):  # a registry's names as they are now
        if value not in key.check:
            raise JobError(f"{where}: {value!r} is not allowed; allowed: {', '.join(key.check)}")
    elif key.check is not None and not key.check(value):
        raise JobError(f"{where}: {value!r} is out of range; allowed: {key.allowed}")
    return value
