"""One job in a forked copy of this process: the green channel beside the red one.

On two or three cores, ``bacttrack run`` tracks the green channel in a child made with
:func:`os.fork` once the run's imports are done, while the parent tracks the red one. The
child starts with every module already imported (a fresh worker interpreter spends about
a second of CPU importing them again, which on two cores competes with detection), and the
two channels then share neither one interpreter's lock (the GIL) nor trackpy's state.

Forking a process copies only the thread that forks, so the run forks before it starts any
thread of its own (the import prefetch is joined first, the input's hash starts after) and
only where it owns the process: ``bacttrack run`` and the speed bench ask for it, a library
call of :func:`bacttrack.pipeline.run_recording` does not unless told to (a notebook has
threads of its own). Linux only: macOS frameworks are not fork-safe.

The child writes nothing but its answer, pickled on a pipe; its stdout and stderr go to
the null device (the parent reports for both channels), and it leaves with
:func:`os._exit`, so no cleanup of the parent's (the staging folder, the output lock)
runs in it. Any failure to fork, to compute or to answer makes :meth:`ForkedJob.result`
return None, and the caller does the job itself.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import time
from collections.abc import Callable
from contextlib import suppress
from typing import Any

__all__ = ["ForkedJob", "can_fork"]


def can_fork() -> bool:
    """Whether this platform forks safely enough for a job (Linux)."""
    return hasattr(os, "fork") and sys.platform.startswith("linux")


def _silence() -> None:
    """Point the child's stdout and stderr at the null device (the file descriptors and
    Python's streams, which a caller may have replaced by objects of its own)."""
    null = os.open(os.devnull, os.O_WRONLY)
    for fd in (1, 2):
        os.dup2(null, fd)
    os.close(null)
    sys.stdout = sys.stderr = open(os.devnull, "w")  # noqa: SIM115 (lives until _exit)


class ForkedJob:
    """``fn(*args, **kwargs)`` in a forked child; :meth:`result` collects it.

    ``started`` is False where the fork failed (or the platform cannot fork): then
    :meth:`result` returns None at once.
    """

    def __init__(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        self.pid: int | None = None
        self._read: int | None = None
        if not can_fork():
            return
        read, write = os.pipe()  # close-on-exec: later subprocesses do not hold them
        try:
            pid = os.fork()
        except OSError:
            os.close(read)
            os.close(write)
            return
        if pid == 0:  # the child: compute, answer, leave without any cleanup
            code = 1
            try:
                os.close(read)
                _silence()
                t0 = time.perf_counter()
                value = fn(*args, **kwargs)
                answer = ("ok", value, time.perf_counter() - t0)
                with os.fdopen(write, "wb") as pipe:
                    pickle.dump(answer, pipe, protocol=pickle.HIGHEST_PROTOCOL)
                code = 0
            except BaseException:  # any failure: the parent does the job itself
                pass
            finally:
                os._exit(code)
        os.close(write)
        self.pid, self._read = pid, read

    @property
    def started(self) -> bool:
        return self.pid is not None

    def result(self) -> tuple[Any, float] | None:
        """(the job's return value, the child's seconds on it), or None on any failure."""
        if self.pid is None or self._read is None:
            return None
        read, self._read = self._read, None
        try:
            with os.fdopen(read, "rb") as pipe:
                data = pipe.read()  # until the child closes its end (it exits)
        except OSError:
            data = b""
        ok = self._reap() == 0
        if not ok or not data:
            return None
        try:
            kind, value, seconds = pickle.loads(data)
        except Exception:
            return None
        return (value, seconds) if kind == "ok" else None

    def close(self) -> None:
        """Abandon the job: end the child if it still runs (idempotent)."""
        if self.pid is None:
            return
        if self._read is not None:
            os.close(self._read)
            self._read = None
        with suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)
        self._reap()

    def _reap(self) -> int | None:
        """Wait for the child; its exit code (None if it was reaped already)."""
        pid, self.pid = self.pid, None
        if pid is None:
            return None
        try:
            _, status = os.waitpid(pid, 0)
        except ChildProcessError:
            return None
        return os.waitstatus_to_exitcode(status)
