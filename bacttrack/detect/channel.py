"""Detection of every frame of one channel (:func:`detect_channel`) and its table."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
import pandas as pd

from ..errors import InputError, ParameterError
from ..params import DetectParams
from . import settings
from .background import BlockModel, block_model
from .crops import (
    _active_crops,
    _batches,
    _full_crops,
    _HotPixels,
    _mosaic,
    _owned,
    _whole_dense_frames,
)
from .elongated import split_elongated
from .filter import _bin, matched_sigma_px
from .objects import _measure_mosaic

DETECTION_COLUMNS = [
    "frame",
    "x_um",
    "y_um",
    "x_px",
    "y_px",
    "intensity",
    "area_px",
    "major_um",
    "minor_um",
    "orientation_deg",
    "snr",
]


def _detect_chunk(
    raw: np.ndarray, model: BlockModel, *, params: DetectParams, pixel_size_um: float
) -> dict[str, np.ndarray]:
    """Detections of one chunk (n, Y, X) of raw frames; ``frame`` relative to the chunk."""
    b = settings.BIN
    sigma = matched_sigma_px(params, pixel_size_um) / b
    gap = int(np.ceil(settings.TRUNCATE * sigma))  # binned px
    n, ny, nx = raw.shape
    braw = _bin(raw, b)
    hot = _HotPixels(raw, model, b, braw)
    if params.tile_skip:
        # margin: the filter radius plus one coarse pixel for regions that grow past the
        # active coarse pixels, so the filtered values there equal the full pass's
        crops = _active_crops(
            braw,
            model,
            params=params,
            pixel_size_um=pixel_size_um,
            margin=b * gap + settings.COARSE_FACTOR,
            shape=(ny, nx),
        )
        crops = _whole_dense_frames(crops, n, ny - ny % b, nx - nx % b)
    else:
        crops = _full_crops(n, ny - ny % b, nx - nx % b)
    if not len(crops):
        return {}
    resid = braw
    bg = model.binned_background
    if bg is None or bg.shape != resid.shape[1:]:
        bg = _bin(model.background[None], b)[0]
    resid -= bg
    bcrops = crops.copy()
    bcrops[:, 1:5] //= b
    parts = []
    for sel in _batches(bcrops, gap):
        canvas, owner, origin = _mosaic(resid, bcrops[sel], gap)
        part = _measure_mosaic(
            canvas,
            owner,
            origin,
            bcrops[sel],
            raw,
            hot,
            model,
            params=params,
            sigma=sigma,
            area_px=params.area_limits_px(pixel_size_um),
        )
        part["crop"] = sel[part["crop"]]
        parts.append(part)
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    keep = _owned(d["frame"], d.pop("crop"), d["x_px"], d["y_px"], crops)
    return {k: v[keep] for k, v in d.items()}


def _to_table(parts: Sequence[dict[str, np.ndarray]], pixel_size_um: float) -> pd.DataFrame:
    """Assemble chunk results into the detections table (see ``DETECTION_COLUMNS``)."""
    parts = [p for p in parts if p and len(p["frame"])]
    if not parts:
        return empty_detections()
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    df = pd.DataFrame(
        {
            "frame": d["frame"].astype(np.int64),
            "x_um": d["x_px"] * pixel_size_um,
            "y_um": d["y_px"] * pixel_size_um,
            "x_px": d["x_px"],
            "y_px": d["y_px"],
            "intensity": d["intensity"],
            "area_px": d["area_px"].astype(np.int64),
            "major_um": d["major_px"] * pixel_size_um,
            "minor_um": d["minor_px"] * pixel_size_um,
            "orientation_deg": d["orientation_deg"],
            "snr": d["snr"],
        }
    )
    return df.sort_values(["frame", "y_px", "x_px"], kind="stable").reset_index(drop=True)


def empty_detections() -> pd.DataFrame:
    """A detections table with no rows and the right columns and dtypes."""
    ints = {"frame", "area_px"}
    return pd.DataFrame(
        {c: pd.Series(dtype=np.int64 if c in ints else np.float64) for c in DETECTION_COLUMNS}
    )


def _check_stack(frames: Any) -> tuple[int, int, int]:
    """(T, Y, X) of a stack, or InputError when it is not a 3-D stack."""
    shape = tuple(getattr(frames, "shape", ()))
    if len(shape) != 3:
        raise InputError(f"expected a (T, Y, X) stack of one channel, got shape {shape}")
    return int(shape[0]), int(shape[1]), int(shape[2])


def chunk_length(params: DetectParams, shape_yx: tuple[int, int]) -> int:
    """Frames per chunk: ``params.chunk_frames``, fewer for large frames."""
    ny, nx = shape_yx
    return max(1, min(params.chunk_frames, settings.CHUNK_PIXELS // max(ny * nx, 1)))


def _thread_count(threads: int | None) -> int:
    """Worker threads for ``threads`` (None: every core, ``os.cpu_count()``)."""
    if threads is None:
        return max(1, os.cpu_count() or 1)
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ParameterError(
            f"threads must be a whole number >= 1 (or None for every core), got {threads!r}"
        )
    return int(threads)


def _chunk_plan(
    n_frames: int, params: DetectParams, shape_yx: tuple[int, int]
) -> list[tuple[int, int, list[tuple[int, int]]]]:
    """``(b0, b1, [(c0, c1), ...])`` per background block: the block's frames and its chunks.

    The chunks never cross a block, so every chunk sees the model of its own block whatever
    the number of threads."""
    step = chunk_length(params, shape_yx)
    plan = []
    for b0 in range(0, n_frames, params.background_block_frames):
        b1 = min(n_frames, b0 + params.background_block_frames)
        plan.append((b0, b1, [(c0, min(b1, c0 + step)) for c0 in range(b0, b1, step)]))
    return plan


def detect_channel(
    frames: Any,
    *,
    params: DetectParams,
    pixel_size_um: float,
    progress: Callable[[int, int], None] | None = None,
    threads: int | None = None,
) -> pd.DataFrame:
    """Detect the objects of one channel in every frame.

    Parameters
    ----------
    frames : lazy stack, shape (T, Y, X)
        Anything with ``len()``, ``.shape`` and slicing ``frames[a:b]`` -> (n, Y, X)
        ndarray (a numpy array, ``bacttrack.stack.ChannelStack``). It is read
        ``params.chunk_frames`` frames at a time and never converted whole to float;
        with several threads, slices are read from several threads at once.
    params : DetectParams
        Use ``DetectParams.red()`` / ``DetectParams.green()``.
    pixel_size_um : float
        µm per pixel.
    progress : callable, optional
        Called as ``progress(frames_done, n_frames)`` after every chunk, in frame order,
        from the calling thread.
    threads : int, optional
        Threads that process chunks of frames (and the background models of the blocks)
        at the same time; None (default) uses every core (``os.cpu_count()``), 1 runs in
        the calling thread. numpy, scipy.ndimage and scikit-image release the GIL in
        their loops. The result does not depend on it: every chunk is computed alone from
        its block's background model and the chunks are joined in frame order. Memory
        grows with it: about ``2 * threads`` chunks are in flight (each up to
        ``settings.CHUNK_PIXELS`` pixels and their float32 work arrays).

    Returns
    -------
    pandas.DataFrame
        One row per object and frame, columns ``DETECTION_COLUMNS``: ``frame``, ``x_um``,
        ``y_um``, ``x_px``, ``y_px`` (intensity-weighted centre; pixel (0, 0) centre is
        (0, 0)), ``intensity`` (background-subtracted integrated counts), ``area_px``,
        ``major_um``, ``minor_um``, ``orientation_deg``, ``snr``. Sorted by frame.

    Raises
    ------
    InputError
        ``frames`` is not a 3-D stack, the pixel size is not positive, or a read fails.
    ParameterError
        ``threads`` is not None or a whole number >= 1.
    """
    n_frames, _, _ = _check_stack(frames)
    if not pixel_size_um > 0:
        raise InputError(f"pixel size must be > 0 µm, got {pixel_size_um}")
    n_threads = _thread_count(threads)
    plan = _chunk_plan(n_frames, params, frames.shape[1:])

    def model_of(b0: int, b1: int) -> BlockModel:
        return block_model(frames, params=params, pixel_size_um=pixel_size_um, start=b0, stop=b1)

    def chunk(model: BlockModel | Future, c0: int, c1: int) -> dict[str, np.ndarray]:
        if isinstance(model, Future):
            model = model.result()  # submitted before this chunk: never waits on a queue
        part = _detect_chunk(
            np.asarray(frames[c0:c1]), model, params=params, pixel_size_um=pixel_size_um
        )
        if part:
            part["frame"] = part["frame"] + c0
        return part

    parts = []
    if n_threads == 1 or sum(len(chunks) for _, _, chunks in plan) == 1:
        for b0, b1, chunks in plan:
            model = model_of(b0, b1)
            for c0, c1 in chunks:
                parts.append(chunk(model, c0, c1))
                if progress is not None:
                    progress(c1, n_frames)
    else:
        pool = ThreadPoolExecutor(max_workers=n_threads, thread_name_prefix="detect")
        pending: deque[tuple[int, Future]] = deque()

        def collect() -> None:
            c1, fut = pending.popleft()
            parts.append(fut.result())
            if progress is not None:
                progress(c1, n_frames)

        try:
            for b0, b1, chunks in plan:
                model = pool.submit(model_of, b0, b1)
                for c0, c1 in chunks:
                    pending.append((c1, pool.submit(chunk, model, c0, c1)))
                    # a bounded window of chunks in flight keeps memory bounded
                    while len(pending) > 2 * n_threads:
                        collect()
            while pending:
                collect()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    table = split_elongated(
        _to_table(parts, pixel_size_um),
        factor=params.split_length_factor,
        pixel_size_um=pixel_size_um,
    )
    return drop_edge_objects(
        table,
        shape=frames.shape[1:],
        margin_um=edge_margin_um(params),
        pixel_size_um=pixel_size_um,
    )


def edge_margin_um(params: DetectParams) -> float:
    """Half the object length unless set: objects cut by the border have biased centres."""
    return 0.5 * params.object_length_um if params.edge_margin_um is None else params.edge_margin_um


def drop_edge_objects(
    det: pd.DataFrame, *, shape: tuple[int, int], margin_um: float, pixel_size_um: float
) -> pd.DataFrame:
    """Remove detections whose centre lies within ``margin_um`` of the image border.

    A cell entering or leaving the field is only partly visible; its centroid is pulled
    inwards, which reads as a slow or reversed velocity at every track end.
    """
    if margin_um <= 0 or not len(det):
        return det
    m = margin_um / pixel_size_um
    ny, nx = shape
    x, y = det["x_px"].to_numpy(), det["y_px"].to_numpy()
    keep = (x >= m) & (y >= m) & (x <= nx - 1 - m) & (y <= ny - 1 - m)
    return det[keep].reset_index(drop=True)
