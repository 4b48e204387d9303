"""Binary genomes and their decoding to design variables.

A genome is a row of ``n_var * bits`` sites (uint8 0/1), most significant bit
first in each variable. Variable ``i`` takes one of ``2**bits`` evenly spaced
levels ``x = lower + (upper - lower) * level / (2**bits - 1)`` (docs/model.md).
With Gray coding the sites hold the reflected Gray code of the level.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._kernels import decode_levels, decode_values


@dataclass(frozen=True)
class Encoding:
    lower: np.ndarray
    upper: np.ndarray
    bits: int = 6
    gray: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.bits, int) and 1 <= self.bits <= 30):
            raise ValueError(f"bits_per_variable must be an integer in 1..30; got {self.bits!r}")
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ValueError("lower and upper bounds must be vectors of the same length")
        if not (lo < hi).all():
            i = int(np.argmin(lo < hi))
            raise ValueError(
                f"bounds of variable {i}: lower ({lo[i]}) must be below upper ({hi[i]})"
            )
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def n_var(self) -> int:
        return len(self.lower)

    @property
    def length(self) -> int:
        """Genome length L in sites."""
        return self.n_var * self.bits

    @property
    def n_levels(self) -> int:
        return 1 << self.bits

    def random(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, L) uniformly random genomes."""
        return rng.integers(0, 2, size=(n, self.length), dtype=np.uint8)

    def levels(self, genomes: np.ndarray) -> np.ndarray:
        """(n, n_var) int64 levels 0 .. 2**bits - 1 of ``genomes`` (n, L)."""
        return decode_levels(
            np.ascontiguousarray(genomes, dtype=np.uint8), self.n_var, self.bits, self.gray
        )

    def genomes(self, levels: np.ndarray) -> np.ndarray:
        """Inverse of ``levels``: (n, L) uint8 genomes of integer levels (n, n_var)."""
        levels = np.asarray(levels, dtype=np.int64)
        if ((levels < 0) | (levels >= self.n_levels)).any():
            raise ValueError(f"levels must be in 0..{self.n_levels - 1}")
        if self.gray:
            levels = levels ^ (levels >> 1)
        bits = (levels[..., None] >> np.arange(self.bits - 1, -1, -1)) & 1
        return bits.reshape(levels.shape[0], self.length).astype(np.uint8)

    def decode(self, genomes: np.ndarray) -> np.ndarray:
        """(n, n_var) float64 designs of ``genomes`` (``values(levels(genomes))``, compiled)."""
        return decode_values(
            np.ascontiguousarray(genomes, dtype=np.uint8),
            self.lower,
            self.upper,
            self.bits,
            self.gray,
        )

    def values(self, levels: np.ndarray) -> np.ndarray:
        return self.lower + (self.upper - self.lower) * (levels / (self.n_levels - 1))
