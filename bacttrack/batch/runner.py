"""Running a batch: work units, executors whose workers die with their batch, the scheduler
of drift-then-recordings per condition, and :func:`run_batch`."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import contextvars
import multiprocessing
import os
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from .. import __version__, _io
from .._io import check_not_input, output_lock
from ..drift import Drift
from ..errors import BacttrackWarning, InputError, warn
from ..params import PipelineParams
from . import lifeline
from .config import Plan, plan_batch
from .discover import SUMMARY_DIR, Condition, experiment_folder
from .lifeline import worker_init
from .pool import pool_groups, write_pooled
from .report import BatchResult, Record, write_failures, write_report
from .state import (
    DRIFT_NAME,
    FAILURES_NAME,
    REPORT_NAME,
    STATE_NAME,
    DriftEntry,
    HashCache,
    check_batch_out,
    clean_batch_folder,
    mark_batch_folder,
    params_digest,
    stamp,
    up_to_date,
)

SCHEDULER_TIMEOUT = "5s"  # connecting to a --scheduler (one line and exit 2 past it)
#: With tasks pending and none finished for this long, ask the executor whether they ever
#: will (a dask cluster may have lost its scheduler or every worker: dask_exec.py).
POLL_S = 5.0

Progress = Callable[[str], None]
#: ``analyse_one(path, out_dir, *, params, drift, plots) -> summary dict`` (summary.json)
AnalyseOne = Callable[..., dict[str, Any]]
#: ``measure_one(calibration, out_json, *, params) -> Drift`` (writes drift.json)
MeasureOne = Callable[..., Drift]


#: ``(lock file, holder)`` of the batch whose task runs in this thread (see BatchGone).
_TASK_BATCH: contextvars.ContextVar[tuple[str, str] | None] = contextvars.ContextVar(
    "bacttrack_task_batch", default=None
)


class BatchGone(RuntimeError):
    """The batch that started a task no longer holds its output folder's lock: another
    batch took the folder over (or it ended), so the task's result must not be written."""


def check_task_batch() -> None:
    """Raise :class:`BatchGone` when the batch of the task running here lost OUT's lock.

    This guards workers that are not the batch's own processes (a dask cluster's): a
    killed batch's task still running there must not overwrite the results of the batch
    that took its folder over. The lock file beside OUT names its holder.
    """
    guard = _TASK_BATCH.get()
    if guard is None:
        return
    lock, holder = guard
    try:
        now = Path(lock).read_text().split()[:1]
    except OSError:
        now = []
    if now != [holder]:
        raise BatchGone(
            f"the batch {holder} that started this task no longer holds {lock}"
            f" (now: {now[0] if now else 'nobody'}); its result is not written"
        )


# Before any output is renamed into place: a batch worker whose batch is gone exits
# (lifeline.py; a no-op elsewhere), and a task whose batch lost OUT writes nothing.
for _check in (lifeline.exit_if_orphaned, check_task_batch):
    if _check not in _io.COMMIT_CHECKS:
        _io.COMMIT_CHECKS.append(_check)


def _silent(_msg: str) -> None:
    pass


# =========================================================================== work units


def stage_of(exc: BaseException, default: str = "unknown") -> str:
    """The pipeline stage an exception came from: its ``stage`` attribute (set by the
    pipeline's stage timer), else ``default``."""
    stage = getattr(exc, "stage", None)
    return stage if isinstance(stage, str) and stage else default


def one_line(exc: BaseException, limit: int = 400) -> str:
    """A one-line reason: the InputError text, else ``Type: message``."""
    text = str(exc) if isinstance(exc, InputError) else f"{type(exc).__name__}: {exc}"
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def analyse_recording(
    path: Path, out_dir: Path, *, params: PipelineParams, drift: Drift | None, plots: bool
) -> dict[str, Any]:
    """Default ``analyse_one``: :func:`bacttrack.pipeline.run_recording` with a given drift."""
    from ..pipeline import run_recording

    return run_recording(path, out_dir, params=params, drift=drift, plots=plots)


