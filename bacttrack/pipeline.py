"""Chain the stages of one recording and write its outputs with provenance.

Each stage is a function from tables (and the stack) to a table; this module only wires
them, times them, skips what a recording does not need (no drift stage without drift
data, no pairing or modes for a one-channel input) and writes ``DIR/`` atomically.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ._imports import import_trackpy
from ._io import output_dir, write_csv, write_json
from ._schema import FRAME_COLUMNS, MODES, RUN_COLUMNS, TRACK_COLUMNS
from ._slot import HERE, WorkerSlot, _closing, start_worker  # noqa: F401 (re-exported)
from .errors import InputError, warn
from .frame_rate import describe_scaled, for_frame_rate
from .params import PipelineParams, StackParams
from .provenance import hash_inputs, provenance

Progress = Callable[[str], None]


def _silent(_msg: str) -> None:
    pass


@dataclass
class Timer:
    """Wall time per stage, in the order the stages ran."""

    seconds: dict[str, float] = field(default_factory=dict)

    def __call__(self, name: str, func: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """Run ``func`` as stage ``name``; an exception leaves tagged with ``.stage``."""
        t0 = time.perf_counter()
        try:
            return func(*args, **kwargs)
        except Exception as exc:
            if getattr(exc, "stage", None) is None:
                exc.stage = name  # type: ignore[attr-defined]  # read by batch's failures.csv
            raise
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


@dataclass
class Analysis:
    """Everything one recording produced, in memory."""

    tracks_red: pd.DataFrame
    tracks_green: pd.DataFrame | None
    frames: pd.DataFrame
    runs: pd.DataFrame
    tables: dict[str, pd.DataFrame]
    drift: Any
    drift_source: str | None
    timings: dict[str, float]
    skipped: list[str]
    pairing: dict[str, Any] = field(default_factory=dict)  # |P| prior and pair counts
    quality: dict[str, Any] = field(default_factory=dict)  # self-check, with "warnings"
    # frame-counted defaults scaled to the recording's frame rate: {"sec.key": [from, to]}
    frame_rate_scaled: dict[str, list[int]] = field(default_factory=dict)


def prefetch_imports(modules: tuple[str, ...] = ("trackpy",)) -> threading.Thread:
    """Import what a later stage needs on a background thread, while the stack is opened
    and detected: trackpy (with the scipy.stats it imports) is about a second of the
    start-up otherwise paid before linking. The stage's own ``import`` then waits for it.
    """

    def load() -> None:
        for name in modules:
            with contextlib.suppress(Exception):  # the stage's own import reports it
                if name == "trackpy":
                    import_trackpy()
                else:
                    importlib.import_module(name)

    thread = threading.Thread(target=load, name="bacttrack-prefetch", daemon=True)
    thread.start()
    return thread


# --------------------------------------------------------------------------- inputs


def open_input(
    path: str | os.PathLike | None = None,
    *,
    red: str | os.PathLike | None = None,
    green: str | os.PathLike | None = None,
    params: StackParams | None = None,
):
    """Open a recording from one file or a red/green pair (see :mod:`bacttrack.stack`)."""
    from .stack import open_recording

    if path is None and red is None:
        raise InputError("give a STACK or --red FILE (and --green FILE)")
    return open_recording(path, red=red, green=green, params=params or StackParams())


def detect_and_link(
    frames_stack: Any,
    *,
    detect_params: Any,
    link_params: Any,
    pixel_size_um: float,
    fps: float,
    drift_um_s: tuple[float, float] | None = None,
    link: bool = True,
    progress: Callable[[int, int], None] | None = None,
    threads: int | None = None,
    after_detect: Callable[[], None] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame | None, dict[str, float]]:
    """Detect one channel (on ``threads`` threads) and (unless ``link=False``) link it;
    ``after_detect`` is called between the two.

    Returns detections, tracks (None when not linked) and stage times.
    """
    from .detect import detect_channel
    from .link import link_channel

    timer = Timer()
    det = timer(
        "detect",
        detect_channel,
        frames_stack,
        params=detect_params,
        pixel_size_um=pixel_size_um,
        progress=progress,
        threads=threads,
    )
    if after_detect is not None:
        after_detect()
    if not link:
        return det, None, timer.seconds
    factor = getattr(detect_params, "split_area_factor", None)  # the body channel's
    kw = {"params": link_params, "fps": fps, "drift_um_s": drift_um_s, "merged_factor": factor}
    trk = timer("link", link_channel, det, **kw)
    if factor is not None:
        trk = timer("merge_fill", _fill_merges, det, trk, factor, link_params)
    return det, trk, timer.seconds


def _fill_merges(det: pd.DataFrame, trk: pd.DataFrame, factor: float, link_params: Any):
    """The bodies of blobs of two touching cells, put back into their tracks."""
    from .detect.merged import merged_body_halves
    from .merge_fill import fill_merged_bodies

    halves = merged_body_halves(det, factor=factor)
    return fill_merged_bodies(trk, halves, min_frames=link_params.min_track_frames)


def predictive_drift(drift: Any, params: PipelineParams) -> tuple[float, float] | None:
    """The drift velocity linking predicts positions with (None: not predictive)."""
    if not params.link.predictive:
        return None
    return (drift.vx_um_s, drift.vy_um_s) if drift is not None else (0.0, 0.0)


def track_channels(
    recording: Any,
    params: PipelineParams,
    *,
    drift_um_s: tuple[float, float] | None = None,
    progress: Progress = _silent,
    link: bool = True,
    worker: Any = None,
    reopen: dict[str, Any] | None = None,
) -> tuple[dict, dict, dict[str, float], dict[str, Any]]:
    """Detect and link every channel present, the two channels in parallel.

    The channels run side by side in threads, or, given the run's ``worker``
    (:class:`WorkerSlot`) with a started worker and the :func:`open_input` keywords
    ``reopen``, the green one of a large recording in the worker's interpreter (no shared
    GIL), or, where the slot has forked the green channel's job
    (:meth:`WorkerSlot.fork_green`), in that child. Either way each channel gets its share
    of ``params.stack.threads`` and the tables are the same; a worker or child that fails
    leaves its channel to this process. A slot waiting to start its figure worker starts
    it when the first channel is detected.

    Bodies are detected in the red channel with the green light that bleeds into it
    taken out (:func:`bacttrack.detect.unmix.bleed_correction`, ``stack.green_bleed_through``).

    Returns ``(detections, tracks, timings, bleed)``: the first three keyed by ``"red"`` /
    ``"green"``, ``bleed`` the bleed-through measure (empty for one channel).
    """
    # imported before any thread starts: two threads importing one package race
    from .detect import detect_channel  # noqa: F401
    from .detect.unmix import bleed_correction

    jobs = {"red": (recording.red, params.detect_red)}
    if recording.green is not None:
        jobs["green"] = (recording.green, params.detect_green)
    kw = dict(
        link_params=params.link,
        pixel_size_um=recording.pixel_size_um,
        fps=recording.fps,
        drift_um_s=drift_um_s,
        link=link,
    )
    what = "detecting and linking" if link else "detecting"
    progress(f"{what} {', '.join(jobs)} ({recording.n_frames} frames)")
    # the cores are shared out: channels side by side, each detected in frame chunks on
    # its share of threads (scipy.ndimage and numpy release the GIL in the heavy loops)
    cores = params.stack.threads or os.cpu_count() or 1
    kw["threads"] = max(1, cores // len(jobs))
    remote = None
    big = recording.n_frames * int(np.prod(recording.red.shape[1:])) >= OFFLOAD_MIN_PIXEL_FRAMES
    helper = worker.worker if worker is not None else None
    forked = getattr(worker, "forked", None)
    if forked is not None and "green" in jobs and link:
        helper, remote = forked, jobs.pop("green")
    elif helper is not None and reopen is not None and "green" in jobs and big:
        job = {**kw, "threads": max(1, cores - cores // 2), "detect_params": params.detect_green}
        if helper.submit("track", reopen, "green", **job):
            remote = jobs.pop("green")
    if worker is not None:
        kw["after_detect"] = worker.start_late
    bleed: dict[str, Any] = {}
    t_bleed: dict[str, float] = {}
    with ThreadPoolExecutor(max_workers=min(len(jobs), cores)) as pool:

        def submit(ch: str) -> Future:
            stack, dp = jobs[ch]
            tell = None if progress is _silent else _every_tenth(ch, progress)
            return pool.submit(detect_and_link, stack, detect_params=dp, progress=tell, **kw)

        futures = {"green": submit("green")} if "green" in jobs else {}
        if recording.green is not None:
            # measured while the green channel is detected: only the red one needs it
            t0 = time.perf_counter()
            red, bleed = bleed_correction(
                recording.red,
                recording.green,
                fraction=params.stack.green_bleed_through,
                pixel_size_um=recording.pixel_size_um,
            )
            t_bleed["bleed_through"] = time.perf_counter() - t0
            jobs["red"] = (red, params.detect_red)
            if bleed.get("applied"):
                progress(
                    f"green light in the red channel: {100 * bleed['applied']:.1f} % of the "
                    f"green signal taken out before bodies are detected ({bleed['source']})"
                )
        futures["red"] = submit("red")
        results = {ch: futures[ch].result() for ch in ("red", "green") if ch in futures}
    if remote is not None:
        if worker is not None and helper is forked:
            worker.idle()
        got = helper.result()
        if got is None:  # the worker failed: track the channel here
            stack, dp = remote
            results["green"] = detect_and_link(stack, detect_params=dp, **{**kw, "threads": cores})
        else:
            results["green"] = got[0]
    dets = {ch: r[0] for ch, r in results.items()}
    trks = {ch: r[1] for ch, r in results.items()}
    timings = {f"{stage}_{ch}": t for ch, r in results.items() for stage, t in r[2].items()}
    return dets, trks, {**t_bleed, **timings}, bleed


def _every_tenth(channel: str, progress: Progress) -> Callable[[int, int], None]:
    """A detect_channel progress callback that reports each further tenth of the frames."""
    last = [0]

    def report(done: int, total: int) -> None:
        tenth = 10 * done // max(total, 1)
        if tenth > last[0] and done < total:
            last[0] = tenth
            progress(f"{channel}: {done}/{total} frames detected")

    return report


def drift_from_calibration(
    path: str | os.PathLike, params: PipelineParams, *, progress: Progress = _silent
):
    """Measure the flow drift on a recording of non-motile cells (red channel)."""
    from .drift import measure_drift

    rec = open_input(path, params=params.stack)
    params, _ = for_frame_rate(params, rec.fps)
    progress(f"measuring drift on {path}")
    _, trk, _ = detect_and_link(
        rec.red,
        detect_params=params.detect_red,
        link_params=params.link,
        pixel_size_um=rec.pixel_size_um,
        fps=rec.fps,
        threads=params.stack.threads,
    )
    try:
        return measure_drift(trk, params=params.drift, fps=rec.fps), rec
    except InputError as exc:
        raise InputError(exc.problem, path) from None


def load_drift(
    source: str | os.PathLike | None, params: PipelineParams, *, progress: Progress = _silent
):
    """Drift from a ``drift.json``, a calibration stack, or none (zero drift).

    Returns ``(drift, description)``; the description lands in summary.json.
    """
    from .drift import Drift, read_drift_json

    if source is None:
        return Drift.zero(), None
    src = Path(source)
    if not src.exists():
        raise InputError("drift file does not exist", src)
    if src.suffix.lower() == ".json":
        return read_drift_json(src), f"drift.json {src}"
    drift, _ = drift_from_calibration(src, params, progress=progress)
    return drift, f"calibration stack {src}"


# --------------------------------------------------------------------------- analysis


def _empty(columns: list[str]) -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=float) for c in columns})


def single_channel_frames(
    tracks_red: pd.DataFrame, *, fps: float, drift: Any, params: PipelineParams
) -> pd.DataFrame:
    """frames for a one-channel input: tracking, velocities and θ; no pairing or modes."""
    from .angles import add_angles
    from .modes import RUN_CUT_COLUMN, add_velocity

    paired = tracks_red[["track_id", "frame", "x_um", "y_um"]].rename(
        columns={"track_id": "cell_id"}
    )
    paired["flag_x_um"] = np.nan
    paired["flag_y_um"] = np.nan
    paired["green_track_id"] = pd.array([pd.NA] * len(paired), dtype="Int64")
    table = add_velocity(paired, fps=fps, drift=drift, params=params.modes)
    table = table.drop(columns=[RUN_CUT_COLUMN], errors="ignore")  # no runs without modes
    table["p_len_um"] = np.nan
    table["mode"] = "unknown"
    table["run_id"] = pd.array([pd.NA] * len(table), dtype="Int64")
    return add_angles(
        table, flow_dir=drift.flow_direction(), fps=fps, params=params.angles, drift=drift
    )


def analyse(
    recording: Any,
    *,
    params: PipelineParams,
    drift: Any = None,
    drift_source: str | None = None,
    progress: Progress = _silent,
    with_stats: bool = True,
    worker: Any = None,
    reopen: dict[str, Any] | None = None,
) -> Analysis:
    """Run every stage a recording needs, in memory.

    Parameters
    ----------
    recording : bacttrack.stack.Recording
        The opened input; ``recording.green`` may be None (one channel).
    params : PipelineParams
        Parameters of every stage.
    drift : bacttrack.drift.Drift, optional
        Flow drift; None means no drift data (nothing subtracted).
    worker, reopen : optional
        The run's :class:`WorkerSlot` and the :func:`open_input` keywords that reopen
        ``recording`` in its worker (see :func:`track_channels`).
    """
    from .angles import add_angles
    from .drift import Drift
    from .modes import add_velocity, label_frames
    from .pair import pair_tracks
    from .runs import split_runs

    timer = Timer()
    skipped: list[str] = []
    if drift is None:
        drift = Drift.zero()
        skipped.append("drift (no drift data given: nothing subtracted)")
        warn(
            "no drift data (--drift): velocities are relative to the lab frame and the "
            "flow direction is taken as +y"
        )
    fps = recording.fps
    params, scaled = for_frame_rate(params, fps)  # a no-op where run_recording did it
    predictive = predictive_drift(drift, params)
    _, trks, t_track, bleed = track_channels(
        recording,
        params,
        drift_um_s=predictive,
        progress=progress,
        worker=worker,
        reopen=reopen,
    )
    timer.seconds.update(t_track)
    tracks_red, tracks_green = trks["red"], trks.get("green")

    pairing: dict[str, Any] = {}
    if tracks_green is None:
        skipped.append("pair, modes, runs (one-channel input)")
        frames = timer(
            "velocity", single_channel_frames, tracks_red, fps=fps, drift=drift, params=params
        )
        runs = _empty(RUN_COLUMNS)
    else:
        progress(
            f"pairing {tracks_red.track_id.nunique()} body tracks with "
            f"{tracks_green.track_id.nunique()} bundle tracks"
        )
        paired, pairing = timer(
            "pair", pair_tracks, tracks_red, tracks_green, params=params.pair, return_info=True
        )
        table = timer("velocity", add_velocity, paired, fps=fps, drift=drift, params=params.modes)
        table = timer("modes", label_frames, table, drift=drift, params=params.modes)
        table, runs = timer("runs", split_runs, table, fps=fps, params=params.runs)
        frames = timer(
            "angles",
            add_angles,
            table,
            flow_dir=drift.flow_direction(),
            fps=fps,
            params=params.angles,
            drift=drift,
        )
    frames = _order(frames, FRAME_COLUMNS, fps)
    runs = _order(runs, RUN_COLUMNS, None)
    quality = timer("quality", _quality, frames, recording, pairing, bleed)
    tables: dict[str, pd.DataFrame] = {}
    if with_stats:
        from .stats import compute_stats

        tables = timer(
            "stats",
            compute_stats,
            frames,
            runs,
            params=params.stats,
            flow_dir=drift.flow_direction(),
        )
    return Analysis(
        tracks_red=_order(tracks_red, TRACK_COLUMNS, None),
        tracks_green=None if tracks_green is None else _order(tracks_green, TRACK_COLUMNS, None),
        frames=frames,
        runs=runs,
        tables=tables,
        drift=drift,
        drift_source=drift_source,
        timings=timer.seconds,
        skipped=skipped,
        pairing=pairing,
        quality=quality,
        frame_rate_scaled=scaled,
    )


def _quality(
    frames: pd.DataFrame, recording: Any, pairing: dict[str, Any], bleed: dict[str, Any]
) -> dict[str, Any]:
    """The self-check of :mod:`bacttrack.quality`; each warning also goes to stderr."""
    from .quality import quality_check

    ny, nx = recording.shape
    ps = recording.pixel_size_um
    figures, warnings = quality_check(
        frames,
        field_um=((ny - 1) * ps, (nx - 1) * ps),
        last_frame=recording.n_frames - 1,
        pairing=pairing or None,
        bleed=bleed or None,
        fps=recording.fps,
    )
    for line in warnings:
        warn(line)
    return {**figures, "warnings": list(warnings)}


def _order(df: pd.DataFrame, first: list[str], fps: float | None) -> pd.DataFrame:
    df = df.copy()
    if fps is not None and "time_s" not in df and "frame" in df:
        df["time_s"] = df["frame"] / fps
    for c in first:
        if c not in df:
            df[c] = np.nan
    rest = [c for c in df.columns if c not in first]
    return df[first + rest].reset_index(drop=True)


# --------------------------------------------------------------------------- outputs


def counts(result: Analysis) -> dict[str, Any]:
    runs = result.runs
    per_mode = runs["mode"].value_counts().to_dict() if len(runs) else {}
    return {
        "tracks_red": int(result.tracks_red.track_id.nunique()) if len(result.tracks_red) else 0,
        "tracks_green": (
            None
            if result.tracks_green is None
            else int(result.tracks_green.track_id.nunique())
            if len(result.tracks_green)
            else 0
        ),
        "cells": int(result.frames.cell_id.nunique()) if len(result.frames) else 0,
        "frames": len(result.frames),
        "runs": len(runs),
        "runs_per_mode": {m: int(per_mode.get(m, 0)) for m in MODES},
        "frames_per_mode": result.frames["mode"].value_counts().to_dict()
        if len(result.frames)
        else {},
    }


def drift_summary(result: Analysis) -> dict[str, Any]:
    d = result.drift
    if result.drift_source is None:
        return {
            "used": False,
            "note": "no drift data given: velocities are lab-frame, "
            "nothing subtracted; flow direction taken as +y",
        }
    return {
        "used": True,
        "source": result.drift_source,
        "vx_um_s": d.vx_um_s,
        "vy_um_s": d.vy_um_s,
        "sx_um_s": d.sx_um_s,
        "sy_um_s": d.sy_um_s,
        "n_tracks": d.n_tracks,
        "n_steps": d.n_steps,
        "flow_direction": list(d.flow_direction()),
    }


def write_outputs(
    result: Analysis,
    out_dir: Path,
    *,
    summary: dict[str, Any],
    plots: str | bool = "all",
    plot_formats: tuple[str, ...] = ("png",),
    progress: Progress = _silent,
    figure_worker: Any = None,
    defer_figures: bool = False,
) -> Callable[[], None]:
    """Write frames/runs/tracks/stats/plots/summary into ``out_dir`` (which exists).

    The figures (``plots``: "all", "summary" or "none") are drawn while the tables are
    written: by ``figure_worker`` (a started :class:`bacttrack._worker.Worker`, or a list
    of helpers with its API, which share the figures out) when given, else on a thread; a
    recording without cells gets no figures. A helper that fails leaves its figures to
    this process; the files are the same whoever draws them.

    Returns
    -------
    wait : callable
        Waits for the figures and records ``summary["wall_time_s"]["plots"]`` (the seconds
        the run waited for them: their cost on the critical path) and ``plots_drawing``
        (the drawing itself, overlapped with the tables and the report). Called before
        returning unless ``defer_figures``; then the caller calls it (e.g. once the
        report's gallery is built).
    """
    plots = {True: "all", False: "none"}.get(plots, plots)  # type: ignore[call-overload]
    draw = bool(result.tables) and plots != "none" and len(result.frames) > 0
    args = (result.frames, result.runs, result.tables, out_dir / "plots")
    kw = {
        "which": plots,
        "flow_dir": tuple(result.drift.flow_direction()),
        "formats": tuple(plot_formats),
    }
    if isinstance(figure_worker, (list, tuple)):
        helpers = [h for h in figure_worker if h is not None]
    else:
        helpers = [figure_worker] if figure_worker is not None else []
    sent: list[tuple[Any, dict[str, Any]]] = []  # (helper, its keywords)
    here: list[str] = []  # figures drawn in this process
    if draw:
        from .plots import _selected

        names = _selected(plots)
        for i, helper in enumerate(helpers):  # alternate figures: they cost about alike
            job = {**kw, "which": names[i :: len(helpers)]}
            if helper == HERE:
                here += job["which"]
            elif job["which"] and helper.submit("plots", *args, **job):
                sent.append((helper, job))
            else:
                here += job["which"]
        if not helpers:
            here = list(names)
    future, pool = None, None
    if here:
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bacttrack-plots")
        future = pool.submit(_timed_plots, args, {**kw, "which": tuple(here)})
    write_csv(result.frames, out_dir / "frames.csv")
    write_csv(result.runs, out_dir / "runs.csv")
    write_csv(result.tracks_red, out_dir / "tracks_red.csv")
    if result.tracks_green is not None:
        write_csv(result.tracks_green, out_dir / "tracks_green.csv")
    if result.tables:
        from .stats import write_stats

        write_stats(result.tables, out_dir / "stats")
    done = [not draw]

    def wait() -> None:
        if done[0]:
            return
        done[0] = True
        t_wait = time.perf_counter()
        drawing = []  # seconds of each drawer: they draw side by side
        for helper, job in sent:
            got = helper.result()
            if got is None:  # the helper failed: its figures are drawn here
                got = _timed_plots(args, job)
            drawing.append(got[1])
        if future is not None:
            drawing.append(future.result()[1])
            pool.shutdown()
        summary["wall_time_s"]["plots"] = time.perf_counter() - t_wait
        summary["wall_time_s"]["plots_drawing"] = max(drawing, default=0.0)

    if not defer_figures:
        wait()
    write_json(summary, out_dir / "summary.json")
    return wait


def _timed_plots(args: tuple, kw: dict[str, Any]) -> tuple[list, float]:
    from .plots import make_plots

    t0 = time.perf_counter()
    return make_plots(*args, **kw), time.perf_counter() - t0


#: Pixel-frames per channel from which the green channel is tracked in the worker: its
#: detection then takes several seconds, far more than the worker's ~1 s start.
OFFLOAD_MIN_PIXEL_FRAMES = 100_000_000


def run_inputs(
    path: str | os.PathLike | None,
    *,
    red: str | os.PathLike | None = None,
    green: str | os.PathLike | None = None,
    drift_source: str | os.PathLike | None = None,
) -> list[str | os.PathLike]:
    """Every file a run reads (an output may be none of them, nor hold one)."""
    return [p for p in (path, red, green, drift_source) if p is not None]


def run_recording(
    path: str | os.PathLike | None,
    out_dir: str | os.PathLike,
    *,
    red: str | os.PathLike | None = None,
    green: str | os.PathLike | None = None,
    params: PipelineParams | None = None,
    drift_source: str | os.PathLike | None = None,
    drift: Any = None,
    plots: bool | str = True,
    plot_formats: tuple[str, ...] = ("png",),
    progress: Progress = _silent,
    inputs: tuple[str | os.PathLike, ...] = (),
    report: bool = True,
    fork_channels: bool = False,
) -> dict[str, Any]:
    """The whole analysis of one recording into ``out_dir`` (``bacttrack run``).

    The output folder is checked, locked and staged before any work
    (:func:`bacttrack._io.output_dir`): an input under it, a non-empty folder bacttrack
    did not write, another writer or an unwritable place is refused at once. The new
    folder replaces an old one bacttrack wrote only when complete; a failure leaves the
    old one be.

    Parameters
    ----------
    plots : {"all", "summary", "none"} or bool
        Which figures to draw (True is "all", False "none").
    report : bool
        Also write ``report.html`` (summary, quality warnings, figures, runs, a per-cell
        gallery; :func:`bacttrack.report.write_report`).
    inputs : tuple of path
        Further files the caller read (a config file), protected like the recording.
    fork_channels : bool
        On 2-3 cores (Linux), track the green channel in a forked copy of this process
        while this one tracks the red (:mod:`bacttrack._fork`; same tables). For callers
        that own the process (``bacttrack run``); the default keeps both channels here.

    Returns
    -------
    summary : dict
        What ``summary.json`` holds.
    """
    params = params or PipelineParams()
    which = {True: "all", False: "none"}.get(plots, plots)  # type: ignore[call-overload]
    if which not in ("all", "summary", "none"):
        raise InputError(f"plots must be 'all', 'summary' or 'none', got {plots!r}")
    t_start = time.perf_counter()
    reads = [*run_inputs(path, red=red, green=green, drift_source=drift_source), *inputs]
    with (
        output_dir(out_dir, inputs=reads, command="run") as tmp,
        _closing(start_worker(which, params.stack.threads)) as worker,
    ):
        # a worker imports what it needs itself; without one, prefetch matplotlib here
        mpl = ("matplotlib.figure", "matplotlib.backends.backend_agg")
        later = mpl if which != "none" and not worker.draws_figures else ()
        prefetch = prefetch_imports(("trackpy", *later))
        timer = Timer()
        recording = timer("open", open_input, path, red=red, green=green, params=params.stack)
        for note in recording.notices:
            progress(note)
        if drift is None and drift_source is not None:
            drift, desc = timer("drift", load_drift, drift_source, params, progress=progress)
        elif drift is None:
            desc = None
        else:
            desc = str(drift_source) if drift_source is not None else "given"
        # after the drift: a calibration recording has its own frame rate
        params, scaled = for_frame_rate(params, recording.fps)
        if scaled:
            progress(describe_scaled(scaled, recording.fps))
        stack_params = params.stack
        if getattr(recording, "split_shift_px", None) is not None:  # measured once, here
            stack_params = stack_params.replace(split_shift_px=tuple(recording.split_shift_px))
        reopen = {"path": path, "red": red, "green": green, "params": stack_params}
        if fork_channels:  # before the hash thread: the fork copies no thread
            worker.fork_green(
                recording,
                params,
                drift=drift,
                reopen=reopen,
                before=prefetch,
                progress=None if progress is _silent else _every_tenth("green", progress),
            )
        hashes = hash_inputs(recording.paths)
        result = analyse(
            recording,
            params=params,
            drift=drift,
            drift_source=desc,
            progress=progress,
            worker=worker,
            reopen=reopen,
        )
        if not len(result.frames):
            warn(f"{path or red}: no cells found: empty tables written, no plots")
        summary = {
            **provenance(recording, params, hashes=hashes()),
            "drift": drift_summary(result),
            "skipped_stages": result.skipped,
            "counts": counts(result),
            "pairing": result.pairing,
            "quality": result.quality,
            "frame_rate_scaled": scaled,
            "wall_time_s": {**timer.seconds, **result.timings},
        }
        progress(f"writing outputs to {out_dir}")
        wait = write_outputs(
            result,
            tmp,
            summary=summary,
            plots=which,
            plot_formats=plot_formats,
            figure_worker=worker.for_figures() if which != "none" else [],
            defer_figures=report,
        )
        if report:
            from .report import write_report

            t0 = time.perf_counter()
            write_report(tmp, stack=recording, staged=True, figures_ready=wait)
            waited = summary["wall_time_s"].get("plots", 0.0)
            summary["wall_time_s"]["report"] = time.perf_counter() - t0 - waited
        wait()
        summary["wall_time_s"]["total"] = time.perf_counter() - t_start
        write_json(summary, tmp / "summary.json")
    return summary
