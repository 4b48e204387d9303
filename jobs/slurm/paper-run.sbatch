#!/bin/bash
# One paper run of distga under Slurm. Submit from the repository root:
#   sbatch jobs/slurm/paper-run.sbatch
#   JOB=jobs/paper-passive.toml SEED=7 sbatch jobs/slurm/paper-run.sbatch
# sbatch passes the submitting environment on, so JOB, SEED, OUT, SETS and
# DISTGA_VENV can be set like this (see jobs/common.sh).
#
# CHANGE_ME: put your project/account on the --account line below.
#SBATCH --account=CHANGE_ME
#SBATCH --job-name=distga-paper
#SBATCH --ntasks=16
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
#SBATCH --output=%x-%j.out
#SBATCH --open-mode=append
#SBATCH --requeue
#
# Time limit: Slurm sends SIGUSR1 to the tasks of the job steps (the distga ranks
# started by srun) 120 s before the limit; rank 0 writes a checkpoint and distga
# exits 75, and this script requeues the job, which then resumes $OUT. There is
# no "B:" prefix on purpose: "B:USR1" would signal only this batch shell, which
# dies on SIGUSR1 unless it traps it, and bash runs a trap only after the
# foreground srun has returned. Slurm may send the signal up to 60 s early. If
# the limit is reached anyway, Slurm sends SIGTERM (distga checkpoints on that
# too) and SIGKILL KillWait seconds later. With --requeue, a preempted job is
# requeued by Slurm itself and resumes the same way. (--open-mode=append keeps
# the log of earlier attempts.)
#SBATCH --signal=USR1@120

set -euo pipefail
source jobs/common.sh

JOB=${JOB:-jobs/paper-active.toml}
SEED=${SEED:-1}
OUT=${OUT:-runs/$(basename "$JOB" .toml)-seed$SEED.h5}

DISTGA_LAUNCHER=srun
rc=0
# shellcheck disable=SC2046
distga_run_or_resume "$OUT" "$JOB" --seed "$SEED" $(distga_set_args) || rc=$?
if [ "$rc" -eq "$DISTGA_EX_INTERRUPTED" ]; then
    echo "distga: interrupted, checkpoint in $OUT; requeueing job $SLURM_JOB_ID"
    scontrol requeue "$SLURM_JOB_ID"
    exit 0
fi
exit "$rc"
