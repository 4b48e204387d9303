"""The paper's results, statistically, over ten seeds of each paper job (issue: Tables 2, 3)."""

import numpy as np
import pytest
from mpi_util import REPO

from distga.config import load_job
from distga.driver import Runner
from distga.evaluators import SerialEvaluator
from distga.problems import make_problem

SEEDS = range(1, 11)


def _study(job_name, tmp_path):
    rows = []
    for seed in SEEDS:
        job = load_job(REPO / "jobs" / f"{job_name}.toml", seed=seed)
        ev = SerialEvaluator(make_problem(job.problem_spec()))
        r = Runner(job, ev, tmp_path / f"{job_name}-{seed}.h5", quiet=True).run()
        rows.append((r.best["objective"], r.best["feasible"], r.generations, r.analyses))
    return np.array(rows, dtype=float)


@pytest.mark.slow
def test_paper_active_over_ten_seeds(tmp_path):
    a = _study("paper-active", tmp_path)
    f, feasible, gens = a[:, 0], a[:, 1], a[:, 2]
    assert feasible.all()
    assert np.median(f) <= 0.42 and f.min() <= 0.39
    assert (gens >= 20).all() and (gens <= 150).all()


@pytest.mark.slow
def test_paper_passive_over_ten_seeds(tmp_path):
    a = _study("paper-passive", tmp_path)
    f, feasible = a[:, 0], a[:, 1]
    assert feasible.all()
    assert np.median(f) <= 3.26 and f.min() <= 3.20
