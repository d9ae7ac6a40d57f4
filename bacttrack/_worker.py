"""A second interpreter that works beside ``bacttrack run``: one channel, then the figures.

``bacttrack run`` on two or more cores starts :class:`Worker` when it enters its output
folder: a fresh ``python -m bacttrack._worker`` imports the detection and linking code
(trackpy with it), then matplotlib, while the parent opens the recording. It then takes
jobs one at a time, each pickled over its stdin and answered on its stdout:

- ``"track"``: open the recording itself and detect and link one channel
  (:func:`bacttrack.pipeline.detect_and_link`), while the parent does the other: the two
  channels run in parallel without sharing one interpreter's lock (the GIL) or trackpy's
  module state. The same functions on the same pixels give the same tables.
- ``"plots"``: draw the figures (:func:`bacttrack.plots.make_plots`) into the (staging)
  folder while the parent writes the tables and the report's gallery.

A plain subprocess rather than :mod:`multiprocessing`: ``spawn`` and ``forkserver`` re-run
the parent's ``__main__`` in the child, which breaks a user's script without an
``if __name__ == "__main__"`` guard, and ``fork`` copies a process with live threads. The
child reads only its stdin and the recording, and writes only the figures and its answers;
when the parent dies it exits within :data:`PARENT_POLL_S`, even in the middle of a job.
Any failure to start, to compute or to answer makes the caller do the job itself
(:meth:`Worker.result` returns None).
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["Worker"]

#: seconds a finished parent waits for the worker to exit before killing it
EXIT_WAIT_S = 2.0
#: the byte the worker writes once its imports are done
READY = b"R"
#: seconds between the worker's checks that its parent still lives
PARENT_POLL_S = 0.2


class Sender:
    """Writes one job to a helper on a thread: a pipe holds 64 KiB and the helper may
    still be importing, so the caller does not wait. :meth:`join` returns the write's
    error, if any (the helper died)."""

    def __init__(self, write: Callable[[], None], name: str) -> None:
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(write,), name=name, daemon=True)
        self._thread.start()

    def _run(self, write: Callable[[], None]) -> None:
        try:
            write()
        except BaseException as exc:  # the helper died: result() says so
            self.error = exc

    def join(self) -> BaseException | None:
        self._thread.join()
        return self.error


def unpack_answer(answer: Any, send_error: BaseException | None) -> tuple[Any, float] | None:
    """(value, seconds) of a helper's ``("ok", value, seconds)`` answer to a job that was
    sent whole, else None."""
    if send_error is not None or not isinstance(answer, tuple) or len(answer) != 3:
        return None
    return (answer[1], answer[2]) if answer[0] == "ok" else None


class Worker:
    """One worker interpreter; :meth:`submit` a job, then :meth:`result`, then the next."""

    def __init__(self, *, figures_only: bool = False) -> None:
        self._proc: subprocess.Popen | None = None
        self._sender: Sender | None = None
        self._used = False
        self._ready = False
        # the parent's pid on the command line: it may be gone before the child asks
        args = ["--parent", str(os.getpid()), *(["--figures"] if figures_only else [])]
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "bacttrack._worker", *args],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
        except OSError:
            self._proc = None

    @property
    def alive(self) -> bool:
        """Started and not exited."""
        return self._proc is not None and self._proc.poll() is None

    def ready(self, timeout_s: float = 0.0) -> bool:
        """Whether the worker has finished its imports (waiting at most ``timeout_s``)."""
        if self._ready or not self.alive:
            return self._ready and self.alive
        import select

        try:
            readable, _, _ = select.select([self._proc.stdout], [], [], timeout_s)
            if readable:
                self._ready = self._proc.stdout.read(1) == READY
        except (OSError, ValueError):
            self._ready = False
        return self._ready

    def submit(self, kind: str, *args: Any, **kwargs: Any) -> bool:
        """Send a job without waiting for it; False when the worker is gone or busy."""
        if not self.alive or self._sender is not None:
            return False
        payload = pickle.dumps((kind, args, kwargs), protocol=pickle.HIGHEST_PROTOCOL)
        stdin = self._proc.stdin

        def send() -> None:
            stdin.write(payload)
            stdin.flush()

        self._used = True
        self._sender = Sender(send, "bacttrack-worker")
        return True

    def result(self) -> tuple[Any, float] | None:
        """(the job's return value, the child's seconds on it), or None on any failure.

        After a failure the worker is closed (later submits return False)."""
        if self._proc is None or self._sender is None:
            return None
        try:
            if not self._ready:  # the ready byte comes first
                self._ready = self._proc.stdout.read(1) == READY
            answer = pickle.load(self._proc.stdout) if self._ready else None
        except Exception:
            answer = None
        error = self._sender.join()
        self._sender = None
        got = unpack_answer(answer, error)
        if got is None:
            self.close()
        return got

    def close(self) -> None:
        """End the worker (a job in progress is abandoned)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if not self._used or self._sender is not None:  # nothing to finish: stop it now
            proc.kill()
        for stream in (proc.stdin, proc.stdout):
            try:
                stream.close()
            except Exception:
                pass
        try:
            proc.wait(timeout=EXIT_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# --------------------------------------------------------------------------- the child


def track(
    open_kw: dict[str, Any],
    channel: str,
    *,
    pixel_size_um: float,
    fps: float,
    **kw: Any,
) -> tuple:
    """Open the recording (``pipeline.open_input(**open_kw)``) and detect and link one
    channel with the parent's calibration: ``pipeline.detect_and_link``'s result."""
    from .pipeline import detect_and_link, open_input

    rec = open_input(**open_kw)
    try:
        stack = rec.green if channel == "green" else rec.red
        return detect_and_link(stack, pixel_size_um=pixel_size_um, fps=fps, **kw)
    finally:
        rec.close()


def _plots(*args: Any, **kwargs: Any) -> list:
    from .plots import make_plots

    return make_plots(*args, **kwargs)


def _warm_figures_job() -> None:
    _warm_figures()


JOBS = {"track": track, "plots": _plots, "warm_figures": _warm_figures_job}


def _warm_figures() -> None:
    """Import matplotlib and draw one small figure: fonts and caches load now."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from . import plots  # noqa: F401

    fig = Figure(figsize=(1, 1), dpi=50)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot([0, 1], [0, 1])
    ax.set_xlabel("x")
    fig.savefig(io.BytesIO(), format="png")


def _warm(figures_only: bool) -> threading.Thread | None:
    """Import the tracking code now, the figures' on a thread (needed later); or, for a
    worker that only draws, the figures' code now."""
    if figures_only:
        _warm_figures()
        return None
    from . import detect, link, pipeline  # noqa: F401

    def figures() -> None:
        try:
            _warm_figures()
        except Exception:
            pass  # a plots job reports it

    thread = threading.Thread(target=figures, daemon=True)
    thread.start()
    return thread


def _exit_with_parent(parent_pid: int, period_s: float = PARENT_POLL_S) -> None:
    """Leave at once (mid-job too) when the parent is gone: its folder is not ours."""

    def watch() -> None:
        while True:
            time.sleep(period_s)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="bacttrack-parent-watch", daemon=True).start()


