"""Jobs in a forked copy of this process: the green channel beside the red one, then figures.

On two or three cores, ``bacttrack run`` tracks the green channel in a child made with
:func:`os.fork` once the run's imports are done, while the parent tracks the red one. The
child starts with every module already imported (a fresh worker interpreter spends about
a second of CPU importing them again, which on two cores competes with detection), and the
two channels then share neither one interpreter's lock (the GIL) nor trackpy's state.
Once it has answered, the child imports the figures' code (``after``) and takes further
jobs: it draws part of the figures while the worker interpreter draws the rest.

Forking a process copies only the thread that forks, so the run forks before it starts any
thread of its own (the import prefetch is joined first, the input's hash starts after) and
only where it owns the process: ``bacttrack run`` and the speed bench ask for it, a library
call of :func:`bacttrack.pipeline.run_recording` does not unless told to (a notebook has
threads of its own). Linux only: macOS frameworks are not fork-safe.

The child reads the recording and writes only its answers, pickled on a pipe, and the
figures it is asked to draw into the run's staging folder, as the worker interpreter does.
It closes every file descriptor it inherited (the output lock above all) but its pipes,
its stdout and stderr go to the null device (the parent reports for both channels), it is
killed when the parent dies (``PR_SET_PDEATHSIG``), and it leaves with :func:`os._exit`,
so no cleanup of the parent's (the staging folder, the output lock) runs in it. Any
failure to fork, to compute or to answer makes :meth:`ForkedJob.result` return None, and
the caller does the job itself.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import sys
import time
from collections.abc import Callable, Mapping
from contextlib import suppress
from typing import Any

__all__ = ["ForkedJob", "can_fork"]

_LEN = struct.Struct(">Q")
_PR_SET_PDEATHSIG = 1


def can_fork() -> bool:
    """Whether this platform forks safely enough for a job (Linux)."""
    return hasattr(os, "fork") and sys.platform.startswith("linux")


def _silence(*, stderr: bool = True) -> None:
    """Point the child's stdout (and ``stderr``) at the null device: the file descriptors
    and Python's streams, which a caller may have replaced by objects of its own."""
    fds = (1, 2) if stderr else (1,)
    null = os.open(os.devnull, os.O_WRONLY)
    for fd in fds:
        os.dup2(null, fd)
    os.close(null)
    sink = open(os.devnull, "w")  # noqa: SIM115 (lives until _exit)
    sys.stdout = sink
    if stderr:
        sys.stderr = sink


def _close_inherited(keep: set[int]) -> None:
    """Close every file descriptor the child inherited but ``keep`` and 0-2: above all
    the run's output lock (an ``flock`` lives as long as any copy of its descriptor), so
    that a killed run's lock is free once the run is gone, whatever its child does."""
    try:
        fds = [int(n) for n in os.listdir("/proc/self/fd")]
    except OSError:
        return
    for fd in fds:
        if fd > 2 and fd not in keep:
            with suppress(OSError):
                os.close(fd)


def _die_with(parent: int) -> None:
    """Have the kernel kill this child when its parent dies (Linux), and check it lives."""
    with suppress(Exception):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # gone before the request took effect
        os._exit(1)


def _write(fd: int, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(_LEN.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view) :]


def _read_exact(fd: int, n: int) -> bytes | None:
    parts, left = [], n
    while left:
        block = os.read(fd, min(left, 1 << 20))
        if not block:
            return None  # the other end closed
        parts.append(block)
        left -= len(block)
    return b"".join(parts)


def _read(fd: int) -> Any:
    """The next message; EOFError when the other end closed."""
    head = _read_exact(fd, _LEN.size)
    if head is None:
        raise EOFError
    body = _read_exact(fd, _LEN.unpack(head)[0])
    if body is None:
        raise EOFError
    return pickle.loads(body)


def _serve(jobs: Mapping[str, Callable[..., Any]], first: tuple, after: str | None, io) -> None:
    """The child: answer ``first``, run ``after``, then answer jobs until the pipe closes."""
    requests, answers = io
    job: tuple | None = first
    while job is not None:
        kind, args, kwargs = job
        try:
            t0 = time.perf_counter()
            value = jobs[kind](*args, **kwargs)
            answer: tuple = ("ok", value, time.perf_counter() - t0)
        except Exception as exc:  # reported: the parent does the job itself
            answer = ("error", repr(exc), 0.0)
        _write(answers, answer)
        if after is not None:
            with suppress(Exception):  # a later job that needs it reports the failure
                jobs[after]()
            after = None
        try:
            job = _read(requests)
        except EOFError:
            job = None


