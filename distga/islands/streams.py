"""The islands' random streams, and why an island run that stops ends (pure)."""

from __future__ import annotations

import numpy as np


def run_stop_reason(done: list, stop: str) -> str:
    """Why an island run that stops now ends, from each island's ``(generation, reason)``
    of meeting its own stop rule (None: not yet).

    ``stop = "any"``: the reason of the first island to meet its rule (the first in
    island order among those of that generation). ``stop = "all"``: "max_generations"
    when the cap brought any island to its end, else the reason of the last island to
    meet its rule.
    """
    met = [d for d in done if d]
    if not met:
        return "max_generations"
    if stop == "all":
        if any(reason == "max_generations" for _, reason in met):
            return "max_generations"
        last = max(g for g, _ in met)
        return next(reason for g, reason in met if g == last)
    first = min(g for g, _ in met)
    return next(reason for g, reason in met if g == first)


def island_streams(seed: int, count: int) -> tuple[list[np.random.Generator], np.random.Generator]:
    """The islands' generators and the migrations' generator, all from ``seed``."""
    children = np.random.SeedSequence(seed).spawn(count + 1)
    return [np.random.default_rng(c) for c in children[:count]], np.random.default_rng(children[-1])
