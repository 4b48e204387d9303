"""Plot scaling runs: speedup, parallel efficiency and the per-rank time breakdown.

Reads run logs written by ``scaling_run.py`` (any mix of rank counts of one
job), draws the measured speedup beside the ideal line, a fitted Amdahl serial
fraction and the master/worker model of ``distga.perfmodel`` (fitted to the
1-rank run's analysis cost and master overhead and to a measured message
round trip), plus a stacked bar of busy / communication / idle seconds per
rank of the largest run. Writes ``scaling.png``, ``scaling.md`` and a table of
the model's predicted efficiency at 16 to 1024 ranks.

    python analysis/scaling.py runs/scaling/strong-n*.h5 --out runs/scaling [--msg-seconds 2e-5]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from common import mpiexec, out_dir, pyplot

from distga.config import job_from_text
from distga.perfmodel import (
    Figures,
    amdahl_fit,
    amdahl_speedup,
    efficiency,
    master_bound_ranks,
)
from distga.runlog import RunLogError, RunReader

PREDICT = (16, 64, 256, 1024)


def _setup(r) -> tuple:
    """What must agree between the runs of one scaling study: the problem and the GA but
    its population (weak scaling scales it)."""
    job = job_from_text(r.job, stored=True).values
    ga = {k: v for k, v in job["ga"].items() if k != "population"}
    return repr(job["problem"]), repr(sorted(ga.items())), repr(job["cache"])


def load(paths):
    rows, setups = [], set()
    for p in paths:
        try:
            r = RunReader(p)
        except RunLogError as e:
            sys.exit(f"error: {e}")
        with r:
            if r.n_islands > 1:
                sys.exit(f"error: {p}: an island run; scaling.py reads one-population runs")
            if r.generations == 0:
                sys.exit(f"error: {p}: no committed generation")
            setups.add(_setup(r))
            if len(setups) > 1:
                sys.exit(
                    f"error: {p}: another problem, GA or cache than the runs before it; "
                    "give the runs of one job (any rank counts and populations)"
                )
            pop = r.population(0)
            t = r.timing()
            counts = sorted({int(c) for c in t.get("n_ranks", [r.attrs["n_ranks"]])})
            if len(counts) > 1:
                sys.exit(
                    f"error: {p}: resumed on another number of ranks (its generations ran "
                    f"on {', '.join(map(str, counts))}); give runs made on one rank count"
                )
            rows.append(
                {
                    "file": Path(p).name,
                    "ranks": counts[0],
                    "population": int(pop["genomes"].shape[1]),
                    "seconds": float(pop["wall_time"].sum()),
                    "generations": r.generations,
                    "analyses": int(pop["new_analyses"].sum()),
                    "busy": t["rank_busy"].sum(axis=0),
                    "comm": t["rank_comm"].sum(axis=0),
                    "idle": t["rank_idle"].sum(axis=0),
                    "designs": t["rank_designs"].sum(axis=0),
                    "master": float(t["master_overhead"].mean()),
                }
            )
    return sorted(rows, key=lambda r: r["ranks"])


def measure_message_seconds() -> float:
    """Round trip of a task and its result between two ranks, with this environment's MPI."""
    out = subprocess.run(
        [*mpiexec(), "-n", "2", sys.executable, "-m", "distga.parallel.pingpong"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])["task_roundtrip_s"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument(
        "--msg-seconds",
        type=float,
        default=None,
        help="task round trip [s] (default: measured now with mpiexec -n 2)",
    )
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)
    plt = pyplot()
    rows = load(args.runs)
    out_dir(args.out)
    ranks = np.array([r["ranks"] for r in rows])
    base = rows[0]
    # throughput against the first run's: analyses a second, per rank of the first run. A
    # fixed job (strong scaling) gives t1 / tn; a population scaled with the ranks (weak
    # scaling) the scaled speedup n t1 / tn
    rate = np.array([r["analyses"] / r["seconds"] for r in rows])
    speedup = rate / rate[0] * base["ranks"]
    eff = speedup / ranks
    weak = len({r["population"] for r in rows}) > 1
    # Amdahl's fit on the time the first run's work would take at each speedup
    s = amdahl_fit(ranks, base["seconds"] * base["ranks"] / speedup)
    t_msg = args.msg_seconds if args.msg_seconds is not None else measure_message_seconds()
    per_gen = base["analyses"] / base["generations"]
    t_a = float(base["busy"].sum() / max(base["designs"].sum(), 1))
    fig_in = Figures(
        t_analysis=t_a, t_master=base["master"], t_msg=t_msg, analyses=int(round(per_gen))
    )
    grid = np.unique(np.concatenate([ranks, np.geomspace(1, max(1024, ranks.max()), 40)]))

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    ax[0].plot(ranks, speedup, "o-", label="measured")
    ax[0].plot(
        grid[grid <= max(ranks.max(), 2) * 2],
        grid[grid <= max(ranks.max(), 2) * 2],
        "k--",
        lw=0.8,
        label="ideal",
    )
    g2 = grid[grid <= max(ranks.max(), 2) * 2]
    ax[0].plot(g2, amdahl_speedup(s, g2), ":", label=f"Amdahl, serial fraction {s:.3f}")
    ax[0].plot(g2, g2 * efficiency(fig_in, g2), "-.", label="master/worker model")
    ax[0].set(
        xlabel="ranks",
        ylabel="speedup",
        title=args.title or ("weak scaling (population x ranks)" if weak else "strong scaling"),
    )
    ax[0].legend(fontsize=8)
    ax[1].semilogx(grid, efficiency(fig_in, grid), "-.", label="model, 1 population")
    for k in (4, 16):
        gk = grid[grid >= k]
        ax[1].semilogx(gk, efficiency(fig_in, gk, islands=k), label=f"model, {k} islands")
    ax[1].semilogx(ranks, eff, "o", color="C0", label="measured")
    ax[1].set(xlabel="ranks", ylabel="parallel efficiency", ylim=(0, 1.05))
    ax[1].legend(fontsize=8)
    big = rows[-1]
    idx = np.arange(big["ranks"])
    ax[2].bar(idx, big["busy"], label="busy (analysis)")
    ax[2].bar(idx, big["comm"], bottom=big["busy"], label="communication")
    ax[2].bar(idx, big["idle"], bottom=big["busy"] + big["comm"], label="idle")
    ax[2].set(
        xlabel="rank", ylabel="seconds", title=f"{big['ranks']} ranks: time per rank", xticks=idx
    )
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "scaling.png", dpi=100)

    lines = [
        f"# Scaling: {args.title or rows[0]['file']}",
        "",
        "weak scaling: the speedup is the scaled one, n t1 / tn, from the analyses a second"
        if weak
        else "strong scaling: the speedup is t1 / tn (from the analyses a second)",
        "",
        "| ranks | population | seconds | speedup | efficiency | busy s | comm s | idle s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r, sp, e in zip(rows, speedup, eff):
        lines.append(
            f"| {r['ranks']} | {r['population']} | {r['seconds']:.3f} | {sp:.2f} | {e:.2f} | "
            f"{r['busy'].sum():.3f} | {r['comm'].sum():.4f} | {r['idle'].sum():.3f} |"
        )
    lines += [
        "",
        f"Amdahl serial fraction {s:.4f}. Model inputs: analysis {t_a * 1e3:.3f} ms, "
        f"master {fig_in.t_master * 1e6:.0f} us a generation, task round trip "
        f"{t_msg * 1e6:.1f} us, {fig_in.analyses} analyses a generation; the master "
        f"saturates beyond about {master_bound_ranks(fig_in):.0f} ranks "
        f"(1 population).",
        "",
        "| ranks | model efficiency, 1 population | 4 islands | 16 islands |",
        "| --- | --- | --- | --- |",
    ]
    for n in PREDICT:
        e1 = float(efficiency(fig_in, n))
        e4 = float(efficiency(fig_in, n, islands=4))
        e16 = float(efficiency(fig_in, n, islands=16))
        lines.append(f"| {n} | {e1:.2f} | {e4:.2f} | {e16:.2f} |")
    (args.out / "scaling.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
