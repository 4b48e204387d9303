"""Compiled inner loops of the GA operators (numpy and numba only).

The random numbers are always drawn by the caller from its ``numpy.random.Generator``
with the same calls as before; these loops only apply them, so the stream, and with it
every run, is the same as with the plain numpy version.
"""

from __future__ import annotations

import ctypes

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic


@njit(cache=True)
def apply_crossover(parents, cross, cuts):
    """Children of consecutive parent pairs: pair p swaps its tails from ``cuts[p]`` on."""
    children = parents.copy()
    n_pairs = cross.shape[0]
    length = parents.shape[1]
    for p in range(n_pairs):
        if cross[p]:
            a, b = 2 * p, 2 * p + 1
            for s in range(cuts[p], length):
                children[a, s] = parents[b, s]
                children[b, s] = parents[a, s]
    return children


@njit(cache=True)
def apply_mutation(genomes, draws, rate):
    """Flip every site whose uniform draw is below ``rate``."""
    out = genomes.copy()
    n, length = genomes.shape
    for i in range(n):
        for s in range(length):
            if draws[i, s] < rate:
                out[i, s] ^= 1
    return out


@njit(cache=True)
def decode_levels(genomes, n_var, bits, gray):
    """(n, n_var) integer levels of (n, n_var * bits) genomes, most significant bit first."""
    n = genomes.shape[0]
    levels = np.empty((n, n_var), dtype=np.int64)
    for i in range(n):
        for v in range(n_var):
            value = 0
            bit = 0
            for b in range(bits):
                site = genomes[i, v * bits + b]
                bit = (bit ^ site) if gray else site
                value = (value << 1) | bit
            levels[i, v] = value
    return levels


@njit(cache=True)
def penalised(objective, constraints, diverged, fmax, alpha, eta):
    """``fmax - alpha f - eta sum(max(0, g))``, summed left to right; -inf where unusable."""
    n, m = constraints.shape
    y = np.empty(n)
    for i in range(n):
        penalty = 0.0
        for j in range(m):
            g = constraints[i, j]
            penalty += g if g > 0.0 else 0.0
        v = fmax - alpha * objective[i] - eta * penalty
        if diverged[i] or not np.isfinite(v):
            v = -np.inf
        y[i] = v
    return y


@njit(cache=True)
def share_of(genomes, row):
    """Fraction of the rows of ``genomes`` equal to ``genomes[row]``."""
    n, length = genomes.shape
    same = 0
    for i in range(n):
        equal = True
        for s in range(length):
            if genomes[i, s] != genomes[row, s]:
                equal = False
                break
        if equal:
            same += 1
    return same / n


@njit(cache=True)
def decode_values(genomes, lower, upper, bits, gray):
    """(n, n_var) designs ``lower + (upper - lower) * (level / (2**bits - 1))`` of genomes."""
    n_var = lower.shape[0]
    levels = decode_levels(genomes, n_var, bits, gray)
    top = float((1 << bits) - 1)
    out = np.empty((genomes.shape[0], n_var))
    for i in range(genomes.shape[0]):
        for v in range(n_var):
            out[i, v] = lower[v] + (upper[v] - lower[v]) * (levels[i, v] / top)
    return out


@njit(cache=True)
def assess_arrays(objective, constraints, diverged, genomes, fmax, alpha, eta):
    """Fitness, the best row (the first of the fittest), its share of the rows, feasibility,
    and the best feasible row (the first of the fittest feasible ones; -1 if none)."""
    fitness = penalised(objective, constraints, diverged, fmax, alpha, eta)
    n, m = constraints.shape
    feasible = np.empty(n, dtype=np.bool_)
    best = 0
    best_feasible = -1
    for i in range(n):
        ok = not diverged[i]
        for j in range(m):
            if not constraints[i, j] <= 0.0:
                ok = False
        feasible[i] = ok
        if fitness[i] > fitness[best]:
            best = i
        if ok and (best_feasible < 0 or fitness[i] > fitness[best_feasible]):
            best_feasible = i
    return fitness, best, share_of(genomes, best), feasible, best_feasible


# -- draws straight from a numpy bit generator ---------------------------------------
# ``rng.bit_generator.ctypes`` gives the C functions and the state of a generator
# (numpy's documented interface for compiled code). The loops below make the same
# calls to them as ``Generator.random`` and ``Generator.integers`` do, so the stream,
# the draws and the state afterwards are those of the numpy calls they replace. The
# functions come in as their addresses (``function_address``) and are called through
# ``_double``/``_uint32``: numba types a ctypes function object anew at every call,
# which cost more than the rest of the call together.


