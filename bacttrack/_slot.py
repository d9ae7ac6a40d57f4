"""The helpers of one run: its worker interpreter, its forked child, who draws the figures.

:class:`WorkerSlot` holds what beside a ``bacttrack run`` can take work off it: a worker
interpreter (:mod:`bacttrack._worker`) and, on 2-3 cores, a forked child that tracks the
green channel (:mod:`bacttrack._fork`); :meth:`WorkerSlot.for_figures` says who draws the
figures. :func:`bacttrack.pipeline.track_channels` and
:func:`bacttrack.pipeline.write_outputs` use them; any failure hands the job back.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable
from typing import Any

from .params import PipelineParams

#: Cores from which a run starts its worker interpreter at once, for the green channel of
#: a large recording and the figures. Its imports (pandas, scipy, trackpy, matplotlib: ~2 s
#: of CPU, measured on the 2-core development machine) would compete with detection on
#: fewer cores; there a figure-only worker starts once the first channel is detected, so
#: that its imports (~0.8 s) run beside the single-threaded linking.
WORKER_MIN_CORES = 4
#: Seconds the figures wait for a late worker still importing before drawing here.
LATE_WORKER_WAIT_S = 0.2


#: A figure helper that stands for this process (:meth:`WorkerSlot.for_figures`).
HERE = "here"


def _warm_quietly(warm: Callable[[], None]) -> None:
    with contextlib.suppress(Exception):  # the figures' own imports report a failure
        warm()


class WorkerSlot:
    """The run's worker interpreter (:class:`bacttrack._worker.Worker`) and forked child
    (:class:`bacttrack._fork.ForkedJob`), if any.

    With at least :data:`WORKER_MIN_CORES` cores (``threads``; None: every core) the worker
    starts at once; with 2-3 cores the green channel goes to a forked child where the
    caller asks for it (:meth:`fork_green`), else a worker for the figures starts at
    :meth:`start_late` (when the first channel is detected); otherwise neither.
    ``BACTTRACK_WORKER=0`` turns both off.
    """

    def __init__(self, plots: str, threads: int | None) -> None:
        n = threads if threads is not None else (os.cpu_count() or 1)
        self.worker: Any = None
        self.forked: Any = None  # the green channel's ForkedJob (fork_green)
        self._warming: threading.Thread | None = None  # figures' imports here (idle)
        self._warm_when_idle = False
        self._cores = n
        self._plots = plots
        self._late = False
        self._lock = threading.Lock()
        self._off = os.environ.get("BACTTRACK_WORKER", "1") == "0"
        if n < 2 or self._off:
            return
        if n >= WORKER_MIN_CORES:
            self.worker = self._start(figures_only=False)
        elif plots != "none":
            self._late = True

    @staticmethod
    def _start(*, figures_only: bool) -> Any:
        from ._worker import Worker

        worker = Worker(figures_only=figures_only)
        return worker if worker.alive else None

    def fork_green(
        self,
        recording: Any,
        params: PipelineParams,
        *,
        drift: Any,
        reopen: dict[str, Any],
        before: threading.Thread | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> None:
        """Start tracking the green channel in a forked child (:mod:`bacttrack._fork`).

        ``progress`` is the green channel's ``detect_channel`` progress callback (None: no
        lines); the child calls it and writes its lines on the run's stderr.

        Only on 2 or more cores where no worker interpreter runs yet (from
        :data:`WORKER_MIN_CORES` cores the worker takes large recordings), for a
        recording with a green channel, on Linux, and not with ``BACTTRACK_WORKER=0``.
        ``before`` (the import prefetch) is joined first: a fork in the middle of an
        import would hand the child a half-imported module. Call it before the run starts
        threads of its own.
        """
        from ._fork import ForkedJob, can_fork

        if (
            self._off
            or self._cores < 2
            or self.worker is not None
            or self.forked is not None
            or recording.green is None
            or not can_fork()
        ):
            return
        if before is not None:
            before.join()
        from ._worker import JOBS

        job = green_job(
            recording, params, drift=drift, threads=max(1, self._cores - self._cores // 2)
        )
        # then it readies the figures' code, to draw half of them beside this process
        after = "warm_figures" if self._plots != "none" else None
        if progress is not None:
            job["progress"] = progress
        forked = ForkedJob(
            JOBS, "track", reopen, "green", after=after, keep_stderr=progress is not None, **job
        )
        if forked.started:
            self.forked = forked

    def start_late(self) -> None:
        """Start the figure-only worker now, if this run has one waiting (thread-safe).

        Where a forked child tracks the green channel, no worker interpreter is started
        (its start costs a run on 2 cores about a second of CPU while both channels are
        detected): this process imports the figures' code while it waits for the child's
        channel (:meth:`idle`), and the figures are shared between it and the child."""
        with self._lock:
            if not (self._late and self.worker is None):
                return
            self._late = False
            if self.forked is not None:
                self._warm_when_idle = True  # see idle()
            else:
                self.worker = self._start(figures_only=True)

    def idle(self) -> None:
        """This process is about to wait for the forked child's channel: where no worker
        interpreter was started for the figures (:meth:`start_late`), import their code
        now on a thread, in the time otherwise spent waiting."""
        with self._lock:
            if not self._warm_when_idle:
                return
            self._warm_when_idle = False
            from ._worker import _warm_figures

            self._warming = threading.Thread(
                target=_warm_quietly, args=(_warm_figures,), name="bacttrack-warm", daemon=True
            )
            self._warming.start()

    @property
    def draws_figures(self) -> bool:
        """A worker is (or will be) there to draw the figures."""
        return self.worker is not None or self._late

    def for_figures(self) -> list[Any]:
        """The helpers ready to draw: the worker (if ready, else it is stopped), the
        forked child once it has answered its channel, and :data:`HERE` (this process)
        where it warmed the figures' code beside the child (the figures are shared out)."""
        helpers: list[Any] = []
        if self._warming is not None:
            self._warming.join()  # matplotlib is not thread-safe: the warm-up ends first
            self._warming = None
            if self.forked is not None and self.forked.alive:
                helpers.append(HERE)
        if self.worker is not None:
            if self.worker.ready(LATE_WORKER_WAIT_S):
                helpers.append(self.worker)
            else:
                worker, self.worker, self._late = self.worker, None, False
                worker.close()
        if self.forked is not None and self.forked.alive:
            helpers.append(self.forked)
        return helpers

    def close(self) -> None:
        worker, self.worker, self._late = self.worker, None, False
        forked, self.forked = self.forked, None
        if forked is not None:
            forked.close()
        if worker is not None:
            worker.close()


def start_worker(plots: str, threads: int | None) -> WorkerSlot:
    """The :class:`WorkerSlot` of a run with these ``plots`` and ``threads``."""
    return WorkerSlot(plots, threads)


@contextlib.contextmanager
def _closing(slot: WorkerSlot):
    try:
        yield slot
    finally:
        slot.close()


def green_job(
    recording: Any, params: PipelineParams, *, drift: Any, threads: int
) -> dict[str, Any]:
    """The keywords of :func:`detect_and_link` for the green channel of ``recording``,
    as :func:`bacttrack.pipeline.track_channels` gives them, on ``threads`` threads."""
    from .pipeline import predictive_drift

    return {
        "link_params": params.link,
        "pixel_size_um": recording.pixel_size_um,
        "fps": recording.fps,
        "drift_um_s": predictive_drift(drift, params),
        "link": True,
        "threads": threads,
        "detect_params": params.detect_green,
    }
