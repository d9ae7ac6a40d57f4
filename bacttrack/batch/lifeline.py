"""Batch workers die with their batch (standard library only: it loads in a fresh worker
before anything heavy, so the guards are up within a fraction of a second).

A worker that outlives its batch (say, ``kill -9`` of the batch) could go on writing and
overwrite the results of a later batch with stale options. Three guards, set up by
:func:`worker_init`, the initializer of every worker process:

* Linux: the kernel's parent-death signal (``prctl(PR_SET_PDEATHSIG, SIGKILL)``), when the
  worker was started by a thread that outlives it (see :func:`worker_init`);
* a daemon thread polling the parent PID every :data:`PARENT_POLL_S` seconds;
* :func:`exit_if_orphaned` just before any output is renamed into place
  (``bacttrack._io.COMMIT_CHECKS``), so an orphan never commits a result.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time

PARENT_POLL_S = 0.5  # how often a worker checks that its batch is still alive
_PR_SET_PDEATHSIG = 1  # linux/prctl.h

#: The batch process this worker serves; None outside batch workers.
PARENT_PID: int | None = None


def exit_if_orphaned() -> None:
    """End this process at once when it is a batch worker whose batch is gone."""
    if PARENT_PID is not None and os.getppid() != PARENT_PID:
        os._exit(1)


def _watch_parent() -> None:
    while True:
        exit_if_orphaned()
        time.sleep(PARENT_POLL_S)


def set_parent_death_signal() -> None:
    """Linux: the kernel SIGKILLs this process when the thread that started it exits."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(
            ctypes.c_int(_PR_SET_PDEATHSIG),
            ctypes.c_ulong(signal.SIGKILL),
            ctypes.c_ulong(0),
            ctypes.c_ulong(0),
            ctypes.c_ulong(0),
        )


def worker_init(parent_pid: int, death_signal: bool) -> None:
    """Initializer of every batch worker process: die with the batch ``parent_pid``.

    Parameters
    ----------
    parent_pid : int
        The batch process (``os.getpid()`` there, not ``os.getppid()`` here: the batch
        may already be gone).
    death_signal : bool
        Also ask the kernel for SIGKILL on the parent's death. The signal follows the
        *thread* that started the worker, so the caller passes True only when every
        worker is started by a thread that lives as long as the pool.
    """
    global PARENT_PID
    PARENT_PID = parent_pid
    # the pool's processes already share the cores: no run starts its own worker
    # interpreter (bacttrack._slot.WorkerSlot), whose imports would only add CPU
    os.environ["BACTTRACK_WORKER"] = "0"
    if death_signal:
        set_parent_death_signal()
    exit_if_orphaned()  # the batch died before the guards were up
    threading.Thread(target=_watch_parent, name="bacttrack-parent-watch", daemon=True).start()