def _caller(result: ir.Type, numba_result):
    """An intrinsic ``f(address, state)`` calling the C function ``result f(void *)``."""

    @intrinsic
    def call(typingctx, address, state):
        def codegen(context, builder, signature, args):
            fnty = ir.FunctionType(result, [ir.IntType(8).as_pointer()])
            fn = builder.inttoptr(args[0], fnty.as_pointer())
            return builder.call(fn, [builder.inttoptr(args[1], ir.IntType(8).as_pointer())])

        return numba_result(types.intp, types.intp), codegen

    return call


_double = _caller(ir.DoubleType(), types.float64)
_uint32 = _caller(ir.IntType(32), types.uint32)


_ADDRESSES: dict[int, tuple[object, int]] = {}  # id -> (the function object, its address)


def function_address(fn) -> int:
    """The address of a ctypes function pointer (as ``rng.bit_generator.ctypes`` has them;
    numpy keeps one such object a generator, so the address is looked up once)."""
    hit = _ADDRESSES.get(id(fn))
    if hit is not None and hit[0] is fn:
        return hit[1]
    if len(_ADDRESSES) >= 256:
        _ADDRESSES.clear()
    address = ctypes.cast(fn, ctypes.c_void_p).value
    _ADDRESSES[id(fn)] = (fn, address)  # the object is kept, so its id is not reused
    return address


@njit(cache=True)
def _uniforms(next_double, state, out):
    """``out[:] = rng.random(out.shape)`` (one double a call, C order)."""
    flat = out.reshape(-1)
    for i in range(flat.shape[0]):
        flat[i] = _double(next_double, state)


@njit(cache=True)
def _bounded(next_uint32, state, span):
    """An integer in ``0..span`` as ``Generator.integers`` draws it for a span below
    2**32 - 1: Lemire's multiply-and-reject on 32-bit draws."""
    if span == 0:
        return np.int64(0)
    excl = np.uint64(span) + np.uint64(1)
    m = np.uint64(_uint32(next_uint32, state)) * excl
    leftover = m & np.uint64(0xFFFFFFFF)
    if leftover < excl:
        threshold = (np.uint64(0xFFFFFFFF) - np.uint64(span)) % excl
        while leftover < threshold:
            m = np.uint64(_uint32(next_uint32, state)) * excl
            leftover = m & np.uint64(0xFFFFFFFF)
    return np.int64(m >> np.uint64(32))


@njit(cache=True)
def _cross_and_mutate_drawing(next_double, next_uint32, state, pool, probability, rate):
    """One-point crossover of consecutive pairs of ``pool``, then bit-flip mutation, in
    place. The draws are ``rng.random(n // 2)`` (which pairs cross), ``rng.integers(1,
    length, n // 2)`` (the cuts; zeros without a draw for one-site genomes) and
    ``rng.random((n, length))`` (a site flips below ``rate``), in that order; the
    mutation draws are compared as they are made, site by site in C order."""
    n, length = pool.shape
    n_pairs = n // 2
    cross = np.empty(n_pairs)
    _uniforms(next_double, state, cross)
    cuts = np.zeros(n_pairs, dtype=np.int64)
    if length > 1:
        for p in range(n_pairs):
            cuts[p] = 1 + _bounded(next_uint32, state, length - 2)
    for p in range(n_pairs):
        if cross[p] < probability:
            a, b = 2 * p, 2 * p + 1
            for s in range(cuts[p], length):
                t = pool[a, s]
                pool[a, s] = pool[b, s]
                pool[b, s] = t
    for i in range(n):
        for s in range(length):
            if _double(next_double, state) < rate:
                pool[i, s] ^= 1
    return pool


@njit(cache=True)
def rank_breed_drawing(
    next_double, next_uint32, state, genomes, fitness, cum, n, probability, rate
):
    """One generation of children by rank roulette, one-point crossover and mutation,
    drawing as ``rank_selection`` (``rng.random(n)`` spins), then as
    ``one_point_crossover`` and ``bit_flip_mutation``: the pool is
    ``order[min(searchsorted(cum, spin * cum[-1], "right"), n - 1)]`` with ``order``
    the stable ranking of ``fitness`` from best to worst."""
    spins = np.empty(n)
    _uniforms(next_double, state, spins)
    m = fitness.shape[0]
    order = np.argsort(-fitness, kind="mergesort")
    total = cum[-1]
    pool = np.empty((n, genomes.shape[1]), dtype=genomes.dtype)
    for i in range(n):
        r = np.searchsorted(cum, spins[i] * total, side="right")
        pool[i] = genomes[order[min(r, m - 1)]]
    return _cross_and_mutate_drawing(next_double, next_uint32, state, pool, probability, rate)


@njit(cache=True)
def cross_and_mutate_drawing(next_double, next_uint32, state, parents, probability, rate):
    """Crossover and mutation of a drawn pool (a copy), with their draws made here."""
    return _cross_and_mutate_drawing(
        next_double, next_uint32, state, parents.copy(), probability, rate
    )
