"""Let numba use the widest vector registers the host has.

LLVM tunes some AVX-512 CPUs to prefer 256-bit vectors. The batch kernel is
pure multiply-add streaming with no FMA contraction, so 512-bit vectors give
the same bits twice as fast. This must run before numba is first imported; it
changes nothing when the user has set ``NUMBA_CPU_FEATURES`` themselves, when
``DISTGA_WIDE_VECTORS=0``, or when numba is already loaded.
"""

from __future__ import annotations

import os
import sys


def prefer_wide_vectors() -> None:
    if os.environ.get("DISTGA_WIDE_VECTORS", "1") == "0":
        return
    if "NUMBA_CPU_FEATURES" in os.environ or "numba" in sys.modules:
        return
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features().flatten()
    except Exception:  # pragma: no cover - no host feature query on this platform
        return
    if "+avx512f" in features:
        os.environ["NUMBA_CPU_FEATURES"] = features + ",-prefer-256-bit"
