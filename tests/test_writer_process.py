"""The run log's writer process: round trip, errors, signals, and a feeder that dies."""

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from distga.evaluators.serial import RankTiming
from distga.runlog import RunLogError, RunReader, WriterProcess, channel, service
from distga.runlog.channel import LAG

SHAPES = dict(
    n_islands=1, population=4, genome_length=6, n_var=2, n_constraints=6, n_peaks=2, n_ranks=2
)


def _row(g):
    rng = np.random.default_rng(g)
    return {
        "genomes": rng.integers(0, 2, (4, 6), dtype=np.uint8),
        "designs": rng.random((4, 2)),
        "fitness": rng.random(4),
        "objective": rng.random(4),
        "diverged": np.array([False, True, False, False]),
        "constraints": rng.random((4, 6)),
        "peaks": rng.random((4, 2)),
        "new_analyses": 3,
        "cache_hits": 1,
        "best_index": 2,
        "best_share": 0.25,
        "wall_time": 0.5 + g,
        "rng_state": b'{"g": %d}' % g,
    }


def _timing(g):
    t = RankTiming.zeros(2)
    t.busy += [g, 2 * g]
    t.designs += [g, 1]
    return t


def _write(w, generations):
    for g in range(generations):
        w.append_population(0, g, _row(g))
        w.append_timing(g, _timing(g), 0.01 * g)
        w.commit(g + 1)


def test_generations_round_trip_through_the_writer_process(tmp_path):
    out = tmp_path / "w.h5"
    w = WriterProcess().create(out, {"job": "x", "seed": 1}, **SHAPES)
    _write(w, 3)
    w.set_best_from_row(0, 1, 3, True)  # design 1 of the row last appended (generation 3)
    w.set_status("converged", "converged")
    w.close()
    w.close()  # a second close does nothing
    with RunReader(out) as r:
        assert r.generations == 3 and r.status == "converged"
        pop = r.population()
        for g in range(3):
            for k, v in _row(g).items():
                if k == "rng_state":
                    assert pop[k][g].rstrip(b"\0") == v
                else:
                    assert np.array_equal(pop[k][g], v), k
        t = r.timing()
        assert np.array_equal(t["rank_busy"][2], [2, 4])
        assert np.array_equal(t["rank_designs"][:, 1], [1, 1, 1])
        best, row = r.best(), _row(2)
        for k, v in (("design", "designs"), ("genome", "genomes"), ("constraints", "constraints")):
            assert np.array_equal(best[k], row[v][1]), k
        assert np.array_equal(best["peaks"], row["peaks"][1])
        assert best["objective"] == row["objective"][1] and best["fitness"] == row["fitness"][1]
        assert best["generation"] == 3 and best["population"] == 0 and best["feasible"]
        assert r.f["populations/0/objective"].shape == (3, 4)  # trimmed to the commits
        assert np.array_equal(t["n_ranks"], [2, 2, 2])


def test_a_write_error_is_raised_once_with_the_childs_traceback(tmp_path):
    out = tmp_path / "e.h5"
    w = WriterProcess().create(out, {"job": "x"}, **SHAPES)
    _write(w, 2)
    bad = _row(2)
    bad["genomes"] = np.zeros((5, 6), np.uint8)  # a row of the wrong size
    w.append_population(0, 2, bad)
    w.commit(3)  # sent; its answer is read when the lag rule next waits
    with pytest.raises(RunLogError, match="(?s)Traceback.*holds 970 bytes"):
        for g in range(4, 5 + LAG):
            w.commit(g)
    assert g <= 3 + LAG  # raised by the commit that waited for commit 3's answer
    w.commit(g + 1)  # raised once: later calls go on (and are skipped by the child)
    w.set_status("failed", "bad row")
    w.close()
    with RunReader(out) as r:
        assert r.generations == 2 and r.status == "failed"


def test_messages_that_wait_are_written_together_up_to_a_bad_row(tmp_path, monkeypatch):
    # the child is stopped while rank 0 sends: it then finds every message waiting at
    # once and writes them as one batch, with the one commit for the good generations
    monkeypatch.setattr(channel, "LAG_SECONDS", 600.0)  # no wait for the stopped child
    out = tmp_path / "b.h5"
    w = WriterProcess().create(out, {"job": "x"}, **SHAPES)
    os.kill(w._proc.pid, signal.SIGSTOP)
    try:
        _write(w, LAG - 1)
        bad = _row(LAG - 1)
        bad["designs"] = np.zeros((4, 3))
        w.append_population(0, LAG - 1, bad)
        w.commit(LAG)  # LAG commits unanswered (and the create): nothing waits yet
        w.set_status("failed", "bad row")
    finally:
        os.kill(w._proc.pid, signal.SIGCONT)
    with pytest.raises(RunLogError, match="(?s)Traceback.*holds"):
        w.close()
    with RunReader(out) as r:
        assert r.generations == LAG - 1 and r.status == "failed"
        for g in range(LAG - 1):
            assert np.array_equal(r.population()["designs"][g], _row(g)["designs"])


