"""The island model: several populations evolving in lockstep, with migration.

Every island's GA, its cache, the migrations and the run log live in one
process (rank 0), which keeps one writer and makes the run depend only on the
seed and the island count. The analyses of island ``i`` go through a *router*
(``submit(i, designs)`` for every island, then ``collect()``), which runs them
on island ``i``'s own group of ranks under MPI, or in this process serially.

Per generation::

    for every island: genomes_i <- breed(island_i) (or random, generation 1)
    for every island: submit its designs that the cache has not seen
    collect every island's analyses; assess each island
    if generation % migration_interval == 0: migrate (emigrants chosen after
        evolving, merged before the next breeding)
    record every island, commit; stop when one island (stop = "any") or every
        island (stop = "all") has met its stop rule, or at max_generations

Seeds: island i draws from ``SeedSequence(seed).spawn(count)[i]``; migrations
from a further stream of the same seed.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..cache import CachedEvaluation, FitnessCache
from ..config import Job
from ..driver import (
    has_generations,
    prefill,
    resumed_attrs,
)
from ..ga import Encoding, Generation, assess, breed
from ..hybrid import PHASES
from ..hybrid_stage import HybridStage, refine_populations
from ..lifecycle import RunLifecycle
from ..outcome import (
    RunResult,
    progress_line,
    rng_json,
    status_of,
    versions,
)
from ..problems import make_problem
from ..records import record_population, restore_population, restore_stage
from ..runlog import UNFINISHED, RunReader, WriterProcess, repair
from .migration import migrate, topology_edges
from .streams import island_streams, run_stop_reason


class IslandRunner(RunLifecycle):
    """Run a job with ``[islands] count >= 2`` through ``router``, writing ``out``."""

    def __init__(
        self,
        job: Job,
        router,
        out: str | Path,
        *,
        quiet: bool = False,
        overwrite: bool = False,
        stop_requested: Callable[[], bool] = lambda: False,
        print_fn: Callable[[str], None] = print,
        warm_logs: list[str] | None = None,
    ) -> None:
        self.job = job
        self.warm_logs = warm_logs or []
        self.isl = job.section("islands")
        self.k = self.isl["count"]
        self.problem = make_problem(job.problem_spec())
        self.config = job.ga_config()
        self.fitness_config = job.fitness_config()
        self.encoding = Encoding(
            self.problem.lower, self.problem.upper, self.config.bits_per_variable, self.config.gray
        )
        self.router = router
        self.out = Path(out)
        self.quiet, self.overwrite = quiet, overwrite
        self.stop_requested = stop_requested
        self.print = print_fn
        scope = job.section("cache")["scope"]
        p = self.problem
        if self.isl["cache"] == "shared":
            shared = FitnessCache(scope, p.n_constraints, p.n_peaks)
            self.caches = [shared] * self.k
        else:
            self.caches = [FitnessCache(scope, p.n_constraints, p.n_peaks) for _ in range(self.k)]
        self.cached = [CachedEvaluation(c, None) for c in self.caches]
        self.best = None
        self.stages: list[HybridStage] = []  # each island's refinement, after the GA
        if job.section("hybrid")["enabled"]:
            say = None if quiet else print_fn
            self.stages = [
                HybridStage(
                    job.hybrid_config(),
                    self.encoding,
                    self.cached[i],
                    scope,
                    functools.partial(self._analyse, i),
                    stop_requested,
                    say,
                    island=i,
                    ga_config=self.config,
                    fitness_config=self.fitness_config,
                )
                for i in range(self.k)
            ]
        self.refined = None
        self.refined_analyses = None  # the run's analyses once the refinement ran

    def _analyse(self, island: int, designs: np.ndarray):
        """Island ``island``'s analysis of ``designs`` on its group of ranks."""
        self.router.submit(island, designs)
        return self.router.collect()[island]

    def _evaluate_all(self, genomes: list[np.ndarray]) -> list:
        """Every island's evaluation of this generation.

        With per-island caches all islands are planned and submitted before any
        result is collected, so their analyses run at the same time on their
        groups. With the shared cache the islands go one after another, so a
        design that island i analysed is a hit for island i+1.
        """
        shared = self.isl["cache"] == "shared"
        plans, out = [], [None] * self.k
        for i, g in enumerate(genomes):
            plan, todo = self.cached[i].plan(g, self.encoding.decode(g))
            self.router.submit(i, todo)
            if shared:
                out[i] = self.cached[i].complete(plan, self.router.collect()[i])
            plans.append(plan)
        if not shared:
            results = self.router.collect()
            out = [c.complete(p, results[i]) for i, (c, p) in enumerate(zip(self.cached, plans))]
        return out

    def _create_log(self, writer: WriterProcess, compile_seconds: float) -> None:
        p = self.problem
        attrs = {
            "job": self.job.text(),
            "seed": self.job.seed,
            "n_ranks": self.router.n_ranks,
            "versions": json.dumps(versions()),
            "mpi_library": self.router.library,
            "problem": json.dumps(p.describe()),
            "names": json.dumps(list(p.names)),
            "compile_seconds": compile_seconds,
            "island_ranks": json.dumps(self.router.island_ranks),
        }
        writer.create(
            self.out,
            attrs,
            n_islands=self.k,
            population=self.config.population,
            genome_length=self.encoding.length,
            n_var=p.n_var,
            n_constraints=p.n_constraints,
            n_peaks=p.n_peaks,
            n_ranks=self.router.n_ranks,
            overwrite=self.overwrite,
            refinement_phases=PHASES if self.stages else (),
        )

    def _record(self, writer, i, gen: Generation, rng, seconds):
        self.best = record_population(writer, i, gen, self.cached[i], seconds, rng, self.best)
        if self.stages:
            self.stages[i].add_generation(gen.genomes, gen.evaluation)

    def _restore(self, reader, rngs, mig_rng) -> tuple[list[Generation], list]:
        """Islands, caches, streams, stop flags and best design after the last logged generation."""
        g = reader.generations
        gens = []
        for i in range(self.k):
            data = reader.resume_rows(i)
            gens.append(
                restore_population(
                    reader,
                    i,
                    self.cached[i],
                    self.encoding,
                    self.config,
                    self.fitness_config,
                    rngs[i],
                    data,
                )
            )
            if self.stages:
                restore_stage(self.stages[i], reader, data)
        mig_rng.bit_generator.state = reader.migration_rng_state(g)
        done = [tuple(d) if d else None for d in json.loads(reader.attrs["island_stops"])]
        self.best = {k: v for k, v in reader.best().items()}
        return gens, done

    def _stopping(self, done: list, g: int) -> bool:
        """Whether the run stops after generation ``g``."""
        met = any(done) if self.isl["stop"] == "any" else all(done)
        return met or g >= self.config.max_generations

    def _result(self, status: str, reason: str, g: int, seconds: float) -> RunResult:
        analyses = self.refined_analyses
        if analyses is None:  # no refinement ran
            analyses = sum(c.total_new for c in self.cached)
        return RunResult(
            status, reason, g, self.best or {}, analyses, seconds, self.out, self.problem.names
        )

    # -- the life cycle's steps (``lifecycle.RunLifecycle``) ---------------------
    def _streams(self):
        return island_streams(self.job.seed, self.k)

    def _evaluator(self):
        return self.router

    def _made(self) -> int:
        return self._g

    def _open_log(self, writer: WriterProcess, resume: bool, streams, compile_seconds):
        """Restore the islands from the log and reopen it (``resume``), or make it; the
        islands' last generations (None for a new run) and each island's generation of
        meeting its stop rule, or, where the run has nothing left to do, its result."""
        self._g = 0  # the last generation made, whatever ends the run
        done = [None] * self.k  # generation at which each island met its stop rule
        if resume and not has_generations(self.out):  # killed before its first: start again
            resume, self.overwrite = False, True
        if not resume:
            prefill(self.caches, self.job, self.warm_logs)
            self._create_log(writer, compile_seconds)
            return None, done
        with RunReader(self.out) as reader:
            status = reader.status
            gens, done = self._restore(reader, *streams)
            self._g = g = reader.generations
            stop_reason = reader.attrs.get("stop_reason", "")
        if status not in UNFINISHED:
            if not self.quiet:
                self.print(f"{self.out}: the run is already finished ({status}); nothing to do")
            return self._result(status, stop_reason, g, 0.0)
        repair(self.out)
        r = self.router
        attrs = {**resumed_attrs(r.n_ranks, r.library), "island_ranks": json.dumps(r.island_ranks)}
        writer.reopen(self.out, attrs, r.n_ranks)
        if self._stopping(done, g) and not self.stages:  # finished, not marked so
            reason = run_stop_reason(done, self.isl["stop"])
            writer.set_status(status_of(reason), reason)
            writer.close()
            return self._result(status_of(reason), reason, g, 0.0)
        return gens, done

    def _generations(self, writer, state, streams, compile_seconds: float):
        """Every island's generations into the log, then the hybrid's refinement; the
        run's status and its reason."""
        (gens, done), (rngs, mig_rng) = state, streams
        if not self.quiet:
            self.print(
                f"compile/load {compile_seconds:.2f} s; {self.k} islands on "
                f"{self.router.n_ranks} rank(s) {self.router.island_ranks}; "
                f"writing {self.out}"
            )
        stopping = gens is not None and self._stopping(done, self._g)
        for stage in self.stages:
            stage.attach(writer)
        while not stopping:
            self._g += 1
            gens, stopping = self._generation(writer, self._g, gens, done, rngs, mig_rng)
            if not stopping and self.stop_requested():
                return "interrupted", "signal"
        if self.stages:
            self._refine(writer, self._g)
        reason = run_stop_reason(done, self.isl["stop"])
        return status_of(reason), reason

    def _generation(self, writer, g: int, gens, done: list, rngs, mig_rng):
        """Generation ``g`` of every island: bred (or drawn, the first), analysed,
        assessed, migrated, recorded and committed; the islands, and whether the run
        stops after it."""
        t0 = time.perf_counter()
        if gens is not None and self.stages and self.stages[0].memetic:
            gens = [stage.improve(x) for stage, x in zip(self.stages, gens)]
        if gens is None:
            genomes = [self.encoding.random(r, self.config.population) for r in rngs]
        else:
            genomes = [breed(x.genomes, x.fitness, r, self.config) for x, r in zip(gens, rngs)]
        evs = self._evaluate_all(genomes)
        gens = [
            assess(g, gm, self.encoding, ev, self.config, self.fitness_config)
            for gm, ev in zip(genomes, evs)
        ]
        for i, x in enumerate(gens):
            if done[i] is None and x.stop_reason is not None:
                done[i] = (g, x.stop_reason)
        stopping = self._stopping(done, g)
        records = []
        if not stopping and g % self.isl["migration_interval"] == 0:
            isl = self.isl
            edges = topology_edges(isl["topology"], self.k, self.job.seed, g, isl["edges"])
            gens, records = migrate(
                gens,
                edges,
                isl["migrants"],
                isl["emigrants"],
                isl["replacement"],
                mig_rng,
                self.encoding,
                self.config,
                self.fitness_config,
            )
        if records:  # migrants are known designs: every island's table keeps them
            for c, x in zip(self.cached, gens):
                c.cache.add_generation(x.genomes, x.evaluation)
        seconds = time.perf_counter() - t0
        for i, x in enumerate(gens):
            self._record(writer, i, x, rngs[i], seconds)
        writer.append_migration_rng(g - 1, rng_json(mig_rng))
        writer.append_migrations([(g, s, t, obj, gm) for s, t, gm, obj in records])
        writer.append_timing(g - 1, self.router.take_timing(), 0.0)
        writer.set_attr("island_stops", json.dumps(done))
        writer.commit(g, last=stopping and not self.stages)
        if not self.quiet:
            b = max(range(self.k), key=lambda i: gens[i].fitness[gens[i].best_index])
            self.print(
                progress_line(
                    gens[b],
                    sum(c.last_new for c in self.cached),
                    sum(c.last_hits for c in self.cached),
                    seconds,
                )
                + f"  island {b}"
                + (f"  migrants {len(records)}" if records else "")
            )
        return gens, stopping

    def _refine(self, writer, g: int) -> None:
        """Each island's refinement in turn, after the GA's last generation ``g``."""
        self.best, self.refined, self.refined_analyses = refine_populations(
            self.stages,
            writer,
            sum(c.total_new for c in self.cached),
            self.best,
            self.encoding,
            self.fitness_config,
            g,
        )
