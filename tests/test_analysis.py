"""analysis/: every script runs on tiny runs, writes a figure and tables equal to the run logs."""

import ast
import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from distga.runlog import RunLogError, RunReader

REPO = Path(__file__).resolve().parents[1]
ANALYSIS = REPO / "analysis"
SCRIPTS = sorted(p.stem for p in ANALYSIS.glob("*.py") if p.stem != "common")
ACTIVE = REPO / "jobs" / "paper-active.toml"
TINY = ["--set", "ga.population=20", "--set", "ga.max_generations=4"]
PNG = b"\x89PNG\r\n\x1a\n"


def script(name, *args, check=True, timeout=120):
    cmd = [sys.executable, str(ANALYSIS / f"{name}.py"), *map(str, args)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    if check:
        assert p.returncode == 0, p.stdout + p.stderr
    return p


def table(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def log(path):
    with RunReader(path) as r:
        pops = [r.population(i) for i in range(r.n_islands)]
        return {
            "generations": r.generations,
            "analyses": sum(int(p["new_analyses"].sum()) for p in pops),
            "hits": sum(int(p["cache_hits"].sum()) for p in pops),
            "wall": float(pops[0]["wall_time"].sum()),
            "best": r.best(),
            "names": r.names,
            "pops": pops,
        }


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """make_figures.py end to end on tiny jobs: seeds 1-2 of both jobs, cache set of seed 1."""
    root = tmp_path_factory.mktemp("figures")
    runs, out = root / "runs", root / "out"
    args = ["--seeds", 2, "--cache-seeds", 1, "--runs-dir", runs, "--out", out, *TINY]
    script("make_figures", *args, timeout=300)
    return runs, out


def run_path(runs: Path, label: str) -> Path:
    """The run log behind a table's run label (a file stem, or folder/stem where ambiguous)."""
    folder, _, stem = label.rpartition("/")
    return runs / (folder or "study") / f"{stem}.h5"


@pytest.mark.slow
def test_every_script_has_help():
    procs = [
        subprocess.Popen(
            [sys.executable, str(ANALYSIS / f"{s}.py"), "--help"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for s in SCRIPTS
    ]
    for s, p in zip(SCRIPTS, procs):
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0 and "usage:" in out, (s, err)
    assert {"convergence", "response", "tables", "cache_effect", "diversity"} <= set(SCRIPTS)
    assert {"study", "study_summary", "make_figures"} <= set(SCRIPTS)


def test_no_script_imports_mpi4py_or_h5py():
    for path in ANALYSIS.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                mods = [node.module or ""]
            else:
                continue
            for m in mods:
                assert m.split(".")[0] not in ("mpi4py", "h5py"), (path.name, m)
                assert not m.startswith("distga.parallel"), (path.name, m)


@pytest.mark.slow
def test_figures_and_tables_are_written(made):
    _, out = made
    for name in ("convergence", "response", "cache_effect", "diversity"):
        data = (out / f"{name}.png").read_bytes()
        assert data.startswith(PNG) and len(data) > 5000, name
    for name in ("tables", "cache_effect", "study"):
        assert "| --- |" in (out / f"{name}.md").read_text()
    for name in ("convergence", "response", "tables", "cache_effect", "diversity", "study"):
        assert len(table(out / f"{name}.csv")) > 0


@pytest.mark.slow
def test_convergence_equals_the_log(made):
    runs, out = made
    rows = table(out / "convergence.csv")
    labels = sorted({r["run"] for r in rows})
    assert labels == ["paper-active-seed1", "paper-active-seed2"]
    for label in labels:
        d = log(run_path(runs, label))
        pop = d["pops"][0]
        mine = [r for r in rows if r["run"] == label]
        assert [int(r["generation"]) for r in mine] == list(range(1, d["generations"] + 1))
        for g, r in enumerate(mine):
            i = pop["best_index"][g]
            assert float(r["best_f"]) == pop["objective"][g, i]
            feasible = bool((pop["constraints"][g, i] <= 0).all() and not pop["diverged"][g, i])
            assert r["feasible"] == str(feasible)
            obj = pop["objective"][g]
            assert float(r["median"]) == np.median(obj[np.isfinite(obj)])


@pytest.mark.slow
def test_response_equals_the_log(made):
    runs, out = made
    rows = table(out / "response.csv")
    assert sorted(r["variant"] for r in rows) == ["active", "passive"]
    for r in rows:
        best = log(run_path(runs, r["run"]))["best"]
        k = int(np.argmax(best["peaks"]))
        assert int(r["profile"]) == k + 1 and float(r["wavelength_m"]) == (24.4, 3.05)[k]
        assert float(r["peak"]) == best["peaks"][k]
        assert float(r["peak_recomputed"]) == pytest.approx(best["peaks"][k], rel=1e-9)
    # the study's best run of each variant: feasible first, then the lowest f
    for variant in ("active", "passive"):
        bests = [log(p)["best"] for p in sorted(runs.glob(f"study/*{variant}*.h5"))]
        (r,) = [r for r in rows if r["variant"] == variant]
        b = log(run_path(runs, r["run"]))["best"]
        key = [(not x["feasible"], x["objective"]) for x in bests]
        assert (not b["feasible"], b["objective"]) == min(key)


@pytest.mark.slow
def test_tables_equal_the_log(made):
    runs, out = made
    rows = table(out / "tables.csv")
    md = (out / "tables.md").read_text()
    columns = {r["column"] for r in rows}
    assert {"paper run 5", "paper GA (search table)", "paper GA (no table)"} <= columns
    ours = sorted(c for c in columns if not c.startswith("paper "))
    assert ours == [
        "cache-generation/paper-passive-seed1",
        "cache-none/paper-passive-seed1",
        "paper-active-seed1",
        "paper-active-seed2",
    ]
    for label in ours:
        d = log(run_path(runs, label))
        q = {r["quantity"]: r["value"] for r in rows if r["column"] == label}
        b = d["best"]
        for name, x in zip(d["names"], b["design"]):
            assert float(q[name]) == x
        peaks = [float(v) for k, v in q.items() if k.startswith("peak profile")]
        assert peaks == list(b["peaks"])
        assert float(q["f [m/s^2]"]) == b["objective"]
        assert int(q["generations"]) == d["generations"]
        assert int(q["analyses"]) == d["analyses"]
        assert float(q["time [s] (paper: CPU)"]) == d["wall"]
        assert f"| {b['objective']:.6g} |" in md and f"| {d['analyses']} |" in md
    paper5 = {r["quantity"]: r["value"] for r in rows if r["column"] == "paper run 5"}
    assert paper5["analyses"] == "2558" and float(paper5["f [m/s^2]"]) == 0.3705


@pytest.mark.slow
def test_cache_effect_equals_the_log(made):
    runs, out = made
    rows = table(out / "cache_effect.csv")
    for job in ("paper-active", "paper-passive"):
        mine = {r["scope"]: r for r in rows if r["group"] == f"{job} seed 1"}
        assert sorted(mine) == ["generation", "none", "run"]
        logs = {
            s: log(runs / ("study" if s == "run" else f"cache-{s}") / f"{job}-seed1.h5")
            for s in mine
        }
        for s, r in mine.items():
            d = logs[s]
            assert int(r["generations"]) == d["generations"]
            assert int(r["analyses"]) == d["analyses"] and int(r["cache hits"]) == d["hits"]
            assert float(r["wall [s]"]) == d["wall"]
            assert float(r["analyses / none"]) == d["analyses"] / logs["none"]["analyses"]
            assert r["identical history"] == "True"
        assert logs["none"]["analyses"] == 20 * logs["none"]["generations"]
    paper = [r for r in rows if r["group"].startswith("paper Table 3")]
    assert [r["analyses"] for r in paper] == ["2500", "1436"]


@pytest.mark.slow
def test_diversity_equals_the_log(made):
    runs, out = made
    rows = table(out / "diversity.csv")
    labels = {"paper-active-seed1", "paper-active-seed2", "paper-passive-seed1"}
    assert {r["run"] for r in rows} == labels
    for r in rows:
        pop = log(run_path(runs, r["run"]))["pops"][0]
        g = int(r["generation"]) - 1
        G = pop["genomes"][g]
        d = (G[:, None, :] != G[None, :, :]).sum(axis=2)
        pairs = d[np.triu_indices(len(G), 1)]
        assert float(r["mean_hamming_bits"]) == pytest.approx(pairs.mean(), rel=1e-12)
        assert float(r["best_share"]) == pop["best_share"][g]
        assert float(r["stop_share"]) == 0.3


@pytest.mark.slow
def test_study_summary_equals_the_logs(made):
    runs, out = made
    rows = table(out / "study.csv")
    for job in ("paper-active", "paper-passive"):
        logs = [log(p) for p in sorted(runs.glob(f"study/{job}-seed*.h5"))]
        assert len(logs) == 2
        values = {
            "f": [d["best"]["objective"] for d in logs],
            "generations": [d["generations"] for d in logs],
            "analyses": [d["analyses"] for d in logs],
            "wall_s": [d["wall"] for d in logs],
        }
        for key, v in values.items():
            (r,) = [r for r in rows if (r["job"], r["source"], r["quantity"]) == (job, "ours", key)]
            assert int(r["runs"]) == 2
            got = [float(r[s]) for s in ("min", "median", "max", "mean")]
            assert got == [min(v), float(np.median(v)), max(v), float(np.mean(v))]
    (r,) = [
        r for r in rows if (r["job"], r["source"], r["quantity"]) == ("paper-active", "paper", "f")
    ]
    assert int(r["runs"]) == 5 and float(r["min"]) == 0.3705 and float(r["max"]) == 0.385


@pytest.mark.slow
def test_study_skips_finished_runs_and_refuses_another_job(made, tmp_path):
    runs, _ = made
    again = script("study", "--jobs", ACTIVE, "--seeds", 2, "--out-dir", runs / "study", *TINY)
    assert again.stdout.count(": skip") == 2
    other = ["--jobs", ACTIVE, "--seeds", 1, "--out-dir", runs / "study"]
    other = script("study", *other, "--set", "ga.population=22", check=False)
    assert other.returncode != 0 and "different job" in other.stderr
    (tmp_path / "paper-active-seed1.h5").write_bytes(b"not a run log")
    fresh = script("study", "--jobs", ACTIVE, "--seeds", 1, "--out-dir", tmp_path, *TINY)
    assert ": overwrite" in fresh.stdout
    with RunReader(tmp_path / "paper-active-seed1.h5") as r:
        assert r.status in ("converged", "max_generations") and r.attrs["seed"] == 1


@pytest.mark.slow
def test_islands_run_gives_one_line_per_island(tmp_path):
    job = REPO / "jobs" / "islands-ring.toml"
    out = tmp_path / "isl.h5"
    cmd = [sys.executable, "-m", "distga", "run", str(job), "--out", str(out), "--quiet"]
    cmd += ["--set", "ga.population=10", "--set", "ga.max_generations=3"]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    script("convergence", out, "--spread", "--out", tmp_path)
    script("diversity", out, "--out", tmp_path)
    with RunReader(out) as r:
        n, g = r.n_islands, r.generations
    for name in ("convergence", "diversity"):
        rows = table(tmp_path / f"{name}.csv")
        assert sorted({int(r["population"]) for r in rows}) == list(range(n))
        assert len(rows) == n * g


@pytest.mark.slow
def test_study_resumes_an_interrupted_run(tmp_path):
    out = tmp_path / "paper-active-seed1.h5"
    sets = ["--set", "ga.max_generations=30", "--set", "problem.repeat=20"]  # ~0.1 s a generation
    cmd = [sys.executable, "-m", "distga", "run", str(ACTIVE), "--out", str(out), "--seed", "1"]
    p = subprocess.Popen(cmd + sets + ["--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            with RunReader(out) as r:
                if r.generations >= 1:
                    break
        except RunLogError:
            pass
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=60)
    with RunReader(out) as r:  # signalled after generation 1 of 30 (about 3 s)
        assert r.status == "interrupted", r.status
        done = r.generations
    resumed = script("study", "--jobs", ACTIVE, "--seeds", 1, "--out-dir", tmp_path, *sets)
    assert ": resume" in resumed.stdout
    with RunReader(out) as r:
        assert r.status == "max_generations" and r.generations == 30 > done


@pytest.mark.slow
def test_migrations_script_equals_the_log(tmp_path, job_file):
    import csv as _csv

    from distga.runlog import RunReader as _Reader

    run_log = tmp_path / "isl.h5"
    changes = {"ga": {"population": 16, "max_generations": 7}, "islands": {"migration_interval": 2}}
    job = job_file(changes, base="islands-ring")
    r = subprocess.run(
        [sys.executable, "-m", "distga", "run", str(job), "--out", str(run_log), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    out = tmp_path / "mig"
    r = subprocess.run(
        [sys.executable, str(REPO / "analysis" / "migrations.py"), str(run_log), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    assert (out / "migrations.png").stat().st_size > 5000
    with open(out / "migrations.csv") as fh:
        rows = list(_csv.DictReader(fh))
    with _Reader(run_log) as rd:
        mig = rd.migrations()
    assert len(rows) == len(mig) > 0
    for row, m in zip(rows, mig):
        assert int(row["generation"]) == m["generation"] and int(row["source"]) == m["source"]
        assert int(row["target"]) == m["target"] and float(row["objective"]) == m["objective"]


def _run(out, *args, job=ACTIVE):
    cmd = [sys.executable, "-m", "distga", "run", str(job), "--out", str(out), "--quiet", *args]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True, cwd=REPO)
    return out


@pytest.mark.slow
def test_scripts_tell_apart_or_skip_runs_they_cannot_compare(made, tmp_path):
    import h5py

    runs, _ = made
    active = runs / "study" / "paper-active-seed1.h5"
    analytic = _run(tmp_path / "analytic.h5", *TINY, "--set", 'problem.kind="analytic"')
    passive = _run(tmp_path / "pa.h5", *TINY, "--set", 'problem.variant="passive"')
    other = tmp_path / "other" / "study"
    other.mkdir(parents=True)
    twin = _run(other / "paper-active-seed1.h5", *TINY, "--set", "ga.population=22")
    empty = tmp_path / "empty.h5"  # as a run killed before its first generation reads
    empty.write_bytes(active.read_bytes())
    with h5py.File(empty, "r+") as f:
        f.attrs["generations"], f.attrs["status"] = 0, "running"

    # tables: the analytic run is skipped, the paper's rows stay in line, the twins differ
    t = script("tables", active, twin, analytic, empty, "--out", tmp_path / "t")
    assert "skipped" in t.stderr and "analytic" in t.stderr and "no committed" in t.stderr
    rows = table(tmp_path / "t" / "tables.csv")
    paper_f = [r for r in rows if r["column"] == "paper run 1" and r["quantity"] == "f [m/s^2]"]
    assert [float(r["value"]) for r in paper_f] == [0.385]
    assert (
        len(
            {r["column"] for r in rows if r["table"] == "active"}
            - {f"paper run {i}" for i in range(1, 6)}
        )
        == 2
    )  # the two paper-active-seed1 files, labelled apart

    # study summary: one job name, two variants and two populations: three groups
    script("study_summary", active, passive, twin, "--out", tmp_path / "s")
    heads = [ln for ln in (tmp_path / "s" / "study.md").read_text().splitlines() if ln[:3] == "## "]
    assert len(heads) == 3 and sum("(passive)" in h for h in heads) == 1

    # the same run twice is one row of the cache table
    c = script("cache_effect", active, active, "--out", tmp_path / "c")
    assert "skipped" in c.stderr
    assert len([r for r in table(tmp_path / "c" / "cache_effect.csv") if "seed" in r["group"]]) == 1

    # nothing to read, or the wrong kind of run: one line, non-zero
    for name, args, message in (
        ("tables", [empty], "no run with a committed generation"),
        ("migrations", [active], "not an island run"),
        ("scaling", [active, analytic, "--msg-seconds", "1e-5"], "another problem"),
        ("scaling", [tmp_path / "missing.h5", "--msg-seconds", "1e-5"], "no such file"),
        ("convergence", [active], "exists and is not a folder"),
    ):
        out = tmp_path / "t" / "tables.md" if name == "convergence" else tmp_path / "x"
        p = script(name, *args, "--out", out, check=False)
        assert p.returncode != 0 and message in p.stderr and "Traceback" not in p.stderr, p.stderr

    # the response of an analytic run: skipped; of nothing but such runs: an error
    r = script("response", active, analytic, "--out", tmp_path / "r")
    assert "skipped" in r.stderr and "analytic" in r.stderr
    assert len(table(tmp_path / "r" / "response.csv")) == 1
    p = script("response", analytic, "--out", tmp_path / "r2", check=False)
    assert p.returncode != 0 and "Traceback" not in p.stderr


@pytest.mark.slow
def test_sweep_scripts_refuse_bad_counts_and_a_file_as_out_dir(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("")
    cases = [
        ("study", ["--jobs", ACTIVE, "--seeds", 0, "--out-dir", tmp_path / "s"], "--seeds"),
        ("study", ["--jobs", ACTIVE, "--ranks", 0, "--out-dir", tmp_path / "s"], "--ranks"),
        ("study", ["--jobs", ACTIVE, "--out-dir", afile], "not a folder"),
        ("islands_study", ["--ranks", 0, "--out-dir", tmp_path / "i"], "--ranks"),
        ("islands_study", ["--seeds", 1, "--out-dir", afile], "not a folder"),
        (
            "scaling_run",
            ["--job", ACTIVE, "--repeats", 0, "--out-dir", tmp_path / "x"],
            "--repeats",
        ),
        ("scaling_run", ["--job", ACTIVE, "--ranks", 1, 0, "--out-dir", tmp_path / "x"], "--ranks"),
        ("scaling_run", ["--job", ACTIVE, "--out-dir", afile], "not a folder"),
    ]
    for name, args, message in cases:
        p = script(name, *args, check=False)
        assert p.returncode != 0 and message in p.stderr, (name, args, p.stderr)
        assert "Traceback" not in p.stderr, (name, p.stderr)
    assert not (tmp_path / "s").exists() and not (tmp_path / "x").exists()


def test_the_mpi_launcher_is_found_beside_python_then_on_path(tmp_path, monkeypatch):
    """``mpiexec_command`` (tests and the sweep scripts): the launcher beside this Python,
    else the one on PATH, with Open MPI's flags for root and oversubscription; None
    where there is none."""
    from distga.mpiexec import mpiexec_command

    def fake(folder, banner):
        folder.mkdir()
        exe = folder / "mpiexec"
        exe.write_text(f"#!/bin/sh\necho '{banner}'\n")
        exe.chmod(0o755)
        return str(exe)

    beside = fake(tmp_path / "venv", "mpiexec (OpenRTE) 4.1.6")
    on_path = fake(tmp_path / "site", "HYDRA build details: Version: 4.2.0")
    monkeypatch.setenv("PATH", str(tmp_path / "site"))
    monkeypatch.setattr(sys, "executable", str(tmp_path / "venv" / "python"))
    assert mpiexec_command() == [beside, "--allow-run-as-root", "--oversubscribe"]
    monkeypatch.setattr(sys, "executable", str(tmp_path / "nowhere" / "python"))
    assert mpiexec_command() == [on_path]
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    assert mpiexec_command() is None
    assert mpiexec_command(on_path) == [on_path]


@pytest.mark.slow
def test_scripts_refuse_damaged_logs_twins_and_bad_output_folders_in_one_line(made, tmp_path):
    import h5py

    runs, _ = made
    active = runs / "study" / "paper-active-seed1.h5"
    for name, damage in (
        ("names", lambda f: f.attrs.__delitem__("names")),
        ("best", lambda f: f.__delitem__("best")),
        ("job", lambda f: f.attrs.__setitem__("job", "[ga]\npopulation = 'x'")),
    ):
        bad = tmp_path / f"no-{name}.h5"
        bad.write_bytes(active.read_bytes())
        with h5py.File(bad, "r+") as f:
            damage(f)
        for s in ("convergence", "tables"):
            p = script(s, bad, "--out", tmp_path / "o", check=False)
            assert p.returncode != 0 and "Traceback" not in p.stderr, (name, s, p.stderr)
            assert p.stderr.strip().startswith("error:") and len(p.stderr.splitlines()) == 1
    # the same file twice is one run
    script("study_summary", active, active, "--out", tmp_path / "s")
    assert "): 1 runs (seeds 1-1)" in (tmp_path / "s" / "study.md").read_text()
    p = script("convergence", active, "--out", active / "sub", check=False)
    assert (
        p.returncode != 0 and "cannot make the folder" in p.stderr and "Traceback" not in p.stderr
    )
    # nothing the tables can use: an error, not empty tables
    analytic = _run(tmp_path / "an.h5", *TINY, "--set", 'problem.kind="analytic"')
    p = script("tables", analytic, "--out", tmp_path / "t", check=False)
    assert p.returncode != 0 and not (tmp_path / "t" / "tables.md").exists()
    # an interrupted run is no case for the cache comparison
    cut = tmp_path / "cut.h5"
    cut.write_bytes(active.read_bytes())
    with h5py.File(cut, "r+") as f:
        f.attrs["status"] = "interrupted"
    p = script("cache_effect", cut, active, "--out", tmp_path / "c")
    assert "not finished" in p.stderr


# run a script as if matplotlib were not installed: its import raises ModuleNotFoundError
WITHOUT_MATPLOTLIB = """
import runpy, sys
sys.modules["matplotlib"] = None
sys.path.insert(0, sys.argv[1])
sys.argv = sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""
FIGURE_SCRIPTS = {
    "convergence": ["missing.h5"],
    "response": ["missing.h5"],
    "diversity": ["missing.h5"],
    "cache_effect": ["missing.h5"],
    "migrations": ["missing.h5"],
    "scaling": ["missing.h5", "--msg-seconds", "1e-5"],
    "make_figures": ["--runs-dir", "runs"],
}


def without_matplotlib(name, *args, cwd):
    cmd = [sys.executable, "-c", WITHOUT_MATPLOTLIB, str(ANALYSIS), str(ANALYSIS / f"{name}.py")]
    return subprocess.run(
        [*cmd, *map(str, args)], capture_output=True, text=True, timeout=120, cwd=cwd
    )


# every figure script in one process (one interpreter's start, not seven), each in a
# folder of its own: {name: [exit code, stderr]} as JSON on stdout
EACH_WITHOUT_MATPLOTLIB = """
import contextlib, io, json, os, runpy, sys
sys.modules["matplotlib"] = None
sys.path.insert(0, sys.argv[1])
out = {}
for name, folder, *args in json.loads(sys.argv[2]):
    os.chdir(folder)
    sys.argv = [os.path.join(sys.path[0], name + ".py"), *args]
    err, code = io.StringIO(), 0
    with contextlib.redirect_stderr(err):
        try:
            runpy.run_path(sys.argv[0], run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
    out[name] = [code, err.getvalue()]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def figure_scripts_without_matplotlib(tmp_path_factory):
    """Each figure script's (folder, exit code, stderr), run as if matplotlib were missing."""
    folders = {name: tmp_path_factory.mktemp(name) for name in FIGURE_SCRIPTS}
    jobs = [[n, str(f), *FIGURE_SCRIPTS[n], "--out", str(f / "out")] for n, f in folders.items()]
    cmd = [sys.executable, "-c", EACH_WITHOUT_MATPLOTLIB, str(ANALYSIS), json.dumps(jobs)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return {n: (folders[n], *r) for n, r in json.loads(p.stdout.splitlines()[-1]).items()}


@pytest.mark.parametrize("name", sorted(FIGURE_SCRIPTS))
def test_a_figure_script_without_matplotlib_says_how_to_install_it(
    figure_scripts_without_matplotlib, name
):
    folder, code, stderr = figure_scripts_without_matplotlib[name]
    assert code == 2, stderr
    assert stderr.startswith("error:") and len(stderr.splitlines()) == 1, stderr
    assert "matplotlib" in stderr and "pip install -e '.[plots]'" in stderr
    assert list(folder.iterdir()) == []  # said before any run or output folder is made


@pytest.mark.slow
def test_the_table_scripts_need_no_matplotlib(made, tmp_path):
    runs, _ = made
    active = runs / "study" / "paper-active-seed1.h5"
    for name in ("tables", "study_summary"):
        p = without_matplotlib(name, active, "--out", tmp_path / name, cwd=REPO)
        assert p.returncode == 0, p.stderr
        assert "| --- |" in next((tmp_path / name).glob("*.md")).read_text()


@pytest.mark.slow
def test_tables_and_response_read_the_profile_peaks_of_a_local_peaks_run(tmp_path):
    plain = _run(tmp_path / "plain.h5", *TINY, "--seed", "3")
    local = _run(tmp_path / "local.h5", *TINY, "--seed", "3", "--set", 'problem.peaks="local"')
    a, b = log(plain)["best"], log(local)["best"]
    assert len(a["peaks"]) == 2 and len(b["peaks"]) == 6  # the same GA, more peaks logged
    assert np.array_equal(b["peaks"].reshape(2, 3)[:, 0], a["peaks"])
    script("tables", local, "--out", tmp_path / "t")
    rows = table(tmp_path / "t" / "tables.csv")
    q = {r["quantity"]: r["value"] for r in rows if r["column"] == "local"}
    assert [float(v) for k, v in q.items() if k.startswith("peak profile")] == list(a["peaks"])
    script("response", local, "--out", tmp_path / "r")
    (r,) = table(tmp_path / "r" / "response.csv")
    k = int(np.argmax(a["peaks"]))
    assert int(r["profile"]) == k + 1 and float(r["peak"]) == a["peaks"][k]
