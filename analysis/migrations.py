"""Per-island convergence with the migrations of an island run.

For one island run: f of each island's best-fitness design per generation, one line an
island, with every migration drawn as an arrow from the source island's curve to the
target's at its generation; and the table of migrations (generation, source, target,
the migrant's f). Writes ``migrations.png`` and ``migrations.csv``.

    python analysis/migrations.py RUN.h5 --out DIR
"""

from __future__ import annotations

import sys

import numpy as np
from common import best_track, load_run, out_dir, parser, pyplot, save_figure, write_csv

from distga.runlog import RunReader


def main(argv=None) -> int:
    p = parser(__doc__)
    args = p.parse_args(argv)
    if len(args.runs) != 1:
        sys.exit("error: give one island run")
    run = load_run(args.runs[0])
    with RunReader(run.path) as r:
        mig = r.migrations()
    out = out_dir(args.out)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    tracks = []
    for i, pop in enumerate(run.pops):
        f, feasible = best_track(pop)
        tracks.append(f)
        ax.semilogy(np.arange(1, len(f) + 1), f, label=f"island {i}")
    for g in sorted({int(m["generation"]) for m in mig}):
        ax.axvline(g, color="0.85", lw=0.8, zorder=0)
    for m in mig:
        g, s, t = int(m["generation"]), int(m["source"]), int(m["target"])
        ax.annotate(
            "",
            xy=(g, tracks[t][g - 1]),
            xytext=(g, tracks[s][g - 1]),
            arrowprops={"arrowstyle": "->", "color": f"C{t}", "alpha": 0.5, "lw": 0.8},
        )
    ax.set(
        xlabel="generation",
        ylabel="f of the best-fitness design [m/s^2]",
        title=f"{run.label}: {run.n_islands} islands, {len(mig)} migrants",
    )
    ax.legend(fontsize=8)
    save_figure(fig, out / "migrations.png")
    write_csv(
        out / "migrations.csv",
        ["generation", "source", "target", "objective"],
        [
            [int(m["generation"]), int(m["source"]), int(m["target"]), float(m["objective"])]
            for m in mig
        ],
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
