"""The batch scripts in jobs/: shell syntax, and the commands they would run.

Each script is run with bash against a dry-run scheduler stub: fake ``srun``,
``mpiexec``, ``scontrol``, ``distga``, ``python`` ... executables first on PATH that
log their argv (shell-quoted, one call a line) and exit with a code taken from the
environment. The launchers then exec the rest of their command line, so a fake
``distga`` started by ``srun`` logs too and its exit status comes back through
them. No MPI, scheduler or installed package is needed.
"""

import os
import shlex
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
JOBS = ROOT / "jobs"
SCRIPTS = sorted([*JOBS.glob("slurm/*.sbatch"), *JOBS.glob("pbs/*.pbs")])
TIMEOUT = 30

SLURM_JOB_ID = "4242"
PBS_JOB_ID = "777.pbs-server"
NPROCS = 8

LOG = """#!/bin/bash
line=$(printf '%q ' "$(basename "$0")" "$@")
printf '%s\\n' "${line% }" >>"$FAKE_LOG"
"""
# srun, mpiexec: log, drop their own options, run the rest (the real coreutils
# timeout in the PBS scripts runs the fake mpiexec)
LAUNCH = """
while [ $# -gt 0 ]; do
    case $1 in
    -n | -np | -N | --ntasks | -x) shift 2 ;;
    -*) shift ;;
    *) break ;;
    esac
done
exec "$@"
"""
DISTGA = """
{
    echo "NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR-}"
    echo "VIRTUAL_ENV=${VIRTUAL_ENV-}"
    echo "OMP_NUM_THREADS=${OMP_NUM_THREADS-}"
} >"$FAKE_ENV_LOG"
if [ -n "${FAKE_DISTGA_SLEEP:-}" ]; then
    sleep "$FAKE_DISTGA_SLEEP" >/dev/null 2>&1 &
    trap 'kill $!; echo "distga got USR1" >>"$FAKE_LOG"; exit 75' USR1
    wait $!
fi
exit "${FAKE_DISTGA_RC:-0}"
"""
STUBS = {
    "srun": LOG + LAUNCH,
    "mpiexec": LOG + LAUNCH,
    "distga": LOG + DISTGA,
    "python": LOG + 'exit "${FAKE_PYTHON_RC:-0}"\n',
    "scontrol": LOG + "exit 0\n",
    "qrerun": LOG + "exit 0\n",
    "qsub": LOG + "exit 0\n",
    "module": LOG + "exit 0\n",
}
# like older venv activate scripts, touches an unset variable (common.sh must cope
# with the scripts' 'set -u')
ACTIVATE = """
if [ -n "$ZSH_VERSION$PS1" ]; then :; fi
export VIRTUAL_ENV="{venv}"
export PATH="$VIRTUAL_ENV/bin:$PATH"
"""


class Sandbox:
    """A copy of jobs/ in a temporary repository, a stub bin/ and a scheduler env."""

    def __init__(self, tmp: Path):
        self.repo = tmp / "repo"
        shutil.copytree(JOBS, self.repo / "jobs")
        venv = self.repo / ".venv"
        (venv / "bin").mkdir(parents=True)
        (venv / "bin" / "activate").write_text(ACTIVATE.replace("{venv}", str(venv)))
        self.venv = venv
        self.bin = tmp / "bin"
        self.bin.mkdir()
        for name, text in STUBS.items():
            (self.bin / name).write_text(text)
            (self.bin / name).chmod(0o755)
        self.home = tmp / "home"
        self.home.mkdir()
        self.tmpdir = tmp / "tmp"
        self.tmpdir.mkdir()
        self.log = tmp / "calls.log"
        self.env_log = tmp / "distga-env.log"
        nodefile = tmp / "nodefile"
        nodefile.write_text("node01\n" * NPROCS)
        # built from scratch: nothing of a real scheduler's environment leaks in
        self.base_env = {
            "PATH": f"{self.bin}:/usr/bin:/bin",
            "HOME": str(self.home),
            "USER": "tester",
            "TMPDIR": str(self.tmpdir),
            "LC_ALL": "C",
            "FAKE_LOG": str(self.log),
            "FAKE_ENV_LOG": str(self.env_log),
        }
        self.slurm_env = {
            "SLURM_JOB_ID": SLURM_JOB_ID,
            "SLURM_NTASKS": str(NPROCS),
            "SLURM_ARRAY_JOB_ID": "4240",
            "SLURM_ARRAY_TASK_ID": "3",
            "SLURM_SUBMIT_DIR": str(self.repo),
        }
        self.pbs_env = {
            "PBS_JOBID": PBS_JOB_ID,
            "PBS_ARRAY_INDEX": "3",
            "PBS_O_WORKDIR": str(self.repo),
            "PBS_NODEFILE": str(nodefile),
            "NCPUS": str(NPROCS),
        }

    def run(self, script: str, scheduler: str = "", **env: str) -> subprocess.CompletedProcess:
        """Run jobs/SCRIPT as its scheduler would: Slurm starts it in the submit
        directory, PBS in $HOME (the script itself changes to $PBS_O_WORKDIR).
        ``scheduler``: "slurm" or "pbs" (default: the script's own)."""
        pbs = (scheduler or ("pbs" if script.startswith("pbs/") else "slurm")) == "pbs"
        full = {**self.base_env, **(self.pbs_env if pbs else self.slurm_env), **env}
        return subprocess.run(
            ["bash", str(self.repo / "jobs" / script)],
            cwd=self.home if pbs else self.repo,
            env=full,
            capture_output=True,
            text=True,
            timeout=TIMEOUT,
        )

    def calls(self) -> list[list[str]]:
        """Every stub call, in order, as argv lists."""
        if not self.log.exists():
            return []
        return [shlex.split(line) for line in self.log.read_text().splitlines()]

    def commands(self) -> list[list[str]]:
        """The commands the script itself runs (not the distga its launcher starts)."""
        return [c for c in self.calls() if c[0] != "distga"]

    def distga_env(self) -> dict[str, str]:
        lines = self.env_log.read_text().splitlines()
        return dict(line.split("=", 1) for line in lines)

    def touch(self, rel: str) -> None:
        path = self.repo / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")


