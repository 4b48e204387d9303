"""The island model: pure migration logic and the lockstep island runner."""

from .migration import Migrants, choose_emigrants, merge, migrate, replacement_slots, topology_edges
from .runner import IslandRunner, island_streams

__all__ = [
    "IslandRunner",
    "Migrants",
    "choose_emigrants",
    "island_streams",
    "merge",
    "migrate",
    "replacement_slots",
    "topology_edges",
]
