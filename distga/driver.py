"""The one run engine: a job's GA over an archipelago of k >= 1 islands, wired to the
caches, an evaluator and the run log.

One population is an archipelago of one. Per generation::

    for every island: improve its last generation (a memetic step, where one is due)
    for every island: ask its GA for the genomes to evaluate (random, generation 1)
    submit every island's designs that its cache has not seen; collect; tell each island
    if islands and generation % migration_interval == 0: migrate
    record every island, commit; stop when one island (stop = "any") or every island
        (stop = "all") has met its stop rule, or at max_generations
    then, with [hybrid], refine each island's elites in turn

Seeds: one population draws from ``default_rng(seed)``; island i of an island run from
``SeedSequence(seed).spawn(count + 1)[i]``, its migrations from the last child.

This layer is serial code around pure parts (the GA, the migrations): the analyses go
through an island *router* (``submit(island, designs)``, ``collect()``); a plain
``Evaluator`` is routed in this process. It never imports mpi4py. The run's life (the
writer, the warm-up, statuses, interrupts) is ``lifecycle.RunLifecycle``'s.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .cache import CachedEvaluation, FitnessCache
from .config import Job
from .evaluators.router import LocalRouter
from .ga import Encoding, Population
from .hybrid import PHASES
from .hybrid_stage import HybridStage, refine_populations
from .islands import island_streams, migrate, run_stop_reason, topology_edges
from .lifecycle import RunLifecycle
from .outcome import RunResult, progress_line, rng_json, status_of, versions
from .problems import Evaluation, make_problem
from .protocols import Evaluator
from .records import (
    has_generations,
    record_population,
    restore_population,
    restore_stage,
    resumed_attrs,
)
from .runlog import UNFINISHED, RunReader, WriterProcess, repair
from .warmcache import prefill

EXIT_INTERRUPTED = 75  # EX_TEMPFAIL: the run can be resumed


class Runner(RunLifecycle):
    """A job's run, writing to ``out``: one population, or ``[islands] count`` of them.

    Parameters
    ----------
    job : validated job
    evaluator : the evaluation backend (``distga.protocols.Evaluator``), or an island
        router (``submit``/``collect``, as ``parallel.MPIRouter``)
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
        self.isl = job.section("islands")
        self.k = self.isl["count"]
        self.islands = self.k > 1  # the island layout: migrations, island attributes
        self.problem = p = make_problem(job.problem_spec())
        self.config = job.ga_config()
        self.fitness_config = job.fitness_config()
        self.encoding = Encoding(p.lower, p.upper, self.config.bits_per_variable, self.config.gray)
        routed = hasattr(evaluator, "submit")
        self.router = evaluator if routed else LocalRouter(evaluator, self.k)
        self.out = Path(out)
        self.quiet, self.overwrite = quiet, overwrite
        self.stop_requested = stop_requested
        self.print = print_fn
        self.warm_logs = warm_logs or []
        scope = job.section("cache")["scope"]
        if self.isl["cache"] == "shared":
            self.caches = [FitnessCache(scope, p.n_constraints, p.n_peaks)] * self.k
        else:
            self.caches = [FitnessCache(scope, p.n_constraints, p.n_peaks) for _ in range(self.k)]
        analyse = [functools.partial(self._analyse, i) for i in range(self.k)]
        self.cached = [CachedEvaluation(c, a) for c, a in zip(self.caches, analyse)]
        self.stages: list[HybridStage] = []  # each island's refinement, after the GA
        if job.section("hybrid")["enabled"]:
            self.stages = [self._stage(i, analyse[i], scope) for i in range(self.k)]
        self.best = self.refined = None
        self._analyse_seconds = 0.0  # in the router since the last generation's record

    def _stage(self, i: int, analyse, scope: str) -> HybridStage:
        return HybridStage(
            self.job.hybrid_config(),
            self.encoding,
            self.cached[i],
            scope,
            analyse,
            self.stop_requested,
            None if self.quiet else self.print,
            island=i if self.islands else None,
            ga_config=self.config,
            fitness_config=self.fitness_config,
        )

    # -- the analyses ----------------------------------------------------------
    def _analyse(self, island: int, designs: np.ndarray) -> Evaluation:
        """Island ``island``'s analysis of ``designs`` (its group of ranks, under MPI)."""
        return self._routed({island: designs}, True)[island]

    def _routed(self, sends: dict[int, np.ndarray], collect: bool) -> dict:
        """Submit each island's designs in ``sends``, then collect where asked."""
        t0 = time.perf_counter()
        try:
            for island, designs in sends.items():
                self.router.submit(island, designs)
            return self.router.collect() if collect else {}
        finally:
            self._analyse_seconds += time.perf_counter() - t0

    def _evaluate_all(self, asked: list[tuple[np.ndarray, np.ndarray]]) -> list:
        """Every island's evaluation of its asked genomes and designs.

        With per-island caches all islands are planned and submitted before any result
        is collected, so their analyses run at the same time on their groups. With the
        shared cache the islands go one after another, so a design that island i
        analysed is a hit for island i+1. Designs all known are not sent.
        """
        shared = self.isl["cache"] == "shared"
        plans, out = [], [None] * self.k
        for i, (genomes, designs) in enumerate(asked):
            cached = self.cached[i]
            plan, todo = cached.plan(genomes, designs)
            send = {i: todo} if cached.sends(plan, todo) else {}
            plans.append(plan)
            if shared:  # complete before the next island plans: its hits include these
                out[i] = cached.complete(plan, self._routed(send, True).get(i))
            else:
                self._routed(send, collect=False)
        if not shared:
            results = self._routed({}, collect=True)
            out = [self.cached[i].complete(p, results.get(i)) for i, p in enumerate(plans)]
        return out

    # -- the log -------------------------------------------------------------------
    def _create_log(self, writer: WriterProcess, compile_seconds: float) -> None:
        p, r = self.problem, self.router
        attrs = {
            "job": self.job.text(),
            "seed": self.job.seed,
            "n_ranks": r.n_ranks,
            "versions": json.dumps(versions()),
            "mpi_library": r.library,
            "problem": json.dumps(p.describe()),
            "names": json.dumps(list(p.names)),
            "compile_seconds": compile_seconds,
        }
        if self.islands:
            attrs["island_ranks"] = json.dumps(r.island_ranks)
        writer.create(
            self.out,
            attrs,
            n_islands=self.k,
            population=self.config.population,
            genome_length=self.encoding.length,
            n_var=p.n_var,
            n_constraints=p.n_constraints,
            n_peaks=p.n_peaks,
            n_ranks=r.n_ranks,
            overwrite=self.overwrite,
            refinement_phases=PHASES if self.stages else (),
        )

    def _restore(self, reader: RunReader, streams) -> tuple[list, list]:
        """Every island's last logged generation (caches, streams and hybrid archives
        restored with it) and each island's (generation, reason) of meeting its stop rule."""
        (rngs, mig_rng), g = streams, reader.generations
        lasts = []
        for i in range(self.k):
            data = reader.resume_rows(i)
            args = (self.cached[i], self.encoding, self.config, self.fitness_config, rngs[i])
            lasts.append(restore_population(reader, i, *args, data))
            if self.stages:
                restore_stage(self.stages[i], reader, data)
        if self.islands:
            mig_rng.bit_generator.state = reader.migration_rng_state(g)
            done = [tuple(d) if d else None for d in json.loads(reader.attrs["island_stops"])]
        else:
            done = [(g, lasts[0].stop_reason) if lasts[0].stop_reason else None]
        best = reader.best().items()
        self.best = {k: (np.asarray(v) if isinstance(v, np.ndarray) else v) for k, v in best}
        return lasts, done

    def _record(self, writer, g: int, pops, done, migrants, seconds, streams, last) -> None:
        """Send generation ``g`` of every island to the log's writer, and commit it (the
        run's final commit goes with the status and the close after it)."""
        rngs, mig_rng = streams
        for i, pop in enumerate(pops):
            gen, row = pop.last, (self.cached[i], seconds, rngs[i])
            self.best = record_population(writer, i, gen, *row, self.best)
            if self.stages:
                self.stages[i].add_generation(gen.genomes, gen.evaluation)
        if self.islands:
            writer.append_migration_rng(g - 1, rng_json(mig_rng))
            writer.append_migrations([(g, s, t, obj, gm) for s, t, gm, obj in migrants])
            writer.set_attr("island_stops", json.dumps(done))
        overhead, self._analyse_seconds = seconds - self._analyse_seconds, 0.0
        writer.append_timing(g - 1, self.router.take_timing(), overhead)
        writer.commit(g, last=last)

    # -- the life cycle's steps (``lifecycle.RunLifecycle``) ---------------------
    def _streams(self):
        if self.islands:
            return island_streams(self.job.seed, self.k)
        return [np.random.default_rng(self.job.seed)], None

    def _evaluator(self):
        return self.router

    def _made(self) -> int:
        return self._g

    def _open_log(self, writer: WriterProcess, resume: bool, streams, compile_seconds):
        """Restore the islands from the log and reopen it (``resume``), or make it; the
        islands' populations and each one's generation of meeting its stop rule, or,
        where the run has nothing left to do, its result."""
        self._g, self.best = 0, None  # the last generation made; the best design so far
        lasts, done = [None] * self.k, [None] * self.k
        if resume and not has_generations(self.out):  # killed before its first: start again
            resume, self.overwrite = False, True
        if not resume:
            prefill(self.caches, self.job, self.warm_logs)
            self._create_log(writer, compile_seconds)
        else:
            with RunReader(self.out) as reader:
                status, reason = reader.status, reader.attrs.get("stop_reason", "")
                lasts, done = self._restore(reader, streams)
                self._g = g = reader.generations
            if status not in UNFINISHED:
                if not self.quiet:
                    self.print(f"{self.out}: the run is already finished ({status}); nothing to do")
                return self._result(status, reason, g, 0.0)
            repair(self.out)
            r = self.router
            attrs = resumed_attrs(r.n_ranks, r.library)
            if self.islands:
                attrs["island_ranks"] = json.dumps(r.island_ranks)
            writer.reopen(self.out, attrs, r.n_ranks)
            if self._stopping(done, g) and not self.stages:  # finished, not marked so
                reason = run_stop_reason(done, self.isl["stop"])
                writer.set_status(status_of(reason), reason)
                writer.close()
                return self._result(status_of(reason), reason, g, 0.0)
        rngs = streams[0]
        args = (self.config, self.encoding)
        return [Population(*args, r, self.fitness_config, x) for r, x in zip(rngs, lasts)], done

    def _generations(self, writer, state, streams, compile_seconds: float):
        """Every island's generations into the log, then the hybrid's refinement; the
        run's status and its reason."""
        pops, done = state
        if not self.quiet:
            self.print(self._start_line(compile_seconds))
        self.router.take_timing()  # the warm-up's is not a generation's
        stopping = self._g > 0 and self._stopping(done, self._g)
        for stage in self.stages:
            stage.attach(writer)
        while not stopping:
            stopping = self._generation(writer, self._g + 1, pops, done, streams)
            self._g += 1
            if not stopping and self.stop_requested():
                return "interrupted", "signal"
        if self.stages:
            writer.end_generations()
            self.best, self.refined, _ = refine_populations(
                self.stages,
                writer,
                sum(c.total_new for c in self.cached),
                self.best,
                self.encoding,
                self.fitness_config,
                self._g,
            )
        reason = run_stop_reason(done, self.isl["stop"])
        return status_of(reason), reason

    def _generation(self, writer, g: int, pops: list[Population], done: list, streams) -> bool:
        """Generation ``g`` of every island: improved, asked, analysed, told, migrated,
        recorded and committed; whether the run stops after it."""
        t0 = time.perf_counter()
        if g > 1 and self.stages and self.stages[0].memetic:
            for pop, stage in zip(pops, self.stages):
                pop.last = stage.improve(pop.last)
        evaluations = self._evaluate_all([pop.ask() for pop in pops])
        for i, (pop, ev) in enumerate(zip(pops, evaluations)):
            if pop.tell(ev).stop_reason is not None and done[i] is None:
                done[i] = (g, pop.last.stop_reason)
        stopping = self._stopping(done, g)
        migrants = []
        if self.islands and not stopping and g % self.isl["migration_interval"] == 0:
            migrants = self._migrate(pops, g, streams[1])
        seconds = time.perf_counter() - t0
        last = stopping and not self.stages
        self._record(writer, g, pops, done, migrants, seconds, streams, last)
        if not self.quiet:
            self.print(self._progress(pops, migrants, seconds))
        return stopping

    def _migrate(self, pops: list[Population], g: int, mig_rng) -> list:
        """Generation ``g``'s migrations between the islands; their records."""
        isl = self.isl
        edges = topology_edges(isl["topology"], self.k, self.job.seed, g, isl["edges"])
        gens, records = migrate(
            [pop.last for pop in pops],
            edges,
            isl["migrants"],
            isl["emigrants"],
            isl["replacement"],
            mig_rng,
            self.encoding,
            self.config,
            self.fitness_config,
        )
        for pop, gen, cached in zip(pops, gens, self.cached):
            pop.last = gen
            if records:  # migrants are known designs: every island's table keeps them
                cached.cache.add_generation(gen.genomes, gen.evaluation)
        return records

    def _stopping(self, done: list, g: int) -> bool:
        """Whether the run stops after generation ``g``."""
        met = any(done) if self.isl["stop"] == "any" else all(done)
        return met or g >= self.config.max_generations

    def _start_line(self, compile_seconds: float) -> str:
        r, loaded = self.router, f"compile/load {compile_seconds:.2f} s"
        if not self.islands:
            return f"{loaded} on {r.n_ranks} rank(s); writing {self.out}"
        where = f"{self.k} islands on {r.n_ranks} rank(s) {r.island_ranks}"
        return f"{loaded}; {where}; writing {self.out}"

    def _progress(self, pops: list[Population], migrants: list, seconds: float) -> str:
        b = max(range(self.k), key=lambda i: pops[i].last.fitness[pops[i].last.best_index])
        new, hits = sum(c.last_new for c in self.cached), sum(c.last_hits for c in self.cached)
        line = progress_line(pops[b].last, new, hits, seconds)
        if not self.islands:
            return line
        return line + f"  island {b}" + (f"  migrants {len(migrants)}" if migrants else "")

    def _result(self, status: str, reason: str, g: int, seconds: float) -> RunResult:
        ran = [s for s in self.stages if s.ran]  # the last to run counts the run's analyses
        analyses = ran[-1].total if ran else sum(c.total_new for c in self.cached)
        return RunResult(
            status, reason, g, self.best or {}, analyses, seconds, self.out, self.problem.names
        )