@pytest.fixture
def box(tmp_path):
    return Sandbox(tmp_path)


def ok(proc: subprocess.CompletedProcess, rc: int = 0) -> None:
    assert proc.returncode == rc, proc.stdout + proc.stderr


# --- static checks -------------------------------------------------------------------


@pytest.mark.parametrize("path", [*SCRIPTS, JOBS / "common.sh"], ids=lambda p: p.name)
def test_bash_syntax(path):
    proc = subprocess.run(
        ["bash", "-n", str(path)], capture_output=True, text=True, timeout=TIMEOUT
    )
    assert proc.returncode == 0, proc.stderr


def test_all_eight_scripts_exist():
    names = {str(p.relative_to(JOBS)) for p in SCRIPTS}
    kinds = ("paper-run", "seed-array", "strong-scaling", "weak-scaling")
    assert names == {f"slurm/{k}.sbatch" for k in kinds} | {f"pbs/{k}.pbs" for k in kinds}


DIRECTIVES = {
    "slurm/paper-run.sbatch": ["--account=CHANGE_ME", "--requeue", "--signal=USR1@120"],
    "slurm/seed-array.sbatch": [
        "--account=CHANGE_ME",
        "--requeue",
        "--signal=USR1@120",
        "--array=1-20",
    ],
    "slurm/strong-scaling.sbatch": ["--account=CHANGE_ME", "--no-requeue"],
    "slurm/weak-scaling.sbatch": ["--account=CHANGE_ME", "--no-requeue"],
    "pbs/paper-run.pbs": ["-A CHANGE_ME", "-r y"],
    "pbs/seed-array.pbs": ["-A CHANGE_ME", "-r y", "-J 1-20"],
    "pbs/strong-scaling.pbs": ["-A CHANGE_ME", "-r n"],
    "pbs/weak-scaling.pbs": ["-A CHANGE_ME", "-r n"],
}


@pytest.mark.parametrize("script", sorted(DIRECTIVES))
def test_directives(script):
    lines = (JOBS / script).read_text().splitlines()
    prefix = "#SBATCH " if script.startswith("slurm/") else "#PBS "
    assert lines[0] == "#!/bin/bash"
    directives = [line[len(prefix) :].strip() for line in lines if line.startswith(prefix)]
    for expected in DIRECTIVES[script]:
        assert expected in directives
    if prefix == "#PBS ":
        (select,) = [d for d in directives if d.startswith("-l select=")]
        assert ":mpiprocs=" in select
    # sbatch and qsub stop reading directives at the first command
    first_command = next(
        i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")
    )
    assert all(not line.startswith(prefix) for line in lines[first_command:])
    assert "source jobs/common.sh" in lines


# --- Slurm -----------------------------------------------------------------------------

ACTIVE_RUN = ["run", "jobs/paper-active.toml", "--out", "runs/paper-active-seed1.h5"]


