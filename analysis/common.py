"""Helpers shared by the analysis scripts: loading runs, the paper's printed numbers, tables.

Runs are read only through ``distga.runlog.RunReader`` (never the HDF5 file directly), so
a finished, running or killed run can be analysed alike: only committed generations count.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from distga.config import Job, job_from_text
from distga.model.params import ACTIVE_NAMES, LAMBDAS, PASSIVE_NAMES
from distga.problems.suspension import profile_maxima
from distga.runlog import DAMAGED, RunLogError, RunReader, read_retrying

FINISHED = ("converged", "max_generations", "target_reached")

# ---- the seed paper's printed numbers (Baumal, McPhee, Calamai 1998) -------------------------
# Table 2, active designs (k1, c1, k3, c3, cr, k4, c4, cf), peak |q1''| per road profile
# [m/s^2], generations, analyses and CPU time [s] of the five runs.
TABLE2 = {
    "paper run 1": ([8756, 484, 123979, 875, 140101, 57264, 875, 106744], (0.3850, 0.3786)),
    "paper run 2": ([8756, 484, 117307, 875, 133847, 55040, 875, 106744], (0.3738, 0.3714)),
    "paper run 3": ([8756, 484, 88397, 1293, 98405, 57264, 875, 112999], (0.3748, 0.3829)),
    "paper run 4": ([12510, 350, 68383, 875, 79641, 72831, 875, 140101], (0.3650, 0.3706)),
    "paper run 5": ([12510, 350, 108412, 875, 123423, 63935, 875, 123423], (0.3662, 0.3705)),
}
TABLE2_STATS = {  # generations, analyses, CPU time [s]
    "paper run 1": (53, 3185, 860),
    "paper run 2": (47, 2605, 700),
    "paper run 3": (38, 2223, 595),
    "paper run 4": (59, 2660, 715),
    "paper run 5": (57, 2558, 687),
}
# Table 3, passive designs (k1, c1, k3, c3, k4, c4); "generations" of the gradient
# projection method are its iterations; its CPU time was not printed.
TABLE3 = {
    "paper gradient projection": ([8756, 1564, 35025, 6622, 35025, 8042], (3.19, 3.30)),
    "paper GA (search table)": ([63796, 751, 72831, 3169, 35025, 1918], (3.17, 3.12)),
    "paper GA (no table)": ([63796, 751, 72831, 3169, 35025, 1918], (3.17, 3.12)),
}
TABLE3_STATS = {
    "paper gradient projection": (40, 40, None),
    "paper GA (search table)": (25, 1436, 321),
    "paper GA (no table)": (25, 2500, 630),
}


def paper_columns(variant: str) -> list[dict]:
    """The paper's runs for a variant as dicts like ``Run.summary()``: Table 2 or Table 3."""
    table, stats, names = (
        (TABLE2, TABLE2_STATS, ACTIVE_NAMES)
        if variant == "active"
        else (TABLE3, TABLE3_STATS, PASSIVE_NAMES)
    )
    out = []
    for label, (design, peaks) in table.items():
        g, n, cpu = stats[label]
        out.append(
            {
                "label": label,
                "design": dict(zip(names, design)),
                "peaks": tuple(peaks),
                "f": max(peaks),
                "feasible": True,
                "generations": g,
                "analyses": n,
                "wall_s": cpu,
            }
        )
    return out


