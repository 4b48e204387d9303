"""Per-island convergence with the migrations of an island run.

For one island run: f of each island's best-fitness design per generation, one line an
island (the logged rows, taken after each migration's merge), and every migrant as a
marker at its generation and f, filled in its target island's colour and ringed in its
source's; and the table of migrations (generation, source, target, the migrant's f).
Writes ``migrations.png`` and ``migrations.csv``.

    python analysis/migrations.py RUN.h5 --out DIR
"""

from __future__ import annotations

import sys

import numpy as np
from common import best_track, load_runs, out_dir, parser, pyplot, save_figure, write_csv

from distga.runlog import RunReader


def main(argv=None) -> int:
    p = parser(__doc__)
    args = p.parse_args(argv)
    plt = pyplot()
    if len(args.runs) != 1:
        sys.exit("error: give one island run")
    (run,) = load_runs(args.runs)
    if run.n_islands < 2:
        sys.exit(f"error: {run.path}: one population, not an island run")
    with RunReader(run.path) as r:
        mig = r.migrations()
    mig = mig[mig["generation"] <= run.generations]
    out = out_dir(args.out)
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, pop in enumerate(run.pops):
        f, _ = best_track(pop)
        ax.semilogy(np.arange(1, len(f) + 1), f, label=f"island {i}")
    for g in sorted({int(m["generation"]) for m in mig}):
        ax.axvline(g, color="0.85", lw=0.8, zorder=0)
    for m in mig:
        g, s, t = int(m["generation"]), int(m["source"]), int(m["target"])
        f = float(m["objective"])
        if np.isfinite(f) and f > 0:
            ax.plot(g, f, "o", ms=5, mfc=f"C{t}", mec=f"C{s}", mew=1.5, alpha=0.8)
    if len(mig):
        ax.plot([], [], "o", mfc="w", mec="k", label="migrant (fill: target, ring: source)")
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
