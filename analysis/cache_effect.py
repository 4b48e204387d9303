"""The look-up table's effect (the last two columns of the paper's Table 3).

Runs are grouped by job and seed, apart from the cache scope (none, generation: the paper's
table of the current generation, run: every design seen). For each group and scope: analyses,
cache hits, wall time and their ratios to scope none, and whether the history (the genomes of
every generation) is identical across the group's scopes. Writes cache_effect.md,
cache_effect.csv and cache_effect.png.
"""

import numpy as np
from common import (
    FINISHED,
    TABLE3_STATS,
    load_runs,
    markdown,
    out_dir,
    parser,
    pyplot,
    save_figure,
    setup_labels,
    skip,
    write_csv,
    write_text,
)

SCOPES = ("none", "generation", "run")


def main() -> None:
    args = parser(__doc__).parse_args()
    plt = pyplot()
    groups: dict[str, dict] = {}
    for run in load_runs(args.runs):
        if run.status not in FINISHED:  # its history is cut short: no fair comparison
            skip(run, f"not finished (status {run.status})")
            continue
        scopes = groups.setdefault(run.job_key("cache"), {})
        if run.scope in scopes:  # one row a scope: a repeat of a run adds nothing
            skip(run, f"the same job, seed and scope as {scopes[run.scope].path}")
            continue
        scopes[run.scope] = run
    out = out_dir(args.out)
    firsts = [next(iter(g.values())) for g in groups.values()]
    names = setup_labels([f"{r.name} seed {r.seed}" for r in firsts])
    header = ["group", "scope", "generations", "analyses", "cache hits", "wall [s]"]
    header += ["analyses / none", "wall / none", "identical history"]
    rows = []
    for first, name, scopes in zip(firsts, names, groups.values()):
        ref = scopes.get("none")
        same = all(
            np.array_equal(a["genomes"], b["genomes"])
            for r in scopes.values()
            for a, b in zip(r.pops, first.pops)
        ) and all(r.generations == first.generations for r in scopes.values())
        for s in sorted(scopes, key=SCOPES.index):
            r = scopes[s]
            hits = int(sum(int(p["cache_hits"].sum()) for p in r.pops))
            ratio = (r.analyses / ref.analyses, r.wall / ref.wall) if ref else (None, None)
            rows.append([name, s, r.generations, r.analyses, hits, r.wall, *ratio, same])
    for label, s in (("paper GA (no table)", "none"), ("paper GA (search table)", "generation")):
        g, n, cpu = TABLE3_STATS[label]
        g0, n0, cpu0 = TABLE3_STATS["paper GA (no table)"]
        rows.append(["paper Table 3 (passive)", s, g, n, None, cpu, n / n0, cpu / cpu0, True])
    text = "## Cache scope: analyses and time (cf. paper Table 3)\n\n" + markdown(header, rows, 4)
    text += "\nWall time: the sum of the generations' wall_time (the paper: CPU time). Runs that\n"
    text += "take a fraction of a second give noisy time ratios; the analysis counts are exact.\n"
    write_text(out / "cache_effect.md", text)
    write_csv(out / "cache_effect.csv", header, rows)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    labels = list(dict.fromkeys(r[0] for r in rows))
    for ax, col, name in ((axes[0], 6, "analyses"), (axes[1], 7, "wall time")):
        for j, s in enumerate(SCOPES):
            vals = [next((r[col] for r in rows if r[0] == g and r[1] == s), np.nan) for g in labels]
            vals = [np.nan if v is None else v for v in vals]
            ax.bar(np.arange(len(labels)) + (j - 1) * 0.27, vals, 0.27, label=f"scope {s}")
        ax.set_xticks(np.arange(len(labels)), labels, rotation=20, ha="right", fontsize=7)
        ax.set_ylabel(f"{name} / scope none")
        ax.axhline(1, color="k", lw=0.6)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    fig.suptitle("Effect of the look-up table (cf. paper Table 3)", fontsize=10)
    save_figure(fig, out / "cache_effect.png")


if __name__ == "__main__":
    main()
