"""The green channel in a forked child (bacttrack._fork): same tables, safe fallbacks."""

from __future__ import annotations

import os
import time

import pytest

from bacttrack import _fork, _worker, pipeline
from bacttrack.params import PipelineParams
from bacttrack.synth import draw_recording, write_recording

pytestmark = pytest.mark.skipif(not _fork.can_fork(), reason="forks on Linux only")

TWO = PipelineParams.from_dict({"stack": {"threads": 2}})  # two cores whatever the machine
TABLES = ("frames.csv", "runs.csv", "tracks_red.csv", "tracks_green.csv")


def _double(x):
    return 2 * x


def _fail():
    raise RuntimeError("boom")


def _talk():
    print("from the child", flush=True)
    os.write(2, b"child stderr\n")
    return os.getpid()


JOBS = {"double": _double, "fail": _fail, "talk": _talk, "sleep": time.sleep}


def test_job_answers_with_its_value_and_seconds():
    job = _fork.ForkedJob(JOBS, "double", 21)
    assert job.started
    value, seconds = job.result()
    assert value == 42 and 0 <= seconds < 30
    assert job.result() is None  # collected once
    assert job.submit("double", 5) and not job.submit("double", 6)  # one job at a time
    assert job.result()[0] == 10
    job.close()
    assert not job.alive and not job.submit("double", 1)


def test_after_job_runs_once_before_the_next_job(tmp_path):
    mark = tmp_path / "after"
    jobs = {**JOBS, "mark": lambda: mark.write_text("x"), "seen": lambda: mark.exists()}
    job = _fork.ForkedJob(jobs, "double", 1, after="mark")
    assert job.result()[0] == 2
    assert job.submit("seen") and job.result()[0] is True
    job.close()


def test_failing_job_answers_none():
    job = _fork.ForkedJob(JOBS, "fail")
    assert job.result() is None
    assert not job.alive  # a failed job ends the child


def test_child_output_goes_nowhere(capfd):
    job = _fork.ForkedJob(JOBS, "talk")
    pid = job.result()[0]
    job.close()
    assert pid != os.getpid()
    out, err = capfd.readouterr()
    assert "child" not in out and "child" not in err


def test_close_ends_a_running_child():
    job = _fork.ForkedJob(JOBS, "sleep", 60)
    pid = job.pid
    t0 = time.perf_counter()
    job.close()
    assert time.perf_counter() - t0 < 5
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)  # reaped: no zombie left
    job.close()  # idempotent
    assert job.result() is None


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    d = tmp_path_factory.mktemp("fork")
    rec = draw_recording(n_cells=6, shape=(128, 128), n_frames=80, seed=7, render=False)
    write_recording(rec, d / "rec")
    return d / "rec.tif"


def _tables(out):
    return {n: (out / n).read_bytes() for n in TABLES}


@pytest.fixture(scope="module")
def alone(stack, tmp_path_factory):
    out = tmp_path_factory.mktemp("alone") / "out"
    pipeline.run_recording(stack, out, params=TWO, plots="none", report=False)
    return _tables(out)


def _spy(monkeypatch):
    answers = []
    real = _fork.ForkedJob.result

    def result(self):
        got = real(self)
        answers.append(got is not None)
        return got

    monkeypatch.setattr(_fork.ForkedJob, "result", result)
    return answers


def test_forked_green_channel_gives_the_same_tables(stack, alone, tmp_path, monkeypatch):
    answers = _spy(monkeypatch)
    out = tmp_path / "out"
    summary = pipeline.run_recording(
        stack, out, params=TWO, plots="none", report=False, fork_channels=True
    )
    assert answers == [True]  # the child tracked the green channel
    assert len(alone["tracks_green.csv"]) > 1000
    assert _tables(out) == alone
    assert summary["wall_time_s"]["detect_green"] > 0  # the child's stage times come back


def test_failed_child_leaves_the_channel_to_the_run(stack, alone, tmp_path, monkeypatch):
    answers = _spy(monkeypatch)

    def broken(*args, **kwargs):
        raise RuntimeError("the child fails")

    monkeypatch.setitem(_worker.JOBS, "track", broken)  # the fork inherits the patch
    out = tmp_path / "out"
    pipeline.run_recording(stack, out, params=TWO, plots="none", report=False, fork_channels=True)
    assert answers == [False]
    assert _tables(out) == alone


