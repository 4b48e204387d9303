"""Run a job: the GA loop wired to the cache, an evaluator and the run log.

This layer is serial code around pure parts: it takes any evaluator with
``analyse(designs)`` (serial or MPI master) and never imports mpi4py. It also
restores a run from its log (``resume``) and stops cleanly between generations
when ``stop_requested()`` turns true (the CLI's signal handlers set it).
"""

from __future__ import annotations

import json
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cache import CachedEvaluation, FitnessCache
from .cache import warm_up as cache_warm_up
from .config import Job, job_from_text
from .evaluators.serial import Interrupted
from .ga import Encoding, Generation, assess, evolve
from .ga.engine import warm_up as ga_warm_up
from .hybrid import PHASES
from .hybrid_stage import HybridStage, refine_populations
from .problems import Evaluation, make_problem
from .protocols import Evaluator
from .runlog import (
    UNFINISHED,
    RunReader,
    WriterProcess,
    refuse_in_use,
    repair,
    writer_process,
)
from .runlog.layout import pack_rng_state, rng_state_text

EXIT_INTERRUPTED = 75  # EX_TEMPFAIL: the run can be resumed
# a resume rebuilds its cache from this many logged generations a call
RESTORE_BLOCK = 256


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
) -> list[str]:
    out = [
        f"status {status}"
        + (f" ({stop_reason})" if stop_reason else "")
        + f", {generations} generations, {analyses} analyses"
        + (f", {seconds:.2f} s" if seconds is not None else "")
    ]
    if best.get("generation", 0):
        feas = "feasible" if best["feasible"] else "infeasible"
        out.append(
            f"best f = {best['objective']:.6g} ({feas}), found in generation {best['generation']}"
        )
        out += [f"  {n:>4s} = {v:.6g}" for n, v in zip(names, best["design"])]
    if refined is not None:
        feas = "feasible" if refined["feasible"] else "infeasible"
        out.append(f"refined f = {refined['objective']:.6g} ({feas}), off the grid")
        out += [f"  {n:>4s} = {v:.6g}" for n, v in zip(names, refined["design"])]
    return out