def measure_calibration(calibration: Path, out_json: Path, *, params: PipelineParams) -> Drift:
    """Default ``measure_one``: drift of a calibration stack, written to ``out_json``.

    Raises
    ------
    InputError
        If the calibration has no non-motile cell tracks.
    """
    from .._io import sha256_file
    from ..drift import write_drift_json
    from ..frame_rate import for_frame_rate
    from ..pipeline import drift_from_calibration

    drift, rec = drift_from_calibration(calibration, params)
    if not drift.n_tracks:
        raise InputError("calibration has no non-motile cell tracks", calibration)
    write_drift_json(
        drift,
        out_json,
        source=str(calibration),
        sha256=sha256_file(calibration),
        params=for_frame_rate(params, rec.fps)[0].drift,
        extra={
            "pixel_size_um": rec.pixel_size_um,
            "fps": rec.fps,
            "bacttrack_version": __version__,
        },
    )
    return drift


def recording_task(
    analyse_one: AnalyseOne,
    path: str,
    out_dir: str,
    params: PipelineParams,
    drift: Drift | None,
    plots: bool,
    capture: bool = True,
    batch: tuple[str, str] | None = None,
) -> dict[str, Any]:
    """Worker entry point for one recording; picklable arguments, never raises.

    ``batch`` is ``(lock file, holder)`` of the batch that submitted the task: nothing is
    committed once another batch holds that lock (:func:`check_task_batch`).

    With ``capture`` the analysis' :class:`~bacttrack.errors.BacttrackWarning` messages
    are returned (the batch says them on its own stderr, naming the recording) instead of
    going to the worker's stderr; ``catch_warnings`` is not thread-safe, so executors
    that run tasks in threads (dask) pass False.

    Returns
    -------
    dict
        ``status`` ("done" or "failed"), ``wall_s``, ``warnings``, and
        ``sha256``/``cells``/``runs`` or ``stage``/``reason``.
    """
    t0 = time.perf_counter()
    token = _TASK_BATCH.set(batch)
    with contextlib.ExitStack() as stack:
        stack.callback(_TASK_BATCH.reset, token)
        caught = stack.enter_context(warnings.catch_warnings(record=True)) if capture else []
        if capture:
            warnings.simplefilter("always", BacttrackWarning)
        try:
            summary = analyse_one(
                Path(path), Path(out_dir), params=params, drift=drift, plots=plots
            )
            c = summary.get("counts", {}) if isinstance(summary, dict) else {}
            result = {
                "status": "done",
                "sha256": summary.get("sha256"),
                "cells": c.get("cells"),
                "runs": c.get("runs"),
            }
        except Exception as exc:  # noqa: BLE001 - isolated: becomes a failures.csv row
            result = {"status": "failed", "stage": stage_of(exc), "reason": one_line(exc)}
    notes = [str(w.message) for w in caught if issubclass(w.category, BacttrackWarning)]
    if drift is None:  # said once for the whole condition by the batch
        notes = [n for n in notes if not n.startswith("no drift data")]
    return {**result, "wall_s": time.perf_counter() - t0, "warnings": notes}


def drift_task(
    measure_one: MeasureOne,
    calibration: str,
    out_json: str,
    params: PipelineParams,
    batch: tuple[str, str] | None = None,
) -> dict[str, Any]:
    """Worker entry point for one calibration; never raises.

    A failure without a stage of its own is a failure of stage ``drift`` (all this task
    does is measure the drift). ``batch`` as for :func:`recording_task`.
    """
    t0 = time.perf_counter()
    token = _TASK_BATCH.set(batch)
    try:
        drift = measure_one(Path(calibration), Path(out_json), params=params)
        if not drift.n_tracks:
            raise InputError("calibration has no non-motile cell tracks", calibration)
        return {"status": "done", "wall_s": time.perf_counter() - t0, "drift": drift}
    except Exception as exc:  # noqa: BLE001 - isolated: fails the condition
        stage = stage_of(exc, default="drift")
        reason = one_line(exc)
        if isinstance(exc, InputError) and stage == "drift" and "non-motile" not in reason:
            reason = f"calibration {calibration} has no non-motile cell tracks ({exc.problem})"
        elif not reason.startswith(str(calibration)):
            reason = f"calibration {calibration}: {reason}"
        return {
            "status": "failed",
            "wall_s": time.perf_counter() - t0,
            "stage": stage,
            "reason": reason,
        }
    finally:
        _TASK_BATCH.reset(token)


