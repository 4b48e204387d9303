"""A resume's start-up against a fresh run's, for a long log of one job.

Makes once (kept in ``--out-dir``) a log of ``--generations`` generations of the job
(``max_generations`` that many and ``stop_share = 1.0``, so that it never converges
first), marks it interrupted with room for ``--more`` generations, then times the whole
command of a fresh run of ``--more`` generations and of the resume of a copy of the long
log (which adds as many), interleaved over ``--repeats``, on each rank count. Prints the
medians and their difference, the resume's extra start-up: reading the log and
rebuilding the cache from it. Figures are printed, not checked.

    python analysis/resume_startup.py --generations 20000 --ranks 1 2 --out-dir runs/resume
"""

from __future__ import annotations

import argparse
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import distga_command, out_dir, positive_int

from distga.config import job_from_text
from distga.runlog import RunReader, RunWriter

REPO = Path(__file__).resolve().parents[1]


def long_log(job: str, generations: int, more: int, folder: Path) -> Path:
    """The job's log of ``generations`` generations, interrupted, ``more`` to go (made
    once: a run of the paper job's 20,000 takes a few minutes)."""
    path = folder / f"long-{generations}.h5"
    if path.exists():
        return path
    made = folder / f".long-{generations}.making.h5"
    cmd = distga_command() + ["run", job, "--out", str(made), "--overwrite", "--quiet"]
    cmd += ["--set", f"ga.max_generations={generations}", "--set", "ga.stop_share=1.0"]
    subprocess.run(cmd, check=True)
    with RunReader(made) as r:
        text = r.job
    longer = job_from_text(text, [f"ga.max_generations={generations + more}"], stored=True)
    w = RunWriter.reopen(made, attrs={"job": longer.text()})
    w.set_status("interrupted", "signal")
    w.close()
    made.rename(path)
    return path


def timed(cmd: list[str]) -> tuple[float, float]:
    """The command's wall seconds and its processes' CPU seconds (user and system, the
    ranks' and the writer's: what a busy machine inflates the least)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return wall, cpu


def measure(job: str, long: Path, more: int, ranks: int, repeats: int, folder: Path) -> dict:
    """Medians of the whole command's wall and CPU seconds, fresh and resumed, on
    ``ranks`` ranks."""
    fresh, resumed = [], []
    base = distga_command(ranks)
    for _ in range(repeats):
        out = folder / f"fresh-{ranks}.h5"
        cmd = base + ["run", job, "--out", str(out), "--overwrite", "--quiet"]
        fresh.append(timed(cmd + ["--set", f"ga.max_generations={more}"]))
        work = folder / f"resumed-{ranks}.h5"
        shutil.copyfile(long, work)
        resumed.append(timed(base + ["resume", str(work), "--quiet"]))
    return {
        key: [statistics.median(t[i] for t in got) for i in (0, 1)]
        for key, got in (("fresh", fresh), ("resumed", resumed))
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--job", default=str(REPO / "jobs" / "paper-active.toml"))
    p.add_argument("--generations", type=positive_int, default=20000)
    p.add_argument("--more", type=positive_int, default=5, help="generations each command adds")
    p.add_argument("--ranks", type=positive_int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--out-dir", type=Path, default=Path("runs/resume"))
    args = p.parse_args(argv)
    folder = out_dir(args.out_dir, "--out-dir")
    long = long_log(args.job, args.generations, args.more, folder)
    print(f"{long.name}: wall s (CPU s of the command's processes), medians")
    print(f"{'ranks':>5s} {'fresh':>15s} {'resume':>15s} {'extra':>15s}")
    for n in args.ranks:
        m = measure(args.job, long, args.more, n, args.repeats, folder)
        cells = [*m["fresh"], *m["resumed"], *(r - f for r, f in zip(m["resumed"], m["fresh"]))]
        print(f"{n:5d}" + "".join(f" {w:7.2f} ({c:5.2f})" for w, c in zip(cells[::2], cells[1::2])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