# ---- runs ------------------------------------------------------------------------------------
@dataclass
class Run:
    """Everything an analysis needs from one run log, read into memory."""

    path: Path
    label: str
    attrs: dict
    job: Job
    names: list[str]
    generations: int
    n_islands: int
    status: str
    pops: list[dict]
    best: dict

    @property
    def seed(self) -> int:
        return int(self.attrs["seed"])

    @property
    def variant(self) -> str:
        """The suspension's variant (active, passive), or the problem's kind for others."""
        p = self.job.values["problem"]
        return p["variant"] if p["kind"] == "suspension" else p["kind"]

    def job_key(self, *without: str) -> str:
        """The resolved job apart from the top-level keys or sections ``without``."""
        values = {k: v for k, v in self.job.values.items() if k not in without}
        return repr(sorted(values.items()))

    @property
    def setup(self) -> str:
        """The job apart from its seed (and the parallel layout, which changes no result):
        runs with the same setup are seeds of one study."""
        return self.job_key("seed", "parallel")

    @property
    def scope(self) -> str:
        return self.job.values["cache"]["scope"]

    @property
    def name(self) -> str:
        return self.job.values["name"] or self.path.stem

    @property
    def analyses(self) -> int:
        return int(sum(int(p["new_analyses"].sum()) for p in self.pops))

    @property
    def wall(self) -> float:
        # one generation row is one step of every island, so island 0 holds the run's time
        return float(self.pops[0]["wall_time"].sum())

    @property
    def profile_peaks(self) -> tuple[float, ...]:
        """The best design's peak of each road profile (a suspension run's logged peaks
        are each profile's local maxima, largest first, where ``problem.peaks = "local"``)."""
        kind = self.job.values["problem"].get("peaks", "profiles")
        return tuple(float(v) for v in profile_maxima(self.best["peaks"], kind))

    def summary(self) -> dict:
        b = self.best
        return {
            "label": self.label,
            "design": dict(zip(self.names, (float(v) for v in b["design"]))),
            "peaks": self.profile_peaks,
            "f": float(b["objective"]),
            "feasible": bool(b["feasible"]),
            "generations": self.generations,
            "analyses": self.analyses,
            "wall_s": self.wall,
        }


def load_run(path, label: str | None = None) -> Run:
    """A run log's committed generations; ``RunLogError`` for any file that is not a
    readable run log (damaged, or a stored job this version cannot read)."""
    path = Path(path)
    try:
        return read_retrying(path, lambda: _read_one(path, label))
    except RunLogError:
        raise
    except DAMAGED as e:  # a JobError of the stored job too (a ValueError)
        raise RunLogError(
            f"{path}: cannot be read as a run log ({type(e).__name__}: {e})"
        ) from None


def _read_one(path: Path, label: str | None) -> Run:
    with RunReader(path) as r:
        return _read_run(r, path, label)


def _read_run(r: RunReader, path: Path, label: str | None) -> Run:
    int(r.attrs["seed"])  # what the tables read later: missing is a damaged log
    pops = [r.population(i) for i in range(r.n_islands)]
    r.check_sums(pops)  # a corrupted generation is named, not analysed
    return Run(
        path=path,
        label=label or path.stem,
        attrs=dict(r.attrs),
        job=job_from_text(r.job, source=f"{path} (stored job)", stored=True),
        names=r.names,
        generations=r.generations,
        n_islands=r.n_islands,
        status=r.status,
        pops=pops,
        best=r.best(),
    )


def unique_labels(paths: list[Path]) -> list[str]:
    """Each path's shortest tail of folders and file stem that no other path shares
    (the stem alone where it is unique); a file given twice gets ``#2``, ``#3``..."""
    parts = [(*p.resolve().parent.parts, p.stem) for p in paths]
    labels = []
    for pt in parts:
        k = 1
        while k < len(pt) and any(o != pt and o[-k:] == pt[-k:] for o in parts):
            k += 1
        labels.append("/".join(pt[-k:]).lstrip("/"))
    seen: dict[str, int] = {}
    for i, label in enumerate(labels):
        seen[label] = seen.get(label, 0) + 1
        if seen[label] > 1:
            labels[i] = f"{label} #{seen[label]}"
    return labels


def load_runs(paths, skip_empty: bool = True) -> list[Run]:
    """Load run logs, labelled by ``unique_labels``; a run without a committed generation
    (killed before its first) is skipped with a note on stderr, and none left is an error."""
    paths = [Path(p) for p in paths]
    runs, seen = [], set()
    for p, label in zip(paths, unique_labels(paths)):
        if p.resolve() in seen:
            print(f"note: skipped {p}: given twice", file=sys.stderr)
            continue
        seen.add(p.resolve())
        try:
            run = load_run(p, label)
        except RunLogError as e:
            sys.exit(f"error: {e}")
        if skip_empty and run.generations == 0:
            print(f"note: skipped {p}: no committed generation ({run.status})", file=sys.stderr)
            continue
        runs.append(run)
    if not runs:
        sys.exit("error: no run with a committed generation among the files given")
    return runs


