"""The island model's pure parts: migration, its topologies and policies, the islands'
streams and their stop rule. The run engine (``distga.driver.Runner``) runs islands as
it runs one population (an archipelago of one).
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
    "Migrants",
    "choose_emigrants",
    "island_streams",
    "run_stop_reason",
    "merge",
    "migrate",
    "replacement_slots",
    "topology_edges",
]
