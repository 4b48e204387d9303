"""numba's one-time start-up, which needs no job.

The first compiled function that a process calls costs about 0.3 s however small it
is, loaded from the cache or not: numba then sets up its code generator and its
registries. The kernels a job loads afterwards cost a few hundredths of a second.
A worker rank has this done while rank 0 reads and checks the job, instead of after
rank 0 has sent it (when rank 0 would wait for it).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def _one(x):
    return x + 1


def start() -> None:
    """Set up numba in this process (a no-op after the first compiled call)."""
    _one(1)
