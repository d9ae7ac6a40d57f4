"""The worker interpreter beside a run (green channel, figures): same outputs, safe fallbacks."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bacttrack import _slot, _worker, pipeline
from bacttrack.params import PipelineParams
from bacttrack.synth import draw_recording, write_recording

FOUR = PipelineParams.from_dict({"stack": {"threads": 4}})  # a worker whatever the machine
TABLES = ("frames.csv", "runs.csv", "tracks_red.csv", "tracks_green.csv")


@pytest.fixture(autouse=True)
def offload_any_size(monkeypatch):
    """The green channel goes to the worker however small the test recording."""
    monkeypatch.setattr(pipeline, "OFFLOAD_MIN_PIXEL_FRAMES", 0)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    d = tmp_path_factory.mktemp("worker")
    rec = draw_recording(n_cells=6, shape=(128, 128), n_frames=80, seed=5, render=False)
    write_recording(rec, d / "rec")
    return d / "rec.tif"


@pytest.fixture(scope="module")
def alone(stack, tmp_path_factory):
    """The run in one process (no worker): the reference outputs."""
    out = tmp_path_factory.mktemp("alone") / "out"
    mp = pytest.MonkeyPatch()
    mp.setenv("BACTTRACK_WORKER", "0")
    try:
        pipeline.run_recording(stack, out, params=FOUR)
    finally:
        mp.undo()
    return _outputs(out)


def _outputs(out):
    files = {n: (out / n).read_bytes() for n in TABLES}
    files.update({p.name: p.read_bytes() for p in sorted((out / "plots").glob("*.png"))})
    return files


def _spy(monkeypatch, base=_worker.Worker):
    jobs = []

    class Spy(base):
        def submit(self, kind, *args, **kwargs):
            sent = super().submit(kind, *args, **kwargs)
            if sent:
                jobs.append(kind)
            return sent

    monkeypatch.setattr(_worker, "Worker", Spy)
    return jobs


def test_worker_gives_the_same_outputs(stack, alone, tmp_path, monkeypatch):
    jobs = _spy(monkeypatch)
    summary = pipeline.run_recording(stack, tmp_path / "out", params=FOUR)
    assert jobs == ["track", "plots"]  # the green channel, then the figures
    assert summary["wall_time_s"]["plots_drawing"] > 0
    got = _outputs(tmp_path / "out")
    assert len(alone["frames.csv"]) > 1000 and sum(n.endswith(".png") for n in alone) == 8
    assert got == alone  # tables and PNGs byte for byte
    assert "figures" in (tmp_path / "out" / "report.html").read_text()


def test_late_worker_on_two_cores_draws_the_figures(stack, alone, tmp_path, monkeypatch):
    """On 2-3 cores a figure-only worker starts once a channel is detected (this small
    recording is linked before the worker's imports end: wait for them here)."""
    monkeypatch.setattr(_slot, "LATE_WORKER_WAIT_S", 60.0)
    jobs = _spy(monkeypatch)
    two = PipelineParams.from_dict({"stack": {"threads": 2}})
    pipeline.run_recording(stack, tmp_path / "out", params=two)
    assert jobs == ["plots"]
    assert _outputs(tmp_path / "out") == alone


def test_a_late_worker_not_ready_leaves_the_figures_here(stack, alone, tmp_path, monkeypatch):
    monkeypatch.setattr(_slot, "LATE_WORKER_WAIT_S", 0.0)
    jobs = _spy(monkeypatch)
    monkeypatch.setattr(_worker.Worker, "ready", lambda self, timeout_s=0.0: False)
    two = PipelineParams.from_dict({"stack": {"threads": 2}})
    pipeline.run_recording(stack, tmp_path / "out", params=two)
    assert jobs == []
    assert _outputs(tmp_path / "out") == alone


def test_which_runs_get_a_worker(monkeypatch):
    slot = pipeline.start_worker("all", 1)
    assert slot.worker is None and not slot.draws_figures
    slot = pipeline.start_worker("none", 2)  # nothing to draw, too few cores to track
    assert slot.worker is None and not slot.draws_figures
    slot = pipeline.start_worker("all", 2)
    assert slot.worker is None and slot.draws_figures  # waits for the first detection
    slot.start_late()
    try:
        assert slot.worker is not None and slot.worker.ready(30.0)
    finally:
        slot.close()
    assert slot.worker is None
    monkeypatch.setenv("BACTTRACK_WORKER", "0")
    assert not pipeline.start_worker("all", 8).draws_figures


@pytest.mark.slow
def test_a_dead_worker_leaves_its_jobs_here(stack, alone, tmp_path, monkeypatch):
    class Dead(_worker.Worker):
        def submit(self, kind, *args, **kwargs):
            if self._proc is not None:
                self._proc.kill()
                self._proc.wait()
            return super().submit(kind, *args, **kwargs)

    _spy(monkeypatch, Dead)
    pipeline.run_recording(stack, tmp_path / "out", params=FOUR)
    assert _outputs(tmp_path / "out") == alone


@pytest.mark.slow
def test_failing_jobs_are_done_here(stack, alone, tmp_path, monkeypatch):
    class Garbled(_worker.Worker):
        def submit(self, kind, *args, **kwargs):  # jobs the child cannot do
            if kind == "track":
                return super().submit(kind, {"path": tmp_path / "missing.tif"}, "green")
            return super().submit(kind, "not a table", None, None, str(tmp_path / "x"))

    jobs = _spy(monkeypatch, Garbled)
    pipeline.run_recording(stack, tmp_path / "out", params=FOUR)
    assert jobs == ["track"]  # a failed job closes the worker: the figures are drawn here
    assert _outputs(tmp_path / "out") == alone
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_script_without_main_guard_runs_once(stack, tmp_path):
    """A user's script calling bacttrack at module level (no ``__main__`` guard) is not
    re-run by the worker, as multiprocessing's spawn would re-run it."""
    marker = tmp_path / "count.txt"
    script = tmp_path / "user_script.py"
    script.write_text(
        textwrap.dedent(
            f"""
            from bacttrack.params import PipelineParams
            from bacttrack.pipeline import run_recording
            with open({str(marker)!r}, "a") as fh:
                fh.write("x")
            params = PipelineParams.from_dict({{"stack": {{"threads": 4}}}})
            run_recording({str(stack)!r}, {str(tmp_path / "out")!r}, params=params)
            """
        )
    )
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert marker.read_text() == "x"
    assert sum(1 for _ in (tmp_path / "out" / "plots").glob("*.png")) == 8


def _children(pid):
    """PIDs of the live processes whose parent is ``pid`` and that run the worker."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid and b"bacttrack._worker" in cmd:
            found.append(int(d.name))
    return found


def _alive(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_worker_dies_with_a_killed_run(stack, tmp_path):
    """SIGKILL of `bacttrack run` leaves no worker running (it polls its parent)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "bacttrack.cli", "run", str(stack), "--out",
         str(tmp_path / "out"), "--threads", "4", "-q"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    workers = []
    deadline = time.monotonic() + 30
    while not workers and time.monotonic() < deadline and proc.poll() is None:
        workers = _children(proc.pid)
        time.sleep(0.02)
    proc.kill()
    proc.wait()
    assert workers, "the run started no worker"
    deadline = time.monotonic() + 5
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_parent_watch_ends_a_busy_worker():
    """A worker in the middle of a long job (here: a sleep) exits when its parent dies."""
    child = (
        "import os, sys, time; from bacttrack._worker import _exit_with_parent; "
        "_exit_with_parent(int(sys.argv[1]), 0.05); print('watching', flush=True); "
        "time.sleep(60)"
    )
    parent = (
        "import os, subprocess, sys, time; "
        f"p = subprocess.Popen([sys.executable, '-c', {child!r}, str(os.getpid())], "
        "stdout=subprocess.PIPE, text=True); p.stdout.readline(); "
        "print(p.pid, flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    worker = int(proc.stdout.readline())
    assert _alive(worker)
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 5
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(worker)
