"""Background, hot pixels and noise of a block of frames (:func:`block_model`)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage as ndi

from ..params import DetectParams
from . import settings
from .filter import _bin, _box, _coarse_box, matched_filter, matched_sigma_px


@functools.lru_cache(maxsize=64)
def _selection_network(n: int, keep: tuple[int, ...]) -> tuple[tuple[int, int], ...]:
    """Batcher odd-even merge-sort network for ``n`` items, pruned to the ranks ``keep``.

    Comparators touching padding (index >= n, +inf) are no-ops and dropped; working
    backwards, comparators that cannot influence a kept rank are dropped too.
    """
    p = 1
    while p < n:
        p *= 2
    net: list[tuple[int, int]] = []
    pp = 1
    while pp < p:
        kk = pp
        while kk >= 1:
            for j in range(kk % pp, p - kk, 2 * kk):
                for i in range(min(kk, p - j - kk)):
                    a, b = i + j, i + j + kk
                    if a // (2 * pp) == b // (2 * pp) and b < n:
                        net.append((a, b))
            kk //= 2
        pp *= 2
    need, pruned = set(keep), []
    for a, b in reversed(net):
        if a in need or b in need:
            pruned.append((a, b))
            need.update((a, b))
    return tuple(reversed(pruned))


def temporal_percentile(sample: np.ndarray, percentile: float, *, rows: int = 64) -> np.ndarray:
    """Per-pixel percentile over axis 0 (numpy's 'linear' method), fast for uint data.

    Parameters
    ----------
    sample : ndarray, shape (n, Y, X)
        Frames (any real dtype).
    percentile : float
        In [0, 100].
    rows : int
        Rows processed at once (keeps the working set in cache).

    Returns
    -------
    ndarray, shape (Y, X), float32
        Identical to ``np.percentile(sample, percentile, axis=0)``; computed with a
        vectorised min/max selection network, ~7x faster than ``np.percentile``.
    """
    n = sample.shape[0]
    k = (n - 1) * percentile / 100.0
    lo = int(np.floor(k))
    hi = min(lo + 1, n - 1)
    frac = np.float32(k - lo)
    net = _selection_network(n, (lo, hi))
    out = np.empty(sample.shape[1:], np.float32)
    for r0 in range(0, sample.shape[1], rows):
        blk = list(sample[:, r0 : r0 + rows].copy())
        spare = np.empty_like(blk[0])
        for a, b in net:  # compare-exchange; the minimum's buffer is swapped in, not copied
            np.minimum(blk[a], blk[b], out=spare)
            np.maximum(blk[a], blk[b], out=blk[b])
            blk[a], spare = spare, blk[a]
        low = blk[lo].astype(np.float32)
        out[r0 : r0 + rows] = low + frac * (blk[hi].astype(np.float32) - low)
    return out


def _sample_indices(start: int, stop: int, n_sample: int) -> np.ndarray:
    """``n_sample`` frame indices spread evenly over ``[start, stop)`` (all if fewer)."""
    n = stop - start
    if n <= n_sample:
        return np.arange(start, stop)
    return np.unique(np.round(np.linspace(start, stop - 1, n_sample)).astype(int))


def _read_frames(frames: Any, idx: np.ndarray) -> np.ndarray:
    """Read frames ``idx`` (sorted) of a lazy stack as one (n, Y, X) array."""
    if len(idx) and idx[-1] - idx[0] + 1 == len(idx):
        return np.asarray(frames[int(idx[0]) : int(idx[-1]) + 1])
    out = None
    for j, i in enumerate(idx):  # into one array: no list of frames to stack (copy) after
        frame = np.asarray(frames[int(i) : int(i) + 1])[0]
        if out is None:
            out = np.empty((len(idx), *frame.shape), frame.dtype)
        out[j] = frame
    return out if out is not None else np.asarray(frames[0:0])


def background_estimate(
    frames: Any, *, params: DetectParams, start: int = 0, stop: int | None = None
) -> np.ndarray:
    """Static background of frames ``[start, stop)``: a temporal percentile.

    Parameters
    ----------
    frames : lazy stack, shape (T, Y, X)
        Anything with ``len()`` and slicing ``frames[a:b]`` -> (n, Y, X) ndarray.
    params : DetectParams
        ``background_percentile`` and ``background_sample_frames`` are used.
    start, stop : int
        The block of frames (default: the whole stack).

    Returns
    -------
    ndarray, shape (Y, X), float32
        The percentile over up to ``background_sample_frames`` evenly spaced frames.
        Moving cells cover a pixel in far fewer than half the frames, so the median
        ignores them.
    """
    stop = len(frames) if stop is None else stop
    if not 0 <= start < stop <= len(frames):
        raise ValueError(f"bad frame range [{start}, {stop}) for {len(frames)} frames")
    idx = _sample_indices(start, stop, params.background_sample_frames)
    return temporal_percentile(_read_frames(frames, idx), params.background_percentile)


def robust_sigma(values: np.ndarray) -> float:
    """Gaussian-equivalent sigma from the median absolute deviation (1.4826 x MAD)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(v - np.median(v))))


_NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
_NINE = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])