class ForkedJob:
    """``jobs[kind](*args, **kwargs)`` in a forked child, which then takes more jobs.

    The API is :class:`bacttrack._worker.Worker`'s: :meth:`result` collects the first job,
    :meth:`submit` sends the next (one at a time), :meth:`close` ends the child.
    ``started`` is False where the fork failed (or the platform cannot fork): then
    :meth:`result` returns None at once. ``after`` names a job (no arguments, no answer)
    the child runs once it has answered the first, e.g. imports for the jobs to come.
    The child's stdout goes to the null device, and its stderr too unless
    ``keep_stderr`` (for the progress lines of a job that is given a callback).
    """

    def __init__(
        self,
        jobs: Mapping[str, Callable[..., Any]],
        kind: str,
        *args: Any,
        after: str | None = None,
        keep_stderr: bool = False,
        **kwargs: Any,
    ) -> None:
        self.pid: int | None = None
        self._requests: int | None = None  # parent -> child
        self._answers: int | None = None  # child -> parent
        self._pending = False
        self._sender: Any = None  # bacttrack._worker.Sender of the job in flight
        if not can_fork():
            return
        req_r, req_w = os.pipe()  # close-on-exec: later subprocesses do not hold them
        ans_r, ans_w = os.pipe()
        parent = os.getpid()
        try:
            pid = os.fork()
        except OSError:
            for fd in (req_r, req_w, ans_r, ans_w):
                os.close(fd)
            return
        if pid == 0:  # the child: serve, then leave without any cleanup
            code = 1
            try:
                _close_inherited({req_r, ans_w})
                _die_with(parent)
                _silence(stderr=not keep_stderr)
                _serve(jobs, (kind, args, kwargs), after, (req_r, ans_w))
                code = 0
            except BaseException:
                pass
            finally:
                os._exit(code)
        os.close(req_r)
        os.close(ans_w)
        self.pid, self._requests, self._answers = pid, req_w, ans_r
        self._pending = True

    @property
    def started(self) -> bool:
        return self.pid is not None

    @property
    def alive(self) -> bool:
        """Started, not closed, and its child not exited (an exited child is reaped here
        and never signalled again: its PID may be another process's by then)."""
        if self.pid is None:
            return False
        try:
            done, _ = os.waitpid(self.pid, os.WNOHANG)
        except ChildProcessError:
            done = self.pid
        if done == 0:
            return True
        self.pid = None
        self.close()
        return False

    def submit(self, kind: str, *args: Any, **kwargs: Any) -> bool:
        """Send the next job without waiting; False when the child is gone or busy."""
        if self._pending or self._requests is None or not self.alive:
            return False
        from ._worker import Sender

        fd = self._requests
        self._pending = True
        self._sender = Sender(lambda: _write(fd, (kind, args, kwargs)), "bacttrack-fork-send")
        return True

    def result(self) -> tuple[Any, float] | None:
        """(the job's return value, the child's seconds on it), or None on any failure.

        After a failure the child is ended (later submits return False)."""
        if not self._pending or self._answers is None:
            return None
        self._pending = False
        try:
            answer = _read(self._answers)
        except Exception:
            answer = None
        error = self._sender.join() if self._sender is not None else None
        self._sender = None
        from ._worker import unpack_answer

        got = unpack_answer(answer, error)
        if got is None:
            self.close()
        return got

    def close(self) -> None:
        """End the child (a job in progress is abandoned; idempotent)."""
        pid, self.pid = self.pid, None
        if pid is not None:  # not reaped yet, so the PID is still our child's
            with suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            with suppress(ChildProcessError):
                os.waitpid(pid, 0)
        if self._sender is not None:  # its write fails now that the child is gone
            self._sender.join()
            self._sender = None
        for name in ("_requests", "_answers"):
            fd = getattr(self, name)
            if fd is not None:
                with suppress(OSError):
                    os.close(fd)
                setattr(self, name, None)
        self._pending = False