class Runner:
    """One population's run from a job, writing to ``out``.

    Parameters
    ----------
    job : validated job
    evaluator : the evaluation backend (``distga.protocols.Evaluator``)
    out : run log path
    """

    def __init__(
        self,
        job: Job,
        evaluator: Evaluator,
        out: str | Path,
        *,
        quiet: bool = False,
        overwrite: bool = False,
        stop_requested: Callable[[], bool] = lambda: False,
        print_fn: Callable[[str], None] = print,
        warm_logs: list[str] | None = None,
    ) -> None:
        self.job = job
        self.problem = make_problem(job.problem_spec())
        self.config = job.ga_config()
        self.fitness_config = job.fitness_config()
        self.encoding = Encoding(
            self.problem.lower, self.problem.upper, self.config.bits_per_variable, self.config.gray
        )
        self.evaluator = evaluator
        self.out = Path(out)
        self.quiet = quiet
        self.overwrite = overwrite
        self.stop_requested = stop_requested
        self.print = print_fn
        self.cache = FitnessCache(
            job.section("cache")["scope"], self.problem.n_constraints, self.problem.n_peaks
        )
        self.cached = CachedEvaluation(self.cache, self._analyse)
        self.warm_logs = warm_logs or []
        self._analyse_seconds = 0.0
        self.stage = None
        if job.section("hybrid")["enabled"]:
            self.stage = HybridStage(
                job.hybrid_config(),
                self.encoding,
                self.cached,
                self.cache.scope,
                self._analyse,
                stop_requested,
                None if quiet else print_fn,
                ga_config=self.config,
                fitness_config=self.fitness_config,
            )
        self.refined = None

    def _analyse(self, designs: np.ndarray) -> Evaluation:
        t0 = time.perf_counter()
        try:
            return self.evaluator.analyse(designs)
        finally:
            self._analyse_seconds += time.perf_counter() - t0

    # -- the log ---------------------------------------------------------
    def _attrs(self, compile_seconds: float) -> dict:
        return {
            "job": self.job.text(),
            "seed": self.job.seed,
            "n_ranks": self.evaluator.n_ranks,
            "versions": json.dumps(versions()),
            "mpi_library": self.evaluator.library,
            "problem": json.dumps(self.problem.describe()),
            "names": json.dumps(list(self.problem.names)),
            "compile_seconds": compile_seconds,
        }

    def _create_log(self, writer: WriterProcess, compile_seconds: float) -> None:
        p = self.problem
        writer.create(
            self.out,
            self._attrs(compile_seconds),
            n_islands=1,
            population=self.config.population,
            genome_length=self.encoding.length,
            n_var=p.n_var,
            n_constraints=p.n_constraints,
            n_peaks=p.n_peaks,
            n_ranks=self.evaluator.n_ranks,
            overwrite=self.overwrite,
            refinement_phases=PHASES if self.stage is not None else (),
        )

    def _record(
        self, writer, gen: Generation, rng, seconds: float, timing, master_overhead: float
    ) -> None:
        """Send generation ``gen`` to the run log's writer process and commit it (the
        last generation's commit goes with the status and the close after it)."""
        self.best = record_population(writer, 0, gen, self.cached, seconds, rng, self.best)
        if self.stage is not None:
            self.stage.add_generation(gen.genomes, gen.evaluation)
        writer.append_timing(gen.generation - 1, timing, master_overhead)
        writer.commit(gen.generation, last=gen.stop_reason is not None)

    # -- resume ------------------------------------------------------------
    def _restore(self, reader: RunReader, rng: np.random.Generator) -> Generation:
        if reader.generations < 1:
            raise ValueError(f"{reader.path}: no complete generation to resume from")
        data = reader.resume_rows(0)
        gen = restore_population(
            reader, 0, self.cached, self.encoding, self.config, self.fitness_config, rng, data
        )
        if self.stage is not None:
            restore_stage(self.stage, reader, data)
        best = reader.best()
        self.best = {
            k: (np.asarray(v) if isinstance(v, np.ndarray) else v) for k, v in best.items()
        }
        return gen

    # -- the loop ----------------------------------------------------------
    def run(self, resume: bool = False) -> RunResult:
        return with_writer(lambda writer: self._run(writer, resume), self.stop_requested)

    def _run(self, writer: WriterProcess, resume: bool) -> RunResult:
        rng = np.random.default_rng(self.job.seed)
        self.best = None
        last = None
        compile_seconds = warm_up(self, self.evaluator)
        if resume and not has_generations(self.out):  # killed before its first: start again
            resume, self.overwrite = False, True
        if resume:
            with RunReader(self.out) as reader:
                last = self._restore(reader, rng)
                status = reader.status
            if last.stop_reason is not None and status not in UNFINISHED:
                if not self.quiet:
                    self.print(f"{self.out}: the run is already finished ({status}); nothing to do")
                return self._result(status, last.stop_reason, last.generation, 0.0)
            repair(self.out)
            ev = self.evaluator
            writer.reopen(self.out, resumed_attrs(ev.n_ranks, ev.library), ev.n_ranks)
            if last.stop_reason is not None and self.stage is None:  # finished, not marked
                writer.set_status(status_of(last.stop_reason), last.stop_reason)
                writer.close()
                return self._result(
                    status_of(last.stop_reason), last.stop_reason, last.generation, 0.0
                )
        else:
            self.prefill_cache()
            self._create_log(writer, compile_seconds)
        writer.watch(self.stop_requested, self.job.section("parallel")["stall_seconds"])
        status, reason = "failed", ""
        t_run = time.perf_counter()
        gen = last
        try:  # from here on, whatever goes wrong is the log's status
            if not self.quiet:
                self.print(
                    f"compile/load {compile_seconds:.2f} s on {self.evaluator.n_ranks} "
                    f"rank(s); writing {self.out}"
                )
            self.evaluator.take_timing()
            improve = None
            if self.stage is not None and self.stage.memetic:
                self.stage.attach(writer)
                improve = self.stage.improve
            stream = evolve(
                self.config,
                self.encoding,
                self.cached,
                rng,
                self.fitness_config,
                last=last,
                improve=improve,
            )
            t0 = time.perf_counter()
            for gen in stream:
                seconds = time.perf_counter() - t0
                timing = self.evaluator.take_timing()
                overhead = seconds - self._analyse_seconds
                self._analyse_seconds = 0.0
                self._record(writer, gen, rng, seconds, timing, overhead)
                if not self.quiet:
                    self.print(
                        progress_line(gen, self.cached.last_new, self.cached.last_hits, seconds)
                    )
                if gen.stop_reason is None and self.stop_requested():
                    status, reason = "interrupted", "signal"
                    break
                t0 = time.perf_counter()
            else:
                if self.stage is not None:
                    self._refine(writer, gen)
                status, reason = status_of(gen.stop_reason), gen.stop_reason
        except Interrupted:
            status, reason = "interrupted", "signal (generation in flight dropped)"
        except KeyboardInterrupt:
            status, reason = "interrupted", "keyboard interrupt"
            raise
        except BaseException as exc:
            status, reason = "failed", failure_reason(exc)
            raise
        finally:
            if not writer.closed:  # a writer that died has raised why; nothing to tell it
                try:
                    writer.set_status(status, reason)
                finally:
                    writer.close()
        seconds = time.perf_counter() - t_run
        result = self._result(status, reason, gen.generation if gen else 0, seconds)
        if not self.quiet:
            for line in summary_lines(
                self.problem.names,
                self.best or {},
                status,
                reason,
                result.generations,
                result.analyses,
                seconds,
                self.refined,
            ):
                self.print(line)
        return result

    def _refine(self, writer, gen: Generation) -> None:
        """The hybrid's refinement after the GA's last generation ``gen``."""
        self.best, self.refined, _ = refine_populations(
            [self.stage],
            writer,
            self.cached.total_new,
            self.best,
            self.encoding,
            self.fitness_config,
            gen.generation,
        )

    def _result(self, status, reason, generations, seconds) -> RunResult:
        return RunResult(
            status,
            reason,
            generations,
            self.best or {},
            self.stage.total
            if self.stage is not None and self.stage.ran
            else self.cached.total_new,
            seconds,
            self.out,
            self.problem.names,
        )

    def prefill_cache(self) -> None:
        prefill([self.cache], self.job, self.warm_logs)


