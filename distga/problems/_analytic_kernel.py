"""Numba kernel of the analytic test problem (imports only numpy and numba)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def analytic_batch(Z, work):
    """Objective and constraint of designs ``Z`` (n, d) scaled to [0, 1].

    ``f = sum (z - 0.3)^2 + 0.1 sum (1 - cos(6 pi (z - 0.3)))`` (a rippled bowl,
    optimum at z = 0.3) and ``g = mean(z) - 0.8``. ``work`` extra iterations of
    arithmetic per design make it as costly as wanted; they do not change the
    result (their sum enters multiplied by 0.0, which no compiler may drop
    without fastmath).
    """
    n, d = Z.shape
    f = np.empty(n)
    g = np.empty(n)
    for i in range(n):
        s = 0.0
        m = 0.0
        for j in range(d):
            u = Z[i, j] - 0.3
            s += u * u + 0.1 * (1.0 - np.cos(6.0 * np.pi * u))
            m += Z[i, j]
        acc = 0.0
        v = Z[i, 0] + 1.0
        for _ in range(work):
            v = v * 0.999999 + 1e-6
            acc += v
        f[i] = s + 0.0 * acc
        g[i] = m / d - 0.8
    return f, g
