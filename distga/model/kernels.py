"""Numba kernels of the half-car analysis. Imports only numpy and numba.

All inputs are plain floats and float64 arrays in SI units. A design is the
8-vector ``x = (k1, c1, k3, c3, cr, k4, c4, cf)`` (springs [N/m], dampers and
skyhook gains [N s/m]); the passive design is ``cr = cf = 0``.

State ``y = (q1..q5, q1'..q5')`` [m, rad, m/s, rad/s]. The system is
``y' = A y + E r(t)`` with ``r = (kt qA + ct qA', kt qB + ct qB')`` [N], the tyre
forces of the road inputs on the rear and front wheel.

Per sample ``t_n = n dt`` (n = 0..N) the kernels track six absolute maxima, in
this order (the *response channels*):

0. ``|q1''|`` seat acceleration [m/s^2]
1. ``|q4 - qB|`` front tyre deflection [m]
2. ``|q3 - qA|`` rear tyre deflection [m]
3. ``|q1 - q2 + b q5|`` seat travel [m]
4. ``|q2 + a q5 - q3|`` rear working space [m]
5. ``|q2 - (b+d) q5 - q4|`` front working space [m]

Two integrators of the same classical RK4 scheme exist:

* ``reference.reference_response``: one design at a time, one RK4 stage after another,
  the derivative formed from M, C and K. Written the obvious way; the check for the
  fast path.
* ``analyse_batch`` (here): a linear time-invariant system makes one RK4 step exactly
  ``y <- P y + G0 r(t) + G1 r(t + h/2) + G2 r(t + h)`` with
  ``P = I + H + H^2/2 + H^3/6 + H^4/24`` (``H = h A``),
  ``G0 = h/6 (I + H + H^2/2 + H^3/4) E``, ``G1 = h/6 (4 I + 2 H + H^2/2) E`` and
  ``G2 = h/6 E``. Designs are processed in blocks of ``LANES`` (a tail of at
  most ``NARROW_LANES`` in a narrower block) with the design index innermost so
  that the step vectorises; once both wheels have left the
  road profile the input terms are dropped. No ``fastmath``: every lane performs
  the same IEEE operations in the same order, so a design's result does not
  depend on the batch it is in or its position there.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import params as _p
from ._block import (
    LANES,
    LOCAL_PEAKS,
    NARROW_LANES,
    ROW_G0,
    ROW_G1,
    ROW_LAST,
    ROW_LOCAL,
    ROW_P,
    ROW_PEAK,
    ROW_X,
    ROW_Y,
    ROWS,
    run_block,
    run_block_local,
    run_block_narrow,
    run_block_narrow_local,
)

NQ = 5
NY = 10
NCHAN = 6
#: A response channel beyond this magnitude (SI units), or a non-finite one,
#: marks the design as diverged. Physical responses are below 1e2.
DIVERGENCE_LIMIT = 1.0e6

_M1, _M2, _I2, _MT = _p.M1, _p.M2, _p.I2, _p.MT
_KT, _CT = _p.KT, _p.CT
_A, _B, _D = _p.A, _p.B, _p.D
_MASS = np.array([_p.M1, _p.M2, _p.MT, _p.MT, _p.I2])


@njit(cache=True)
def assemble_mck(x):
    """Mass diagonal, damping and stiffness matrices of design ``x`` (8,).

    Returns ``(m, C, K)``: ``m`` (5,) [kg, kg m^2], ``C`` (5, 5) [N s/m],
    ``K`` (5, 5) [N/m]; ``M q'' + C q' + K q = f`` with ``M = diag(m)``.
    The skyhook terms make ``C`` unsymmetric.
    """
    k1, c1, k3, c3, cr, k4, c4, cf = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    us = np.array([1.0, -1.0, 0.0, 0.0, _B])  # seat travel q1 - zs
    ur = np.array([0.0, 1.0, -1.0, 0.0, _A])  # rear space zr - q3
    uf = np.array([0.0, 1.0, 0.0, -1.0, -(_B + _D)])  # front space zf - q4
    wr = np.array([0.0, 1.0, 0.0, 0.0, _A])  # body point above the rear wheel
    wf = np.array([0.0, 1.0, 0.0, 0.0, -(_B + _D)])  # body point above the front wheel
    K = np.zeros((NQ, NQ))
    C = np.zeros((NQ, NQ))
    for i in range(NQ):
        for j in range(NQ):
            K[i, j] = k1 * us[i] * us[j] + k3 * ur[i] * ur[j] + k4 * uf[i] * uf[j]
            C[i, j] = c1 * us[i] * us[j] + c3 * ur[i] * ur[j] + c4 * uf[i] * uf[j]
    K[2, 2] += _KT
    K[3, 3] += _KT
    C[2, 2] += _CT
    C[3, 3] += _CT
    # skyhook: -cr zr' on the body at zr, +cr zr' on the rear wheel (front alike)
    for j in range(NQ):
        for i in range(NQ):
            C[i, j] += cr * wr[i] * wr[j] + cf * wf[i] * wf[j]
        C[2, j] -= cr * wr[j]
        C[3, j] -= cf * wf[j]
    m = np.empty(NQ)
    m[0], m[1], m[2], m[3], m[4] = _M1, _M2, _MT, _MT, _I2
    return m, C, K


@njit(cache=True)
def system_matrix(x):
    """First-order system matrix ``A`` (10, 10) [1/s, 1/s^2] of design ``x``."""
    m, C, K = assemble_mck(x)
    a = np.zeros((NY, NY))
    for i in range(NQ):
        a[i, NQ + i] = 1.0
        for j in range(NQ):
            a[NQ + i, j] = -K[i, j] / m[i]
            a[NQ + i, NQ + j] = -C[i, j] / m[i]
    return a


@njit(cache=True)
def road(t, wavelength):
    """Front-wheel road input ``(qB, qB')`` [m, m/s] at time ``t`` [s].

    ``qB = h/2 (cos(w t) - 1)`` for ``0 <= t <= 2 lambda / V``, else 0. The rear
    input is ``qA(t) = qB(t - tau)``.
    """
    w = 2.0 * np.pi * _p.V / wavelength
    if t < 0.0 or t > 2.0 * wavelength / _p.V:
        return 0.0, 0.0
    return 0.5 * _p.H * (np.cos(w * t) - 1.0), -0.5 * _p.H * w * np.sin(w * t)


@njit(cache=True)
def road_samples(wavelength, dt, n_steps):
    """Road data shared by every design on one profile.

    Returns ``(r0, rh, qs, n_forced)``: tyre forces ``r`` (2,) [N] at
    ``t_n`` (``r0``, shape (N+1, 2)) and ``t_n + dt/2`` (``rh``, (N, 2)); road
    heights ``(qA, qB)`` at ``t_n`` (``qs``, (N+1, 2)) [m]; ``n_forced``, the
    number of leading steps with any non-zero input (after it every input is 0).
    """
    tau = _p.WHEELBASE / _p.V
    r0 = np.zeros((n_steps + 1, 2))
    rh = np.zeros((n_steps, 2))
    qs = np.zeros((n_steps + 1, 2))
    n_forced = 0
    for n in range(n_steps + 1):
        for half in range(2):
            if half == 1 and n == n_steps:
                break
            tt = n * dt + 0.5 * dt * half
            qa, qad = road(tt - tau, wavelength)
            qb, qbd = road(tt, wavelength)
            ra = _KT * qa + _CT * qad
            rb = _KT * qb + _CT * qbd
            if half == 0:
                r0[n, 0], r0[n, 1] = ra, rb
                qs[n, 0], qs[n, 1] = qa, qb
            else:
                rh[n, 0], rh[n, 1] = ra, rb
            if ra != 0.0 or rb != 0.0 or qa != 0.0 or qb != 0.0:
                n_forced = n + 1
    return r0, rh, qs, min(n_forced, n_steps)


@njit(cache=True)
def _fill_lane(x, dt, w, lane, lanes):
    """Write design ``x``'s step matrices and seat parameters into lane ``lane`` of the
    ``lanes``-wide work array ``w``."""
    H = system_matrix(x) * dt
    eye = np.eye(NY)
    H2 = H @ H
    H3 = H2 @ H
    H4 = H3 @ H
    Pm = eye + H + H2 / 2.0 + H3 / 6.0 + H4 / 24.0
    S0 = (eye + H + H2 / 2.0 + H3 / 4.0) * (dt / 6.0)
    S1 = (4.0 * eye + 2.0 * H + H2 / 2.0) * (dt / 6.0)
    for i in range(NY):
        for j in range(NY):
            w[(ROW_P + i * NY + j) * lanes + lane] = Pm[i, j]
        # E has 1/mt in rows q3' (7) and q4' (8), channels rear (0) and front (1)
        for c in range(2):
            w[(ROW_G0 + 2 * i + c) * lanes + lane] = S0[i, NQ + 2 + c] / _MT
            w[(ROW_G1 + 2 * i + c) * lanes + lane] = S1[i, NQ + 2 + c] / _MT
    w[ROW_X * lanes + lane] = x[0]
    w[(ROW_X + 1) * lanes + lane] = x[1]


@njit(cache=True)
def road_table(wavelengths, dt, n_steps):
    """``road_samples`` of every profile stacked: ``(r0, rh, qs, n_forced)`` with a
    leading profile axis. Shared by every design; compute it once per problem."""
    npro = wavelengths.shape[0]
    r0 = np.zeros((npro, n_steps + 1, 2))
    rh = np.zeros((npro, n_steps, 2))
    qs = np.zeros((npro, n_steps + 1, 2))
    nf = np.zeros(npro, dtype=np.int64)
    for p in range(npro):
        a, b, c, n = road_samples(wavelengths[p], dt, n_steps)
        r0[p], rh[p], qs[p] = a, b, c
        nf[p] = n
    return r0, rh, qs, nf


@njit(cache=True)
def analyse_batch(X, wavelengths, dt, n_steps):
    """Analyse a batch of designs on every road profile.

    Parameters
    ----------
    X : (n, 8) designs ``(k1, c1, k3, c3, cr, k4, c4, cf)`` [N/m, N s/m]
    wavelengths : (p,) road profile lengths [m]
    dt : RK4 step [s]; n_steps : steps (horizon ``T = n_steps dt``)

    Returns
    -------
    peaks : (n, p, 6) maxima of the response channels (module docstring) [SI]
    ok : (n,) False where the integration diverged on any profile
    """
    r0, rh, qs, nf = road_table(wavelengths, dt, n_steps)
    return analyse_batch_on(X, r0, rh, qs, nf, dt)


@njit(cache=True, nogil=True)
def analyse_batch_on(X, r0, rh, qs, n_forced, dt):
    """``analyse_batch`` on a precomputed ``road_table`` (the fast path for repeated calls).

    Releases the GIL, so another thread (the MPI master's) can run meanwhile.
    """
    peaks, _, ok = _analyse(X, r0, rh, qs, n_forced, dt, False)
    return peaks, ok


@njit(cache=True, nogil=True)
def analyse_batch_local_on(X, r0, rh, qs, n_forced, dt):
    """``analyse_batch_on`` and ``local`` (n, p, LOCAL_PEAKS): the largest local maxima
    in time of channel 0 on each profile, largest first (0 where fewer); the first is
    that channel's maximum, bitwise."""
    return _analyse(X, r0, rh, qs, n_forced, dt, True)


@njit(cache=True, nogil=True)
def _analyse(X, r0, rh, qs, n_forced, dt, local):
    n = X.shape[0]
    npro = r0.shape[0]
    n_steps = rh.shape[1]
    peaks = np.zeros((n, npro, NCHAN))
    tops = np.zeros((n, npro, LOCAL_PEAKS if local else 0))
    ok = np.ones(n, dtype=np.bool_)
    if n == 0:
        return peaks, tops, ok
    g2 = dt / 6.0 / _MT
    wide = np.zeros(ROWS * LANES)
    narrow = np.zeros(ROWS * NARROW_LANES)
    start = 0
    while start < n:
        # a tail of at most NARROW_LANES designs runs in the narrow block
        lanes = NARROW_LANES if n - start <= NARROW_LANES else LANES
        w = narrow if lanes == NARROW_LANES else wide
        for k in range(lanes):
            # pad the last block with copies of the last design
            _fill_lane(X[min(start + k, n - 1)], dt, w, k, lanes)
        for p in range(npro):
            _run(w, lanes, local, g2, r0[p], rh[p], qs[p], n_forced[p], n_steps)
            for k in range(lanes):
                d = start + k
                if d >= n:
                    break
                for c in range(NCHAN):
                    v = w[(ROW_PEAK + c) * lanes + k]
                    peaks[d, p, c] = v
                    if not v <= DIVERGENCE_LIMIT:
                        ok[d] = False
                for i in range(NY):
                    if not abs(w[(ROW_Y + i) * lanes + k]) <= DIVERGENCE_LIMIT:
                        ok[d] = False
                if local:
                    _local_tops(w, lanes, k, tops[d, p])
        start += lanes
    return peaks, tops, ok


@njit(cache=True, nogil=True)
def _run(w, lanes, local, g2, r0, rh, qs, n_forced, n_steps):
    """The block integrator for ``lanes`` designs (with local maxima or not)."""
    if local:
        if lanes == NARROW_LANES:
            run_block_narrow_local(w, g2, r0, rh, qs, n_forced, n_steps)
        else:
            run_block_local(w, g2, r0, rh, qs, n_forced, n_steps)
    elif lanes == NARROW_LANES:
        run_block_narrow(w, g2, r0, rh, qs, n_forced, n_steps)
    else:
        run_block(w, g2, r0, rh, qs, n_forced, n_steps)


@njit(cache=True, nogil=True)
def _local_tops(w, lanes, k, out):
    """Lane ``k``'s local maxima rows into ``out``, the last sample among them where
    channel 0 rose to it (a maximum at the end of the horizon)."""
    last = w[ROW_LAST * lanes + k]
    c = last if last > w[(ROW_LAST + 1) * lanes + k] else 0.0
    for j in range(LOCAL_PEAKS):
        t = w[(ROW_LOCAL + j) * lanes + k]
        out[j] = t if t >= c else c
        c = c if t >= c else t