def prefill(caches: list[FitnessCache], job: Job, paths) -> None:
    """Fill each of ``caches`` (one object listed twice is filled once) from earlier
    runs' logs of the same problem and encoding (``--warm-cache``): every design their
    logs hold, from every population (an island's design that a migrant displaced
    before it was logged is not among them)."""
    distinct = list({id(c): c for c in caches}.values())
    for path in paths:
        check_warm_log(job, path)
        with RunReader(path) as r:
            for isl in range(r.n_islands):
                d = r.population(isl)
                for i in range(r.generations):
                    for cache in distinct:
                        cache.add_generation(d["genomes"][i], _evaluation(d, i))


def check_warm_log(job: Job, path) -> None:
    """Raise ``ValueError`` unless the run log at ``path`` can warm ``job``'s cache: the
    same problem and encoding, and a cache of scope ``run``."""
    if job.section("cache")["scope"] != "run":
        raise ValueError('--warm-cache needs cache.scope = "run"')
    with RunReader(path) as r:
        other = job_from_text(r.job, stored=True)
        r.check_sums()  # a corrupted log would warm the cache with wrong results
    theirs = (other.problem_spec(), other.ga_config().bits_per_variable, other.ga_config().gray)
    mine = (job.problem_spec(), job.ga_config().bits_per_variable, job.ga_config().gray)
    if theirs != mine:
        raise ValueError(
            f"--warm-cache {path}: a different problem or encoding "
            f"({theirs[0]}, bits {theirs[1]}, gray {theirs[2]}; this job: {mine[0]}, "
            f"bits {mine[1]}, gray {mine[2]})"
        )


def with_writer(body: Callable[[WriterProcess], RunResult], stop=None) -> RunResult:
    """``body(writer)`` with a run log writer process, closed after it (on an error the
    child closes the file itself, status ``failed`` unless one was set). ``stop``: the
    run's stop flag; the writer is told of a stop signal (``WriterProcess.note_stop``)."""
    writer = writer_process()  # started ahead, or now: its imports overlap the warm-up
    if hasattr(stop, "on_stop"):
        stop.on_stop(writer.note_stop)
    try:
        result = body(writer)
    except BaseException:
        writer.abandon()
        raise
    writer.close()
    return result


def resumed_attrs(n_ranks: int, library: str) -> dict:
    """The root attributes a resumed run sets: the ranks and the MPI it goes on with."""
    return {"n_ranks": n_ranks, "mpi_library": library}


def has_generations(path) -> bool:
    """Whether the run log at ``path`` holds a complete generation to resume from; a log
    that another run writes is refused (``LogInUse``) before it is read."""
    refuse_in_use(path)
    with RunReader(path) as reader:
        return reader.generations > 0


def warm_up(runner, evaluator) -> float:
    """Compile or load everything ``runner``'s job runs; the seconds: the GA's and the
    cache's loops first, so that the evaluator's warm-up, which waits for the other
    ranks to load their kernels, waits the less."""
    loops = warm_up_loops(runner)
    return evaluator.warm_up() + loops


def warm_up_loops(runner) -> float:
    """Compile or load the GA's and the cache's loops for ``runner``'s job; seconds taken."""
    t0 = time.perf_counter()
    ga_warm_up(runner.config, runner.encoding, runner.fitness_config)
    p = runner.problem
    cache_warm_up(p.n_constraints, p.n_peaks, runner.encoding.length)
    return time.perf_counter() - t0


