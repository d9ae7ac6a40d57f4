"""Child processes timed for the benchmarks: wall time, exit status, peak RSS (own and
with the process's children)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any


def _exe(name: str = "bacttrack") -> list[str]:
    """The console script beside this interpreter, else ``python -m bacttrack.cli``."""
    script = Path(sys.executable).with_name(name)
    return [str(script)] if script.exists() else [sys.executable, "-m", "bacttrack.cli"]


def _tree_rss_kb(pid: int) -> int:
    """Summed RSS (KiB) of ``pid`` and its descendants, from /proc (0 where unreadable).

    Pages a forked child shares with its parent count twice: an upper bound."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as fh:
                total += next((int(x.split()[1]) for x in fh if x.startswith("VmRSS")), 0)
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    todo += [int(c) for c in fh.read().split()]
        except (OSError, ValueError):
            continue
    return total


def _hwm_kb(pid: int) -> int:
    """Peak RSS (KiB) of ``pid``'s current program (``VmHWM``; 0 where unreadable)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            return next((int(x.split()[1]) for x in fh if x.startswith("VmHWM")), 0)
    except (OSError, ValueError):
        return 0


def _watch_tree(pid: int, done: threading.Event, peak: list[int], every_s: float = 0.02) -> None:
    """``peak[0]``: the tree's summed RSS; ``peak[1]``: the process's own ``VmHWM``."""
    while not done.wait(every_s):
        peak[0] = max(peak[0], _tree_rss_kb(pid))
        peak[1] = max(peak[1], _hwm_kb(pid))


def spawn(cmd: list[str], *, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``cmd``; its wall time, exit status, output and peak RSS: its own and, sampled
    every 20 ms, that of it and its children together (``peak_tree_rss_mb``: a run's
    forked child and worker interpreter; Linux).

    Its own peak is the largest ``VmHWM`` read from /proc while it runs. ``os.wait4``'s
    ``ru_maxrss`` is only the fallback: Linux keeps the high-water mark of the memory a
    child replaces at ``exec``, and a child started by ``vfork`` replaces its parent's,
    so a bare ``python -c pass`` from a parent holding 600 MB reads 627 MB there."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env)
        done, peak = threading.Event(), [0, 0]
        watch = threading.Thread(target=_watch_tree, args=(proc.pid, done, peak), daemon=True)
        watch.start()
        _, status, usage = os.wait4(proc.pid, 0)
        done.set()
        watch.join()
        wall = time.perf_counter() - t0
        own_kb = peak[1] or usage.ru_maxrss  # Linux: KiB
        proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
        out.seek(0)
        err.seek(0)
        res = {
            "wall_s": wall,
            "rc": proc.returncode,
            "stdout": out.read(),
            "stderr": err.read(),
            "peak_rss_mb": own_kb / 1024.0,
            "peak_tree_rss_mb": max(peak[0], own_kb) / 1024.0,
            "cpu_s": usage.ru_utime + usage.ru_stime,
        }
    if res["rc"] != 0:
        tail = res["stderr"].strip().splitlines()[-3:]
        raise RuntimeError(f"{' '.join(cmd[:3])} ... failed (exit {res['rc']}): {tail}")
    return res
