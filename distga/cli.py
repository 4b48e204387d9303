"""The ``distga`` command: ``run``, ``resume``, ``info``, ``compile``, ``bench``.

``mpiexec -n N distga run JOB.toml --out RUN.h5`` runs the GA on rank 0 and
analyses on every rank; without mpiexec it runs in one process. Input errors
are reported in one line (``distga: error: ...``) with exit code 2 before any
compute; an interrupted run exits with 75 (resumable); a failure with 1.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
import traceback
from pathlib import Path

from .config import TOP_LEVEL, JobError
from .driver import EXIT_INTERRUPTED, Runner
from .evaluators.serial import Stalled
from .outcome import summary_lines
from .runcheck import UsageError, prepare_run
from .runlog import (
    DAMAGED,
    DiskFull,
    LogInUse,
    RunLogError,
    RunReader,
    WriterDied,
    WriterStalled,
    read_retrying,
    writer_state,
)
from .stopflag import StopFlag, launcher_rank

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as ``UsageError`` (one line, exit code 2)."""

    def error(self, message: str):
        raise UsageError(f"{message} (see {self.prog} --help)")


def _seed(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an integer; allowed: {TOP_LEVEL['seed'].allowed}"
        ) from None


def _batch(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 1 << 20:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed: an integer in 1..{1 << 20}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 < value <= 3600:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed: seconds in (0, 3600]")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="distga", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    _run_parser(sub.add_parser("run", help="run a job file"))
    rs = sub.add_parser("resume", help="continue a run from its log")
    rs.add_argument("run", help="run log (HDF5)")
    rs.add_argument("--quiet", action="store_true", help="print nothing (as for run)")
    i = sub.add_parser("info", help="summarise a run log (finished, running or killed)")
    i.add_argument("run", nargs="+", help="run log(s)")
    c = sub.add_parser(
        "compile",
        help="fill numba's cache ahead (once after an install, or once a node), so that "
        "the first run loads the kernels instead of compiling them",
    )
    c.add_argument(
        "jobs",
        nargs="*",
        metavar="JOB.toml",
        help="job files to compile for (default: the paper's job, tournament selection "
        "and the analytic problem, which cover the jobs shipped)",
    )
    b = sub.add_parser("bench", help="kernel benchmark: analyses per second per core")
    b.add_argument(
        "--batches",
        type=_batch,
        nargs="+",
        default=[1, 64, 1024],
        metavar="N",
        help="batch sizes (designs a kernel call) to time (default: 1 64 1024)",
    )
    b.add_argument(
        "--seconds", type=_seconds, default=1.0, help="minimum seconds per figure (default 1)"
    )
    return p


def _run_parser(r: argparse.ArgumentParser) -> None:
    """The arguments of ``distga run``."""
    r.add_argument("job", help="job file (TOML)")
    r.add_argument("--out", required=True, help="run log to write (HDF5)")
    r.add_argument("--seed", type=_seed, default=None, help="override the job's seed")
    r.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        dest="overrides",
        help="override a job value (repeatable)",
    )
    r.add_argument(
        "--quiet",
        action="store_true",
        help="print nothing: no header, per-generation lines or summary (errors still go "
        "to standard error; `distga info` gives the summary)",
    )
    g = r.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the run in --out")
    g.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    r.add_argument(
        "--warm-cache",
        nargs="+",
        default=[],
        metavar="RUN.h5",
        help="start with the analyses of earlier runs of the same problem",
    )


def cmd_info(args) -> int:
    code = 0
    for path in args.run:
        try:
            lines = read_retrying(path, functools.partial(_info_lines, path))
        except RunLogError as e:
            print(f"distga: error: {e}", file=sys.stderr)
            code = EXIT_USAGE
            continue
        except DAMAGED as e:
            kind = type(e).__name__
            print(f"distga: error: {path}: a damaged run log ({kind}: {e})", file=sys.stderr)
            code = EXIT_USAGE
            continue
        try:  # an error here is the output's, not the file's
            for line in lines:
                print_line(line)
            sys.stdout.flush()
        except BrokenPipeError:  # piped into `head`: ends quietly (main)
            raise
        except OSError as e:  # a full device
            print(f"distga: error: cannot write the output ({e.strerror or e})", file=sys.stderr)
            return 1
    return code


def _info_lines(path) -> list[str]:
    """``distga info``'s lines for the run log at ``path``."""
    import json

    with RunReader(path) as r:
        r.check_sums()  # a corrupted generation: one line naming it, exit 2
        names = json.loads(r.attrs["names"])
        analyses = r.analyses
        wall = float(r.dataset(0, "wall_time").sum())
        status = r.status
        if status == "running":
            state = writer_state(str(r.attrs.get("writer", "")))
            if state == "gone":
                status = "running (no writer: killed? resume it)"
            elif state == "elsewhere":
                status = f"running (written on {r.attrs['writer'].rpartition(':')[0]})"
        head = (
            f"{path}: seed {r.attrs['seed']}, {r.attrs['n_ranks']} rank(s), "
            f"{r.n_islands} population(s), MPI {r.attrs.get('mpi_library', '?')}"
        )
        return [
            head,
            *summary_lines(
                names,
                r.best(),
                status,
                r.attrs.get("stop_reason", ""),
                r.generations,
                analyses,
                wall,
                r.refined(),
                r.refines,
                " in its generations",
            ),
        ]


