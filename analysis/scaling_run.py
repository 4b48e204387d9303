"""Sweep MPI rank counts for one job and write one run log each.

Strong scaling keeps the job fixed; ``--weak`` multiplies the population by the
number of ranks. Prints, per rank count, the run's wall time (generations only,
without start-up and compilation), the speedup and efficiency against the
smallest rank count, the median over the repeats of the whole command's wall time
(``command s``: MPI's and the interpreters' start, the kernels' load and the exit
too), the analysis seconds summed over ranks ("busy s"), the
utilisation (busy over ranks x wall time: what the parallel layer loses to idle
and messages) and the master's time outside analysis per generation. When busy
grows with the rank count for the same analyses, the cores themselves got
slower (shared caches, memory bandwidth, a virtual machine's siblings): the
speedup then falls short of the utilisation by that factor. ``--ceiling`` measures
that factor directly, after each run: the job's analyses in n independent processes
at once against one alone (``distga.bench.core_ceiling``), the speedup perfect
parallel code would get at that moment, printed beside the runs' speedup (as the
median over the repeats of each repeat's ratio).

    python analysis/scaling_run.py --job jobs/scaling-cost.toml --ranks 1 2 --out-dir runs/scaling
    python analysis/scaling_run.py ... --launcher "srun -n {n}"          # on a cluster
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import distga_command, mpiexec, out_dir, positive_int

from distga.runlog import RunReader


def default_launcher() -> str:
    return shlex.join(mpiexec()) + " -n {n}"


def summarise(path: Path) -> dict:
    with RunReader(path) as r:
        p = r.population(0)
        t = r.timing()
        return {
            "file": str(path),
            "ranks": int(r.attrs["n_ranks"]),
            "population": int(p["genomes"].shape[1]),
            "generations": r.generations,
            "analyses": int(p["new_analyses"].sum()),
            "seconds": float(p["wall_time"].sum()),
            "master_overhead_us": 1e6 * float(t["master_overhead"].mean()),
            "busy": t["rank_busy"].sum(axis=0).tolist(),
            "comm": t["rank_comm"].sum(axis=0).tolist(),
            "idle": t["rank_idle"].sum(axis=0).tolist(),
        }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--job", required=True)
    ap.add_argument("--ranks", type=positive_int, nargs="+", default=[1, 2])
    ap.add_argument("--out-dir", required=True, type=Path)
    ap.add_argument("--launcher", default=None, help='e.g. "srun -n {n}" (default: mpiexec)')
    ap.add_argument("--weak", action="store_true", help="population = base x ranks")
    ap.add_argument("--label", default=None, help="file prefix (default strong/weak)")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument(
        "--repeats",
        type=positive_int,
        default=1,
        help="run the sweep this many times, interleaved, and keep each rank "
        "count's fastest run (shared machines are noisy)",
    )
    ap.add_argument(
        "--ceiling",
        action="store_true",
        help="after each run on n > 1 ranks, measure this machine's n-core ceiling "
        "(with --ranks starting at 1, strong scaling)",
    )
    args = ap.parse_args(argv)
    out_dir(args.out_dir, "--out-dir")
    launcher = args.launcher or default_launcher()
    label = args.label or ("weak" if args.weak else "strong")
    base_pop = None
    if args.weak:
        from distga.config import JobError, load_job

        try:
            base_pop = load_job(args.job, args.overrides).values["ga"]["population"]
        except JobError as e:
            sys.stderr.write(f"distga: error: {e}\n")
            return 2
    best: dict[int, dict] = {}
    seconds: dict[int, list[float]] = {n: [] for n in args.ranks}  # each repeat's run
    ceilings: dict[int, list[float]] = {n: [] for n in args.ranks}
    commands: dict[int, list[float]] = {n: [] for n in args.ranks}  # whole-command walls
    for rep in range(args.repeats):
        for n in args.ranks:
            out = args.out_dir / f"{label}-n{n}.h5"
            tmp = out.with_name(f"{out.stem}.try{rep}.h5")
            cmd = shlex.split(launcher.format(n=n)) + [
                *distga_command(),
                "run",
                args.job,
                "--out",
                str(tmp),
                "--overwrite",
                "--quiet",
            ]
            for o in args.overrides:
                cmd += ["--set", o]
            if args.weak:
                cmd += ["--set", f"ga.population={base_pop * n}"]
            if args.seed is not None:
                cmd += ["--seed", str(args.seed)]
            t0 = time.perf_counter()
            r = subprocess.run(cmd, capture_output=True, text=True)
            commands[n].append(time.perf_counter() - t0)
            if r.returncode != 0:
                sys.stderr.write(r.stdout + r.stderr)
                return r.returncode
            row = summarise(tmp)
            seconds[n].append(row["seconds"])
            if args.ceiling and n > 1:
                from distga.bench import core_ceiling

                c = core_ceiling(args.job, n, args.overrides, pairs=1)
                ceilings[n].append(c["ceiling"])
            if n not in best or row["seconds"] < best[n]["seconds"]:
                tmp.replace(out)
                row["file"] = str(out)
                best[n] = row
            else:
                tmp.unlink()
    rows = [best[n] for n in args.ranks]
    print(
        f"{'ranks':>5} {'pop':>6} {'analyses':>9} {'seconds':>9} {'speedup':>8} "
        f"{'eff.':>6} {'command s':>10} {'busy s':>8} {'util.':>6} {'master us/gen':>14}"
    )
    for row in rows:
        if args.weak:
            eff = rows[0]["seconds"] / row["seconds"]
            sp = eff * row["ranks"] / rows[0]["ranks"]
        else:
            sp = rows[0]["seconds"] / row["seconds"] * rows[0]["ranks"]
            eff = sp / row["ranks"]
        row.update(speedup=sp, efficiency=eff)
        row["command_seconds"] = statistics.median(commands[row["ranks"]])
        busy = sum(row["busy"])
        row["utilisation"] = busy / (row["ranks"] * row["seconds"])
        print(
            f"{row['ranks']:5d} {row['population']:6d} {row['analyses']:9d} "
            f"{row['seconds']:9.3f} {sp:8.2f} {eff:6.2f} {row['command_seconds']:10.3f} "
            f"{busy:8.3f} {row['utilisation']:6.2f} "
            f"{row['master_overhead_us']:14.0f}"
        )
    if args.ceiling and not args.weak and args.ranks[0] == 1:
        import numpy as np

        base = 1
        print(f"\neach repeat against 1 rank, median over {args.repeats} repeat(s):")
        print(f"{'ranks':>5} {'speedup':>8} {'ceiling':>8} {'of ceiling':>11}")
        for row in rows:
            n = row["ranks"]
            if n == base or not ceilings[n]:
                continue
            sp = np.array(seconds[base]) / np.array(seconds[n])
            c = np.array(ceilings[n])
            row.update(
                repeat_speedups=sp.tolist(),
                ceilings=c.tolist(),
                of_ceiling=float(np.median(sp / c)),
            )
            print(f"{n:5d} {np.median(sp):8.2f} {np.median(c):8.2f} {row['of_ceiling']:11.2f}")
    (args.out_dir / f"{label}-summary.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
