"""``distga compile``: numba's cache filled ahead, so that a run compiles nothing."""

import os
import subprocess

import pytest
from mpi_util import REPO, distga_cmd


def _distga(args: list[str], cache, timeout: float = 1700) -> subprocess.CompletedProcess:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    return subprocess.run(
        distga_cmd() + args, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO
    )


def _cached(cache) -> dict[str, int]:
    """Every file of the cache folder, with its size (an index grows with a new kernel)."""
    return {
        os.path.relpath(os.path.join(d, f), cache): os.path.getsize(os.path.join(d, f))
        for d, _, files in os.walk(cache)
        for f in files
    }


@pytest.mark.slow
@pytest.mark.timeout(1800)  # everything compiles once: 20-60 s on an idle core, more on a busy one
def test_compile_fills_the_cache_that_the_shipped_jobs_use(tmp_path):
    cache = tmp_path / "numba"
    r = _distga(["compile"], cache)
    assert r.returncode == 0, r.stderr
    assert f"numba cache {cache}" in r.stdout and r.stdout.rstrip().endswith("load the kernels")
    filled = _cached(cache)
    assert any(name.endswith(".nbc") for name in filled)
    for job in ("paper-active", "paper-passive", "islands-ring", "scaling-analytic"):
        out = tmp_path / f"{job}.h5"
        quick = ["--set", "ga.max_generations=3", "--quiet"]
        run = _distga(["run", f"jobs/{job}.toml", "--out", str(out), *quick], cache)
        assert run.returncode == 0, run.stderr
    assert _cached(cache) == filled  # nothing compiled, nothing added


def test_compile_of_a_bad_job_is_one_line(tmp_path):
    r = _distga(["compile", "jobs/paper-active.toml", str(tmp_path / "nope.toml")], tmp_path)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"distga: error: {tmp_path / 'nope.toml'}: job file not found"]
    assert r.stdout == ""  # checked before anything compiles
