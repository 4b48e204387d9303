"""jobs/slurm/paper-run.sbatch on a real Slurm: signalled before its time limit, exit 75,
requeued, resumed, and the resumed history bitwise the uninterrupted run's.

Needs a cluster with a partition named ``distga-ci`` (``.ci/slurm-up DIR`` starts a
one-node one here and CI runs it; export ``SLURM_CONF=DIR/slurm.conf``), so that the test
never submits to a site's real cluster. Skipped, with the reason, where there is none.
The script is submitted as a user would: its documented variables (JOB, SEED, OUT, SETS,
DISTGA_VENV, NUMBA_CACHE_DIR) and sbatch's own options for the tasks, the time and the
output file; the script itself is not edited.
"""

import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from mpi_util import REPO, wait_for_writer

from distga.cli import main
from distga.runlog import RunReader

PARTITION = "distga-ci"
# 3 minutes with the script's --signal=USR1@120: SIGUSR1 after 60-90 s (slurmctld looks
# every 30 s). The run is far longer than that (every design analysed 100 times, no
# cache, no convergence), so the signal finds it running on any machine; once the
# requeued attempt has resumed and gone on, the test cancels the job.
TIME_LIMIT = "3"
SETS = "cache.scope=none ga.stop_share=1.0"
COST = "problem.repeat=100 ga.max_generations=1000000"  # the same history as repeat 1
SEED = "3"
MORE = 5  # generations the resumed attempt must add before the job is cancelled
pytestmark = [pytest.mark.slurm, pytest.mark.slow, pytest.mark.timeout(1800)]


def _cluster_or_skip() -> None:
    if shutil.which("sbatch") is None:
        pytest.skip("sbatch is missing: no Slurm here (CI starts one with .ci/slurm-up)")
    r = subprocess.run(
        ["sinfo", "-h", "-p", PARTITION, "-o", "%T"], capture_output=True, text=True, timeout=60
    )
    if r.returncode != 0 or not r.stdout.strip():
        pytest.skip(
            f"no Slurm partition {PARTITION} (start a one-node cluster with "
            ".ci/slurm-up DIR and export SLURM_CONF=DIR/slurm.conf)"
        )


def _job(job_id: str) -> dict[str, str]:
    r = subprocess.run(
        ["scontrol", "show", "job", "-o", job_id], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    return dict(re.findall(r"(\w+)=(\S*)", r.stdout))


def _generations(out) -> tuple[str, int] | None:
    """The status and committed generations of the run log ``out``, read while it is
    written (None where it is not there yet, or a read is refused for a moment)."""
    try:
        with RunReader(out) as r:
            return r.status, r.generations
    except Exception:
        return None


def _until(what, timeout: float, job_id: str, out_file):
    """Poll ``what()`` every second until it is true; fail with the job's output."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = what()
        if value:
            return value
        time.sleep(1)
    subprocess.run(["scancel", job_id], timeout=60)
    text = out_file.read_text() if out_file.exists() else ""
    raise AssertionError(f"job {job_id}: timed out waiting for {what.__doc__}\n{text}")


def test_paper_run_sbatch_is_signalled_requeued_and_resumed_bitwise(tmp_path):
    _cluster_or_skip()
    out = tmp_path / "paper.h5"
    env = dict(
        os.environ,
        JOB="jobs/paper-active.toml",
        SEED=SEED,
        OUT=str(out),
        SETS=f"{SETS} {COST}",
        DISTGA_VENV=sys.prefix,
        NUMBA_CACHE_DIR=str(tmp_path / "numba"),  # node-local, as jobs/common.sh sets it
    )
    # the documented first step on a node: fill the cache, so no attempt compiles
    srun = ["srun", "-p", PARTITION, "-n", "1", "-t", "20"]
    compiled = subprocess.run(
        [*srun, os.path.join(sys.prefix, "bin", "distga"), "compile"],
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert compiled.returncode == 0, compiled.stdout + compiled.stderr
    log = tmp_path / "slurm-%j.out"
    submitted = subprocess.run(
        ["sbatch", "--parsable", "-p", PARTITION, "--ntasks=2", f"--time={TIME_LIMIT}"]
        + [f"--output={log}", "jobs/slurm/paper-run.sbatch"],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert submitted.returncode == 0, submitted.stderr
    job_id = submitted.stdout.strip().split(";")[0]
    out_file = tmp_path / f"slurm-{job_id}.out"

    def requeued():
        """the first attempt's checkpoint and the requeue"""
        text = out_file.read_text() if out_file.exists() else ""
        done = re.search(r"^status interrupted \(signal.*\), (\d+) generations", text, re.M)
        return done and int(_job(job_id).get("Restarts", "0")) >= 1 and int(done[1])

    checkpoint = _until(requeued, 900, job_id, out_file)
    # Slurm holds a requeued job a few minutes (BeginTime): start it now; and give the
    # resumed attempt all the time it needs (the signal is the first attempt's test).
    # slurmd refuses ("Job credential revoked") a launch whose credential dates from the
    # second in which the job's last one was revoked, and the job then ends: wait past it
    time.sleep(2)
    update = ["scontrol", "update", f"JobId={job_id}"]
    subprocess.run([*update, "TimeLimit=30"], check=True, timeout=60)
    subprocess.run([*update, "StartTime=now"], timeout=60)  # refused if it has started

    def resumed():
        """the resumed attempt going on from the checkpoint"""
        log = _generations(out)
        return log is not None and log[0] == "running" and log[1] >= checkpoint + MORE

    _until(resumed, 600, job_id, out_file)
    subprocess.run(["scancel", job_id], check=True, timeout=60)
    _until(lambda: _job(job_id)["JobState"] == "CANCELLED", 120, job_id, out_file)
    wait_for_writer(out)
    text = out_file.read_text()
    info = _job(job_id)
    assert info["Restarts"] == "1", (info, text)
    # attempt 1: SIGUSR1 before the limit, distga exits 75, the script requeues the job;
    # attempt 2: the script finds the log and resumes it
    said = "distga: signal SIGUSR1: stopping; the log keeps what is committed (resume it)"
    assert text.count(said) == 1, text
    assert text.count(f"distga: interrupted, checkpoint in {out}; requeueing job {job_id}") == 1
    assert text.count(f"distga: {out} exists, resuming it") == 1, text
    first = text.split("exists, resuming it")[0]
    assert "Exited with exit code 75" in first, text  # srun: both ranks of attempt 1
    with RunReader(out) as r:
        n = r.generations
        assert n >= checkpoint + MORE and r.attrs["n_ranks"] == 2
        got = r.population()
    ref = tmp_path / "reference.h5"
    sets = [a for kv in SETS.split() for a in ("--set", kv)]
    argv = ["run", "jobs/paper-active.toml", "--out", str(ref), "--seed", SEED, *sets]
    assert main([*argv, "--set", f"ga.max_generations={n}", "--quiet"]) == 0
    with RunReader(ref) as r:
        assert r.generations == n
        want = r.population()
    for k in ("genomes", "designs", "objective", "constraints", "fitness", "best_index"):
        assert np.array_equal(got[k], want[k]), k
