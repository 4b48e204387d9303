"""The hybrid against the paper GA and two pymoo peers, at equal analyses (issue: better
designs). For seeds 1..N and each variant (active, passive) it runs, through ``distga run``:
the paper GA (jobs/paper-*.toml), the paper GA given the hybrid's budget (population
``--big-population``), and the hybrid (jobs/hybrid-*.toml); then pymoo's DE (DE/rand/1/bin,
population 20, continuous box) and pymoo's GA on the 64-level integer grid, each given the
hybrid's median analyses, on the same ``SuspensionProblem``. Writes hybrid_study.md and
.csv (per optimiser: median and best f of the strictly feasible final design, analyses)
and hybrid_convergence.png (median over seeds of the best feasible f against analyses).
Needs the ``study`` extra: pip install -e '.[study]'.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from common import distga_command, markdown, out_dir, parser, pyplot, save_figure, write_csv

from distga.runlog import RunReader

REPO = Path(__file__).resolve().parents[1]


def best_so_far(analyses: np.ndarray, f: np.ndarray, feasible: np.ndarray):
    """(analyses, best feasible f so far) step points; inf before the first feasible."""
    f = np.where(feasible, f, np.inf)
    return np.cumsum(analyses), np.minimum.accumulate(f)


def distga_curve(path: Path) -> dict:
    """A run's final grid and refined designs and its best-so-far curve (every phase)."""
    with RunReader(path) as r:
        d = r.population(0)
        feasible = np.all(d["constraints"] <= 0, axis=2) & ~d["diverged"]
        gen_f = np.where(feasible, d["objective"], np.inf).min(axis=1)
        steps = [(int(n), f) for n, f in zip(d["new_analyses"], gen_f)]
        rows = r.refinement()
        if rows is not None:
            feas = rows["feasible"]
            steps += [
                (int(a), f if ok else np.inf)
                for a, f, ok in zip(rows["analysed"], rows["objective"], feas)
            ]
        n, f = best_so_far(*(np.array(x) for x in zip(*steps)), np.ones(len(steps), bool))
        best, refined = r.best(), r.refined()
        return {
            "grid": best["objective"] if best["feasible"] else np.inf,
            "refined": refined["objective"] if refined and refined["feasible"] else np.nan,
            "analyses": r.analyses,
            "curve": (n, f),
        }


def run_distga(job: str, out: Path, seed: int, sets: list[str]) -> dict:
    if not out.exists():
        argv = ["run", str(REPO / "jobs" / job), "--out", str(out), "--seed", str(seed)]
        subprocess.run(distga_command() + argv + ["--quiet", *sets], check=True)
    return distga_curve(out)


def pymoo_run(variant: str, seed: int, budget: int, integer: bool) -> dict:
    """pymoo's DE on the box, or its GA on the grid, for ``budget`` analyses."""
    from pymoo.algorithms.soo.nonconvex.de import DE
    from pymoo.algorithms.soo.nonconvex.ga import GA
    from pymoo.core.callback import Callback
    from pymoo.core.problem import Problem
    from pymoo.operators.crossover.sbx import SBX
    from pymoo.operators.mutation.pm import PM
    from pymoo.operators.repair.rounding import RoundingRepair
    from pymoo.operators.sampling.rnd import IntegerRandomSampling
    from pymoo.optimize import minimize

    from distga.problems import SuspensionProblem

    sp = SuspensionProblem(variant=variant)

    class Suspension(Problem):
        def __init__(self):
            lo, hi = (
                (np.zeros(sp.n_var), np.full(sp.n_var, 63)) if integer else (sp.lower, sp.upper)
            )
            super().__init__(n_var=sp.n_var, n_obj=1, n_ieq_constr=6, xl=lo, xu=hi)

        def _evaluate(self, X, out, *args, **kwargs):
            X = sp.lower + (sp.upper - sp.lower) * X / 63 if integer else X
            e = sp.evaluate(X)
            out["F"], out["G"] = e.objective, e.constraints

    curve = []

    class Track(Callback):
        def notify(self, algorithm):
            opt = algorithm.opt[0]
            ok = opt.CV[0] <= 0 and np.all(opt.G <= 0)
            curve.append((algorithm.evaluator.n_eval, float(opt.F[0]) if ok else np.inf))

    if integer:
        algo = GA(
            pop_size=50,
            sampling=IntegerRandomSampling(),
            eliminate_duplicates=True,
            crossover=SBX(prob=1.0, eta=3.0, vtype=float, repair=RoundingRepair()),
            mutation=PM(prob=1.0, eta=3.0, vtype=float, repair=RoundingRepair()),
        )
    else:
        algo = DE(pop_size=20, variant="DE/rand/1/bin")
    res = minimize(Suspension(), algo, ("n_evals", budget), seed=seed, callback=Track())
    feasible = res.X is not None and np.all(res.G <= 0)
    n, f = (np.array(x) for x in zip(*curve))
    return {
        "grid": np.nan,
        "refined": float(res.F[0]) if feasible else np.inf,
        "analyses": int(res.algorithm.evaluator.n_eval),
        "curve": (n, np.minimum.accumulate(f)),
    }