def setup_labels(names: list[str]) -> list[str]:
    """``names`` of groups, each one that several groups share numbered ``(setup k)``:
    the same job name with other overrides."""
    return [
        f"{n} (setup {names[: i + 1].count(n)})" if names.count(n) > 1 else n
        for i, n in enumerate(names)
    ]


def skip(run: Run, why: str) -> None:
    print(f"note: skipped {run.path}: {why}", file=sys.stderr)


def best_track(pop: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per generation: f of the best-fitness design and whether it is feasible."""
    g = np.arange(len(pop["best_index"]))
    i = pop["best_index"]
    feasible = np.all(pop["constraints"][g, i] <= 0.0, axis=1) & ~pop["diverged"][g, i]
    return pop["objective"][g, i], feasible


def profile_label(k: int) -> str:
    return f"profile {k + 1} (lambda = {LAMBDAS[k]:g} m)"


# ---- output ----------------------------------------------------------------------------------
def parser(doc: str, runs: bool = True) -> argparse.ArgumentParser:
    """An argparse parser with the script's docstring, RUN.h5 arguments and ``--out DIR``."""
    p = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    if runs:
        p.add_argument("runs", nargs="+", metavar="RUN.h5", help="run log(s)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    return p


def out_dir(path: Path, label: str = "--out") -> Path:
    """The output folder, made if missing; a file of that name, or a folder that cannot
    be made, is a one-line error."""
    if path.exists() and not path.is_dir():
        sys.exit(f"error: {label} {path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        sys.exit(f"error: {label} {path}: cannot make the folder ({e.strerror})")
    return path


def mpiexec() -> list[str]:
    """This environment's ``mpiexec`` (``distga.mpiexec.mpiexec_command``: the one
    beside this Python, else the one on PATH, with the flags Open MPI needs here)."""
    from distga.mpiexec import mpiexec_command

    cmd = mpiexec_command()
    if cmd is None:
        sys.exit("error: no mpiexec beside this Python or on PATH (needed for --ranks > 1)")
    return cmd


def distga_command(ranks: int = 1) -> list[str]:
    """The command that runs ``distga`` with this Python, under ``mpiexec -n ranks``
    when ``ranks > 1``."""
    cmd = [sys.executable, "-m", "distga"]
    return cmd if ranks <= 1 else [*mpiexec(), "-n", str(ranks), *cmd]


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} is out of range; allowed: an integer >= 1")
    return v


PLOTS_INSTALL = "pip install -e '.[plots]' (from the repository root) or pip install matplotlib"


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed). Without matplotlib: one
    line saying how to install it, exit 2 (the figures' scripts call this first)."""
    try:
        import matplotlib
    except ModuleNotFoundError as e:
        print(
            f"error: the figures need matplotlib ({e}); install it with: {PLOTS_INSTALL}",
            file=sys.stderr,
        )
        raise SystemExit(2) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


def cell(v, digits: int = 6) -> str:
    """A Markdown table cell: floats to ``digits`` significant digits, None as a dash."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, float | np.floating):
        return f"{float(v):.{digits}g}"
    return str(v)


def plain(v):
    """A CSV value at full precision (Python floats print round-trip exact)."""
    if isinstance(v, np.generic):
        return v.item()
    return "" if v is None else v


def markdown(header: list, rows: list[list], digits: int = 6) -> str:
    lines = ["| " + " | ".join(str(h) for h in header) + " |"]
    lines.append("| " + " | ".join("---" for _ in header) + " |")
    lines += ["| " + " | ".join(cell(v, digits) for v in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, header: list, rows: list[list]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows([plain(v) for v in r] for r in rows)
    print(f"wrote {path}")


def write_text(path: Path, text: str) -> None:
    path.write_text(text)
    print(f"wrote {path}")