def main() -> int:
    """The worker: warm up, then answer pickled jobs from stdin until it closes."""
    argv = sys.argv[1:]
    parent = int(argv[argv.index("--parent") + 1]) if "--parent" in argv else os.getppid()
    if os.getppid() != parent:
        return 1  # the parent is already gone
    _exit_with_parent(parent)
    try:
        warming = _warm("--figures" in sys.argv[1:])
    except Exception:
        warming = None  # the jobs will fail and say so
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    stdout.write(READY)
    stdout.flush()
    while True:
        try:
            kind, args, kwargs = pickle.load(stdin)
        except EOFError:
            return 0
        except Exception:
            return 1
        try:
            if kind == "plots" and warming is not None:
                warming.join()  # matplotlib's import is not thread-safe with our own
            t0 = time.perf_counter()
            value = JOBS[kind](*args, **kwargs)
            answer: tuple = ("ok", value, time.perf_counter() - t0)
        except BaseException as exc:  # reported to the parent, which does the job itself
            answer = ("error", repr(exc), 0.0)
        pickle.dump(answer, stdout, protocol=pickle.HIGHEST_PROTOCOL)
        stdout.flush()


if __name__ == "__main__":
    code = main()
    # every job's files are committed and its answer flushed before the next read, so
    # nothing is left to do: skip the interpreter's teardown (0.3 s with matplotlib)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
