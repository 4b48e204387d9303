"""The distga command, job files and the run log: behaviour and bad input."""

import json
import os
import stat

import h5py
import numpy as np
import pytest
from mpi_util import REPO, run

from distga.cli import main
from distga.config import JobError, job_from_text, load_job
from distga.runlog import RunReader

ACTIVE = str(REPO / "jobs" / "paper-active.toml")
PASSIVE = str(REPO / "jobs" / "paper-passive.toml")
QUICK = ["--set", "ga.population=30", "--set", "ga.max_generations=6", "--quiet"]


def _run(tmp_path, *extra, name="r.h5"):
    out = tmp_path / name
    code = main(["run", ACTIVE, "--out", str(out), *QUICK, *extra])
    return code, out


# soft wheel springs: no design keeps the working space
SOFT = ["--set", "problem.bounds.k3=[500, 1000]", "--set", "problem.bounds.k4=[500, 1000]"]


@pytest.mark.parametrize("extra,any_feasible", [([], True), (SOFT, False)])
def test_run_writes_the_documented_layout(tmp_path, extra, any_feasible):
    code, out = _run(tmp_path, "--seed", "3", *extra)
    assert code == 0
    with h5py.File(out, "r") as f:
        a = f.attrs
        assert a["format"] == "distga-run" and a["format_version"] == 1
        assert a["seed"] == 3 and a["n_ranks"] == 1
        assert a["status"] in ("converged", "max_generations")
        g = int(a["generations"])
        assert 1 <= g <= 6 and "[ga]" in a["job"] and "population = 30" in a["job"]
        assert "numpy" in a["versions"]
        p = f["populations/0"]
        assert p["genomes"].shape == (g, 30, 48) and p["genomes"].dtype == np.uint8
        assert p["designs"].shape == (g, 30, 8)
        for k in ("fitness", "objective"):
            assert p[k].shape == (g, 30)
        assert p["constraints"].shape == (g, 30, 6)
        for k in ("new_analyses", "cache_hits", "best_index", "wall_time"):
            assert p[k].shape == (g,)
        assert (p["new_analyses"][()] + p["cache_hits"][()] == 30).all()
        for k in ("rank_busy", "rank_comm", "rank_idle", "rank_designs"):
            assert f["timing"][k].shape == (g, 1)
        assert {"design", "genome", "objective", "constraints", "generation"} <= set(f["best"])
        best = {k: v[()] for k, v in f["best"].items()}
        pop = {k: v[()] for k, v in p.items()}
    # the best design is the fittest feasible one seen (the fittest of all if none is
    # feasible); a tie keeps the earliest: the first maximum in generation-major order
    feasible = (pop["constraints"] <= 0).all(axis=2) & ~pop["diverged"]
    fitness = np.where(feasible, pop["fitness"], -np.inf) if feasible.any() else pop["fitness"]
    gen, row = np.unravel_index(np.argmax(fitness), fitness.shape)
    assert feasible.any() == any_feasible == bool(best["feasible"])
    assert best["generation"] == gen + 1 and best["fitness"] == pop["fitness"][gen, row]
    assert np.array_equal(best["design"], pop["designs"][gen, row])
    assert np.array_equal(best["genome"], pop["genomes"][gen, row])
    assert best["objective"] == pop["objective"][gen, row]
    assert np.array_equal(best["constraints"], pop["constraints"][gen, row])


def test_same_seed_gives_bitwise_identical_history(tmp_path):
    _, a = _run(tmp_path, "--seed", "11", name="a.h5")
    _, b = _run(tmp_path, "--seed", "11", name="b.h5")
    _, c = _run(tmp_path, "--seed", "12", name="c.h5")
    with RunReader(a) as ra, RunReader(b) as rb, RunReader(c) as rc:
        pa, pb, pc = ra.population(), rb.population(), rc.population()
        for k in ("genomes", "designs", "objective", "constraints", "fitness", "best_index"):
            assert np.array_equal(pa[k], pb[k]), k
        assert not np.array_equal(pa["genomes"][0], pc["genomes"][0])


