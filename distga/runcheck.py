"""What ``distga run`` and ``resume`` check before any compute: the run log named
(a file that can be made, replaced or resumed, with no live writer), the job (loaded,
or the stored one of a resume, compared with the one given), the logs of
``--warm-cache``. Bad input is a ``UsageError``: one line, exit code 2."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from .config import JobError, job_from_text, load_job
from .runlog import (
    STALE_SECONDS,
    UNFINISHED,
    RunLogError,
    RunReader,
    changed_at,
    lock_path,
    locked,
    writer_state,
)

WRITER_WAIT_SECONDS = 10.0  # how long a resume waits for a dying writer to close the log


class UsageError(Exception):
    """Bad input found before any compute: one line, exit code 2."""


def check_out(path: Path, resume: bool, overwrite: bool, label: str = "--out") -> None:
    try:
        _check_out_path(path, resume, overwrite, label)
    except OSError as e:  # a name too long for the file system, a folder we may not look in
        raise UsageError(f"{label} {path}: {e.strerror or e}") from None
    except RuntimeError as e:  # a link to itself (Path.resolve on Python 3.11)
        raise UsageError(f"{label} {path}: {e}") from None


def _check_out_path(path: Path, resume: bool, overwrite: bool, label: str) -> None:
    if path.is_dir():
        raise UsageError(f"{label} {path}: is a folder; give a file name")
    if path.is_symlink() and not path.exists():
        target = path.resolve()
        if not overwrite or resume:
            raise UsageError(f"{label} {path}: is a link to a missing file ({target})")
        if not target.parent.is_dir():  # --overwrite makes the file it points to
            raise UsageError(f"{label} {path}: links to {target}, in a missing folder")
    if path.exists() and not path.is_file():
        raise UsageError(f"{label} {path}: is not a regular file (a device, pipe or socket)")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{label} {path}: folder {parent} does not exist")
    parent = Path(os.path.realpath(path)).parent  # the log is made beside a link's target
    try:  # a log is made (or, on resume, repaired) beside it: root passes os.access
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".distga-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UsageError(
            f"{label} {path}: cannot write in folder {parent} ({e.strerror})"
        ) from None
    if resume:
        if not path.exists():
            raise UsageError(f"{label} {path}: no run log to resume")
    elif path.exists() and not overwrite:
        raise UsageError(
            f"--out {path}: file exists; use --resume to continue it or --overwrite to replace it"
        )
    if overwrite and not resume and path.exists() and not os.access(path, os.W_OK):
        raise UsageError(f"{label} {path}: is read-only, so it cannot be overwritten")


def resume_job(out: Path, job_path: str | None, overrides: list[str], seed: int | None):
    try:
        with RunReader(out) as r:
            stored = r.job
            # a damaged file: one line now, not a traceback after the warm-up; the rows
            # read are kept for the resume (read once)
            r.verify(keep=True)
            unfinished = r.status in UNFINISHED
    except RunLogError as e:
        raise UsageError(f"--resume: {e}") from None
    if unfinished and not os.access(out, os.W_OK):  # a finished one needs no writing
        raise UsageError(f"--resume {out}: is read-only, so it cannot be resumed")
    asking = job_path is not None or overrides or seed is not None
    try:
        job = job_from_text(stored, source=f"{out} (stored job)", stored=True)
        if asking:
            asked = (
                load_job(job_path, overrides, seed)
                if job_path
                else job_from_text(stored, overrides, seed, stored=True)
            )
    except JobError as e:  # one line and exit 2, on one rank or under mpiexec alike
        raise UsageError(str(e)) from None
    if asking:
        diff = [
            f"{s}.{k}: stored {job.values[s][k]!r}, given {asked.values[s][k]!r}"
            for s in job.values
            if isinstance(job.values[s], dict)
            for k in job.values[s]
            if job.values[s][k] != asked.values[s][k]
        ]
        diff += [
            f"{k}: stored {job.values[k]!r}, given {asked.values[k]!r}"
            for k in ("seed", "name")
            if job.values[k] != asked.values[k]
        ]
        if diff:
            raise UsageError(
                f"--resume {out}: the job differs from the stored one: " + "; ".join(diff)
            )
    return job


def prepare_run(args, ranks: int = 1) -> tuple:
    """Validate everything a run on ``ranks`` MPI ranks needs; returns (job, out, resume).
    Raises UsageError."""
    job, out, resume = _prepare(args)
    backend = job.section("parallel")["backend"]
    if ranks > 1 and backend != "auto":
        raise UsageError(
            f"parallel.backend = {backend!r} runs in one process, not on {ranks} MPI ranks; "
            'start it without mpiexec, or set parallel.backend = "auto"'
        )
    return job, out, resume


def _prepare(args) -> tuple:
    if args.command == "resume":
        out = Path(args.run)
        check_out(out, True, False, label="resume")
        wait_for_writer(out, label="resume")
        return resume_job(out, None, [], None), out, True
    out = Path(args.out)
    check_out(out, args.resume, args.overwrite)
    if args.overwrite and not args.resume and out.exists():
        wait_for_writer(out, "overwritten")
    if args.resume:
        if args.warm_cache:
            raise UsageError(
                "--warm-cache: only for a new run (a resumed run rebuilds its cache from its log)"
            )
        wait_for_writer(out)
        return resume_job(out, args.job, args.overrides, args.seed), out, True
    try:
        job = load_job(args.job, args.overrides, args.seed)
    except JobError as e:
        raise UsageError(str(e)) from None
    if Path(args.job).exists() and out.exists() and Path(args.job).samefile(out):
        raise UsageError(f"--out {out}: is the job file {args.job}")
    from .warmcache import check_warm_log

    for w in args.warm_cache:
        try:
            check_warm_log(job, w)
        except RunLogError as e:
            raise UsageError(f"--warm-cache: {e}") from None
        except ValueError as e:  # a JobError too
            raise UsageError(str(e)) from None
    from .problems import make_problem

    try:
        make_problem(job.problem_spec())
        job.ga_config()
    except ValueError as e:
        raise UsageError(str(e)) from None
    return job, out, False


def wait_for_writer(path: Path, doing: str = "resumed", label: str = "--out") -> None:
    """Wait for a writer process still closing ``path``; refuse one that keeps writing
    (a run in progress cannot be ``doing``: resumed, or overwritten).

    The writer's lock first: it is held while a writer lives, whatever a read of the
    log says (a live log can be misread for a moment; a misread must not let it go)."""
    deadline = time.monotonic() + WRITER_WAIT_SECONDS
    while locked(path):
        if time.monotonic() > deadline:
            raise UsageError(
                f"{label} {path}: its writer is still running (it holds the log's lock "
                f"{lock_path(path)}); a run in progress cannot be {doing}"
            )
        time.sleep(0.05)
    try:
        with RunReader(path) as r:
            identity = str(r.attrs.get("writer", ""))
            status = r.status
    except RunLogError:
        return  # not a run log (resume reports what is wrong with it; overwrite may go on)
    if status == "running" and writer_state(identity) == "elsewhere":
        _wait_for_remote_writer(path, identity, doing, label)
        return
    deadline = time.monotonic() + WRITER_WAIT_SECONDS
    while writer_state(identity) == "alive":
        if time.monotonic() > deadline:
            raise UsageError(
                f"{label} {path}: its writer (process {identity}) is still running; "
                f"a run in progress cannot be {doing}"
            )
        time.sleep(0.05)


def _wait_for_remote_writer(path: Path, identity: str, doing: str, label: str) -> None:
    """A log still marked running by a writer on another host, which cannot be looked up:
    a live writer changes it at least every ``HEARTBEAT_SECONDS``, so go on once it has
    not changed for ``STALE_SECONDS`` (that host died, or its run was killed), and refuse
    one that changes. Changes are watched, not compared with this host's clock (which
    may differ from the file server's), but for a log unchanged for over twice as long."""
    first = changed_at(path)
    if first is None or time.time() - first > 2 * STALE_SECONDS:
        return
    deadline = time.monotonic() + STALE_SECONDS
    while time.monotonic() < deadline:
        time.sleep(0.25)
        if changed_at(path) != first:
            raise UsageError(
                f"{label} {path}: its writer on {identity.rpartition(':')[0]} is still "
                f"changing it; a run in progress there cannot be {doing} (a killed one "
                f"can: its log stops changing, which is waited for {STALE_SECONDS:.0f} s)"
            )