@pytest.mark.parametrize(
    "setting", ["library call", "one core", "BACTTRACK_WORKER=0", "one channel"]
)
def test_no_fork_where_it_does_not_apply(stack, tmp_path, monkeypatch, setting):
    forks = []
    monkeypatch.setattr(_fork.ForkedJob, "__init__", lambda self, *a, **k: forks.append(a))
    params, fork, kw = TWO, True, {}
    if setting == "library call":
        fork = False
    elif setting == "one core":
        params = PipelineParams.from_dict({"stack": {"threads": 1}})
    elif setting == "BACTTRACK_WORKER=0":
        monkeypatch.setenv("BACTTRACK_WORKER", "0")
    else:
        rec = draw_recording(n_cells=3, shape=(96, 96), n_frames=30, seed=2, render=False)
        write_recording(rec, tmp_path / "one")
        import tifffile

        red = tifffile.imread(tmp_path / "one.tif")[:, 0]
        tifffile.imwrite(tmp_path / "red.tif", red)
        stack, kw = None, {"red": tmp_path / "red.tif"}
    pipeline.run_recording(
        stack, tmp_path / "out", params=params, plots="none", report=False, fork_channels=fork, **kw
    )
    assert forks == []


def _figures(out):
    return {p.name: p.read_bytes() for p in sorted((out / "plots").glob("*.png"))}


@pytest.fixture(scope="module")
def alone_figures(stack, tmp_path_factory):
    out = tmp_path_factory.mktemp("alone_fig") / "out"
    mp = pytest.MonkeyPatch()
    mp.setenv("BACTTRACK_WORKER", "0")  # every figure drawn in this process
    try:
        pipeline.run_recording(stack, out, params=TWO, report=False)
    finally:
        mp.undo()
    return _tables(out), _figures(out)


@pytest.mark.parametrize("child_fails", [False, True])
def test_figures_shared_with_the_child_are_the_same(
    stack, alone_figures, tmp_path, monkeypatch, child_fails
):
    drawn = []
    real = _fork.ForkedJob.submit

    def submit(self, kind, *args, **kwargs):
        if kind == "plots":
            drawn.append(tuple(kwargs["which"]))
        return real(self, "fail" if child_fails else kind, *args, **kwargs)

    monkeypatch.setitem(_worker.JOBS, "fail", _fail)
    monkeypatch.setattr(_fork.ForkedJob, "submit", submit)
    out = tmp_path / "out"
    summary = pipeline.run_recording(stack, out, params=TWO, report=False, fork_channels=True)
    tables, figures = alone_figures
    assert len(figures) == 8
    assert drawn and len(drawn[0]) >= 4  # the child drew its share (or all of them)
    assert _tables(out) == tables and _figures(out) == figures
    assert summary["wall_time_s"]["plots_drawing"] > 0


def test_no_worker_interpreter_beside_the_fork(stack, alone_figures, tmp_path, monkeypatch):
    started = []
    real = _worker.Worker.__init__

    def init(self, *args, **kwargs):
        started.append(kwargs)
        real(self, *args, **kwargs)

    monkeypatch.setattr(_worker.Worker, "__init__", init)
    out = tmp_path / "out"
    pipeline.run_recording(stack, out, params=TWO, report=False, fork_channels=True)
    assert started == []  # the child and this process draw: no interpreter to start
    assert _figures(out) == alone_figures[1]
    # without the fork, the late figure worker still starts
    pipeline.run_recording(stack, tmp_path / "out2", params=TWO, report=False)
    assert len(started) == 1


def test_child_does_not_hold_the_parents_locks(tmp_path):
    import fcntl

    lock = tmp_path / "lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    job = _fork.ForkedJob(JOBS, "sleep", 30)  # alive while the parent lets go
    try:
        time.sleep(0.3)  # the child has closed what it inherited
        os.close(fd)  # the run is gone: its lock must be free at once
        again = os.open(lock, os.O_RDWR)
        fcntl.flock(again, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if the child holds it
        os.close(again)
        assert job.alive
    finally:
        job.close()


def test_a_child_that_exited_is_reaped_and_never_signalled(monkeypatch):
    job = _fork.ForkedJob({"exit": lambda: os._exit(0)}, "exit")
    t0 = time.perf_counter()
    while job.alive:  # reaps it once it has exited
        assert time.perf_counter() - t0 < 10
        time.sleep(0.01)
    assert job.pid is None
    kills = []
    monkeypatch.setattr(os, "kill", lambda *a: kills.append(a))
    job.close()  # its PID may be another process's by now
    assert kills == [] and job.result() is None


def test_green_progress_lines_come_from_the_child(stack, tmp_path):
    import subprocess
    import sys as _sys

    cmd = [_sys.executable, "-m", "bacttrack.cli", "run", str(stack), "--threads", "2"]
    cmd += ["--plots", "none", "--no-report"]
    res = subprocess.run([*cmd, "--out", str(tmp_path / "a")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    green = [line for line in res.stderr.splitlines() if "green: " in line and "detected" in line]
    red = [line for line in res.stderr.splitlines() if "red: " in line and "detected" in line]
    assert green and len(green) == len(red)  # each once, as for the red channel
    quiet = subprocess.run(
        [*cmd, "--out", str(tmp_path / "b"), "-q"], capture_output=True, text=True
    )
    assert quiet.returncode == 0 and "detected" not in quiet.stderr
