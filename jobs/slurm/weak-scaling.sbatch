#!/bin/bash
# Weak scaling: work that grows with the rank count (--weak), timed on
# 1 2 4 8 ... ranks up to the allocation's task count (and the full count if
# it is not a power of two), one job step per rank count, then plotted.
# Submit from the repository root:
#   sbatch jobs/slurm/weak-scaling.sbatch
#   RANKS="1 2 4" SETS="ga.max_generations=5" sbatch jobs/slurm/weak-scaling.sbatch
# Writes runs/weak-scaling-<job id>/weak-n<N>.h5 and the plots next to them.
# Not requeued: a preempted scaling study is simply submitted again.
#
# CHANGE_ME: put your project/account on the --account line below.
#SBATCH --account=CHANGE_ME
#SBATCH --job-name=distga-weak
#SBATCH --nodes=1
#SBATCH --ntasks=32
#SBATCH --cpus-per-task=1
#SBATCH --exclusive
#SBATCH --time=02:00:00
#SBATCH --output=%x-%j.out
#SBATCH --no-requeue

set -euo pipefail
source jobs/common.sh

JOB=${JOB:-jobs/scaling-cost.toml}
RANKS=${RANKS:-$(distga_rank_list "$SLURM_NTASKS")}
OUT_DIR=${OUT_DIR:-runs/weak-scaling-$SLURM_JOB_ID}
LAUNCHER=${LAUNCHER:-"srun -n {n}"}

mkdir -p "$OUT_DIR"
# shellcheck disable=SC2046,SC2086
python analysis/scaling_run.py --job "$JOB" --ranks $RANKS --out-dir "$OUT_DIR" \
    --launcher "$LAUNCHER" --weak $(distga_set_args)
python analysis/scaling.py "$OUT_DIR"/weak-n*.h5 --out "$OUT_DIR/"
