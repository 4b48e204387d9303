"""A performance model of master/worker and island runs, fitted to measured figures.

Per generation, a single-population master/worker run on ``n`` ranks takes::

    T(n) = t_master + max(work / n + tail(n),  chunks * t_msg)   (the master is also a worker)

with ``work = N * t_a`` (``N`` analyses of ``t_a`` seconds), ``t_master`` the
master's serial time outside analysis (GA, cache, log), ``chunks`` the number of
task messages and ``t_msg`` one task/result round trip handled by the master.
``tail(n) = chunk * t_a / 2`` for n > 1 is the average wait for the last chunk of a
generation (work comes in chunks of ``chunk`` designs, so the ranks cannot all
finish together). The first term is Amdahl's serial part; the ``max`` says the master can hand
out at most ``1 / t_msg`` chunks a second, so beyond ``n* = work / (chunks
t_msg)`` ranks the master's message handling, not the analyses, sets the pace.

With ``k`` islands the ranks form ``k`` groups and each leader hands out its own
island's chunks, so the message bound divides by ``k``; the GA of every island
still runs on rank 0 (``t_master`` grows with ``k``), which keeps the run
deterministic and the writer single.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Figures:
    """Measured inputs [s]: per analysis, master time a generation, message round trip."""

    t_analysis: float
    t_master: float
    t_msg: float
    analyses: int  # per generation
    chunk: int = 8

    @property
    def chunks(self) -> int:
        return -(-self.analyses // self.chunk)


def generation_time(f: Figures, n: np.ndarray, islands: int = 1) -> np.ndarray:
    n = np.asarray(n, dtype=float)
    work = f.analyses * f.t_analysis * islands
    tail = np.where(n > 1, 0.5 * f.chunk * f.t_analysis, 0.0)
    messages = f.chunks * f.t_msg  # each leader hands out its own island's chunks
    return f.t_master * islands + np.maximum(work / n + tail, messages)


def efficiency(f: Figures, n, islands: int = 1) -> np.ndarray:
    n = np.asarray(n, dtype=float)
    return generation_time(f, 1, islands) / (n * generation_time(f, n, islands))


def master_bound_ranks(f: Figures, islands: int = 1) -> float:
    """Ranks beyond which the master's message handling limits the run."""
    return islands * f.analyses * f.t_analysis / (f.chunks * f.t_msg)


def amdahl_fit(ranks, seconds) -> float:
    """Serial fraction ``s`` of ``T(n) = T(1) (s + (1 - s) / n)`` by least squares."""
    n = np.asarray(ranks, dtype=float)
    t = np.asarray(seconds, dtype=float)
    t1 = t[n == 1][0] if (n == 1).any() else t[0] * n[0]
    a = 1.0 - 1.0 / n  # t / t1 - 1 / n = s (1 - 1/n)
    b = t / t1 - 1.0 / n
    if not (a > 0).any():
        return 0.0
    return float(np.clip((a @ b) / (a @ a), 0.0, 1.0))


def amdahl_speedup(s: float, n) -> np.ndarray:
    n = np.asarray(n, dtype=float)
    return 1.0 / (s + (1.0 - s) / n)
