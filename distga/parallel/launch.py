"""Start-up under MPI: who validates, who runs the GA, who serves, and how a job ends.

Rank 0 validates the job and the output path and broadcasts the outcome, so a
bad input ends every rank with exit code 2 before any compute. Rank 0 then
runs the driver with a ``MasterWorkerEvaluator``; the other ranks ``serve``.
However rank 0's run ends (finished, interrupted, failed), it sends every
worker a stop carrying the exit code; an error it cannot report that way ends
the job with ``MPI_Abort``.
"""

from __future__ import annotations

import os
import signal
import sys
import time
import traceback

_LAUNCHER_VARS = (
    "PMI_RANK",
    "PMI_SIZE",
    "PMIX_RANK",
    "OMPI_COMM_WORLD_SIZE",
    "MPI_LOCALRANKID",
    "HYDRA_CONTROL_FD",
)


def launched_by_mpi() -> bool:
    """True when an MPI launcher (mpiexec, mpirun, srun with PMI) started this process."""
    forced = os.environ.get("DISTGA_MPI")
    if forced is not None:
        return forced == "1"
    if any(v in os.environ for v in _LAUNCHER_VARS):
        return True
    return int(os.environ.get("SLURM_NTASKS", "1")) > 1 and "SLURM_PROCID" in os.environ


def world():
    """``MPI.COMM_WORLD`` under an MPI launcher, else None (MPI is not initialised)."""
    if not launched_by_mpi():
        return None
    from mpi4py import MPI

    return MPI.COMM_WORLD


def _fault_hook():
    """Test hooks for fault cases, set by environment variables:

    ``DISTGA_TEST_FAULT=RANK:BATCH`` makes that worker raise before its first
    analysis in the master's BATCH-th batch or later (batch 0 is the first
    generation's), and rank 0 raise as its evaluator takes that batch (a failure of
    the master, outside any worker); ``DISTGA_TEST_KILL=RANK:BATCH`` makes it SIGKILL
    itself instead.
    Batches, unlike a worker's tasks, do not depend on the hand-out's timing.
    """
    from mpi4py import MPI

    rank = MPI.COMM_WORLD.Get_rank()
    hooks = []
    for var in ("DISTGA_TEST_FAULT", "DISTGA_TEST_KILL"):
        rank_s, _, task_s = os.environ.get(var, "").partition(":")
        if rank_s and int(rank_s) == rank:
            hooks.append((var, int(task_s or 0)))
    if not hooks:
        return None

    def fault(batch: int) -> None:
        for var, at in hooks:
            if batch >= at:
                if var == "DISTGA_TEST_KILL":
                    os.kill(os.getpid(), signal.SIGKILL)
                raise RuntimeError(f"injected test fault on rank {rank} in batch {batch}")

    return fault


def send_setup(comm, setup: dict) -> None:
    """Rank 0: broadcast the job's setup once every rank waits for it (``receive_setup``)."""
    comm.Ibarrier().Wait()
    comm.bcast(setup, root=0)


def receive_setup(comm) -> dict:
    """The other ranks: rank 0's setup, waited for with sleeps between tests. A blocking
    collective would spin a core for as long as rank 0 checks the job, which on a resume
    reads the log (seconds for a long one) and would have that core to itself."""
    barrier = comm.Ibarrier()
    pause = 1e-4
    while not barrier.Test():
        time.sleep(pause)
        pause = min(2 * pause, 0.01)
    return comm.bcast(None, root=0)


def build_problem(spec: dict):
    """``(problem, None)``, or ``(None, why)`` where this rank cannot build it (a user's
    class that this rank cannot import, or that fails here only)."""
    from ..problems import make_problem

    try:
        return make_problem(spec), None
    except ValueError as e:  # the problem's own one-line message
        return None, str(e)
    except Exception:
        return None, traceback.format_exc().strip().splitlines()[-1]


