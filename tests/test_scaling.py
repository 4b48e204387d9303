"""The performance model, the scaling runner and its plots (tiny runs, 1 and 2 ranks)."""

import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
from mpi_util import REPO

from distga.perfmodel import (
    Figures,
    amdahl_fit,
    amdahl_speedup,
    efficiency,
    generation_time,
    master_bound_ranks,
)


def test_amdahl_fit_recovers_the_serial_fraction():
    n = np.array([1, 2, 4, 8, 16])
    t = 10.0 * (0.07 + 0.93 / n)
    assert abs(amdahl_fit(n, t) - 0.07) < 1e-12
    assert np.allclose(amdahl_speedup(0.07, n), t[0] / t)


def test_master_worker_model_limits():
    f = Figures(t_analysis=1e-3, t_master=1e-3, t_msg=2e-5, analyses=100)
    # one rank: the master's time plus all the work
    assert generation_time(f, 1) == pytest.approx(1e-3 + 0.1)
    e = efficiency(f, np.array([1, 2, 16, 1024]))
    assert e[0] == pytest.approx(1.0) and (np.diff(e) < 0).all()
    # past n* the master's message handling sets the pace: time stops falling
    nstar = master_bound_ranks(f)
    assert nstar == pytest.approx(0.1 / (13 * 2e-5))
    # many ranks: a generation cannot end before its last chunk (half a chunk on average)
    assert generation_time(f, 1e9) == pytest.approx(1e-3 + 0.5 * 8 * 1e-3, rel=1e-6)
    # messages dearer than analyses: the master's hand-out sets the pace
    g = Figures(t_analysis=1e-6, t_master=0.0, t_msg=1e-4, analyses=100)
    assert generation_time(g, 2) == generation_time(g, 64) == pytest.approx(13e-4)
    # islands multiply the work and the master time alike but split the messages
    assert master_bound_ranks(f, islands=4) == pytest.approx(4 * nstar)
    # and the same per-generation tail is spread over k times the work
    assert efficiency(f, 64, islands=4) > efficiency(f, 64)


@pytest.mark.mpi
def test_scaling_runner_and_plots(tmp_path):
    out = tmp_path / "sc"
    r = subprocess.run(
        [
            sys.executable,
            str(REPO / "analysis" / "scaling_run.py"),
            "--job",
            str(REPO / "jobs" / "scaling-cost.toml"),
            "--ranks",
            "1",
            "2",
            "--out-dir",
            str(out),
            "--set",
            "problem.repeat=1",
            "--set",
            "ga.max_generations=3",
            "--set",
            "ga.population=32",
            "--ceiling",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    rows = json.loads((out / "strong-summary.json").read_text())
    assert [x["ranks"] for x in rows] == [1, 2]
    assert len(rows[1]["ceilings"]) == 1 and rows[1]["ceilings"][0] > 0  # one a repeat
    assert rows[1]["of_ceiling"] > 0 and "of ceiling" in r.stdout
    assert all(x["analyses"] == 3 * 32 for x in rows)  # no cache: a fixed workload
    # the whole command (start-up and exit included) takes longer than its generations
    assert all(x["command_seconds"] > x["seconds"] > 0 for x in rows)
    assert "command s" in r.stdout
    r = subprocess.run(
        [
            sys.executable,
            str(REPO / "analysis" / "scaling.py"),
            str(out / "strong-n1.h5"),
            str(out / "strong-n2.h5"),
            "--out",
            str(out),
            "--msg-seconds",
            "2e-5",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    assert (out / "scaling.png").stat().st_size > 10_000
    md = (out / "scaling.md").read_text()
    assert "| 1024 |" in md and "serial fraction" in md
    speedup = rows[0]["seconds"] / rows[1]["seconds"]
    assert f"{speedup:.2f}" in md


@pytest.mark.mpi
def test_weak_scaling_reads_the_scaled_speedup_and_mixed_rank_runs_are_refused(tmp_path):
    out = tmp_path / "wk"
    sweep = [sys.executable, str(REPO / "analysis" / "scaling_run.py")]
    sweep += ["--job", str(REPO / "jobs" / "scaling-cost.toml"), "--ranks", "1", "2", "--weak"]
    sweep += ["--out-dir", str(out), "--set", "problem.repeat=1", "--set", "ga.max_generations=3"]
    sweep += ["--set", "ga.population=16"]
    r = subprocess.run(sweep, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stderr
    rows = json.loads((out / "weak-summary.json").read_text())
    assert [x["population"] for x in rows] == [16, 32]
    read = [sys.executable, str(REPO / "analysis" / "scaling.py")]
    read += [str(out / "weak-n1.h5"), str(out / "weak-n2.h5"), "--msg-seconds", "2e-5"]
    r = subprocess.run([*read, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    md = (out / "scaling.md").read_text()
    assert "weak scaling" in md and f"| 2 | 32 | {rows[1]['seconds']:.3f} | " in md
    # the scaled speedup, as scaling_run.py gives it (the analyses a second, doubled work)
    assert f"| {rows[1]['speedup']:.2f} | {rows[1]['efficiency']:.2f} |" in md
    mixed = out / "mixed.h5"
    shutil.copy(out / "weak-n2.h5", mixed)
    with h5py.File(mixed, "r+") as f:
        f["timing/n_ranks"][0] = 1  # as if resumed on another rank count
    r = subprocess.run(
        [*read[:2], str(mixed), "--out", str(out), "--msg-seconds", "2e-5"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode != 0 and "resumed on another number of ranks" in r.stderr
