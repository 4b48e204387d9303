"""Convergence (the paper's Fig. 4): f of the best-fitness design in each generation.

One line per run (and per island population), filled markers where that design is feasible,
hollow where not; --spread adds the population's median and 10-90 % band of finite f.
Writes convergence.png and convergence.csv (run, population, generation, best_f, feasible,
median).
"""

import numpy as np
from common import best_track, load_runs, out_dir, parser, pyplot, save_figure, write_csv


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--spread", action="store_true", help="population median and 10-90 %% band")
    p.add_argument("--linear", action="store_true", help="linear f axis (default: log)")
    args = p.parse_args()
    plt = pyplot()
    out = out_dir(args.out)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    rows = []
    for run in load_runs(args.runs):
        for i, pop in enumerate(run.pops):
            label = run.label if run.n_islands == 1 else f"{run.label} island {i}"
            f, feas = best_track(pop)
            gen = np.arange(1, len(f) + 1)
            obj = np.where(np.isfinite(pop["objective"]), pop["objective"], np.nan)
            ok = np.isfinite(obj).any(axis=1)
            median = np.full(len(f), np.nan)
            median[ok] = np.nanmedian(obj[ok], axis=1)
            (line,) = ax.plot(gen, f, "-", lw=1.2, label=label)
            c = line.get_color()
            ax.plot(gen[feas], f[feas], "o", ms=3.5, color=c)
            ax.plot(gen[~feas], f[~feas], "o", ms=3.5, mfc="none", color=c)
            if args.spread and ok.any():
                lo, hi = np.nanpercentile(obj[ok], [10, 90], axis=1)
                ax.fill_between(gen[ok], lo, hi, color=c, alpha=0.12, lw=0)
                ax.plot(gen, median, ":", color=c, lw=1)
            rows += [
                [run.label, i, int(g), float(v), bool(s), float(m)]
                for g, v, s, m in zip(gen, f, feas, median)
            ]
    ax.plot([], [], "ko", ms=3.5, label="feasible")
    ax.plot([], [], "ko", ms=3.5, mfc="none", label="infeasible")
    if args.spread:
        ax.plot([], [], "k:", label="population median (band 10-90 %)")
    if not args.linear:
        ax.set_yscale("log")
    ax.set_xlabel("generation")
    ax.set_ylabel("f of the best-fitness design [m/s$^2$]")
    ax.set_title("Convergence (cf. paper Fig. 4)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    save_figure(fig, out / "convergence.png")
    header = ["run", "population", "generation", "best_f", "feasible", "median"]
    write_csv(out / "convergence.csv", header, rows)


if __name__ == "__main__":
    main()
