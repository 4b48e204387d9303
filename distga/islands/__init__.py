"""The island model: pure migration logic and the lockstep island runner.

The runner is imported when first asked for, so that the job schema can read the
topology and policy registries of ``migration`` without importing the driver.
"""

from .migration import (
    EMIGRANTS,
    REPLACEMENTS,
    TOPOLOGIES,
    Migrants,
    choose_emigrants,
    merge,
    migrate,
    replacement_slots,
    topology_edges,
)
from .streams import island_streams, run_stop_reason

__all__ = [
    "EMIGRANTS",
    "REPLACEMENTS",
    "TOPOLOGIES",
    "IslandRunner",
    "Migrants",
    "choose_emigrants",
    "island_streams",
    "run_stop_reason",
    "merge",
    "migrate",
    "replacement_slots",
    "topology_edges",
]

_LAZY = ("IslandRunner",)


def __getattr__(name: str):
    if name in _LAZY:
        from . import runner

        return getattr(runner, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
