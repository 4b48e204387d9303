"""Islands against one population of the same total size and the same analysis budget.

Runs ``--seeds`` seeds of each layout (1 island of P, 2 of P/2, 4 of P/4) for a
fixed number of generations with no cache, so every layout spends exactly
generations x P analyses, and prints best f (median, best) and analyses. A run whose best
design is infeasible counts as best f = inf (it ranks below every feasible one).

    python analysis/islands_study.py --seeds 10 --out-dir runs/islands [--ranks 2]
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

import numpy as np
from common import distga_command, out_dir, positive_int

from distga.runlog import RunReader

JOB = Path(__file__).resolve().parents[1] / "jobs" / "islands-ring.toml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=positive_int, default=10)
    ap.add_argument("--population", type=positive_int, default=100, help="total over the islands")
    ap.add_argument("--generations", type=positive_int, default=40)
    ap.add_argument("--islands", type=positive_int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--out-dir", type=Path, required=True)
    ap.add_argument("--ranks", type=positive_int, default=1, help="MPI ranks per run")
    args = ap.parse_args(argv)
    for k in args.islands:
        if args.population % k:
            ap.error(
                f"--islands {k}: the total --population {args.population} must split evenly "
                "into that many islands (the same total size for every layout)"
            )
    out_dir(args.out_dir, "--out-dir")
    launch = distga_command(args.ranks)
    lines = [
        "| layout | best f median | best f best | best f worst | feasible | analyses |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for k in args.islands:
        fs, feas, analyses = [], [], []
        for seed in range(1, args.seeds + 1):
            out = args.out_dir / f"islands{k}-seed{seed}.h5"
            cmd = [
                *launch,
                "run",
                str(JOB),
                "--out",
                str(out),
                "--overwrite",
                "--quiet",
                "--seed",
                str(seed),
                "--set",
                f"islands.count={k}",
                "--set",
                f"ga.population={args.population // k}",
                "--set",
                f"ga.max_generations={args.generations}",
                "--set",
                "ga.stop_share=1.0",
                "--set",
                "cache.scope=none",
            ]
            if subprocess.run(cmd).returncode != 0:
                return 1  # distga printed why
            with RunReader(out) as r:
                b = r.best()
                fs.append(b["objective"] if b["feasible"] else np.inf)
                feas.append(b["feasible"])
                analyses.append(
                    sum(int(r.dataset(i, "new_analyses").sum()) for i in range(r.n_islands))
                )
        f = np.array(fs)  # an infeasible best counts as +inf: it ranks below every feasible
        lines.append(
            f"| {k} x {args.population // k} | {np.median(f):.4f} | {f.min():.4f} | "
            f"{f.max():.4f} | {np.mean(feas):.0%} | {int(np.median(analyses))} |"
        )
    text = "\n".join(lines)
    (args.out_dir / "islands_study.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