def test_slurm_paper_run_starts_a_fresh_run(box):
    ok(box.run("slurm/paper-run.sbatch"))
    argv = ["distga", *ACTIVE_RUN, "--seed", "1"]
    assert box.calls() == [["srun", *argv], argv]
    assert (box.repo / "runs").is_dir()
    assert box.distga_env() == {
        "NUMBA_CACHE_DIR": f"{box.tmpdir}/distga-numba-tester",
        "VIRTUAL_ENV": str(box.venv),
        "OMP_NUM_THREADS": "1",
    }


def test_slurm_paper_run_job_seed_and_sets_from_env(box):
    proc = box.run(
        "slurm/paper-run.sbatch",
        JOB="jobs/paper-passive.toml",
        SEED="7",
        SETS="ga.population=40 cache.scope=none",
    )
    ok(proc)
    assert box.commands() == [
        [
            "srun",
            "distga",
            "run",
            "jobs/paper-passive.toml",
            "--out",
            "runs/paper-passive-seed7.h5",
            "--seed",
            "7",
            "--set",
            "ga.population=40",
            "--set",
            "cache.scope=none",
        ]
    ]


def test_slurm_paper_run_resumes_an_existing_output(box):
    box.touch("runs/paper-active-seed1.h5")
    ok(box.run("slurm/paper-run.sbatch"))
    out = "runs/paper-active-seed1.h5"
    assert box.commands() == [
        ["srun", "distga", "run", "jobs/paper-active.toml", "--out", out, "--resume"]
        + ["--seed", "1"]
    ]


@pytest.mark.parametrize("script", ["slurm/paper-run.sbatch", "slurm/seed-array.sbatch"])
def test_slurm_exit_75_requeues_the_job(box, script):
    ok(box.run(script, FAKE_DISTGA_RC="75"))
    commands = box.commands()
    assert commands[0][:3] == ["srun", "distga", "run"]
    assert commands[1:] == [["scontrol", "requeue", SLURM_JOB_ID]]


@pytest.mark.parametrize("script", ["slurm/paper-run.sbatch", "slurm/seed-array.sbatch"])
def test_slurm_other_failures_are_not_requeued(box, script):
    ok(box.run(script, FAKE_DISTGA_RC="1"), rc=1)
    assert [c[0] for c in box.commands()] == ["srun"]


def test_slurm_seed_array_uses_the_array_index_as_seed(box):
    ok(box.run("slurm/seed-array.sbatch"))
    out = "runs/paper-active-array-seed3.h5"
    assert box.commands() == [
        ["srun", "distga", "run", "jobs/paper-active.toml", "--out", out, "--seed", "3"]
    ]
    box.log.unlink()
    ok(box.run("slurm/seed-array.sbatch", JOB="jobs/paper-passive.toml", SLURM_ARRAY_TASK_ID="5"))
    assert box.commands()[0][3:] == [
        "jobs/paper-passive.toml",
        "--out",
        "runs/paper-passive-array-seed5.h5",
        "--seed",
        "5",
    ]


def test_slurm_seed_array_resumes_an_existing_output(box):
    box.touch("runs/paper-active-array-seed3.h5")
    ok(box.run("slurm/seed-array.sbatch"))
    out = "runs/paper-active-array-seed3.h5"
    assert box.commands() == [
        ["srun", "distga", "run", "jobs/paper-active.toml", "--out", out, "--resume"]
        + ["--seed", "3"]
    ]


def scaling_commands(kind, ranks, out_dir, launcher, job="jobs/scaling-cost.toml", extra=()):
    run = ["python", "analysis/scaling_run.py", "--job", job, "--ranks", *ranks]
    run += ["--out-dir", out_dir, "--launcher", launcher]
    run += ["--weak"] if kind == "weak" else []
    logs = sorted(f"{out_dir}/{kind}-n{n}.h5" for n in ranks)  # bash globs in C order
    return [[*run, *extra], ["python", "analysis/scaling.py", *logs, "--out", f"{out_dir}/"]]


@pytest.mark.parametrize("kind", ["strong", "weak"])
@pytest.mark.parametrize(
    "ntasks, ranks", [(8, "1 2 4 8"), (12, "1 2 4 8 12"), (1, "1"), (32, "1 2 4 8 16 32")]
)
def test_slurm_scaling_ranks_follow_the_allocation(box, kind, ntasks, ranks):
    ranks = ranks.split()
    out_dir = f"runs/{kind}-scaling-{SLURM_JOB_ID}"
    for n in ranks:  # what the scaling runner would have written
        box.touch(f"{out_dir}/{kind}-n{n}.h5")
    ok(box.run(f"slurm/{kind}-scaling.sbatch", SLURM_NTASKS=str(ntasks)))
    assert box.commands() == scaling_commands(kind, ranks, out_dir, "srun -n {n}")


