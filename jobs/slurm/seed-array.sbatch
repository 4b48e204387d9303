#!/bin/bash
# A paper job over seeds 1..20 as a Slurm job array, one run log per seed:
# runs/<job name>-array-seed<N>.h5. Submit from the repository root:
#   sbatch jobs/slurm/seed-array.sbatch
#   JOB=jobs/paper-passive.toml sbatch --array=1-50%10 jobs/slurm/seed-array.sbatch
# ("%10": at most 10 array tasks at a time.) Each array task is a separate job
# with its own SLURM_JOB_ID; signal, requeue and resume work as in paper-run.sbatch.
#
# CHANGE_ME: put your project/account on the --account line below.
#SBATCH --account=CHANGE_ME
#SBATCH --job-name=distga-seeds
#SBATCH --array=1-20
#SBATCH --ntasks=16
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
#SBATCH --output=%x-%A_%a.out
#SBATCH --open-mode=append
#SBATCH --requeue
# SIGUSR1 to the distga ranks 120 s before the time limit (see paper-run.sbatch).
#SBATCH --signal=USR1@120

set -euo pipefail
source jobs/common.sh

JOB=${JOB:-jobs/paper-active.toml}
JOB_NAME=$(basename "$JOB" .toml)
SEED=$SLURM_ARRAY_TASK_ID
# "-array-": never the log of a paper run of the same seed (paper-run.sbatch's OUT)
OUT=runs/${JOB_NAME}-array-seed${SEED}.h5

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
