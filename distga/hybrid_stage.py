"""The hybrid's refinement as a stage of a run: its batches through the cache and the
evaluator, each committed to the run log, replayed from the log on a resume.

The searches themselves (``distga.hybrid``) are pure functions of the evaluations; a
resumed run runs them again from the start and answers every batch already in the log
from the log (its designs must match bitwise), then goes on analysing.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from .cache import CachedEvaluation
from .evaluators.serial import Interrupted
from .ga import Encoding
from .hybrid import PHASES, EliteArchive, HybridConfig, HybridResult, better, refine
from .hybrid.memetic import MemeticSchedule, improve
from .hybrid.plan import nearest_levels
from .problems import Evaluation
from .stage_rows import BatchRows, DesignCache, evaluation_of, log_rows

FLUSH_SECONDS = 0.05


class HybridStage:
    """Refine a population's elites after its GA; ``run(writer)`` returns the result.

    Parameters
    ----------
    config : the job's ``[hybrid]`` settings
    encoding : the GA's grid
    cached : the GA's cached evaluation (grid designs go through its cache)
    scope : the cache scope (designs off the grid are remembered unless ``none``)
    analyse : the evaluator's ``analyse(designs) -> Evaluation``
    island : the population refined, in an island run (None: the only one)
    ga_config, fitness_config : the GA's, for memetic steps (``improve``)

    The batches are numbered by ``step``; an island run refines its islands one after
    another, each stage starting at the step where the one before it ended.
    """

    def __init__(
        self,
        config: HybridConfig,
        encoding: Encoding,
        cached: CachedEvaluation,
        scope: str,
        analyse: Callable[[np.ndarray], Evaluation],
        stop_requested: Callable[[], bool],
        say: Callable[[str], None] | None,
        island: int | None = None,
        ga_config=None,
        fitness_config=None,
    ) -> None:
        self.config = config
        self.encoding = encoding
        self.cached = cached
        self.designs = DesignCache(scope)
        self.analyse = analyse
        self.stop_requested = stop_requested
        self.say = say
        self._archive = EliteArchive(config.elites, config.min_distance)
        self._generations: list[tuple] = []  # the GA's, not yet in the archive
        self.island = island
        self.ga_config, self.fitness_config = ga_config, fitness_config  # memetic steps
        self.replay: dict[int, dict] = {}  # logged batches by step
        self.step = 0
        self.analysed = 0  # the refinement's analyses so far (replayed ones included)
        self.phase, self.phase_best, self.phase_counts = None, None, [0, 0, 0.0]
        self.seen = BatchRows()  # the grid designs' rows (the memetic step's, the best's)
        self.schedule = MemeticSchedule(config.memetic_every, config.memetic_stagnation)
        self.generation = 0  # the GA's generation the batches follow
        self.pending: list[tuple] = []  # batches not yet committed to the log
        self.flushed_at = time.monotonic()
        self.ran = False
        self.refined: dict | None = None  # the refined design's record, once it ran
        self.base = 0

    # -- the GA's part ------------------------------------------------------
    def add_generation(self, genomes: np.ndarray, evaluation) -> None:
        """Keep a generation for the archive: the generations go in together when it is
        next used (one decode for the whole GA instead of one a generation)."""
        self._generations.append((genomes, evaluation.objective, evaluation.constraints))

    @property
    def archive(self) -> EliteArchive:
        """The distinct elites' archive, with every generation added so far."""
        if self._generations:
            G, F, C = zip(*self._generations)
            self._generations = []
            L = self.encoding.levels(np.vstack(G))
            self._archive.add(L, np.concatenate(F), np.vstack(C))
        return self._archive

    @property
    def memetic(self) -> bool:
        """Whether memetic steps run during the GA."""
        return self.config.memetic_every > 0 or self.config.memetic_stagnation > 0

    def restore(self, rows: dict | None, data: dict | None = None) -> None:
        """A killed run's state after the logged generations ``data`` (the population's
        ``resume_rows``): the memetic steps before the last one done (their designs in
        the caches), every later batch to replay (``RunReader.refinement``)."""
        generations = 0 if data is None else len(data["objective"])
        if self.config.memetic_stagnation > 0:  # the only schedule with a state to restore
            for i in range(generations - 1):
                self.schedule.due(i + 1, data["objective"][i], data["constraints"][i])
        if rows is None:
            return
        mine = np.flatnonzero(rows["island"] == (self.island or 0))
        done = mine[
            (rows["phase"][mine] == PHASES.index("memetic"))
            & (rows["generation"][mine] < generations)
        ]
        if len(done):
            self._restore_done({k: v[done] for k, v in rows.items() if k != "phases"})
        mine = np.setdiff1d(mine, done)
        steps = rows["step"][mine]
        cuts = np.flatnonzero(np.diff(steps)) + 1
        for part in np.split(mine, cuts) if len(mine) else []:
            batch = {k: v[part] for k, v in rows.items() if k != "phases"}
            self.replay[int(batch["step"][0])] = batch

    def _restore_done(self, rows: dict) -> None:
        """Memetic steps the resumed run does not repeat: their analyses counted, their
        designs in the GA's cache as the run left them."""
        self.step = int(rows["step"].max()) + 1
        self.cached.total_new += int(rows["analysed"].sum())
        e = Evaluation(rows["objective"], rows["constraints"], rows["peaks"], rows["diverged"])
        self._remember(rows["designs"], e, True)
        L = nearest_levels(self.encoding, rows["designs"])
        self.archive.add(L, e.objective, e.constraints)
        if self.cached.cache.scope == "run":
            self.cached.cache.add_generation(self.encoding.genomes(L), e)

    # -- the memetic step -----------------------------------------------------
    def attach(self, writer) -> None:
        """The run log the memetic steps commit to."""
        self.writer = writer

    def improve(self, gen):
        """``gen`` after a memetic step, where one is due (``distga.hybrid.memetic``)."""
        e = gen.evaluation
        if not self.schedule.due(gen.generation, e.objective, e.constraints):
            return gen
        self.generation = gen.generation
        try:
            return improve(
                gen,
                self.encoding,
                self.config,
                self.ga_config,
                self.fitness_config,
                lambda L: self._evaluate(self.encoding.values(L), "memetic", L),
                self.rows_of,
            )
        finally:
            self.flush()

    # -- the refinement -----------------------------------------------------
    def run(self, writer, base_analyses: int, first_step: int = 0, generation: int = 0):
        """Refine, committing each batch to ``writer``; ``base_analyses``: the run's
        before this stage (the GA's, and earlier islands' refinements); ``generation``:
        the GA's last. Returns the ``HybridResult``."""
        self.base, self.ran = base_analyses, True
        self.step, self.generation = max(first_step, self.step), generation
        self.writer = writer
        self.flushed_at = time.monotonic()  # the first batch waits its period like the rest
        try:
            result = refine(self.archive.elites(), self.encoding, self.config, self._evaluate)
        finally:
            self.flush()
        if result.refined is not None:
            x, f, g = result.refined
            self.refined = {
                "design": x,
                "objective": f,
                "constraints": g,
                "feasible": bool(np.all(g <= 0)),
            }
        writer.set_analyses(self.total)
        return result

    @property
    def total(self) -> int:
        return self.base + self.analysed

    def _evaluate(self, designs: np.ndarray, phase: str, levels) -> Evaluation:
        step = self.step
        self.step += 1
        e = self._batch(step, designs, phase, levels)
        if phase == "memetic":  # its designs are the GA's too: candidates for the elites
            self.archive.add(levels, e.objective, e.constraints)
        return e

    def _batch(self, step: int, designs: np.ndarray, phase: str, levels) -> Evaluation:
        if step in self.replay:
            return self._replayed(step, designs, levels)
        dropped = "generation" if phase == "memetic" else "refinement batch"  # in flight
        if self.stop_requested():
            self.flush()
            raise Interrupted("stop requested", dropped)
        if self.pending and self.pending[-1][1] != phase:
            self.flush()  # a phase's rows: the next phase's batches cover the writer's work
        t0 = time.perf_counter()
        try:
            e, analysed = self._analysed(designs, levels)
        except Interrupted as x:  # a stop during the batch
            raise Interrupted(str(x), dropped) from None
        if phase != "memetic":  # the memetic step's analyses count with the GA's
            self.analysed += int(analysed.sum())
        self._remember(designs, e, levels is not None)
        self.pending.append((step, phase, self.generation, designs, e, analysed))
        if time.monotonic() - self.flushed_at > FLUSH_SECONDS:
            self.flush()
        if self.say is not None:  # the progress line's figures
            self._track(phase, e, analysed, time.perf_counter() - t0, len(designs) > 1)
        return e

    def _track(self, phase, e: Evaluation, analysed, seconds, line: bool) -> None:
        """Keep the phase's best and its counts; one progress line a grid sweep or a
        round of the continuous starts (a batch of more than one design)."""
        if phase != self.phase:
            self.phase, self.phase_best, self.phase_counts = phase, None, [0, 0, 0.0]
        if not len(e.objective):
            return
        b = int(np.lexsort((np.arange(len(e.objective)), e.objective, ~e.feasible))[0])
        mine = (float(e.objective[b]), bool(e.feasible[b]))
        pb = self.phase_best
        if pb is None or (mine[1], -mine[0]) > (pb[1], -pb[0]):
            self.phase_best = mine
        c = self.phase_counts
        c[0] += int(analysed.sum())
        c[1] += len(analysed) - int(analysed.sum())
        c[2] += seconds
        if line and self.say is not None:
            self.say(self._progress(phase))
            self.phase_counts = [0, 0, 0.0]

    def _analysed(self, designs, levels) -> tuple[Evaluation, np.ndarray]:
        """The batch's evaluation, and which rows were analysed now (not cache hits)."""
        if levels is not None:  # on the grid: through the GA's cache, by genome
            cached = self.cached
            plan, todo = cached.plan(self.encoding.genomes(levels), designs)
            e = cached.complete(plan, self.analyse(todo) if cached.sends(plan, todo) else None)
            analysed = np.zeros(len(designs), bool)
            analysed[slice(None) if plan[0] is None else plan[1]] = True
            return e, analysed
        todo, keys = self.designs.split(designs)
        analysed = np.zeros(len(designs), bool)
        analysed[todo] = True
        if not todo:
            return self.designs.evaluation(keys), analysed
        got = self.analyse(designs if len(todo) == len(designs) else designs[todo])
        got = evaluation_of(got)
        if self.designs.keep:
            self.designs.add([keys[i] for i in todo], got)
        if len(todo) == len(designs):
            return got, analysed
        return self.designs.evaluation(keys), analysed

    def _remember(self, designs, e: Evaluation, on_grid: bool) -> None:
        if on_grid:
            self.seen.add(designs, e)

    def peaks_of(self, design: np.ndarray) -> np.ndarray:
        return self.seen.rows([design]).peaks[0]

    def rows_of(self, designs: np.ndarray) -> Evaluation:
        """The evaluation of designs this stage asked for."""
        return self.seen.rows(designs)

    def flush(self) -> None:
        """Commit the queued rows to the run log."""
        if self.pending:
            rows = log_rows(self.pending, self.island or 0)
            self.pending = []
            self.writer.append_refinement(rows, self.total)
        self.flushed_at = time.monotonic()

    def _replayed(self, step: int, designs: np.ndarray, levels) -> Evaluation:
        r = self.replay[step]
        if r["designs"].shape != designs.shape or not np.array_equal(r["designs"], designs):
            raise ValueError(
                f"the run log's refinement step {step} holds other designs than this "
                "version asks for; it cannot be resumed by this version"
            )
        if PHASES[int(r["phase"][0])] == "memetic":  # counted as the live run did
            self.cached.total_new += int(r["analysed"].sum())
        else:
            self.analysed += int(r["analysed"].sum())
        e = Evaluation(r["objective"], r["constraints"], r["peaks"], r["diverged"])
        self._remember(designs, e, levels is not None)
        # the caches as the uninterrupted run left them: grid designs in the GA's, by
        # genome; the others by their bytes
        if levels is not None:
            self.cached.cache.add_generation(self.encoding.genomes(levels), e)
        elif self.designs.keep:
            self.designs.add([x.tobytes() for x in designs], e, first=True)
        return e

    def _progress(self, phase) -> str:
        f, feasible = self.phase_best
        new, hits, seconds = self.phase_counts
        where = "on the grid" if phase != "continuous" else "off the grid"
        island = "" if self.island is None else f"  island {self.island}"
        return (
            f"{phase:>10s} {self.step:4d}  best f {f:10.5g}  "
            f"feasible {'yes' if feasible else 'no '}"
            f"  new {new:5d}  hits {hits:5d}  {seconds:8.3f} s  ({where}){island}"
        )