@pytest.mark.parametrize("kind", ["strong", "weak"])
def test_slurm_scaling_overrides_from_env(box, kind):
    env = {
        "JOB": "jobs/other.toml",
        "RANKS": "2 4",
        "OUT_DIR": "runs/mine",
        "LAUNCHER": "srun --cpu-bind=cores -n {n}",
        "SETS": "problem.repeat=3 cache.scope=none",
    }
    for n in (2, 4):
        box.touch(f"runs/mine/{kind}-n{n}.h5")
    ok(box.run(f"slurm/{kind}-scaling.sbatch", **env))
    extra = ["--set", "problem.repeat=3", "--set", "cache.scope=none"]
    expected = scaling_commands(
        kind, ["2", "4"], "runs/mine", env["LAUNCHER"], job="jobs/other.toml", extra=extra
    )
    assert box.commands() == expected


def test_slurm_scaling_stops_when_the_runner_fails(box):
    proc = box.run("slurm/strong-scaling.sbatch", FAKE_PYTHON_RC="3")
    ok(proc, rc=3)
    assert [c[1] for c in box.commands()] == ["analysis/scaling_run.py"]


# --- PBS -------------------------------------------------------------------------------


def test_pbs_paper_run_starts_a_fresh_run_in_the_submit_dir(box):
    ok(box.run("pbs/paper-run.pbs"))
    argv = ["distga", *ACTIVE_RUN, "--seed", "1"]
    assert box.calls() == [["mpiexec", "-n", str(NPROCS), *argv], argv]
    assert (box.repo / "runs").is_dir()  # relative to PBS_O_WORKDIR, not $HOME
    assert not (box.home / "runs").exists()
    assert box.distga_env()["NUMBA_CACHE_DIR"] == f"{box.tmpdir}/distga-numba-tester"


def test_pbs_paper_run_resumes_an_existing_output(box):
    box.touch("runs/paper-active-seed1.h5")
    ok(box.run("pbs/paper-run.pbs"))
    out = "runs/paper-active-seed1.h5"
    assert box.commands() == [
        ["mpiexec", "-n", str(NPROCS), "distga", "run", "jobs/paper-active.toml", "--out", out]
        + ["--resume", "--seed", "1"]
    ]


def test_pbs_paper_run_env_overrides(box):
    env = {"JOB": "jobs/paper-passive.toml", "SEED": "7", "NP": "4"}
    ok(box.run("pbs/paper-run.pbs", MPIEXEC="mpiexec -x PATH", SETS="ga.population=40", **env))
    assert box.commands() == [
        [
            "mpiexec",
            "-x",
            "PATH",
            "-n",
            "4",
            "distga",
            "run",
            "jobs/paper-passive.toml",
            "--out",
            "runs/paper-passive-seed7.h5",
            "--seed",
            "7",
            "--set",
            "ga.population=40",
        ]
    ]


@pytest.mark.parametrize("script", ["pbs/paper-run.pbs", "pbs/seed-array.pbs"])
def test_pbs_exit_75_is_passed_on(box, script):
    ok(box.run(script, FAKE_DISTGA_RC="75"), rc=75)
    assert [c[0] for c in box.commands()] == ["mpiexec"]  # no qrerun, qsub or scontrol


def test_pbs_sigusr1_before_the_walltime(box):
    start = time.monotonic()
    proc = box.run("pbs/paper-run.pbs", STOP_AFTER="1", FAKE_DISTGA_SLEEP="20")
    ok(proc, rc=75)
    assert time.monotonic() - start < 15
    assert box.calls()[-1] == ["distga", "got", "USR1"]


def test_pbs_seed_array_uses_the_array_index_as_seed(box):
    ok(box.run("pbs/seed-array.pbs", PBS_JOBID="777[3].pbs-server"))
    out = "runs/paper-active-array-seed3.h5"
    assert box.commands() == [
        ["mpiexec", "-n", str(NPROCS), "distga", "run", "jobs/paper-active.toml"]
        + ["--out", out, "--seed", "3"]
    ]
    box.log.unlink()
    box.touch(out)  # the fake distga writes nothing
    ok(box.run("pbs/seed-array.pbs"))
    assert box.commands() == [
        ["mpiexec", "-n", str(NPROCS), "distga", "run", "jobs/paper-active.toml", "--out", out]
        + ["--resume", "--seed", "3"]
    ]