# =========================================================================== executors


class InlineExecutor(cf.Executor):
    """Runs each task at submit time in this process (``--workers 1``)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller via the future
            fut.set_exception(exc)
        return fut


def _timeout_s(text: str) -> float:
    return float(text.removesuffix("s"))


@contextlib.contextmanager
def make_executor(workers: int, scheduler: str | None) -> Iterator[cf.Executor]:
    """Inline (1 worker), a spawn-based process pool, or a dask.distributed cluster.

    The pool's workers end with this process, even on SIGKILL (:func:`worker_init`).

    Raises
    ------
    InputError
        When distributed is not installed or the scheduler cannot be reached within
        :data:`SCHEDULER_TIMEOUT`.
    """
    if scheduler:
        from .dask_exec import dask_executor

        with dask_executor(scheduler, timeout_s=_timeout_s(SCHEDULER_TIMEOUT)) as executor:
            yield executor
    elif workers <= 1:
        yield InlineExecutor()
    else:
        # The pool starts its (spawn) workers from the thread calling submit() (without
        # max_tasks_per_child it never respawns them from its manager thread), which is
        # the thread running the batch; it waits for them in shutdown(), so a parent-death
        # signal tied to it fires only when the batch itself is gone. Only the main
        # thread is certain to live that long when a caller runs a batch in a thread.
        death_signal = threading.current_thread() is threading.main_thread()
        pool = cf.ProcessPoolExecutor(
            max_workers=workers,
            # spawn: no inherited locks, threads or file descriptors (the OUT lock stays ours)
            mp_context=multiprocessing.get_context("spawn"),
            initializer=worker_init,
            initargs=(os.getpid(), death_signal),
        )
        try:
            yield pool
        except BaseException:  # Ctrl-C or a bug: do not wait for the queued recordings
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


# =========================================================================== the scheduler


def _failed(reason: str) -> dict[str, Any]:
    """The result of a task that did not run to its end (stage ``worker``)."""
    return {"status": "failed", "stage": "worker", "reason": reason, "wall_s": 0.0}


class _Runner:
    """Schedules drift then recordings of each condition; records what happened."""

    def __init__(
        self,
        plans: list[Plan],
        out_dir: Path,
        *,
        executor: cf.Executor,
        analyse_one: AnalyseOne,
        measure_one: MeasureOne,
        force: bool,
        plots: bool,
        progress: Progress,
        capture: bool = True,
        batch: tuple[str, str] | None = None,
    ) -> None:
        self.plans = plans
        self.out = out_dir
        self.executor = executor
        self.analyse_one = analyse_one
        self.measure_one = measure_one
        self.force = force
        self.plots = plots
        self.progress = progress
        self.capture = capture
        self.batch = batch
        self.cache = HashCache(out_dir / STATE_NAME)
        self.records: list[Record] = []
        self.drift: dict[str, Drift | None] = {}
        self.pending: dict[cf.Future, tuple[str, Any]] = {}
        self.total = sum(len(p.condition.recordings) for p in plans)
        self.finished = 0

    def run(self) -> None:
        for plan in self.plans:
            self._start_condition(plan)
        while self.pending:
            done, _ = cf.wait(list(self.pending), timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
            if not done:
                lost = getattr(self.executor, "lost", None)
                reason = lost() if lost is not None else None
                if reason:  # the rest would never finish: record them as failed
                    self.progress(f"giving up on {len(self.pending)} task(s): {reason}")
                    for fut in list(self.pending):
                        fut.cancel()
                        self._dispatch(fut, _failed(reason))
                continue
            for fut in [f for f in self.pending if f in done]:  # in submission order
                self._dispatch(fut, self._result(fut, self.executor))
        self.cache.save()  # hashes computed for skip checks

    def _dispatch(self, fut: cf.Future, result: dict[str, Any]) -> None:
        kind, item = self.pending.pop(fut)
        if kind == "drift":
            self._drift_done(item, result)
        else:
            self._recording_done(item, result)

    @staticmethod
    def _result(fut: cf.Future, executor: cf.Executor | None = None) -> dict[str, Any]:
        if fut.cancelled():  # dask cancels every future when it loses its scheduler
            lost = getattr(executor, "lost", None)
            return _failed((lost() if lost is not None else None) or "the task was cancelled")
        try:
            return fut.result()
        except Exception as exc:  # noqa: BLE001 - a worker died or could not run the task
            return _failed(one_line(exc))

    def _submit(self, kind: str, item: Any, fn: Callable[..., Any], *args: Any) -> None:
        self.pending[self.executor.submit(fn, *args)] = (kind, item)

    def _start_condition(self, plan: Plan) -> None:
        cond = plan.condition
        if not cond.recordings:
            warn(f"{cond.name}: only a calibration, no recordings: nothing to do")
            return
        if cond.calibration is None:
            warn(
                f"{cond.name}: no calibration in {cond.path}: no drift data: velocities "
                "are relative to the lab frame and the flow direction is taken as +y"
            )
            self.drift[cond.name] = None
            self._schedule_recordings(plan, None)
            return
        cached = self._cached_drift(plan)
        if cached is not None:
            self._use_drift(plan, cached, note="up to date")
            return
        self.progress(f"{cond.name}: measuring drift on {cond.calibration.name}")
        self._submit(
            "drift",
            plan,
            drift_task,
            self.measure_one,
            str(cond.calibration),
            str(self._drift_json(cond)),
            plan.params,
            self.batch,
        )

    def _drift_json(self, cond: Condition) -> Path:
        return self.out / cond.name / DRIFT_NAME

    def _cached_drift(self, plan: Plan) -> Drift | None:
        cond = plan.condition
        entry = self.cache.drift.get(cond.name)
        if self.force or entry is None or not self._drift_json(cond).is_file():
            return None
        if (
            entry.calibration != str(cond.calibration)
            or entry.params_sha256 != params_digest(plan.params)
            or entry.bacttrack_version != __version__
            or entry.sha256 != self.cache.sha256(cond.calibration)
        ):
            return None
        return entry.drift

    def _use_drift(self, plan: Plan, drift: Drift, *, note: str) -> None:
        self.drift[plan.condition.name] = drift
        self.progress(
            f"{plan.condition.name}: drift ({drift.vx_um_s:.2f}, {drift.vy_um_s:.2f}) µm/s "
            f"from {drift.n_tracks} tracks ({note})"
        )
        self._schedule_recordings(plan, drift)

    def _drift_done(self, plan: Plan, result: dict[str, Any]) -> None:
        cond = plan.condition
        calib = Record(
            cond.name,
            cond.calibration,
            self._drift_json(cond),
            kind="calibration",
            wall_s=result.get("wall_s", 0.0),
        )
        self.records.append(calib)
        if result["status"] != "done":
            calib.status, calib.stage, calib.reason = "failed", result["stage"], result["reason"]
            self.drift[cond.name] = None
            self.progress(f"{cond.name}: drift failed: {calib.reason}")
            for path in cond.recordings:
                self._finish(
                    Record(
                        cond.name,
                        path,
                        self._rec_dir(cond, path),
                        status="failed",
                        stage="drift",
                        reason=f"no drift: {calib.reason}",
                    )
                )
            return
        calib.status = "done"
        drift = result["drift"]
        self.cache.drift[cond.name] = DriftEntry(
            str(cond.calibration),
            params_digest(plan.params),
            __version__,
            self.cache.sha256(cond.calibration),
            drift,
        )
        self.cache.save()
        self._use_drift(plan, drift, note=f"{calib.wall_s:.1f} s")

    def _rec_dir(self, cond: Condition, path: Path) -> Path:
        return self.out / cond.name / path.stem

    def _schedule_recordings(self, plan: Plan, drift: Drift | None) -> None:
        cond = plan.condition
        for path in cond.recordings:
            rec = Record(cond.name, path, self._rec_dir(cond, path))
            if not self.force and up_to_date(
                rec.out_dir,
                sha256=lambda p=path: self.cache.sha256(p),
                params=plan.params,
                drift=drift,
                plots=self.plots,
            ):
                rec.status = "skipped"
                self._finish(rec)
                continue
            self._submit(
                "recording",
                (rec, stamp(path)),
                recording_task,
                self.analyse_one,
                str(path),
                str(rec.out_dir),
                plan.params,
                drift,
                self.plots,
                self.capture,
                self.batch,
            )

    def _recording_done(self, item: tuple[Record, dict[str, int]], result: dict[str, Any]) -> None:
        rec, before = item
        rec.wall_s = result.get("wall_s", 0.0)
        for note in result.get("warnings", ()):
            warn(f"{rec.condition}/{rec.path.stem}: {note}")
        if result["status"] == "done":
            rec.status = "done"
            self.cache.remember(rec.path, before, result.get("sha256"))
            self.cache.save()
        else:
            rec.status, rec.stage, rec.reason = "failed", result["stage"], result["reason"]
        self._finish(rec)

    def _finish(self, rec: Record) -> None:
        self.records.append(rec)
        self.finished += 1
        name = f"{rec.condition}/{rec.path.stem}"
        if rec.status == "done":
            msg = f"done ({rec.wall_s:.1f} s)"
        elif rec.status == "skipped":
            msg = "skipped (up to date)"
        else:
            msg = f"failed at {rec.stage}: {rec.reason}"
        self.progress(f"[{self.finished}/{self.total}] {name} {msg}")


def _pool(
    plans: list[Plan], runner: _Runner, out: Path, *, plots: bool, force: bool, progress: Progress
) -> str:
    ok = {
        (r.condition, r.path)
        for r in runner.records
        if r.kind == "recording" and r.status in ("done", "skipped")
    }
    groups = pool_groups(plans, ok, runner.drift, out)
    try:
        state = write_pooled(groups, out, plots=plots, force=force)
    except Exception as exc:  # noqa: BLE001 - recorded like any other failure
        runner.records.append(
            Record(
                "*",
                out / SUMMARY_DIR,
                out / SUMMARY_DIR,
                kind="pool",
                status="failed",
                stage="pool",
                reason=one_line(exc),
            )
        )
        progress(f"pooling failed: {one_line(exc)}")
        return "failed"
    progress(f"pooled summary {state}: {len(groups)} condition(s) -> {out / SUMMARY_DIR}")
    return state


# =========================================================================== entry point


def _inputs(root: Path, plans: list[Plan], config: str | os.PathLike | None) -> list[Path]:
    files: list[Path] = [root]
    if config:
        files.append(Path(config))
    for plan in plans:
        cond = plan.condition
        files.extend(cond.recordings)
        if cond.calibration is not None:
            files.append(cond.calibration)
        if cond.config is not None:
            files.append(cond.config)
    return files


def run_batch(
    experiment_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    calibration_glob: str | None = None,
    pattern: str | None = None,
    config: str | os.PathLike | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    plots: bool = True,
    progress: Progress = _silent,
    analyse_one: AnalyseOne | None = None,
    measure_one: MeasureOne | None = None,
) -> BatchResult:
    """Analyse every recording of an experiment folder and pool them per condition.

    Parameters
    ----------
    experiment_dir : path
        Folder of condition sub-folders (see :mod:`bacttrack.batch`).
    out_dir : path
        Output folder: new, empty, or a batch folder bacttrack wrote; never the
        experiment folder, inside it, or holding an input.
    workers : int, optional
        Parallel processes (default: the ``[batch] workers`` setting, else the number of
        cores); 1 runs everything in this process.
    scheduler : str, optional
        Address of a dask.distributed scheduler; the work is submitted there instead
        (inputs and OUT must be on a file system the workers share).
    force : bool
        Redo recordings, drifts and the pooled summary even when up to date.
    calibration_glob, pattern : str, optional
        Override the ``[batch]`` settings (defaults ``00_calibration.tif``, ``*.tif``).
    config : path, optional
        A ``bacttrack.toml`` applied over the experiment's and the conditions' files.
    overrides : mapping, optional
        ``{section: {key: value}}`` applied last (``--set``); section ``batch`` allowed.
    plots : bool
        Per-recording and comparison figures.
    progress : callable
        Receives one-line progress messages for the batch as a whole. Outcomes the user
        must know of (a condition without calibration) are
        :class:`~bacttrack.errors.BacttrackWarning` warnings instead.
    analyse_one, measure_one : callable
        The per-recording analysis and the calibration measurement (default
        :func:`analyse_recording`, :func:`measure_calibration`; replaceable for tests).
        With processes or dask they must be picklable (module-level functions).

    Returns
    -------
    BatchResult

    Raises
    ------
    InputError
        Bad experiment folder, configuration (ParameterError), output folder (not
        bacttrack's, an input's, or locked by another batch) or scheduler, before any
        work; per-recording problems are recorded instead of raised.
    """
    t0 = time.perf_counter()
    plans, options = plan_batch(
        experiment_dir,
        config=config,
        overrides=overrides,
        calibration_glob=calibration_glob,
        pattern=pattern,
        workers=workers,
    )
    root = experiment_folder(experiment_dir)
    out = Path(os.path.abspath(os.path.expanduser(os.fspath(out_dir)))).resolve()
    check_not_input(out, _inputs(root, plans, config))
    check_batch_out(out)  # before the lock too: refuse at once, without creating anything
    n_tasks = sum(len(p.condition.recordings) for p in plans)
    n_workers = min(options.n_workers(), max(n_tasks, 1))
    with output_lock(out) as lock:
        check_batch_out(out)  # again, under the lock
        with make_executor(n_workers, scheduler) as executor:
            out.mkdir(parents=True, exist_ok=True)
            clean_batch_folder(out)
            mark_batch_folder(out)
            progress(
                f"{len(plans)} condition(s), {n_tasks} recording(s), "
                f"{'scheduler ' + scheduler if scheduler else f'{n_workers} worker(s)'}"
            )
            runner = _Runner(
                plans,
                out,
                executor=executor,
                analyse_one=analyse_one or analyse_recording,
                measure_one=measure_one or measure_calibration,
                force=force,
                plots=plots,
                progress=progress,
                capture=not scheduler,  # dask may run tasks in threads
                batch=(str(lock), str(os.getpid())),
            )
            runner.run()
        clean_batch_folder(out)  # staging of workers killed mid-task (a retried dask task)
        records = runner.records
        pooled = _pool(plans, runner, out, plots=plots, force=force, progress=progress)
        result = BatchResult(
            out,
            [p.condition for p in plans],
            records,
            runner.drift,
            pooled,
            time.perf_counter() - t0,
        )
        write_failures(records, out / FAILURES_NAME)
        write_report(
            result,
            plans,
            {
                "experiment": str(root),
                "out": str(out),
                "workers": n_workers,
                "scheduler": scheduler,
                "force": force,
                "plots": plots,
                "calibration_glob": options.calibration_glob,
                "pattern": options.pattern,
            },
            out / REPORT_NAME,
        )
        if plots:
            _html_report(out)
        mark_batch_folder(out)
    return result


def _html_report(out: Path) -> None:
    """``OUT/report.html``, pooled per condition; a page that cannot be drawn is a warning
    (the results it would show are already written)."""
    from ..report import write_batch_report

    try:
        write_batch_report(out)
    except (InputError, OSError, ValueError) as exc:
        warn(f"{out}: report.html not written ({exc})")