def grid_best_record(result: HybridResult, encoding, fitness_config, island, generation, peaks):
    """The run log's ``best`` record of the refinement's best grid design."""
    from .ga.fitness import penalised_fitness

    L, x, f, g = result.grid
    feasible = bool(np.all(g <= 0))
    fit = penalised_fitness(np.array([f]), g[None], np.array([not np.isfinite(f)]), fitness_config)[
        0
    ]
    return {
        "design": x,
        "genome": encoding.genomes(L[None])[0],
        "objective": f,
        "fitness": float(fit),
        "constraints": g,
        "peaks": peaks,
        "generation": generation,
        "population": island,
        "feasible": feasible,
        "found_by": 1,  # the refinement's grid search (runlog layout: best/found_by)
    }


def beats_record(f: float, g: np.ndarray, record: dict | None) -> bool:
    """Whether a design of objective ``f`` and constraints ``g`` beats a design record
    (feasibility first, then the objective; a tie keeps the record)."""
    if record is None:
        return True
    return better(f, g, record["objective"], np.asarray(record["constraints"]))


def refine_populations(stages, writer, base_analyses, best, encoding, fitness_config, generation):
    """Run each population's stage in turn, its steps numbered on from the one before;
    the run's best grid record (``best`` or better), its best refined record (None
    where none) and its analyses after them. Both records go to ``writer``."""
    refined, step, total = None, 0, base_analyses
    for i, stage in enumerate(stages):
        result = stage.run(writer, total, step, generation)
        total, step = stage.total, stage.step
        if result.grid is not None and beats_record(result.grid[2], result.grid[3], best):
            peaks = stage.peaks_of(result.grid[1])
            best = grid_best_record(result, encoding, fitness_config, i, generation, peaks)
            writer.set_best(**best)
        mine = stage.refined
        if mine is not None and beats_record(mine["objective"], mine["constraints"], refined):
            refined = mine
    if refined is not None:
        writer.set_refined(**refined)
    return best, refined, total
