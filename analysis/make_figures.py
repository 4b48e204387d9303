"""Regenerate the figures and tables of docs/paper.md into analysis/figures/ (one command).

    python analysis/make_figures.py            # from the repository root, a few minutes

Steps: the multi-seed study of both paper jobs (seeds 1..--seeds, run logs in
--runs-dir/study), a cache-effect set (seeds 1-3 of both jobs again with cache scopes none
and generation; scope run is the study's), then convergence (active seeds 1-5), response
(the best passive and the best active run of the study), tables (active seeds 1-5; passive
seed 1 with the paper's generation table and without a table), cache_effect, diversity
(active seeds 1-3, passive seed 1) and study_summary. Finished run logs of the same job are
reused (--overwrite runs them again).
"""

import argparse
import subprocess
import sys
from pathlib import Path

from common import load_runs, positive_int, pyplot

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
SCOPES = ("none", "generation", "run")
JOBS = [str(REPO / "jobs" / "paper-active.toml"), str(REPO / "jobs" / "paper-passive.toml")]


def script(name: str, *args) -> None:
    cmd = [sys.executable, str(HERE / f"{name}.py"), *map(str, args)]
    print("+", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seeds", type=positive_int, default=20, help="seeds of the study (default 20)")
    p.add_argument("--cache-seeds", type=positive_int, default=3, help="seeds of the cache set (3)")
    p.add_argument("--set", action="append", default=[], help="job override for every run")
    p.add_argument("--overwrite", action="store_true", help="run every run log again")
    p.add_argument("--ranks", type=positive_int, default=1, help="MPI ranks per run (default 1)")
    p.add_argument("--runs-dir", type=Path, default=REPO / "runs" / "figures")
    p.add_argument("--out", type=Path, default=HERE / "figures", help="figures and tables")
    args = p.parse_args()
    pyplot()  # the figures' scripts need matplotlib: say so before the study, not after it
    extra = ["--ranks", args.ranks, *(f"--set={s}" for s in args.set)]
    extra += ["--overwrite"] if args.overwrite else []
    study = args.runs_dir / "study"
    script("study", "--jobs", *JOBS, "--seeds", args.seeds, "--out-dir", study, *extra)
    n3, n5 = min(args.cache_seeds, args.seeds), min(5, args.seeds)
    for scope in ("none", "generation"):
        out_dir = args.runs_dir / f"cache-{scope}"
        sets = ["--set", f"cache.scope={scope}"]
        script("study", "--jobs", *JOBS, "--seeds", n3, "--out-dir", out_dir, *extra, *sets)

    def runs(scope, job, n):
        d = study if scope == "run" else args.runs_dir / f"cache-{scope}"
        return [d / f"paper-{job}-seed{k}.h5" for k in range(1, n + 1)]

    everything = runs("run", "active", args.seeds) + runs("run", "passive", args.seeds)
    best = {}  # variant: (infeasible, f), path of the best run of the study
    for r in load_runs(everything):
        key = (not r.best["feasible"], r.best["objective"])
        if r.variant not in best or key < best[r.variant][0]:
            best[r.variant] = (key, r.path)
    cache = [f for s in SCOPES for job in ("active", "passive") for f in runs(s, job, n3)]
    out = args.out
    script("convergence", *runs("run", "active", n5), "--out", out)
    script("response", best["passive"][1], best["active"][1], "--out", out)
    passive = runs("generation", "passive", 1) + runs("none", "passive", 1)
    script("tables", *runs("run", "active", n5), *passive, "--out", out)
    script("cache_effect", *cache, "--out", out)
    script(
        "diversity",
        *runs("run", "active", min(3, args.seeds)),
        *runs("run", "passive", 1),
        "--out",
        out,
    )
    script("study_summary", *everything, "--out", out)


if __name__ == "__main__":
    main()