def test_rank_0_waits_for_a_commit_sent_more_than_lag_seconds_ago(tmp_path, monkeypatch):
    import time

    w = WriterProcess().create(tmp_path / "t.h5", {"job": "x"}, **SHAPES)
    monkeypatch.setattr(channel, "LAG_SECONDS", 600.0)  # however slow this machine is
    _write(w, 2)
    assert w._waiting == 2  # fresh commits: rank 0 went on
    monkeypatch.setattr(channel, "LAG_SECONDS", 0.05)
    time.sleep(0.1)
    w.append_population(0, 2, _row(2))
    w.append_timing(2, _timing(2), 0.0)
    w.commit(3)
    assert w._waiting == 1  # the two old ones answered; only the one just sent is not
    w.close()
    with RunReader(tmp_path / "t.h5") as r:
        assert r.generations == 3


def test_creating_over_an_existing_file_fails_with_the_path(tmp_path):
    out = tmp_path / "x.h5"
    out.write_bytes(b"not a run")
    w = WriterProcess()
    with pytest.raises(RunLogError, match="x.h5"):
        w.create(out, {"job": "x"}, **SHAPES)
    w.abandon()
    assert out.read_bytes() == b"not a run"


def test_the_writer_ignores_scheduler_signals(tmp_path):
    out = tmp_path / "s.h5"
    w = WriterProcess().create(out, {"job": "x"}, **SHAPES)
    _write(w, 1)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
        os.kill(w._proc.pid, sig)
    w.append_population(0, 1, _row(1))
    w.append_timing(1, _timing(1), 0.0)
    w.commit(2)
    w.close()
    with RunReader(out) as r:
        assert r.generations == 2 and r.status == "running"


FEEDER = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {tests!r})
    from test_writer_process import SHAPES, _row, _timing, _write
    from distga.runlog import WriterProcess
    w = WriterProcess().create({out!r}, {{"job": "x"}}, **SHAPES)
    _write(w, 3)
    w.append_population(0, 3, _row(3))  # never committed
    w.commit(3)  # on its way (with others, unanswered) when we die
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_a_killed_feeder_leaves_a_closed_file_marked_failed(tmp_path):
    out = tmp_path / "k.h5"
    tests = os.path.dirname(__file__)
    p = subprocess.run(
        [sys.executable, "-c", FEEDER.format(tests=tests, out=str(out))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    # the writer keeps the feeder's stderr open until the file is closed, so the
    # launcher (here: subprocess.run) returns only after that
    assert p.returncode == -signal.SIGKILL
    assert "ended unexpectedly" in p.stderr and "status failed" in p.stderr
    with RunReader(out) as r:
        assert r.status == "failed" and "killed" in r.attrs["stop_reason"]
        assert r.generations == 3
        assert r.f["populations/0/genomes"].shape[0] == 3
        assert np.array_equal(r.population()["objective"][2], _row(2)["objective"])


STOPPED_FEEDER = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {tests!r})
    from test_writer_process import SHAPES, _write
    from distga.runlog import WriterProcess
    w = WriterProcess().create({out!r}, {{"job": "x"}}, **SHAPES)
    os.kill(w._proc.pid, signal.SIGSTOP)  # the writer answers only after we are gone
    _write(w, 3)
    print(w._proc.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_a_feeder_dead_before_its_answers_still_gets_its_file_closed(tmp_path):
    """The writer's answers meet a closed pipe (rank 0 died with them on their way): it
    reads the input to its end and closes the file, marked failed, as when it finds the
    end first."""
    out = tmp_path / "s.h5"
    code = STOPPED_FEEDER.format(tests=os.path.dirname(__file__), out=str(out))
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    child = int(p.stdout.readline())
    assert p.wait(timeout=60) == -signal.SIGKILL
    os.kill(child, signal.SIGCONT)
    _, err = p.communicate(timeout=60)  # the writer holds stderr until it is done
    assert "Traceback" not in err and "status failed" in err, err
    with RunReader(out) as r:
        assert r.status == "failed" and r.generations == 3


def test_the_writer_is_not_bound_to_the_core_of_its_rank(tmp_path):
    # an MPI launcher that binds rank 0 to one core would otherwise put the writer there
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(allowed)})
    try:
        w = WriterProcess().create(tmp_path / "a.h5", {"job": "x"}, **SHAPES)  # child is up
        assert os.sched_getaffinity(w._proc.pid) == allowed
        w.close()
    finally:
        os.sched_setaffinity(0, allowed)