def median_curve(curves: list, grid: np.ndarray) -> np.ndarray:
    """The median over runs of each best-so-far curve, read at ``grid`` analyses."""
    at = []
    for n, f in curves:
        i = np.searchsorted(n, grid, side="right") - 1
        at.append(np.where(i >= 0, f[np.maximum(i, 0)], np.inf))
    return np.median(np.array(at), axis=0)


def study(variant: str, seeds: range, logs: Path, big: int) -> dict[str, list[dict]]:
    arms = {
        "paper GA": lambda s: run_distga(
            f"paper-{variant}.toml", logs / f"paper-{variant}-{s}.h5", s, []
        ),
        "paper GA, hybrid's budget": lambda s: run_distga(
            f"paper-{variant}.toml",
            logs / f"paper-{variant}-big-{s}.h5",
            s,
            ["--set", f"ga.population={big}"],
        ),
        "hybrid": lambda s: run_distga(
            f"hybrid-{variant}.toml", logs / f"hybrid-{variant}-{s}.h5", s, []
        ),
    }
    out = {name: [arm(s) for s in seeds] for name, arm in arms.items()}
    budget = int(np.median([r["analyses"] for r in out["hybrid"]]))
    out["pymoo DE (box)"] = [pymoo_run(variant, s, budget, False) for s in seeds]
    out["pymoo GA (grid)"] = [pymoo_run(variant, s, budget, True) for s in seeds]
    return out


def grid_median(values: list[float]) -> float:
    """The median of the runs' grid designs; NaN for peers that have none."""
    v = np.asarray(values, float)
    return float(np.median(v[np.isfinite(v)])) if np.isfinite(v).any() else float("nan")


def main() -> None:
    p = parser(__doc__, runs=False)
    p.add_argument("--seeds", type=int, default=10, help="seeds 1..N (default 10)")
    p.add_argument("--logs", type=Path, default=Path("runs/hybrid-study"), help="run logs")
    p.add_argument("--big-population", type=int, default=200)
    args = p.parse_args()
    try:
        import pymoo  # noqa: F401
    except ModuleNotFoundError:
        sys.exit("error: the study needs pymoo: pip install -e '.[study]'")
    out, logs = out_dir(args.out), out_dir(args.logs, "--logs")
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = []
    for ax, variant in zip(axes, ("active", "passive")):
        results = study(variant, range(1, args.seeds + 1), logs, args.big_population)
        grid = np.arange(0, 6001, 25)
        for name, runs in results.items():
            final = np.array(
                [r["refined"] if np.isfinite(r["refined"]) else r["grid"] for r in runs]
            )
            rows.append(
                [
                    variant,
                    name,
                    float(np.median(final)),
                    float(final.min()),
                    grid_median([r["grid"] for r in runs]),
                    int(np.median([r["analyses"] for r in runs])),
                    len(runs),
                ]
            )
            ax.plot(grid, median_curve([r["curve"] for r in runs], grid), label=name)
        ax.set(
            title=f"{variant}: median over seeds",
            xlabel="analyses",
            ylabel="best feasible f so far [m/s$^2$]",
        )
        lo = min(r[3] for r in rows if r[0] == variant)
        ax.set_ylim(lo * 0.995, lo * 1.12)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, out / "hybrid_convergence.png")
    header = [
        "variant",
        "optimiser",
        "median f",
        "best f",
        "median grid f",
        "median analyses",
        "seeds",
    ]
    write_csv(out / "hybrid_study.csv", header, rows)
    (out / "hybrid_study.md").write_text(markdown(header, rows, digits=5) + "\n")
    print(markdown(header, rows, digits=5))


if __name__ == "__main__":
    main()