def test_cache_scopes_change_only_the_number_of_analyses(tmp_path, job_file):
    hist, analyses = {}, {}
    for scope in ("none", "generation", "run"):
        out = tmp_path / f"{scope}.h5"
        job = job_file({"seed": 2, "ga": {"population": 40, "max_generations": 25}})
        code = main(
            ["run", str(job), "--out", str(out), "--quiet", "--set", f"cache.scope={scope}"]
        )
        assert code == 0
        with RunReader(out) as r:
            hist[scope] = r.population()
            analyses[scope] = int(hist[scope]["new_analyses"].sum())
    for scope in ("generation", "run"):
        for k in ("genomes", "objective", "constraints", "fitness", "best_index"):
            assert np.array_equal(hist[scope][k], hist["none"][k]), (scope, k)
    g = len(hist["none"]["genomes"])
    assert analyses["none"] == 40 * g
    assert analyses["run"] < analyses["generation"] < analyses["none"]


def test_progress_lines_and_summary(tmp_path, capsys, job_file):
    out = tmp_path / "p.h5"
    job = job_file({"ga": {"population": 20, "max_generations": 3}})
    assert main(["run", str(job), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    gens = [ln for ln in text.splitlines() if ln.startswith("gen ")]
    assert len(gens) == 3
    for word in ("best f", "feasible", "new", "hits", " s"):
        assert word in gens[0]
    assert "k1 =" in text and "cf =" in text and "status max_generations" in text
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "status max_generations" in info and "k1 =" in info
    assert main(["run", ACTIVE, "--out", str(tmp_path / "q.h5"), *QUICK]) == 0
    assert "gen " not in capsys.readouterr().out


def test_the_stored_job_text_keeps_any_string():
    name = 'a\nb "q" \\ \t\x7f\x01 é'
    job = job_from_text(f"name = {json.dumps(name)}\nseed = 3")
    assert job.values["name"] == name
    assert job_from_text(job.text()).values == job.values


def test_seed_flag_and_set_override_job_values(tmp_path):
    job = load_job(
        ACTIVE, ["ga.population=50", "cache.scope=none", "problem.bounds.k1=[9000, 80000]"], 7
    )
    assert job.seed == 7 and job.values["ga"]["population"] == 50
    assert job.values["cache"]["scope"] == "none"
    assert job.values["problem"]["bounds"]["k1"] == [9000.0, 80000.0]
    again = job_from_text(job.text())  # the stored text reproduces the job
    assert again.values == job.values


def _catalogue(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()

    def job(name, text):
        p = bad / name
        p.write_text(text)
        return str(p)

    trunc = bad / "trunc.h5"
    code = main(["run", ACTIVE, "--out", str(tmp_path / "ok.h5"), *QUICK])
    assert code == 0
    data = (tmp_path / "ok.h5").read_bytes()
    trunc.write_bytes(data[: len(data) // 3])
    foreign = bad / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    newer = bad / "newer.h5"
    newer.write_bytes(data)
    with h5py.File(newer, "r+") as f:
        f.attrs["format_version"] = 999
    out = str(tmp_path / "new.h5")
    fifo = bad / "fifo.h5"
    os.mkfifo(fifo)
    dangling = bad / "dangling.h5"
    dangling.symlink_to(bad / "nowhere.h5")
    return [
        (["run", str(bad / "nope.toml"), "--out", out], "not found"),
        (["run", str(bad), "--out", out], "cannot read"),
        (["run", job("t.toml", "[ga\npopulation = 3"), "--out", out], "invalid TOML"),
        (["run", job("s.toml", "[gaa]\npopulation = 3"), "--out", out], "unknown section 'gaa'"),
        (["run", job("k.toml", "[ga]\npopulaton = 3"), "--out", out], "unknown key 'populaton'"),
        (["run", job("w.toml", "[ga]\npopulation = 'many'"), "--out", out], "ga.population"),
        (["run", job("n.toml", "[ga]\npopulation = -4"), "--out", out], "ga.population"),
        (
            ["run", job("p.toml", "[ga]\nmutation_probability = 1.5"), "--out", out],
            "ga.mutation_probability",
        ),
        (
            ["run", job("b.toml", "[problem.bounds]\nk1 = [9000, 100]"), "--out", out],
            "problem.bounds.k1",
        ),
        (
            ["run", job("v.toml", "[problem]\nvariant = 'semi'"), "--out", out],
            "allowed: active, passive",
        ),
        (
            ["run", ACTIVE, "--out", out, "--set", "problem.peaks=all"],
            "problem.peaks: 'all' is not allowed; allowed: profiles, local",
        ),
        (["run", ACTIVE, "--out", out, "--set", "hybrid.line_search=-1"], "hybrid.line_search"),
        (["run", ACTIVE, "--out", str(tmp_path / "missing" / "x.h5")], "does not exist"),
        (["run", ACTIVE, "--out", str(tmp_path / "ok.h5")], "file exists"),
        (["run", ACTIVE, "--out", out, "--set", "ga.population"], "section.key=value"),
        (["info", str(trunc)], "truncated"),
        (["info", str(foreign)], "not a distga run log"),
        (["resume", str(trunc)], "truncated"),
        (["resume", str(foreign)], "not a distga run log"),
        (["run", ACTIVE, "--out", str(foreign), "--resume"], "not a distga run log"),
        (["run", ACTIVE, "--out", out, "--set", "ga.population.x=5"], "is not a table"),
        (["run", ACTIVE, "--out", out, "--set", "seed.x=1"], "seed is not a section"),
        (["run", ACTIVE, "--out", out, "--set", "problem.dt=1e-300"], "at most 1000000 steps"),
        (["run", ACTIVE, "--out", out, "--set", "problem.t_end=1e300"], "at most 1000000 steps"),
        (["run", ACTIVE, "--out", out, "--set", f"problem.repeat={2**64}"], "1..1000000"),
        (["run", ACTIVE, "--out", out, "--set", "ga.population=10000001"], "2..10000000"),
        (["run", ACTIVE, "--out", out, "--seed", str(2**63)], "0..9223372036854775807"),
        (
            ["run", job("e.toml", "[islands]\ncount = 2\ntopology = 'edges'\nedges = [[true, 0]]")]
            + ["--out", out],
            "islands.edges",
        ),
        (["run", PASSIVE, "--out", out, "--warm-cache", str(tmp_path / "ok.h5")], "different"),
        (["run", job("j.toml", ""), "--out", str(bad / "j.toml"), "--overwrite"], "the job file"),
        (["resume", str(bad / "nope.h5")], "resume "),
        (["info", str(newer)], "format_version 999"),
        (["run", ACTIVE, "--out", str(fifo), "--overwrite"], "not a regular file"),
        (["run", ACTIVE, "--out", str(dangling)], "a link to a missing file"),
        (["run", ACTIVE, "--out", "/proc/distga-x.h5"], "cannot write in folder /proc"),
        (["run", ACTIVE, "--out", out, "--set", f"fitness.fmax={10**400}"], "fitness.fmax"),
        (["run", job("d.toml", f"seed = {'9' * 5000}"), "--out", out], "4300 digits"),
        (["run", ACTIVE, "--out", out, "--set", "ga.population=50\n[x]\ny=1"], "one TOML value"),
        (["run", ACTIVE, "--out", out, "--set", "islands.count=1025"], "1..1024"),
        (
            ["run", job("l.toml", "[islands]\ncount = 2\ntopology = 'edges'\nedges = [[1, 1]]")]
            + ["--out", out],
            "leads an island to itself",
        ),
        (
            ["run", job("u.toml", "[islands]\ncount = 2\ntopology = 'edges'")]
            + ["--set", "islands.edges=[[0, 1], [1, 0], [0, 1]]", "--out", out],
            "given 2 times",
        ),
        (
            ["run", ACTIVE, "--out", str(tmp_path / "ok.h5"), "--resume"]
            + ["--warm-cache", str(tmp_path / "ok.h5")],
            "only for a new run",
        ),
        (["frob"], "invalid choice: 'frob'"),
        (["run", ACTIVE, "--out", out, "--seed", "abc"], "'abc' is not an integer; allowed"),
    ], out


def test_bad_input_catalogue_one_rank(tmp_path, capsys):
    cases, out = _catalogue(tmp_path)
    for argv, message in cases:
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("distga: error:"), (argv, err)
        assert message in lines[0], (argv, lines[0])
        assert not os.path.exists(out), argv
    assert stat.S_ISFIFO(os.stat(tmp_path / "bad" / "fifo.h5").st_mode)  # --overwrite kept it


@pytest.mark.mpi
def test_bad_input_catalogue_two_ranks(tmp_path):
    cases, out = _catalogue(tmp_path)
    for argv, message in cases[::3] + cases[10:12] + cases[-2:]:  # argparse's errors too
        r = run(argv, n=2, timeout=60)
        assert r.returncode == 2, (argv, r.stderr)
        assert message in r.stderr and r.stderr.count("distga: error:") == 1, (argv, r.stderr)
        assert not os.path.exists(out)


@pytest.mark.parametrize(
    "text,match",
    [
        ("[ga]\npopulation = 0", "ga.population"),
        ("[ga]\nelitism = 200", "ga.elitism"),
        ("[ga]\ncrossover_probability = 2.0", "ga.crossover_probability"),
        ("[cache]\nscope = 'forever'", "cache.scope"),
        ("[problem]\ndt = 0.003\nt_end = 5.0", "problem.t_end"),
        ("[problem.bounds]\nzz = [1, 2]", "problem.bounds.zz"),
        ("[islands]\ntopology = 'star'", "islands.topology"),
        ("seed = -1", "seed"),
        ("surprise = 1", "unknown key 'surprise'"),
        ("[problem]\nn_var = 3", "problem.n_var: only the analytic problem"),
        ("[problem]\nkind = 'analytic'\nrepeat = 4", "problem.repeat: only the suspension"),
        ("[problem]\nkind = 'analytic'\nvariant = 'passive'", "problem.variant"),
        ("[problem]\nwork = 10", "problem.work: only the analytic problem"),
    ],
)
def test_job_validation_names_the_key(text, match):
    with pytest.raises(JobError, match=match):
        job_from_text(text)


def test_odd_population_runs_the_unpaired_parent_is_copied(tmp_path, job_file):
    out = tmp_path / "odd.h5"
    ga = {"population": 21, "max_generations": 8, "mutation_probability": 0.0, "stop_share": 1.0}
    assert main(["run", str(job_file({"ga": ga})), "--out", str(out), "--quiet"]) == 0
    with RunReader(out) as r:
        genomes = r.population()["genomes"]
    assert genomes.shape[:2] == (8, 21)
    for before, after in zip(genomes, genomes[1:]):  # no mutation: the last child is a parent
        assert (before == after[20]).all(axis=1).any()


@pytest.mark.parametrize("fraction", [0.2, 0.45, 0.7, 0.95])
def test_a_truncated_run_log_is_an_error_not_a_hang(tmp_path, capsys, fraction):
    ok = tmp_path / "ok.h5"
    assert main(["run", ACTIVE, "--out", str(ok), *QUICK]) == 0
    data = ok.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: int(len(data) * fraction)])
    capsys.readouterr()
    assert main(["info", str(cut)]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and err.count("\n") == 1


@pytest.mark.slow
def test_output_piped_into_head_ends_the_printing_not_the_run(tmp_path):
    """``distga run ... | head -2``: the run goes on, quietly, to its end and its log."""
    import subprocess
    import sys

    out = tmp_path / "p.h5"
    cmd = [sys.executable, "-m", "distga", "run", ACTIVE, "--out", str(out), "--seed", "2"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
    first = [p.stdout.readline() for _ in range(2)]
    p.stdout.close()  # what `head` does after its lines
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 0, err
    assert first[1].startswith(b"gen    1") and "Traceback" not in err
    with RunReader(out) as r:
        assert r.status == "converged" and r.generations > 20


def test_info_piped_into_head_is_no_error(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "i.h5"
    assert main(["run", ACTIVE, "--out", str(out), *QUICK]) == 0
    # more output than a pipe holds, so that it is still printing when the pipe closes
    cmd = [sys.executable, "-m", "distga", "info", *[str(out)] * 400]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
    p.stdout.readline()
    p.stdout.close()  # what `head -1` does
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 0 and err == "", err


@pytest.mark.slow
def test_a_signal_while_the_program_starts_stops_the_run_after_generation_1(tmp_path):
    """The handlers go in before the heavy imports: SIGUSR1 sent as soon as the process
    catches it (before its log exists, while numpy, numba and the kernels load) stops
    the run cleanly after its first generation, exit 75, resumable."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "s.h5"
    cmd = [sys.executable, "-m", "distga", "run", ACTIVE, "--out", str(out), "--quiet"]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=REPO)
    mask = 1 << (signal.SIGUSR1 - 1)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with open(f"/proc/{p.pid}/status") as fh:
            caught = next(ln for ln in fh if ln.startswith("SigCgt:"))
        if int(caught.split()[1], 16) & mask:
            break
        time.sleep(0.001)
    assert not out.exists()
    p.send_signal(signal.SIGUSR1)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 75, err
    assert "stopping; the log keeps what is committed (resume it)" in err
    with RunReader(out) as r:
        assert r.status == "interrupted" and r.generations == 1
    assert main(["resume", str(out), "--quiet"]) == 0


def test_a_serial_run_does_not_start_mpi():
    import subprocess
    import sys

    code = (
        "import sys, distga.cli, distga.parallel as p; "
        "assert p.world() is None; print('mpi4py.MPI' in sys.modules)"
    )
    env = {k: v for k, v in os.environ.items() if k != "DISTGA_MPI"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert r.stdout.strip() == "False", r.stderr


def test_a_stored_job_with_a_key_of_the_other_kind_still_resumes(tmp_path):
    """Earlier versions took and ignored, say, problem.repeat on the analytic problem; a
    log of theirs resumes (the key is now an error in a job file, not in a stored job)."""
    out = tmp_path / "old.h5"
    job = str(REPO / "jobs" / "scaling-analytic.toml")
    sets = ["--set", "ga.max_generations=6", "--set", "ga.population=10", "--quiet"]
    assert main(["run", job, "--out", str(out), *sets]) == 0
    with h5py.File(out, "r+") as f:
        text = f.attrs["job"].replace("repeat = 1\n", "repeat = 3\n", 1)
        assert "repeat = 3" in text
        f.attrs["job"] = text
        f.attrs["status"] = "interrupted"
    assert main(["resume", str(out), "--quiet"]) == 0
    with RunReader(out) as r:
        assert r.status == "max_generations" and r.generations == 6


@pytest.mark.mpi
def test_a_bad_job_given_to_resume_under_mpiexec_is_one_line(tmp_path):
    out = tmp_path / "r.h5"
    assert main(["run", ACTIVE, "--out", str(out), *QUICK]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[ga]\npopulation = 0\n")
    for job in (str(bad), str(tmp_path / "missing.toml")):
        r = run(["run", job, "--out", str(out), "--resume"], n=2, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.count("distga: error:") == 1, r.stderr


def test_quiet_resume_of_a_finished_run_prints_nothing(tmp_path, capsys):
    out = tmp_path / "f.h5"
    assert main(["run", ACTIVE, "--out", str(out), *QUICK]) == 0
    capsys.readouterr()
    assert main(["resume", str(out), "--quiet"]) == 0
    assert main(["run", ACTIVE, "--out", str(out), "--resume", *QUICK]) == 0
    assert capsys.readouterr().out == ""
    assert main(["resume", str(out)]) == 0
    assert "already finished" in capsys.readouterr().out


def test_limits_added_since_do_not_lock_out_stored_jobs(tmp_path):
    text = "[islands]\ncount = 2\ntopology = 'edges'\nedges = [[0, 1], [1, 0], [0, 1]]\n"
    with pytest.raises(JobError, match="given 2 times"):
        job_from_text(text)
    assert job_from_text(text, stored=True).section("islands")["count"] == 2
    big = "[islands]\ncount = 2000\n"
    with pytest.raises(JobError, match="1..1024"):
        job_from_text(big)
    assert job_from_text(big, stored=True).section("islands")["count"] == 2000


def test_overwrite_through_a_link_to_a_missing_file_makes_that_file(tmp_path):
    link = tmp_path / "link.h5"
    link.symlink_to(tmp_path / "target.h5")
    assert main(["run", ACTIVE, "--out", str(link), "--overwrite", *QUICK]) == 0
    assert (tmp_path / "target.h5").is_file() and link.is_symlink()


def test_a_log_missing_migration_states_is_one_line_on_resume(tmp_path, capsys):
    import h5py

    out = tmp_path / "isl.h5"
    job = str(REPO / "jobs" / "islands-ring.toml")
    assert main(["run", job, "--out", str(out), *QUICK]) == 0
    with h5py.File(out, "r+") as f:
        f["migration_rng_state"].resize(2, axis=0)
        f.attrs["status"] = "interrupted"
    capsys.readouterr()
    assert main(["resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert "damaged run log" in err and len(err.strip().splitlines()) == 1
