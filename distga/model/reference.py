"""The reference integrator of the half-car: plain stepping RK4, one design at a time,
one stage after another, the derivative formed from M, C and K. Written the obvious way;
the check for the fast path of ``kernels`` (its docstring names the response channels).
Imports only numpy and numba."""

from __future__ import annotations

import numpy as np
from numba import njit

from . import params as _p
from .kernels import NCHAN, NQ, NY, assemble_mck, road

_M1, _KT, _CT = _p.M1, _p.KT, _p.CT
_A, _B, _D = _p.A, _p.B, _p.D


@njit(cache=True)
def _channels(x, q, qd, qa, qb, m1):
    """The six response channels (signed) at one instant."""
    seat = q[0] - q[1] + _B * q[4]
    seat_rate = qd[0] - qd[1] + _B * qd[4]
    acc = -(x[0] * seat + x[1] * seat_rate) / m1
    return (
        acc,
        q[3] - qb,
        q[2] - qa,
        seat,
        q[1] + _A * q[4] - q[2],
        q[1] - (_B + _D) * q[4] - q[3],
    )


@njit(cache=True)
def _reference_derivative(t, y, m, C, K, wavelength, tau, dy):
    """``dy = y'`` at time ``t``: ``q'' = M^-1 (f(t) - C q' - K q)``."""
    qa, qad = road(t - tau, wavelength)
    qb, qbd = road(t, wavelength)
    for i in range(NQ):
        s = 0.0
        if i == 2:
            s = _KT * qa + _CT * qad
        elif i == 3:
            s = _KT * qb + _CT * qbd
        for j in range(NQ):
            s -= C[i, j] * y[NQ + j] + K[i, j] * y[j]
        dy[i] = y[NQ + i]
        dy[NQ + i] = s / m[i]


@njit(cache=True)
def _reference_step(t, y, dt, m, C, K, wavelength, tau, k1, k2, k3, k4, tmp):
    """One classical RK4 step of ``y`` (in place) from ``t`` to ``t + dt``."""
    _reference_derivative(t, y, m, C, K, wavelength, tau, k1)
    for i in range(NY):
        tmp[i] = y[i] + 0.5 * dt * k1[i]
    _reference_derivative(t + 0.5 * dt, tmp, m, C, K, wavelength, tau, k2)
    for i in range(NY):
        tmp[i] = y[i] + 0.5 * dt * k2[i]
    _reference_derivative(t + 0.5 * dt, tmp, m, C, K, wavelength, tau, k3)
    for i in range(NY):
        tmp[i] = y[i] + dt * k3[i]
    _reference_derivative(t + dt, tmp, m, C, K, wavelength, tau, k4)
    for i in range(NY):
        y[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True)
def reference_response(x, wavelength, dt, n_steps):
    """Plain stepping RK4 of one design on one road profile, full history.

    Parameters
    ----------
    x : (8,) design [N/m, N s/m]
    wavelength : road profile length lambda [m]
    dt : step [s]; n_steps : number of steps (samples t_n = n dt, n = 0..n_steps)

    Returns
    -------
    t (N+1,) [s], y (N+1, 10) state [m, rad, m/s, rad/s], acc (N+1,) seat
    acceleration q1'' [m/s^2], road (N+1, 2) = (qA, qB) [m].
    """
    m, C, K = assemble_mck(x)
    tau = _p.WHEELBASE / _p.V
    t = np.empty(n_steps + 1)
    ys = np.zeros((n_steps + 1, NY))
    acc = np.zeros(n_steps + 1)
    rq = np.zeros((n_steps + 1, 2))
    y = np.zeros(NY)
    k1, k2, k3, k4, tmp = np.empty(NY), np.empty(NY), np.empty(NY), np.empty(NY), np.empty(NY)
    for n in range(n_steps + 1):
        if n > 0:
            _reference_step((n - 1) * dt, y, dt, m, C, K, wavelength, tau, k1, k2, k3, k4, tmp)
        tn = n * dt
        t[n] = tn
        ys[n] = y
        rq[n, 0] = road(tn - tau, wavelength)[0]
        rq[n, 1] = road(tn, wavelength)[0]
        _reference_derivative(tn, y, m, C, K, wavelength, tau, k1)
        acc[n] = k1[NQ]
    return t, ys, acc, rq


@njit(cache=True)
def reference_peaks(x, wavelength, dt, n_steps):
    """Channel maxima (6,) of one design on one profile by plain stepping RK4."""
    m, C, K = assemble_mck(x)
    tau = _p.WHEELBASE / _p.V
    y = np.zeros(NY)
    k1, k2, k3, k4, tmp = np.empty(NY), np.empty(NY), np.empty(NY), np.empty(NY), np.empty(NY)
    peaks = np.zeros(NCHAN)
    for n in range(n_steps + 1):
        if n > 0:
            _reference_step((n - 1) * dt, y, dt, m, C, K, wavelength, tau, k1, k2, k3, k4, tmp)
        tn = n * dt
        qa = road(tn - tau, wavelength)[0]
        qb = road(tn, wavelength)[0]
        ch = _channels(x, y[:NQ], y[NQ:], qa, qb, _M1)
        for c in range(NCHAN):
            v = abs(ch[c])
            if not v <= peaks[c]:
                peaks[c] = v
    return peaks
