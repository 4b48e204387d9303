"""Run log integrity: damaged metadata never hangs a command, checksums name a corrupted
generation, and a log whose writer is alive is never replaced or written into."""

import json
import os
import shutil
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest
from mpi_util import REPO
from test_resume import _wait_generations

from distga.cli import main
from distga.runlog import LogInUse, RunLogError, RunReader, RunWriter, locked, repair

pytestmark = pytest.mark.slow  # real processes: the whole suite runs these, the fast tier not

JOB = str(REPO / "jobs" / "paper-active.toml")
RING = str(REPO / "jobs" / "islands-ring.toml")
# about 0.1 s a generation (repeat), so that a run can be caught while it runs
JOB_SETS = ["--set", "ga.population=20", "--set", "ga.max_generations=10", "--seed", "6"]
SLOW = ["--set", "problem.repeat=30"]
FIELDS = ("genomes", "designs", "objective", "constraints", "fitness", "rng_state")


def _spawn(args):
    return subprocess.Popen(
        [sys.executable, "-m", "distga", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        start_new_session=True,
    )


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A finished log, the same run uninterrupted, and a log of it whose processes were all
    killed after 3 generations (still marked open for writing, status running)."""
    folder = tmp_path_factory.mktemp("logs")
    finished = folder / "finished.h5"
    assert main(["run", JOB, "--out", str(finished), *JOB_SETS, *SLOW, "--quiet"]) == 0
    killed = folder / "killed.h5"
    p = _spawn(["run", JOB, "--out", str(killed), *JOB_SETS, *SLOW, "--quiet"])
    try:
        _wait_generations(killed, 3, p)
        with RunReader(killed) as r:
            os.kill(int(r.attrs["writer"].rpartition(":")[2]), signal.SIGKILL)
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate(timeout=30)
    with RunReader(killed) as r:
        assert r.status == "running" and 3 <= r.generations < 10
    return {"finished": finished, "killed": killed}


def _copy(src, folder, name):
    dst = folder / name
    shutil.copy(src, dst)
    return dst


def _history(path):
    with RunReader(path) as r:
        return {k: v for k, v in r.population().items() if k in FIELDS}, r.best()


def _same_history(a, b):
    (pa, ba), (pb, bb) = _history(a), _history(b)
    assert all(np.array_equal(pa[k], pb[k]) for k in FIELDS)
    assert np.array_equal(ba["design"], bb["design"]) and ba["objective"] == bb["objective"]


# -- case 1: damaged HDF5 metadata ---------------------------------------------------------
# each command on copies of a log with 256 seeded random bytes written at each offset of its
# first 12 KB, all in one child process (a hang fails the test at its timeout)
_DAMAGE = """
import contextlib, io, json, shutil, sys, time
import numpy as np
sys.path.insert(0, sys.argv[4])
from distga.cli import main
from distga.runlog import RunLogError

src, folder, command = sys.argv[1], sys.argv[2], sys.argv[3]
sets, step = json.loads(sys.argv[5]), int(sys.argv[6])

def load(path):
    from analysis.common import load_run
    try:
        load_run(path)
    except RunLogError as e:
        print(f"distga: error: {e}", file=sys.stderr)
        return 2
    return 0

commands = {
    "info": lambda p: main(["info", p]),
    "resume": lambda p: main(["resume", p, "--quiet"]),
    "run --resume": lambda p: main(["run", sets[0], "--out", p, "--resume", *sets[1:]]),
    "run --overwrite": lambda p: main(["run", sets[0], "--out", p, "--overwrite", "--quiet"]),
    "load_run": load,
}
rng = np.random.default_rng(19)
for offset in range(0, 12 * 1024, step):
    path = f"{folder}/d{offset}.h5"
    shutil.copy(src, path)
    with open(path, "r+b") as fh:
        fh.seek(offset)
        fh.write(rng.bytes(256))
    err = io.StringIO()
    t0 = time.monotonic()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = commands[command](path)
        except BaseException as e:  # reported with its offset
            code = f"{type(e).__name__}: {e}"
    print(json.dumps([offset, code, time.monotonic() - t0, err.getvalue()]), flush=True)
"""


@pytest.mark.parametrize("kind", ["finished", "killed"])
@pytest.mark.parametrize(
    "command", ["info", "resume", "run --resume", "run --overwrite", "load_run"]
)
def test_damaged_metadata_ends_every_command_with_one_line(tmp_path, logs, kind, command):
    sets = json.dumps([JOB, *JOB_SETS, *SLOW, "--quiet"])
    # the commands that run the GA take fewer offsets
    step = {"info": 512, "load_run": 512, "run --overwrite": 2048}.get(command, 1024)
    args = [sys.executable, "-c", _DAMAGE, str(logs[kind]), str(tmp_path), command, str(REPO)]
    p = subprocess.run(
        [*args, sets, str(step)], capture_output=True, text=True, timeout=400, cwd=REPO
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    results = [json.loads(line) for line in p.stdout.splitlines()]
    assert len(results) == 12 * 1024 // step
    refused = 0
    for offset, code, seconds, err in results:
        assert seconds < 30, (offset, seconds)  # the bound on HDF5's retries: well below
        assert code in (0, 2), (offset, code, err)
        if code == 2:
            refused += 1
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("distga: error: "), (offset, err)
        elif command != "info" and command != "load_run":  # what it wrote reads back whole
            with RunReader(tmp_path / f"d{offset}.h5") as r:
                r.verify()
    if command == "run --overwrite":
        assert refused == 0  # a damaged log is replaced, as asked, by a whole new one
    else:
        assert refused >= 4  # the damage hit what matters at several offsets


# -- case 3: checksums ------------------------------------------------------------------------
def _overwrite_row(path, dataset, row, nbytes=8):
    """Write seeded random bytes over row ``row`` of ``dataset`` in the file itself."""
    with h5py.File(path, "r", swmr=True, locking=False) as f:
        ds = f[dataset]
        info = ds.id.get_chunk_info_by_coord((row,) + (0,) * (ds.ndim - 1))
        row_bytes = ds.dtype.itemsize * int(np.prod(ds.shape[1:], dtype=np.int64))
        at = (row % ds.chunks[0]) * row_bytes  # the row's place in its chunk
        assert info.filter_mask == 0 and info.size >= at + nbytes
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + at)
        fh.write(np.random.default_rng(row).bytes(nbytes))


def test_a_corrupted_generation_is_named_and_refused(tmp_path, logs, capsys):
    sys.path.insert(0, str(REPO))
    from analysis.common import load_run

    out = _copy(logs["killed"], tmp_path, "bad.h5")
    _overwrite_row(out, "populations/0/objective", 1)
    assert main(["info", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "generation 2 of population 0 does not match its checksum" in err[0]
    assert main(["resume", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "corrupted: generation 2 of population 0" in err[0]
    with pytest.raises(RunLogError, match="generation 2 of population 0"):
        load_run(out)
    warm = ["run", JOB, "--out", str(tmp_path / "w.h5"), "--warm-cache", str(out), "--quiet"]
    assert main([*warm, *JOB_SETS, *SLOW, "--set", 'cache.scope="run"']) == 2
    err = capsys.readouterr().err
    assert err.startswith("distga: error: --warm-cache: ") and "corrupted: generation 2" in err
    timing = _copy(logs["finished"], tmp_path, "timing.h5")
    _overwrite_row(timing, "timing/rank_busy", 2)
    assert main(["info", str(timing)]) == 2
    assert "the timing of generation 3 does not match" in capsys.readouterr().err


def test_a_corrupted_refinement_row_is_named_and_refused(tmp_path, capsys):
    import zlib

    from distga.runlog import refinement

    out = tmp_path / "hybrid.h5"
    hybrid = ["run", str(REPO / "jobs" / "hybrid-active.toml"), "--out", str(out), "--quiet"]
    assert main([*hybrid, "--seed", "2"]) == 0
    with h5py.File(out, "r") as f:  # each row's CRC-32 is of its values as stored, in order
        g = f["refinement"]
        assert g["checksum"].shape == g["objective"].shape
        for row in (0, 300, g["objective"].shape[0] - 1):
            crc = 0
            for name in refinement.COLUMNS:
                crc = zlib.crc32(np.ascontiguousarray(g[name][row]), crc)
            assert crc == int(g["checksum"][row])
        step = int(g["step"][300])
    assert main(["info", str(out)]) == 0
    capsys.readouterr()
    _overwrite_row(out, "refinement/objective", 300)
    assert main(["info", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"corrupted: refinement row 300 (step {step})" in err[0], err


def test_resumed_logs_keep_their_checksums_and_older_logs_still_serve(tmp_path, logs, capsys):
    resumed = _copy(logs["killed"], tmp_path, "resumed.h5")
    assert main(["resume", str(resumed), "--quiet"]) == 0
    _same_history(resumed, logs["finished"])
    with RunReader(resumed) as r:
        r.verify()
        assert r.f["checksums"].shape[0] == r.generations
    # a log as the version before wrote it: no checksums; it reads, resumes and warms
    old = _copy(logs["killed"], tmp_path, "old.h5")
    repair(old)
    with h5py.File(old, "r+") as f:
        del f["checksums"]
    assert main(["info", str(old)]) == 0
    assert main(["resume", str(old), "--quiet"]) == 0
    _same_history(old, logs["finished"])
    with RunReader(old) as r:
        r.verify()
        assert "checksums" not in r.f
    warm = ["run", JOB, "--out", str(tmp_path / "w.h5"), "--warm-cache", str(old), "--quiet"]
    assert main([*warm, *JOB_SETS, *SLOW, "--set", 'cache.scope="run"']) == 0


def test_island_logs_check_migrations_and_their_rng(tmp_path, capsys):
    out = tmp_path / "ring.h5"
    sets = ["--set", "ga.population=10", "--set", "ga.max_generations=12", "--quiet"]
    assert main(["run", RING, "--out", str(out), *sets]) == 0
    with RunReader(out) as r:
        r.verify()
        assert len(r.migrations()) > 0
    for dataset, found in (
        ("migration_rng_state", "the migration RNG state of generation 1"),
        ("migrations", "the migrations table"),
        ("populations/1/genomes", None),  # compressed: HDF5 or the checksum finds it
    ):
        bad = _copy(out, tmp_path, "bad.h5")
        _overwrite_row(bad, dataset, 0, nbytes=4)
        assert main(["info", str(bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and (found is None or found in err[0]), err


# -- case 4: the writer's lock -------------------------------------------------------------
def test_a_live_log_is_never_replaced_even_when_a_read_of_it_fails(tmp_path, monkeypatch, capsys):
    import distga.runcheck as cli  # the checks before a run

    out = tmp_path / "live.h5"
    sets = [*JOB_SETS, "--set", "ga.max_generations=400", "--set", "ga.stop_share=1.0"]
    sets += ["--set", "ga.mutation_probability=0.05"]  # no convergence: it runs till stopped
    p = _spawn(["run", JOB, "--out", str(out), *sets, *SLOW, "--quiet"])
    _wait_generations(out, 1, p)
    monkeypatch.setattr(cli, "WRITER_WAIT_SECONDS", 0.5)

    class Spurious:  # a live log read wrongly for a moment, as HDF5 sometimes does
        def __init__(self, path):
            raise RunLogError(f"{path}: truncated HDF5 file (a spurious read)")

    monkeypatch.setattr(cli, "RunReader", Spurious)
    for args in (
        ["run", JOB, "--out", str(out), "--overwrite", *sets, "--quiet"],
        ["run", JOB, "--out", str(out), "--resume", *sets, *SLOW, "--quiet"],
        ["resume", str(out), "--quiet"],
    ):
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "holds the log's lock" in err[0], err
        assert p.poll() is None  # refused while the run was still going
    # the same with the check before the run missed (a race): its writer refuses the lock
    monkeypatch.setattr(cli, "locked", lambda path: False)
    monkeypatch.setattr(cli, "RunReader", RunReader)
    monkeypatch.setattr(cli, "writer_state", lambda identity: "gone")  # misread as dead
    for args in (
        ["run", JOB, "--out", str(out), "--overwrite", *sets, "--quiet"],
        ["resume", str(out), "--quiet"],
    ):
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "in use: another run's writer holds its lock" in err[0], err
        assert p.poll() is None
    os.killpg(p.pid, signal.SIGTERM)  # the first run stops as asked, its log unharmed
    _, err = p.communicate(timeout=120)
    assert p.returncode == 75, err
    with RunReader(out) as r:
        r.verify()
        assert r.status == "interrupted" and r.generations >= 1


def test_the_writer_holds_the_lock_for_the_logs_life(tmp_path):
    from test_writer_process import SHAPES, _row, _timing

    out = tmp_path / "w.h5"
    w = RunWriter(out, {"job": "x"}, **SHAPES)
    w.append_population_packed(0, 0, _packed(_row(0)))
    w.append_timing(0, _timing(0), 0.0)
    w.commit(1)
    assert locked(out)
    with pytest.raises(LogInUse):
        RunWriter(out, {"job": "y"}, **SHAPES, overwrite=True)
    with pytest.raises(LogInUse):
        repair(out)
    w.close()
    assert not locked(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.h5"]  # no lock file left
    again = RunWriter.reopen(out, n_ranks=3)  # on more ranks: timing rows widened
    assert locked(out)
    again.append_population_packed(0, 1, _packed(_row(1)))
    again.append_timing(1, _timing(1), 0.0)
    again.commit(2)
    again.close()
    with RunReader(out) as r:
        r.check_sums()
        assert r.generations == 2 and r.f["checksums"].shape == (2, 5)
        assert r.timing()["rank_busy"].shape == (2, 3)


def _packed(row: dict) -> bytes:
    """A population row packed as the writer process sends it (``PACKED_ORDER``)."""
    from distga.runlog.layout import PACKED_ORDER, RNG_BYTES

    parts = []
    for name in PACKED_ORDER:
        v = row[name]
        if name == "rng_state":
            parts.append(v.ljust(RNG_BYTES, b"\0"))
        elif name in ("diverged", "genomes"):
            parts.append(np.ascontiguousarray(v, np.uint8).tobytes())
        elif name in ("new_analyses", "cache_hits", "best_index"):
            parts.append(np.int64(v).tobytes())
        else:
            parts.append(np.ascontiguousarray(v, np.float64).tobytes())
    return b"".join(parts)


def test_a_failed_read_of_a_live_log_is_tried_again_not_trusted(tmp_path):
    from distga.runlog import read_retrying
    from distga.runlog.lock import LogLock

    out = tmp_path / "x.h5"
    out.write_bytes(b"")
    answers = []

    def flaky():  # fails once, as a read racing the writer's flush can
        answers.append(len(answers))
        if len(answers) == 1:
            raise RunLogError(f"{out}: truncated HDF5 file (spurious)")
        return "read"

    holder = LogLock(out)  # this test holds the lock as a live writer would
    assert holder.acquire()
    try:
        assert read_retrying(out, flaky) == "read" and answers == [0, 1]
    finally:
        holder.release()
    answers.clear()
    with pytest.raises(RunLogError, match="spurious"):  # no live writer: trusted at once
        read_retrying(out, flaky)
    assert answers == [0]


# a writer between its open of a log and its switch to SWMR mode, as a resume's writer is
_HALF_OPEN = """
import sys, time
import h5py
from distga.runlog.lock import LogLock
lock = LogLock(sys.argv[1])
assert lock.acquire()
f = h5py.File(sys.argv[1], "r+", libver="latest")
print("open", flush=True)
time.sleep(0.25)
f.swmr_mode = True
print("swmr", flush=True)
sys.stdin.read()
"""


def test_a_log_opened_by_a_writer_not_yet_in_swmr_mode_is_read_once_it_is(tmp_path, logs):
    out = _copy(logs["finished"], tmp_path, "half.h5")
    with RunReader(out) as r:
        generations = r.generations
    holder = subprocess.Popen(
        [sys.executable, "-c", _HALF_OPEN, str(out)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert holder.stdout.readline() == "open\n"
        with RunReader(out) as r:  # refused by HDF5 until the switch: tried again, then read
            assert r.generations == generations
        assert holder.stdout.readline() == "swmr\n"
        # a second resume of a log that a run writes: refused in one line, the log unharmed
        assert main(["resume", str(out), "--quiet"]) == 2
    finally:
        holder.communicate(input="", timeout=30)
    with RunReader(out) as r:
        r.check_sums()
        assert r.generations == generations
