"""The messages between the run's process and its writer child (``service``, ``child``).

A message is a length-prefixed frame of records, each a code and a length: a population
row (its fields' buffers in ``layout.PACKED_ORDER``), a timing row, the best design as
its index in a row, a commit, or a pickled ``(op, args, kwargs)`` for the rest. The
child answers each frame with ``OK``, a pickled traceback, or a pickled ``RunLogError``.
"""

from __future__ import annotations

import functools
import os
import pickle
import select
import struct
from types import SimpleNamespace

import numpy as np

from .layout import PACKED_ORDER, PER_GENERATION, RNG_BYTES, RunLogError, field_kind

FRAME = struct.Struct("<Q")  # a message's length
RECORD = struct.Struct("<BQ")  # an operation's code and its body's length
# the fixed fields that open a record's body, and the record's head with them
ROW_BODY = struct.Struct("<qq")  # a population row: island, row
BEST_BODY = struct.Struct("<qqq?")  # island, index in the row, generation, feasible
COMMIT_BODY = struct.Struct("<q")  # generations
ROW, BEST_ROW, COMMIT_ROW = (
    struct.Struct(RECORD.format + body.format[1:]) for body in (ROW_BODY, BEST_BODY, COMMIT_BODY)
)
PICKLED, POPULATION, TIMING, COMMIT, BEST = range(5)


def _fields(kind: str) -> tuple[str, ...]:
    """The population row's fields of one kind (``layout.KINDS``), in ``PACKED_ORDER``."""
    return tuple(name for name in PACKED_ORDER if field_kind(name) == kind)


WIDE_ARRAYS = _fields("wide")
ROW_SCALAR_KEYS = _fields("scalar")
ROW_SCALARS = struct.Struct(
    "<" + "".join("q" if PER_GENERATION[k][1] is np.int64 else "d" for k in ROW_SCALAR_KEYS)
)
NARROW_ARRAYS = _fields("narrow")
ROW_TAIL = ROW_SCALARS.size + RNG_BYTES
assert PACKED_ORDER == (*WIDE_ARRAYS, *ROW_SCALAR_KEYS, *NARROW_ARRAYS, "rng_state")
OK = b"ok"  # the answer to a message that went well; otherwise the pickled traceback
PIPE_BYTES = 1 << 20  # the pipe to the child (Linux's default limit for a user)
# the records that only add rows to the generation being committed
ROW_OPS = (
    "append_population_packed",
    "set_best_from_row",
    "append_timing",
    "append_migration_rng",
    "append_migrations",
)


@functools.lru_cache(maxsize=16)
def timing_row(n_ranks: int) -> struct.Struct:
    """A timing record's body: row and master overhead, then busy, comm and idle
    seconds (float64) and designs (int64) of each rank."""
    return struct.Struct(f"<{2 + 3 * n_ranks}d{n_ranks}q")


def widen(fd: int, size: int) -> None:
    """Let the pipe hold ``size`` bytes (Linux; elsewhere, or if refused, it keeps its
    size)."""
    try:
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)
    except (ImportError, AttributeError, OSError):
        pass


def write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def write_buffers(fd: int, buffers: list, size: int) -> None:
    """Write the buffers in order with one system call where the pipe takes them all."""
    done = os.writev(fd, buffers) if len(buffers) <= 256 else 0
    if done < size:  # a partial write: send the rest in order
        rest = b"".join(memoryview(b).cast("B") for b in buffers)[done:]
        write_all(fd, rest)


def read_exact(fd: int, n: int) -> bytes | None:
    """``n`` bytes, or None at end of input (a message cut short counts as none)."""
    parts, left = [], n
    while left:
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            return None
        parts.append(chunk)
        left -= len(chunk)
    return b"".join(parts)


def read_frame(fd: int) -> bytes | None:
    head = read_exact(fd, FRAME.size)
    if head is None:
        return None
    return read_exact(fd, FRAME.unpack(head)[0])


def records(frame: bytes):
    """The ``(code, body)`` records of a message."""
    view, at = memoryview(frame), 0
    while at < len(frame):
        code, n = RECORD.unpack_from(frame, at)
        at += RECORD.size
        yield code, view[at : at + n]
        at += n


def decode(code: int, body: memoryview) -> tuple:
    """A record as ``(op, args, kwargs)`` of a ``RunWriter`` method."""
    if code == PICKLED:
        return pickle.loads(body)
    if code == POPULATION:
        island, row = ROW_BODY.unpack_from(body)
        return "append_population_packed", (island, row, body[ROW_BODY.size :]), {}
    if code == BEST:
        return "set_best_from_row", BEST_BODY.unpack_from(body), {}
    if code == TIMING:
        n = (len(body) - 16) // 32  # row and overhead, then busy, comm, idle and designs
        f = np.frombuffer(body, np.float64, count=2 + 3 * n)
        designs = np.frombuffer(body, np.int64, count=n, offset=8 * (2 + 3 * n))
        timing = SimpleNamespace(busy=f[2 : 2 + n], comm=f[2 + n : 2 + 2 * n], idle=f[2 + 2 * n :])
        timing.designs = designs
        return "append_timing", (int(f[0]), timing, float(f[1])), {}
    if code == COMMIT:
        return "commit", COMMIT_BODY.unpack_from(body), {}
    raise RunLogError(f"unknown record {code} from the run's process")


def readable(fd: int, seconds: float = 0.0) -> bool:
    """Whether ``fd`` has input waiting (or its end), waiting up to ``seconds`` for it
    (``poll``, which takes any descriptor number, where ``select`` stops at 1024)."""
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return bool(poller.poll(max(0, int(seconds * 1000))))