def _silence_stdout() -> None:
    """Send what is still printed to the null device (standard output was closed)."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def print_line(line: str, flush: bool = False) -> None:
    """Print ``line`` to standard output; what its encoding cannot take (a file name whose
    bytes are not UTF-8, under a locale whose output is strict UTF-8) is escaped."""
    try:
        print(line, flush=flush)
    except UnicodeEncodeError:  # raised before anything is written
        encoding = sys.stdout.encoding or "utf-8"
        print(line.encode(encoding, "backslashreplace").decode(encoding), flush=flush)


def say(line: str) -> None:
    """Print a progress or summary line. Output piped into `head` and closed ends the
    printing, not the run: the run goes on quietly to its end and its log."""
    try:
        print_line(line, flush=True)
    except OSError:  # a closed pipe, a full device (/dev/full): the output only
        _silence_stdout()


def main(argv: list[str] | None = None, stop: StopFlag | None = None) -> int:
    """The ``distga`` command. ``stop``: a flag whose handlers are installed already
    (``distga.entry``), for ``run`` and ``resume``."""
    try:
        return _main(argv, stop)
    except BrokenPipeError:  # output piped into `head` and the like
        _silence_stdout()
        return 0


def _main(argv: list[str] | None = None, stop: StopFlag | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as e:
        # under mpiexec every rank parses: rank 0 says so and exits 2; the others exit 0
        # (before MPI starts), as Open MPI's launcher kills the rest of a job, rank 0's
        # message unwritten, when a rank ends with an error first
        if launcher_rank() != 0:
            return 0
        print(f"distga: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.command in ("info", "bench") and launcher_rank() != 0:
        return 0  # under mpiexec, one copy is enough
    if args.command == "info":
        return cmd_info(args)
    if args.command == "compile":  # every process: one a node fills a node-local cache
        from .precompile import run_compile

        try:
            return run_compile(args.jobs, say=say)
        except JobError as e:
            print(f"distga: error: {e}", file=sys.stderr)
            return EXIT_USAGE
    if args.command == "bench":
        from .bench import run_bench

        return run_bench(args.batches, args.seconds)
    # from here on (from the process start, through ``distga.entry``) a signal stops the
    # run cleanly, even one that comes while the job is checked and the kernels load:
    # the run then stops at its first chance
    previous = None
    if stop is None:
        stop = StopFlag()
        previous = stop.install()
    try:
        return _run_command(args, stop)
    finally:
        if previous is not None:
            StopFlag.restore(previous)


def _run_command(args, stop: StopFlag) -> int:
    """``run`` or ``resume``: on one process, or as this rank of an MPI job."""
    from . import parallel

    comm = parallel.world()
    if comm is not None:
        stop.install()  # again: starting MPI may have set handlers of its own
    if comm is not None and comm.Get_size() > 1:
        if comm.Get_rank() != 0:  # a writer started where the launcher did not say the rank
            from .runlog import discard_ahead

            discard_ahead()
        return parallel.main_mpi(
            comm,
            args,
            functools.partial(prepare_run, ranks=comm.Get_size()),
            functools.partial(run_job, stop=stop),
            UsageError,
        )
    try:
        job, out, resume = prepare_run(args)
    except (UsageError, JobError) as e:
        print(f"distga: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    from .evaluators import make_evaluator
    from .problems import make_problem

    evaluator = make_evaluator(make_problem(job.problem_spec()), job.section("parallel"))
    code = 1
    try:
        code = run_job(job, out, resume, args, evaluator, stop)
    finally:
        evaluator.close(code)  # a thread pool's threads end with the run
    return code


def run_job(job, out: Path, resume: bool, args, evaluator, stop: StopFlag) -> int:
    """Run on this process (rank 0); returns the exit code. ``stop``: the signal flag,
    its handlers installed."""
    evaluator.stop_requested = stop
    common = dict(
        quiet=args.quiet,
        overwrite=getattr(args, "overwrite", False),
        stop_requested=stop,
        print_fn=say,
        warm_logs=getattr(args, "warm_cache", []),
    )
    try:
        result = Runner(job, evaluator, out, **common).run(resume=resume)
    except KeyboardInterrupt:
        print("distga: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except LogInUse as e:  # another run took the log first (made, writes or repairs it)
        print(f"distga: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    # one line: what happened, what is kept
    except (Stalled, WriterDied, WriterStalled, DiskFull) as e:
        print(f"distga: error: {e}", file=sys.stderr)
        return EXIT_INTERRUPTED if getattr(e, "stopping", False) else 1
    except Exception:
        traceback.print_exc()
        return 1
    return EXIT_INTERRUPTED if result.status == "interrupted" else 0