def _built_everywhere(comm, spec: dict):
    """Rank 0's problem if every rank could build it, else None: rank 0 reports each rank
    that could not, in one line, and every rank then ends with exit code 1 (no log is
    made, as nothing ran)."""
    problem, mine = build_problem(spec)
    errors = comm.gather(mine, root=0)
    bad = [(rank, e) for rank, e in enumerate(errors) if e is not None]
    comm.bcast(not bad, root=0)
    for rank, e in bad:
        print(f"distga: error: rank {rank}: {e}", file=sys.stderr, flush=True)
    return None if bad else problem


def main_mpi(comm, args, prepare_run, run_job, usage_error) -> int:
    """``distga run`` under MPI: rank 0 checks the job, tells the other ranks, and runs it;
    every other rank serves analyses (an island leader its island's group) until told
    to stop. The exit code of this rank."""
    if comm.Get_rank() != 0:
        return _other_rank(comm)
    try:
        job, out, resume = prepare_run(args)
        par = job.section("parallel")
        setup = {
            "ok": True,
            "spec": job.problem_spec(),
            "islands": job.section("islands")["count"],
            "parallel": (par["master_share"], par["chunking"], par["min_parallel_seconds"]),
        }
    except usage_error as e:
        print(f"distga: error: {e}", file=sys.stderr, flush=True)
        send_setup(comm, {"ok": False, "code": 2})
        return 2
    except Exception:
        traceback.print_exc()
        send_setup(comm, {"ok": False, "code": 1})
        return 1
    send_setup(comm, setup)
    problem = _built_everywhere(comm, job.problem_spec())
    if problem is None:
        return 1
    evaluator = None
    code = 1
    try:
        evaluator = _evaluator(comm, problem, setup, par)
        code = run_job(job, out, resume, args, evaluator)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            if evaluator is not None:
                evaluator.close(code)
        except Exception:
            comm.Abort(code or 1)
    return code


def _other_rank(comm) -> int:
    """A rank other than 0: rank 0's setup, then analyses until rank 0 stops it."""
    from .master_worker import serve

    for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT):
        signal.signal(s, lambda *_: None)  # rank 0 decides; it stops us
    from .._numba_start import start

    start()  # while rank 0 checks the job: it would wait for this after the setup
    setup = receive_setup(comm)
    if not setup["ok"]:
        return setup["code"]
    problem, error = build_problem(setup["spec"])
    comm.gather(error, root=0)
    if not comm.bcast(None, root=0):  # a rank could not build it: rank 0 says why
        return 1
    if setup["islands"] > 1:
        from .islands_mpi import lead_island, split_islands

        _, group, _ = split_islands(comm, setup["islands"])
        if group.Get_rank() == 0:
            return lead_island(problem, comm, group, *setup["parallel"])
        return serve(problem, group, fault=_fault_hook())
    return serve(problem, comm, fault=_fault_hook())


def _evaluator(comm, problem, setup: dict, par: dict):
    """Rank 0's evaluator: the island router over the islands' groups, or the
    master/worker evaluator over every rank (with the test hook's fault, if set)."""
    from .master_worker import MasterWorkerEvaluator

    if setup["islands"] > 1:
        from .islands_mpi import MPIRouter, split_islands

        _, group, ranks = split_islands(comm, setup["islands"])
        evaluator = MPIRouter(problem, comm, group, ranks, *setup["parallel"])
        evaluator.stall_seconds = evaluator.local.stall_seconds = par["stall_seconds"]
        evaluator.stall_factor = evaluator.local.stall_factor = par["stall_factor"]
        return evaluator
    evaluator = MasterWorkerEvaluator(
        problem, comm, *setup["parallel"][:2], min_parallel_seconds=setup["parallel"][2]
    )
    evaluator.stall_seconds = par["stall_seconds"]
    evaluator.stall_factor = par["stall_factor"]
    fault = _fault_hook()
    if fault is not None:  # the test hook on rank 0: the master's own failure
        analyse = evaluator.analyse

        def faulty(designs, analyse=analyse, ev=evaluator):
            fault(ev.batches)
            return analyse(designs)

        evaluator.analyse = faulty
    return evaluator
