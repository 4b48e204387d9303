"""The life of a run, the same for one population and for an archipelago of islands:
its writer process, the warm-up, the log opened (made, or restored and reopened), the
generations, the status the log ends with whatever ends the run, and the summary.
Interrupts, failures and statuses are handled here, in one place."""

from __future__ import annotations

import time
from collections.abc import Callable

from .cache import warm_up as cache_warm_up
from .evaluators.serial import Interrupted
from .ga.engine import warm_up as ga_warm_up
from .outcome import RunResult, failure_reason, summary_lines
from .runlog import WriterProcess, writer_process


class RunLifecycle:
    """A run's life (``run``) around the steps a runner gives:

    - ``_streams()``: the run's random streams, from its seed;
    - ``_evaluator()``: what analyses its designs (warmed up first);
    - ``_open_log(writer, resume, streams, compile_seconds)``: the state to go on from,
      or a ``RunResult`` where the run has nothing left to do;
    - ``_generations(writer, state, streams, compile_seconds)``: the generations (and the
      hybrid's refinement) into the log; the status and its reason;
    - ``_made()``: the generations made so far; ``_result(status, reason, g, seconds)``.
    """

    def run(self, resume: bool = False) -> RunResult:
        return with_writer(lambda writer: self._run(writer, resume), self.stop_requested)

    def _run(self, writer: WriterProcess, resume: bool) -> RunResult:
        streams = self._streams()
        compile_seconds = warm_up(self, self._evaluator())
        state = self._open_log(writer, resume, streams, compile_seconds)
        if isinstance(state, RunResult):
            return state
        writer.watch(self.stop_requested, self.job.section("parallel")["stall_seconds"])
        status, reason = "failed", ""
        t_run = time.perf_counter()
        try:  # from here on, whatever goes wrong is the log's status
            status, reason = self._generations(writer, state, streams, compile_seconds)
        except Interrupted as e:
            status, reason = "interrupted", f"signal ({e.dropped} in flight dropped)"
        except KeyboardInterrupt:  # no stop flag installed: interrupted too, resumable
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
        result = self._result(status, reason, self._made(), time.perf_counter() - t_run)
        if not self.quiet:
            for line in summary_lines(
                self.problem.names,
                self.best or {},
                status,
                reason,
                result.generations,
                result.analyses,
                result.seconds,
                self.refined,
                bool(self.stages),
            ):
                self.print(line)
        return result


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