def restore_population(
    reader: RunReader,
    island: int,
    cached: CachedEvaluation,
    encoding: Encoding,
    config,
    fitness_config,
    rng,
    data: dict | None = None,
) -> Generation:
    """One population's state after the last logged generation: its cache rebuilt from the
    log (every generation for scope ``run``, the last for ``generation``), its analysis
    count, its RNG stream, and the last generation assessed again. ``data``: the rows of
    ``reader.resume_rows(island)``, if already read."""
    g = reader.generations
    data = reader.resume_rows(island) if data is None else data
    scope = cached.cache.scope
    if scope != "none":
        # generations together (the cache keeps each genome's first row, as one at a time)
        first = 0 if scope == "run" else g - 1
        for start in range(first, g, RESTORE_BLOCK):
            rows = slice(start, min(start + RESTORE_BLOCK, g))
            cached.cache.add_generation(_flat(data["genomes"][rows]), _evaluations(data, rows))
    cached.total_new = int(data["new_analyses"].sum())
    rng.bit_generator.state = reader.rng_state(island, g)
    return assess(
        g, data["genomes"][g - 1], encoding, _evaluation(data, g - 1), config, fitness_config
    )


def restore_stage(stage: HybridStage, reader: RunReader, data: dict) -> None:
    """A population's hybrid stage as the run left it: its archive from every logged
    generation (``data``: the population's ``resume_rows``), as the run fed it, and
    the refinement batches the log holds, to replay."""
    stage.add_generation(_flat(data["genomes"]), _evaluations(data, slice(None)))
    stage.restore(reader.refinement(), data)


def _flat(a: np.ndarray) -> np.ndarray:
    """Generations x designs x ... as one row a design."""
    return a.reshape(-1, *a.shape[2:])


def _evaluations(data: dict, rows: slice) -> Evaluation:
    """Generations ``rows`` of a population read from a run log, one row a design."""
    return Evaluation(
        *(_flat(data[k][rows]) for k in ("objective", "constraints", "peaks", "diverged"))
    )


def _evaluation(data: dict, i: int) -> Evaluation:
    """Generation ``i`` (0-based) of a population read from a run log."""
    return Evaluation(
        data["objective"][i], data["constraints"][i], data["peaks"][i], data["diverged"][i]
    )


def generation_row(gen: Generation, cached: CachedEvaluation, seconds: float, rng) -> dict:
    """One generation's row of the run log's per-population datasets."""
    e = gen.evaluation
    return {
        "genomes": gen.genomes,
        "designs": gen.designs,
        "fitness": gen.fitness,
        "objective": e.objective,
        "diverged": e.diverged,
        "constraints": e.constraints,
        "peaks": e.peaks,
        "new_analyses": cached.last_new,
        "cache_hits": cached.last_hits,
        "best_index": gen.best_index,
        "best_share": gen.best_share,
        "wall_time": seconds,
        "rng_state": pack_rng_state(rng.bit_generator.state),
    }


def record_population(
    writer, island: int, gen: Generation, cached: CachedEvaluation, seconds: float, rng, best
) -> dict | None:
    """Queue generation ``gen`` of population ``island``, and its best design where it
    beats ``best`` (which the writer takes from the row); the best record after it."""
    writer.append_population(island, gen.generation - 1, generation_row(gen, cached, seconds, rng))
    improved = improved_best(gen, best, island)
    if improved is None:
        return best
    writer.set_best_from_row(island, best_candidate(gen), gen.generation, improved["feasible"])
    return improved


def improved_best(gen: Generation, best: dict | None, island: int) -> dict | None:
    """The ``best`` record of ``gen``'s best design if it beats ``best``, else None.

    Feasible beats infeasible, then higher fitness wins; a tie keeps the earlier design.
    """
    feasible = gen.best_feasible_index >= 0
    b = best_candidate(gen)
    if best is not None:
        if feasible != bool(best["feasible"]):
            if not feasible:
                return None
        elif not gen.fitness[b] > best["fitness"]:
            return None
    e = gen.evaluation
    return {
        "design": gen.designs[b].copy(),
        "genome": gen.genomes[b].copy(),
        "objective": float(e.objective[b]),
        "fitness": float(gen.fitness[b]),
        "constraints": e.constraints[b].copy(),
        "peaks": e.peaks[b].copy(),
        "generation": gen.generation,
        "population": island,
        "feasible": feasible,
    }


def best_candidate(gen: Generation) -> int:
    """The generation's best design: the fittest feasible one, else the fittest."""
    return gen.best_feasible_index if gen.best_feasible_index >= 0 else gen.best_index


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