def test_the_writer_never_preempts_its_rank_and_its_pipe_holds_the_lag(tmp_path):
    # woken by a message, a normal child often ran on the sender's core at once and the
    # sender waited out its HDF5 writes inside the pipe write; SCHED_BATCH never preempts
    import fcntl

    from distga.runlog.service import PIPE_BYTES

    w = WriterProcess().create(tmp_path / "a.h5", {"job": "x"}, **SHAPES)  # child is up
    try:
        assert os.sched_getscheduler(w._proc.pid) == os.SCHED_BATCH
        with open("/proc/sys/fs/pipe-max-size") as fh:
            allowed = int(fh.read())
        assert fcntl.fcntl(w._out, fcntl.F_GETPIPE_SZ) == min(PIPE_BYTES, allowed)
    finally:
        w.close()


def test_the_writer_runs_at_a_lower_priority_from_its_start(tmp_path):
    # lowered by the parent as it starts the child, before the child's imports: a writer
    # started ahead must not slow the job's checks and numba's start on a busy machine
    w = WriterProcess()
    try:
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, w._proc.pid) == min(19, mine + service.NICENESS)
        w.create(tmp_path / "a.h5", {"job": "x"}, **SHAPES)
        assert os.getpriority(os.PRIO_PROCESS, w._proc.pid) == min(19, mine + service.NICENESS)
    finally:
        w.close()


def test_a_writer_started_ahead_is_the_one_the_run_takes(tmp_path):
    service.start_ahead()
    service.start_ahead()  # one at most
    assert len(service._ahead) == 1
    ahead = service._ahead[0]
    w = service.writer_process()
    assert w is ahead and not service._ahead
    w.create(tmp_path / "a.h5", {"job": "x"}, **SHAPES)
    _write(w, 2)
    w.close()
    assert RunReader(tmp_path / "a.h5").generations == 2
    assert service.writer_process() is not w  # taken: the next one is new
    service.writer_process().close()


def test_a_writer_started_ahead_and_not_taken_is_killed(tmp_path):
    service.start_ahead()
    proc = service._ahead[0]._proc
    service.discard_ahead()
    assert not service._ahead
    assert proc.wait(timeout=10) == -signal.SIGKILL
    # one that died before it was taken is replaced by a new one
    service.start_ahead()
    dead = service._ahead[0]
    dead._proc.kill()
    dead._proc.wait(timeout=10)
    w = service.writer_process()
    assert w is not dead
    w.create(tmp_path / "b.h5", {"job": "x"}, **SHAPES)
    w.close()


def test_a_writer_that_cannot_start_ahead_is_left_to_the_run(monkeypatch):
    def no_processes():
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(service, "WriterProcess", no_processes)
    service.start_ahead()  # no error here: the run's own start reports it
    assert not service._ahead
    with pytest.raises(OSError, match="temporarily"):
        service.writer_process()


def test_a_run_command_ends_through_its_exit_handlers_with_its_code(tmp_path):
    # distga.entry ends a run's process without Python's teardown: the exit handlers
    # still run, the output is flushed, the code is the command's, no writer is left
    job = tmp_path / "bad.toml"
    job.write_text("[ga]\npopulation = -4\n")
    program = textwrap.dedent(
        f"""
        import atexit, sys
        def last():  # registered first, so it runs last: after distga's own handlers
            service = sys.modules["distga.runlog.service"]
            print("handler ran; ahead", len(service._ahead), "unreaped", len(service._exiting))
        atexit.register(last)
        sys.argv = ["distga", "run", {str(job)!r}, "--out", {str(tmp_path / "r.h5")!r}]
        from distga import entry
        sys.stdout.write("unflushed ")
        entry.main()
        print("not reached")
        """
    )
    r = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "ga.population" in r.stderr
    assert "not reached" not in r.stdout
    # the writer started ahead was killed and reaped by the exit handlers
    assert r.stdout == "unflushed handler ran; ahead 0 unreaped 0\n"
    assert not (tmp_path / "r.h5").exists()


