"""Message round-trip times between rank 0 and rank 1 (``mpiexec -n 2 python -m ...``).

Prints JSON ``{"task_roundtrip_s": ..., "bytes": ...}`` for a typical task and
result (a chunk of 8 designs out, 8 result rows back), the figure the scaling
model takes as the per-chunk message cost.
"""

from __future__ import annotations

import json
import time

import numpy as np
from mpi4py import MPI


def main(reps: int = 2000, chunk: int = 8, n_var: int = 8, width: int = 10) -> None:
    comm = MPI.COMM_WORLD
    task = np.zeros(2 + chunk * n_var)
    result = np.zeros(4 + chunk * width)
    best = np.inf
    for _ in range(5):
        comm.Barrier()
        t0 = time.perf_counter()
        for _ in range(reps):
            if comm.rank == 0:
                comm.Send(task, dest=1, tag=1)
                comm.Recv(result, source=1, tag=2)
            elif comm.rank == 1:
                comm.Recv(task, source=0, tag=1)
                comm.Send(result, dest=0, tag=2)
        best = min(best, (time.perf_counter() - t0) / reps)
    if comm.rank == 0:
        print(json.dumps({"task_roundtrip_s": best, "bytes": task.nbytes + result.nbytes}))


if __name__ == "__main__":
    main()
