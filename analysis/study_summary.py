"""Summary of a multi-seed study: per job, the spread of the runs against the paper's.

For each job (runs of the same job file and overrides, apart from the seed; finished runs
of the paper's suspension only, the others are skipped with a note): min, median, max and
mean over the runs of the best design's f,
generations, analyses and wall time, and the share of runs whose best design is feasible;
beside the paper's five active runs (Table 2) or its passive GA run (Table 3, search table).
Writes study.md and study.csv (job, source, runs, quantity, min, median, max, mean).
"""

import numpy as np
from common import (
    FINISHED,
    load_runs,
    markdown,
    out_dir,
    paper_columns,
    parser,
    setup_labels,
    skip,
    write_csv,
    write_text,
)

QUANTITIES = (("f", "best f [m/s^2]"), ("generations", "generations"), ("analyses", "analyses"))
QUANTITIES += (("wall_s", "time [s] (paper: CPU)"), ("feasible", "feasible share"))
STATS = ("min", "median", "max", "mean")


def stats(cols: list[dict], key: str) -> list:
    v = np.array([c[key] for c in cols if c[key] is not None], dtype=float)
    if key == "feasible":
        return [None, None, None, float(v.mean())]
    return [float(v.min()), float(np.median(v)), float(v.max()), float(v.mean())]


def main() -> None:
    args = parser(__doc__).parse_args()
    groups: dict[str, list] = {}
    for run in load_runs(args.runs):
        if run.variant not in ("active", "passive"):
            skip(run, f"a {run.variant} problem, not the paper's suspension")
        elif run.status not in FINISHED:
            skip(run, f"not finished (status {run.status})")
        else:
            groups.setdefault(run.setup, []).append(run)
    if not groups:
        raise SystemExit("error: no finished run of the paper's suspension problem")
    names = setup_labels([g[0].name for g in groups.values()])
    out = out_dir(args.out)
    text, csv_rows = "", []
    for i, runs in enumerate(groups.values()):
        variant = runs[0].variant
        name = names[i]
        paper = paper_columns(variant)
        if variant == "passive":
            paper = [c for c in paper if c["label"] == "paper GA (search table)"]
        sources = {"ours": [r.summary() for r in runs], "paper": paper}
        rows = []
        for key, label in QUANTITIES:
            ours, theirs = stats(sources["ours"], key), stats(paper, key)
            rows.append([label, *ours, *theirs])
            for src, s in (("ours", ours), ("paper", theirs)):
                csv_rows.append([name, src, len(sources[src]), key, *s])
        seeds = sorted(r.seed for r in runs)
        text += f"## {name} ({variant}): {len(runs)} runs (seeds {seeds[0]}-{seeds[-1]}) "
        text += f"vs the paper's {len(paper)}\n\n"
        header = ["quantity"] + [f"{s} {q}" for s in ("ours", "paper") for q in STATS]
        text += markdown(header, rows, 4) + "\n"
    write_text(out / "study.md", text)
    header = ["job", "source", "runs", "quantity", *STATS]
    write_csv(out / "study.csv", header, csv_rows)


if __name__ == "__main__":
    main()
