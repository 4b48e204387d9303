"""What a run reports: its result, its progress line a generation, its summary, the
reason a failure is logged with, and the versions it ran with."""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .ga import Generation
from .hybrid.elites import better
from .runlog.layout import UNFINISHED, pack_rng_state, rng_state_text


def versions() -> dict[str, str]:
    import numba

    import distga

    from .runlog import library_versions

    return {
        "distga": distga.__version__,
        "numpy": np.__version__,
        "numba": numba.__version__,
        **library_versions(),
        "python": sys.version.split()[0],
    }


@dataclass
class RunResult:
    status: str
    stop_reason: str
    generations: int
    best: dict
    analyses: int
    seconds: float
    path: Path
    names: tuple[str, ...] = field(default_factory=tuple)


def rng_json(rng: np.random.Generator) -> bytes:
    """The generator's state as the JSON text of ``bit_generator.state``."""
    return rng_state_text(pack_rng_state(rng.bit_generator.state))


def progress_line(gen: Generation, new: int, hits: int, seconds: float) -> str:
    e = gen.evaluation
    b = gen.best_index
    feas = "yes" if e.feasible[b] else "no "
    return (
        f"gen {gen.generation:4d}  best f {e.objective[b]:10.5g}  feasible {feas}  "
        f"new {new:5d}  hits {hits:5d}  {seconds:8.3f} s"
    )


def summary_lines(
    names,
    best: dict,
    status: str,
    stop_reason: str,
    generations: int,
    analyses: int,
    seconds: float | None = None,
    refined: dict | None = None,
    refines: bool = False,
    seconds_of: str = "",
) -> list[str]:
    """The run's summary: its status, its best grid design and (``refines``: a hybrid
    run) its refined design off the grid, or why there is none. ``seconds_of`` says what
    ``seconds`` counts where it is not the whole run."""
    out = [
        f"status {status}"
        + (f" ({stop_reason})" if stop_reason else "")
        + f", {generations} generations, {analyses} analyses"
        + (f", {seconds:.2f} s{seconds_of}" if seconds is not None else "")
    ]
    if best.get("generation", 0):
        feas = "feasible" if best["feasible"] else "infeasible"
        g = best["generation"]
        found = (
            f"after generation {g} by the grid search"
            if best.get("found_by")
            else f"in generation {g}"
        )
        out.append(f"best f = {best['objective']:.6g} ({feas}), found {found}")
        out += [f"  {n:>4s} = {v:.6g}" for n, v in zip(names, best["design"])]
    if refined is not None:
        feas = "feasible" if refined["feasible"] else "infeasible"
        worse = best.get("generation", 0) and not better(
            refined["objective"], refined["constraints"], best["objective"], best["constraints"]
        )
        out.append(
            f"refined f = {refined['objective']:.6g} ({feas}), off the grid"
            + (" (not better than the grid design)" if worse else "")
        )
        out += [f"  {n:>4s} = {v:.6g}" for n, v in zip(names, refined["design"])]
    elif refines and status.split()[0] not in UNFINISHED:
        out.append(
            "no refined design off the grid: no continuous phase ran (hybrid.continuous "
            "is false, hybrid.starts is 0, or hybrid.evaluations was spent before it)"
        )
    return out


_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt)\b")


def failure_reason(exc: BaseException, limit: int = 500) -> str:
    """The log's ``stop_reason`` for a run that failed with ``exc``: its type and message;
    of a message of several lines (a traceback from another rank or the writer), the
    first line and the error it ends with (from the last line that names an exception on:
    h5py's messages span lines), the middle cut where it is too long."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if len(lines) > 2:
        last = max((i for i, line in enumerate(lines) if _EXCEPTION_LINE.match(line)), default=0)
        lines = [lines[0], " ".join(lines[max(last, 1) :])]
    text = f"{type(exc).__name__}: " + " ... ".join(lines)
    if len(text) > limit:
        keep = (limit - 5) // 2
        text = text[:keep] + " ... " + text[-(limit - 5 - keep) :]
    return text


def status_of(stop_reason: str) -> str:
    return {
        "converged": "converged",
        "target_reached": "target_reached",
        "max_generations": "max_generations",
    }[stop_reason]