def hot_pixel_mask(
    background: np.ndarray, noise_sigma: float, *, hot_pixel_sigma: float
) -> np.ndarray:
    """Pixels of the background far above its 3 x 3 spatial median (bright in every frame).

    Parameters
    ----------
    background : ndarray, shape (Y, X)
    noise_sigma : float
        Per-frame noise sigma (counts).
    hot_pixel_sigma : float
        Threshold in units of ``noise_sigma``.

    Returns
    -------
    ndarray of bool, shape (Y, X)
    """
    thr = hot_pixel_sigma * max(noise_sigma, 1e-6)
    # the 3 x 3 median is >= the 3 x 3 minimum: a cheap minimum filter finds candidates
    cand = (background - ndi.minimum_filter(background, size=3, mode="nearest")) > thr
    ys, xs = np.nonzero(cand)
    mask = np.zeros(background.shape, bool)
    if ys.size:
        yy = np.clip(ys[:, None] + _NINE[:, 0], 0, background.shape[0] - 1)
        xx = np.clip(xs[:, None] + _NINE[:, 1], 0, background.shape[1] - 1)
        local = np.median(background[yy, xx], axis=-1)
        mask[ys, xs] = (background[ys, xs] - local) > thr
    return mask


def _neighbour_median(images: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Median of the 8 neighbours of pixels (ys, xs); images (..., Y, X) -> (..., n)."""
    yy = np.clip(ys[:, None] + _NEIGHBOURS[:, 0], 0, images.shape[-2] - 1)
    xx = np.clip(xs[:, None] + _NEIGHBOURS[:, 1], 0, images.shape[-1] - 1)
    return np.median(images[..., yy, xx], axis=-1)


@dataclass(frozen=True)
class BlockModel:
    """Background and noise model of one block of frames.

    Attributes
    ----------
    start, stop : int
        Frames ``[start, stop)`` of the block.
    background : ndarray, shape (Y, X), float32
        Temporal percentile, hot pixels replaced by their neighbours' median.
    hot_y, hot_x : ndarray of int
        Hot-pixel coordinates.
    noise_sigma : float
        Robust sigma of the raw residual (counts).
    filtered_sigma : float
        Robust sigma of the matched-filtered residual (block-summed ``BIN`` x ``BIN``).
    coarse_sigma : float
        Robust sigma of the coarse (tile-skip) map.
    coarse_background : ndarray, shape (Y // 4, X // 4), float32
        Block-summed background.
    binned_background : ndarray, shape (Y // BIN, X // BIN), float32
        The background block-summed ``BIN`` x ``BIN`` (``settings.BIN`` when the model was
        made), subtracted from every binned chunk of the block; None: binned per chunk.
    """

    start: int
    stop: int
    background: np.ndarray
    hot_y: np.ndarray
    hot_x: np.ndarray
    noise_sigma: float
    filtered_sigma: float
    coarse_sigma: float
    coarse_background: np.ndarray
    binned_background: np.ndarray | None = None


def block_model(
    frames: Any, *, params: DetectParams, pixel_size_um: float, start: int, stop: int
) -> BlockModel:
    """Background, hot pixels and the three noise sigmas of frames ``[start, stop)``.

    Parameters
    ----------
    frames : lazy stack, shape (T, Y, X)
    params : DetectParams
    pixel_size_um : float
    start, stop : int

    Returns
    -------
    BlockModel
    """
    idx = _sample_indices(start, stop, params.background_sample_frames)
    sample = _read_frames(frames, idx)
    bg = temporal_percentile(sample, params.background_percentile)
    pick = sample[
        np.linspace(0, len(sample) - 1, min(settings.NOISE_FRAMES, len(sample))).astype(int)
    ]
    resid = pick.astype(np.float32) - bg
    sigma = robust_sigma(resid[:, ::2, ::2])
    hot = hot_pixel_mask(bg, sigma, hot_pixel_sigma=params.hot_pixel_sigma)
    hy, hx = np.nonzero(hot)
    if hy.size:
        bg = bg.copy()
        bg[hy, hx] = _neighbour_median(bg, hy, hx)
        resid = pick.astype(np.float32) - bg
        resid[:, hy, hx] = _neighbour_median(resid, hy, hx)
    s = matched_sigma_px(params, pixel_size_um) / settings.BIN
    filt = np.stack([matched_filter(r, s) for r in _bin(resid, settings.BIN)])
    r = int(np.ceil(settings.TRUNCATE * s))
    inner = filt[:, r : -r or None, r : -r or None] if min(filt.shape[1:]) > 4 * r else filt
    coarse = _box(_bin(resid, settings.COARSE_FACTOR), _coarse_box(params, pixel_size_um))
    return BlockModel(
        start=start,
        stop=stop,
        background=bg,
        hot_y=hy,
        hot_x=hx,
        noise_sigma=sigma,
        filtered_sigma=max(robust_sigma(inner), 1e-6),
        coarse_sigma=max(robust_sigma(coarse), 1e-6),
        coarse_background=_bin(bg[None], settings.COARSE_FACTOR)[0],
        binned_background=_bin(bg[None], settings.BIN)[0],
    )
