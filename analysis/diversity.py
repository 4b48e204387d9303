"""Population diversity per generation: mean pairwise Hamming distance and best-design share.

The upper panel is the mean Hamming distance over all pairs of genomes (as a share of the
genome length), the lower one the share of the generation held by its best design, with the
job's stop share (ga.stop_share) as a dashed line. Writes diversity.png and diversity.csv
(run, population, generation, mean_hamming_bits, mean_hamming_share, best_share, stop_share).
"""

import numpy as np
from common import load_runs, out_dir, parser, pyplot, save_figure, write_csv


def mean_hamming(genomes: np.ndarray) -> np.ndarray:
    """(G,) mean pairwise Hamming distance [bits] of (G, P, L) genomes."""
    p = genomes.shape[1]
    ones = genomes.sum(axis=1, dtype=np.int64)  # (G, L): a locus differs in ones*(P-ones) pairs
    return (ones * (p - ones)).sum(axis=1) / (p * (p - 1) / 2)


def main() -> None:
    args = parser(__doc__).parse_args()
    plt = pyplot()
    out = out_dir(args.out)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    rows, stops = [], set()
    for run in load_runs(args.runs):
        stop = run.job.values["ga"]["stop_share"]
        stops.add(stop)
        for i, pop in enumerate(run.pops):
            label = run.label if run.n_islands == 1 else f"{run.label} island {i}"
            bits = mean_hamming(pop["genomes"])
            share = bits / pop["genomes"].shape[2]
            gen = np.arange(1, len(bits) + 1)
            (line,) = ax1.plot(gen, share, lw=1.2, label=label)
            ax2.plot(gen, pop["best_share"], lw=1.2, color=line.get_color())
            rows += [
                [run.label, i, int(g), float(b), float(s), float(bs), stop]
                for g, b, s, bs in zip(gen, bits, share, pop["best_share"])
            ]
    for s in sorted(stops):
        ax2.axhline(s, color="k", ls="--", lw=0.8, label=f"stop share {s:g}")
    ax1.set_ylabel("mean pairwise Hamming\ndistance / genome length")
    ax2.set_ylabel("share of the best design")
    ax2.set_xlabel("generation")
    ax1.set_title("Population diversity")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    save_figure(fig, out / "diversity.png")
    header = ["run", "population", "generation", "mean_hamming_bits", "mean_hamming_share"]
    write_csv(out / "diversity.csv", header + ["best_share", "stop_share"], rows)


if __name__ == "__main__":
    main()