def test_a_packed_pcg64_state_is_stored_as_its_json(tmp_path):
    # rank 0 sends PCG64 states packed (two 128-bit integers); the log keeps the JSON of
    # bit_generator.state, whatever bytes the packed form ends in (zeros included)
    from distga.runlog.layout import pack_rng_state

    states = []
    for seed, draws in ((1, 0), (2, 3), (3, 1)):
        rng = np.random.default_rng(seed)
        rng.integers(0, 7, draws)  # 32-bit draws: has_uint32 0 or 1
        states.append(rng.bit_generator.state)
    zero = dict(states[0], has_uint32=0, uinteger=0)  # the packed form ends in zero bytes
    states.append(zero)
    out = tmp_path / "r.h5"
    w = WriterProcess().create(out, {"job": "x"}, **SHAPES)
    for g, state in enumerate(states):
        row = dict(_row(g), rng_state=pack_rng_state(state))
        assert row["rng_state"][-1:] == b"\0" or g < 3
        w.append_population(0, g, row)
        w.append_timing(g, _timing(g), 0.0)
        w.commit(g + 1)
    w.close()
    with RunReader(out) as r:
        for g, state in enumerate(states):
            assert r.rng_state(0, g + 1) == state
            restored = np.random.default_rng()
            restored.bit_generator.state = r.rng_state(0, g + 1)
            again = np.random.default_rng()
            again.bit_generator.state = state
            assert np.array_equal(restored.random(4), again.random(4))


def _timing_of(n, g):
    t = RankTiming.zeros(n)
    t.busy += np.arange(1, n + 1) * (g + 1)
    t.designs += np.arange(1, n + 1)
    return t


def test_a_run_goes_on_with_more_ranks_then_with_fewer(tmp_path):
    """Resumed on 3 ranks after 2, then on 1: the timing grows to 3 ranks (zeros where a
    generation had fewer) and ``timing/n_ranks`` says which count ran each generation."""
    out = tmp_path / "w.h5"
    w = WriterProcess().create(out, {"job": "x", "seed": 1, "n_ranks": 2}, **SHAPES)
    _write(w, 2)
    w.close()
    for n, rows in ((3, (2, 3)), (1, (4,))):
        w = WriterProcess().reopen(out, {"n_ranks": n}, n_ranks=n)
        for g in rows:
            w.append_population(0, g, _row(g))
            w.append_timing(g, _timing_of(n, g), 0.0)
            w.commit(g + 1)
        w.close()
    with RunReader(out) as r:
        t = r.timing()
        assert r.generations == 5 and int(r.attrs["n_ranks"]) == 1
        assert np.array_equal(t["n_ranks"], [2, 2, 3, 3, 1])
        assert np.array_equal(t["rank_busy"][:2], [[0, 0, 0], [1, 2, 0]])
        assert np.array_equal(t["rank_busy"][2:], [[3, 6, 9], [4, 8, 12], [5, 0, 0]])
        assert np.array_equal(t["rank_designs"][:, 2], [0, 0, 3, 3, 0])
        assert np.array_equal(r.population()["wall_time"], [0.5 + g for g in range(5)])


def test_a_log_without_per_generation_rank_counts_gets_them_at_reopen(tmp_path):
    import h5py

    out = tmp_path / "w.h5"
    w = WriterProcess().create(out, {"job": "x", "seed": 1, "n_ranks": 2}, **SHAPES)
    _write(w, 2)
    w.close()
    with h5py.File(out, "r+") as f:  # as the logs before ``timing/n_ranks`` were
        del f["timing/n_ranks"]
    w = WriterProcess().reopen(out, n_ranks=2)
    w.append_population(0, 2, _row(2))
    w.append_timing(2, _timing(2), 0.0)
    w.commit(3)
    w.close()
    with RunReader(out) as r:
        assert np.array_equal(r.timing()["n_ranks"], [2, 2, 2])


def test_timing_of_more_ranks_than_the_log_holds_is_an_error(tmp_path):
    out = tmp_path / "w.h5"
    w = WriterProcess().create(out, {"job": "x", "seed": 1}, **SHAPES)
    w.append_population(0, 0, _row(0))
    w.append_timing(0, _timing_of(3, 0), 0.0)
    with pytest.raises(RunLogError, match="timing of 3 ranks, but the log has room for 2"):
        w.commit(1)
        w.close()
    w.abandon()
