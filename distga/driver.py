"""Run a job: the GA loop wired to the cache, an evaluator and the run log.

This layer is serial code around pure parts: it takes any evaluator with
``analyse(designs)`` (serial or MPI master) and never imports mpi4py. It also
restores a run from its log (``resume``) and stops cleanly between generations
when ``stop_requested()`` turns true (the CLI's signal handlers set it).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .cache import CachedEvaluation, FitnessCache
from .config import Job, job_from_text
from .ga import Encoding, Generation, evolve
from .hybrid import PHASES
from .hybrid_stage import HybridStage, refine_populations
from .lifecycle import RunLifecycle
from .outcome import (
    RunResult,
    progress_line,
    status_of,
    versions,
)
from .problems import Evaluation, make_problem
from .protocols import Evaluator
from .records import logged_evaluation, record_population, restore_population, restore_stage
from .runlog import (
    UNFINISHED,
    RunReader,
    WriterProcess,
    refuse_in_use,
    repair,
)

EXIT_INTERRUPTED = 75  # EX_TEMPFAIL: the run can be resumed


class Runner(RunLifecycle):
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
    # -- the life cycle's steps (``lifecycle.RunLifecycle``) ---------------------
    def _streams(self):
        return np.random.default_rng(self.job.seed)

    def _evaluator(self):
        return self.evaluator

    def _made(self) -> int:
        return self._gen.generation if self._gen is not None else 0

    def _open_log(self, writer: WriterProcess, resume: bool, rng, compile_seconds: float):
        """Restore the run from its log and reopen the log (``resume``), or make it; the
        last generation restored (None for a new run), or, where the run has nothing
        left to do, its result."""
        self._gen = None  # the last generation made, whatever ends the run
        self.best = None  # a resume restores it from the log
        if resume and not has_generations(self.out):  # killed before its first: start again
            resume, self.overwrite = False, True
        if not resume:
            self.prefill_cache()
            self._create_log(writer, compile_seconds)
            return None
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
            status = status_of(last.stop_reason)
            writer.set_status(status, last.stop_reason)
            writer.close()
            return self._result(status, last.stop_reason, last.generation, 0.0)
        self._gen = last
        return last

    def _generations(self, writer: WriterProcess, last, rng, compile_seconds: float):
        """The GA's generations into the log, then the hybrid's refinement; the run's
        status and its reason."""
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
            self._gen = gen
            seconds = time.perf_counter() - t0
            timing = self.evaluator.take_timing()
            overhead = seconds - self._analyse_seconds
            self._analyse_seconds = 0.0
            self._record(writer, gen, rng, seconds, timing, overhead)
            if not self.quiet:
                self.print(progress_line(gen, self.cached.last_new, self.cached.last_hits, seconds))
            if gen.stop_reason is None and self.stop_requested():
                return "interrupted", "signal"
            t0 = time.perf_counter()
        gen = self._gen
        if self.stage is not None:
            self._refine(writer, gen)
        return status_of(gen.stop_reason), gen.stop_reason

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
                        cache.add_generation(d["genomes"][i], logged_evaluation(d, i))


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


def resumed_attrs(n_ranks: int, library: str) -> dict:
    """The root attributes a resumed run sets: the ranks and the MPI it goes on with."""
    return {"n_ranks": n_ranks, "mpi_library": library}


def has_generations(path) -> bool:
    """Whether the run log at ``path`` holds a complete generation to resume from; a log
    that another run writes is refused (``LogInUse``) before it is read."""
    refuse_in_use(path)
    with RunReader(path) as reader:
        return reader.generations > 0