@pytest.mark.parametrize(
    "paper, array",
    [
        ("slurm/paper-run.sbatch", "slurm/seed-array.sbatch"),
        ("pbs/paper-run.pbs", "pbs/seed-array.pbs"),
    ],
)
def test_an_array_task_never_takes_a_paper_runs_log(box, paper, array):
    # a paper run of seed 3 finished earlier: array task 3 must not find its log and
    # resume it as a no-op, but start a log of its own
    ok(box.run(paper, SEED="3"))
    (paper_out,) = [c[c.index("--out") + 1] for c in box.commands()]
    box.touch(paper_out)
    box.log.unlink()
    ok(box.run(array))
    (command,) = box.commands()
    assert "--resume" not in command
    assert command[command.index("--out") + 1] == "runs/paper-active-array-seed3.h5"


@pytest.mark.parametrize("script", ["paper-run", "seed-array", "strong-scaling", "weak-scaling"])
def test_pbs_scripts_run_under_slurms_qsub_wrapper(box, script):
    # Slurm's qsub wrapper starts the job in the submit folder with Slurm's variables and
    # none of PBS's (no PBS_O_WORKDIR, PBS_NODEFILE, PBS_JOBID or PBS_ARRAY_INDEX)
    if "scaling" in script:
        for n in (1, 2, 4, 8):
            box.touch(f"runs/{script}-{SLURM_JOB_ID}/{script.split('-')[0]}-n{n}.h5")
    proc = box.run(f"pbs/{script}.pbs", scheduler="slurm")
    ok(proc)
    command = box.commands()[0]
    if "scaling" in script:
        assert command[command.index("--ranks") + 1 : command.index("--out-dir")] == [
            "1",
            "2",
            "4",
            "8",
        ]
        assert command[command.index("--out-dir") + 1] == f"runs/{script}-{SLURM_JOB_ID}"
    else:
        assert command[:3] == ["mpiexec", "-n", str(NPROCS)]
        assert command[command.index("--seed") + 1] == ("3" if script == "seed-array" else "1")
    assert (box.repo / "runs").is_dir()


@pytest.mark.parametrize("kind", ["strong", "weak"])
def test_pbs_scaling_ranks_follow_the_nodefile(box, kind):
    ranks = ["1", "2", "4", "8"]
    out_dir = f"runs/{kind}-scaling-777"
    for n in ranks:
        box.touch(f"{out_dir}/{kind}-n{n}.h5")
    ok(box.run(f"pbs/{kind}-scaling.pbs"))
    assert box.commands() == scaling_commands(kind, ranks, out_dir, "mpiexec -n {n}")


def test_pbs_scaling_launcher_follows_mpiexec(box):
    ok(box.run("pbs/strong-scaling.pbs", MPIEXEC="mpiexec -x PATH", NP="2"))
    run = box.commands()[0]
    assert run[run.index("--ranks") + 1 : run.index("--out-dir")] == ["1", "2"]
    assert run[run.index("--launcher") + 1] == "mpiexec -x PATH -n {n}"


# --- jobs/common.sh ----------------------------------------------------------------------


def test_missing_venv_stops_before_running_anything(box):
    proc = box.run("slurm/paper-run.sbatch", DISTGA_VENV=str(box.repo / "nope"))
    assert proc.returncode == 1
    assert "DISTGA_VENV" in proc.stderr
    assert box.calls() == []


def test_empty_venv_skips_activation_and_numba_cache_is_kept(box):
    proc = box.run("slurm/paper-run.sbatch", DISTGA_VENV="", NUMBA_CACHE_DIR="/scratch/nc")
    ok(proc)
    env = box.distga_env()
    assert env["VIRTUAL_ENV"] == ""
    assert env["NUMBA_CACHE_DIR"] == "/scratch/nc"


def test_venv_from_env(box):
    other = box.repo / "venvs" / "cluster"
    shutil.copytree(box.venv, other)
    (other / "bin" / "activate").write_text(ACTIVATE.replace("{venv}", str(other)))
    ok(box.run("pbs/paper-run.pbs", DISTGA_VENV=str(other)))
    assert box.distga_env()["VIRTUAL_ENV"] == str(other)


def test_rank_list():
    script = 'source jobs/common.sh; for n in 1 2 3 6 8 12 16 20; do distga_rank_list "$n"; done'
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "DISTGA_VENV": "", "USER": "x"}
    proc = subprocess.run(
        ["bash", "-c", script],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    ok(proc)
    assert proc.stdout.splitlines() == [
        "1",
        "1 2",
        "1 2 3",
        "1 2 4 6",
        "1 2 4 8",
        "1 2 4 8 12",
        "1 2 4 8 16",
        "1 2 4 8 16 20",
    ]
