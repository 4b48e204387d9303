# shellcheck shell=bash
# Shell glue shared by the batch scripts in jobs/slurm and jobs/pbs.
# Sourced, not run, from the repository root:   source jobs/common.sh
#
# Reads (all optional):
#   DISTGA_VENV      virtual environment to activate (default: $PWD/.venv);
#                    set it to an empty string when distga is already on PATH
#   NUMBA_CACHE_DIR  numba's on-disk cache (default: node-local, see below)
#   SETS             space-separated section.key=value overrides, one --set each
#
# distga's exit status 75 (EX_TEMPFAIL) means: interrupted by SIGTERM/SIGUSR1,
# checkpoint written, run it again to continue.
DISTGA_EX_INTERRUPTED=75

# Site modules (example names, adapt and uncomment):
# module purge
# module load python/3.11 openmpi/4.1

DISTGA_VENV=${DISTGA_VENV-$PWD/.venv}
if [ -n "$DISTGA_VENV" ]; then
    if [ ! -f "$DISTGA_VENV/bin/activate" ]; then
        echo "jobs/common.sh: no virtual environment at DISTGA_VENV=$DISTGA_VENV" >&2
        exit 1
    fi
    case $- in *u*) _distga_u=1 ;; *) _distga_u= ;; esac
    set +u # some activate scripts trip over 'set -u'
    # shellcheck disable=SC1091
    source "$DISTGA_VENV/bin/activate"
    if [ -n "$_distga_u" ]; then set -u; fi
fi

# One numba cache per node: /tmp (or $TMPDIR) is node-local on most clusters.
# A cache on a shared file system is slow and racy with many ranks compiling at
# once, and nodes may differ in CPU. The launchers pass this variable on to ranks.
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-${TMPDIR:-/tmp}/distga-numba-${USER:-$(id -un)}}
# One rank per core: keep numpy's BLAS from starting threads of its own.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

# distga_run_or_resume OUT JOB [ARGS...]
# Continue OUT if it exists (a requeued, rerun or resubmitted job), else start
# JOB writing OUT, with ARGS. A resume passes JOB and ARGS too: distga refuses
# (exit 2, naming the differences) an OUT that another job, seed or --set wrote,
# instead of going on with it. Launches with $DISTGA_LAUNCHER ("srun",
# "mpiexec -n 8", ...), set by the calling script. Returns distga's exit status.
distga_run_or_resume() {
    local out=$1 job=$2
    shift 2
    mkdir -p "$(dirname "$out")"
    if [ -f "$out" ]; then
        # a finished run is left as it is (distga says "already finished"): delete it or
        # choose another OUT to run it again
        echo "distga: $out exists, resuming it"
        # shellcheck disable=SC2086 # the launcher is a command line, split on purpose
        $DISTGA_LAUNCHER distga run "$job" --out "$out" --resume "$@"
    else
        # shellcheck disable=SC2086
        $DISTGA_LAUNCHER distga run "$job" --out "$out" "$@"
    fi
}

# distga_set_args: "--set K=V" for each word of $SETS (values without spaces).
distga_set_args() {
    local kv
    for kv in ${SETS:-}; do printf -- '--set %s ' "$kv"; done
}

# distga_rank_list MAX: 1 2 4 8 ... up to MAX, and MAX itself if not a power of 2.
distga_rank_list() {
    local max=$1 n=1 list=""
    while [ "$n" -le "$max" ]; do
        list="$list $n"
        n=$((n * 2))
    done
    if [ $((n / 2)) -ne "$max" ]; then list="$list $max"; fi
    # shellcheck disable=SC2086 # unquoted: drop the leading space
    echo $list
}

# distga_np: the MPI process count of a PBS job: the lines of $PBS_NODEFILE, else (Slurm's
# qsub wrapper sets no PBS variables) the job's task count, else this node's cores.
distga_np() {
    if [ -n "${PBS_NODEFILE:-}" ] && [ -r "$PBS_NODEFILE" ]; then
        wc -l <"$PBS_NODEFILE"
    else
        echo "${SLURM_NTASKS:-$(nproc)}"
    fi
}

# distga_job_id: the scheduler's job id, without a PBS server name ("777.server" -> 777).
distga_job_id() {
    local id=${PBS_JOBID:-${SLURM_JOB_ID:-$$}}
    echo "${id%%.*}"
}

# distga_array_index: this array task's index (PBS Pro, Torque or Slurm's qsub wrapper).
distga_array_index() {
    local i=${PBS_ARRAY_INDEX:-${PBS_ARRAYID:-${SLURM_ARRAY_TASK_ID:-}}}
    if [ -z "$i" ]; then
        echo "jobs/common.sh: not an array task (no PBS_ARRAY_INDEX or SLURM_ARRAY_TASK_ID)" >&2
        exit 1
    fi
    echo "$i"
}
