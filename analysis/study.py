"""Multi-seed study: run seeds 1..N of each job, one run log each, with ``distga run``.

Writes OUT_DIR/<jobname>-seed<k>.h5. A finished file made with the same job is skipped, an
interrupted or killed one resumed (``distga resume``), a failed or unreadable one run
again; a finished file made with a different job (other --set values) is an error unless
--overwrite. With --ranks N > 1 each run is ``mpiexec -n N`` (the mpiexec beside this
Python). Summarise the files with study_summary.py.
"""

import argparse
import subprocess
import sys
from pathlib import Path

from common import FINISHED, distga_command, out_dir, positive_int

from distga.config import JobError, job_from_text, load_job
from distga.runlog import RunLogError, RunReader


def action(out: Path, job_path: str, sets: list[str], seed: int, overwrite: bool) -> str:
    """What to do with ``out``: run, skip, resume or overwrite."""
    if not out.exists():
        return "run"
    try:
        with RunReader(out) as r:
            status, stored = r.status, job_from_text(r.job, stored=True).values
    except RunLogError:
        return "overwrite"
    if overwrite or status == "failed":
        return "overwrite"
    if stored != load_job(job_path, sets, seed).values:
        sys.exit(
            f"error: {out} was made with a different job; use another --out-dir or --overwrite"
        )
    return "skip" if status in FINISHED else "resume"


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--jobs", nargs="+", required=True, metavar="JOB.toml", help="job files")
    p.add_argument("--seeds", type=positive_int, default=20, help="seeds 1..N (default 20)")
    p.add_argument("--out-dir", type=Path, required=True, help="folder for the run logs")
    p.add_argument("--ranks", type=positive_int, default=1, help="MPI ranks per run (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--overwrite", action="store_true", help="run every file again")
    args = p.parse_args()
    try:
        jobs = {j: load_job(j, args.set) for j in args.jobs}
    except JobError as e:
        sys.exit(f"error: {e}")
    out_dir(args.out_dir, "--out-dir")
    cmd = distga_command(args.ranks)
    failed = 0
    for job_path, job in jobs.items():
        name = job.values["name"] or Path(job_path).stem
        for seed in range(1, args.seeds + 1):
            out = args.out_dir / f"{name}-seed{seed}.h5"
            what = action(out, job_path, args.set, seed, args.overwrite)
            print(f"{out}: {what}", flush=True)
            if what == "skip":
                continue
            if what == "resume":
                argv = ["resume", str(out), "--quiet"]
            else:
                argv = ["run", job_path, "--out", str(out), "--seed", str(seed), "--quiet"]
                argv += [f"--set={s}" for s in args.set]
                argv += ["--overwrite"] if what == "overwrite" else []
            rc = subprocess.run(cmd + argv).returncode
            failed += rc != 0
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
