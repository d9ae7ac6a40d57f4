"""Detection of fluorescent objects (cell bodies, flagellar bundles) in one channel.

Pipeline per block of frames (``DetectParams.background_block_frames``):

1. static background = temporal percentile over a sample of the block's frames
   (:func:`background_estimate`), robust to moving cells and recomputed per block so
   that it follows bleaching;
2. hot pixels (bright in the background itself, far above its 3 x 3 spatial median)
   are replaced in every frame by the median of their eight neighbours;
3. robust noise sigma (MAD) of the background-subtracted residual;
4. matched filter: isotropic Gaussian of sigma = object width / 2.355 (3.5 px for the
   red body, 4.7 px for the green bundle at 0.1083 µm/px). For a 2.2 x 0.9 µm rod this
   gives 98 % of the best isotropic Gaussian's peak SNR (which is at 4-4.7 px), for
   fewer taps; the noise sigma of the filtered image is measured (MAD) on sample frames,
   so correlated camera noise is accounted for;
5. hysteresis threshold: seeds above ``threshold_sigma``, regions grown above
   ``low_threshold_sigma`` (filtered-noise units);
6. connected regions (``scipy.ndimage.label``), area filter;
7. per region, vectorised over all regions with ``np.bincount``: intensity-weighted
   centre, integrated intensity, area, second-moment ellipse, SNR.

With ``tile_skip`` a cheap first pass on the residual block-summed 4 x 4 and box-summed
to the object width (a matched filter at 1/16 of the pixels) finds where there is
signal; only those places (plus a margin of the filter radius) are filtered and
labelled at full resolution. All crops of a chunk are packed into one mosaic separated
by zero gaps of the filter radius, so one ``gaussian_filter`` and one ``label`` call
serve a whole chunk of frames.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import ndimage as ndi
from skimage.segmentation import watershed

from .errors import InputError
from .params import DetectParams

__all__ = [
    "DETECTION_COLUMNS",
    "BlockModel",
    "background_estimate",
    "block_model",
    "detect_channel",
    "empty_detections",
    "matched_filter",
    "temporal_percentile",
    "hot_pixel_mask",
    "matched_sigma_px",
    "robust_sigma",
]

DETECTION_COLUMNS = [
    "frame", "x_um", "y_um", "x_px", "y_px", "intensity", "area_px",
    "major_um", "minor_um", "orientation_deg", "snr",
]

# Gaussian kernels are cut at 3 sigma: < 1 % of the weight is lost, 25 % fewer taps.
TRUNCATE = 3.0
# Block-sum factor of the tile-skip pass: 4 x 4 px per coarse pixel (16x fewer pixels).
COARSE_FACTOR = 4
# A coarse pixel is active above this fraction of ``threshold_sigma`` (coarse-noise
# units). The coarse box filter has ~0.9x the SNR of the fine Gaussian, so 0.75 keeps
# every object the full pass seeds while noise opens ~1 spurious crop per frame.
COARSE_THRESHOLD_FRACTION = 0.85
# Centre and shape use the pixels of a region above this fraction of its filtered peak.
CENTROID_FRACTION = 0.25
# Two maxima of one region are distinct objects when the filtered profile between them
# dips below this fraction of the lower peak (two bundles 2 µm apart dip to ~0.5; the
# lobes of one rotating helix, smoothed by the matched filter, hardly dip at all).
SPLIT_DEPTH = 0.75
# Frames (of the sample) whose residual is filtered to measure the filtered noise.
NOISE_FRAMES = 3
# Largest mosaic (pixels) filtered at once; bounds memory of the full pass.
MAX_CANVAS_PX = 4_000_000


# --------------------------------------------------------------------------- background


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
        blk = sample[:, r0:r0 + rows].copy()
        tmp = np.empty_like(blk[0])
        for a, b in net:
            np.minimum(blk[a], blk[b], out=tmp)
            np.maximum(blk[a], blk[b], out=blk[b])
            blk[a] = tmp
        low = blk[lo].astype(np.float32)
        out[r0:r0 + rows] = low + frac * (blk[hi].astype(np.float32) - low)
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
        return np.asarray(frames[int(idx[0]):int(idx[-1]) + 1])
    return np.stack([np.asarray(frames[int(i):int(i) + 1])[0] for i in idx])


def background_estimate(frames: Any, *, params: DetectParams, start: int = 0,
                        stop: int | None = None) -> np.ndarray:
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


# "gauss" (default: lowest centroid RMSE in tests), "box" or "box2" (cheaper, 10-20 % worse)
MATCHED_FILTER = "gauss"


def matched_filter(image: np.ndarray, sigma: float) -> np.ndarray:
    """Matched filter of a 2-D residual image (zero padding outside)."""
    if MATCHED_FILTER == "gauss":
        return ndi.gaussian_filter(image, sigma, mode="constant", truncate=TRUNCATE)
    if MATCHED_FILTER == "box":
        b = 2 * int(round(sigma * np.sqrt(12) / 2)) + 1
        return ndi.uniform_filter(image, b, mode="constant")
    b = 2 * int(round(sigma * np.sqrt(6) / 2)) + 1
    return ndi.uniform_filter(ndi.uniform_filter(image, b, mode="constant"), b, mode="constant")


_NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
_NINE = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])


def hot_pixel_mask(background: np.ndarray, noise_sigma: float, *,
                   hot_pixel_sigma: float) -> np.ndarray:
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


def matched_sigma_px(params: DetectParams, pixel_size_um: float) -> float:
    """Sigma (px) of the isotropic Gaussian matched filter: object width / 2.355."""
    return params.object_width_um / 2.355 / pixel_size_um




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
        Robust sigma of the matched-filtered residual.
    coarse_sigma : float
        Robust sigma of the coarse (tile-skip) map.
    coarse_background : ndarray, shape (Y // 4, X // 4), float32
        Block-summed background.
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


def _bin(images: np.ndarray, f: int) -> np.ndarray:
    """Block-sum (n, Y, X) by f x f into float32 (n, Y // f, X // f), strided adds."""
    yc, xc = images.shape[-2] // f, images.shape[-1] // f
    a = images[..., :yc * f, :xc * f]
    rows = np.add(a[..., 0::f, :], a[..., 1::f, :], dtype=np.float32) if f > 1 else \
        a.astype(np.float32)
    for i in range(2, f):
        rows += a[..., i::f, :]
    out = rows[..., 0::f].copy()
    for i in range(1, f):
        out += rows[..., i::f]
    return out


def _box(images: np.ndarray, k: int) -> np.ndarray:
    """Sum over k x k windows (valid part): (n, Y, X) -> (n, Y - k + 1, X - k + 1)."""
    rows = images[..., :images.shape[-2] - k + 1, :].copy()
    for i in range(1, k):
        rows += images[..., i:i + rows.shape[-2], :]
    out = rows[..., :rows.shape[-1] - k + 1].copy()
    for i in range(1, k):
        out += rows[..., i:i + out.shape[-1]]
    return out


def _coarse_box(params: DetectParams, pixel_size_um: float) -> int:
    """Box size (coarse px) of the tile-skip matched filter: about the object width."""
    width_px = params.object_width_um / pixel_size_um
    return max(1, int(round(width_px / COARSE_FACTOR)))


def block_model(frames: Any, *, params: DetectParams, pixel_size_um: float, start: int,
                stop: int) -> BlockModel:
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
    pick = sample[np.linspace(0, len(sample) - 1, min(NOISE_FRAMES, len(sample))).astype(int)]
    resid = pick.astype(np.float32) - bg
    sigma = robust_sigma(resid[:, ::2, ::2])
    hot = hot_pixel_mask(bg, sigma, hot_pixel_sigma=params.hot_pixel_sigma)
    hy, hx = np.nonzero(hot)
    if hy.size:
        bg = bg.copy()
        bg[hy, hx] = _neighbour_median(bg, hy, hx)
        resid = pick.astype(np.float32) - bg
        resid[:, hy, hx] = _neighbour_median(resid, hy, hx)
    s = matched_sigma_px(params, pixel_size_um)
    filt = np.stack([matched_filter(r, s) for r in resid])
    r = int(np.ceil(TRUNCATE * s))
    inner = filt[:, r:-r or None, r:-r or None] if min(filt.shape[1:]) > 4 * r else filt
    coarse = _box(_bin(resid, COARSE_FACTOR), _coarse_box(params, pixel_size_um))
    return BlockModel(
        start=start, stop=stop, background=bg, hot_y=hy, hot_x=hx, noise_sigma=sigma,
        filtered_sigma=max(robust_sigma(inner), 1e-6),
        coarse_sigma=max(robust_sigma(coarse), 1e-6),
        coarse_background=_bin(bg[None], COARSE_FACTOR)[0],
    )


# --------------------------------------------------------------------------- crops


def _fix_hot_pixels(raw: np.ndarray, model: BlockModel) -> np.ndarray:
    """Replace hot pixels of a raw chunk (n, Y, X) by background + neighbours' residual."""
    if model.hot_y.size == 0:
        return raw
    out = raw if raw.flags.owndata and raw.flags.writeable else raw.copy()
    hy, hx = model.hot_y, model.hot_x
    resid = out.astype(np.float32) - model.background if out.size < 2**22 else None
    if resid is None:  # large chunk: residual of the neighbourhoods only
        yy = np.clip(hy[:, None] + _NEIGHBOURS[:, 0], 0, raw.shape[-2] - 1)
        xx = np.clip(hx[:, None] + _NEIGHBOURS[:, 1], 0, raw.shape[-1] - 1)
        nb = out[:, yy, xx].astype(np.float32) - model.background[yy, xx]
        fix = np.median(nb, axis=-1)
    else:
        fix = _neighbour_median(resid, hy, hx)
    val = np.rint(fix + model.background[hy, hx])
    info = np.iinfo(out.dtype) if out.dtype.kind in "ui" else None
    if info is not None:
        val = np.clip(val, info.min, info.max)
    out[:, hy, hx] = val.astype(out.dtype)
    return out


def _active_crops(raw: np.ndarray, model: BlockModel, *, params: DetectParams,
                  pixel_size_um: float, margin: int) -> np.ndarray:
    """Crops of a chunk around the coarse pixels with signal (the tile-skip first pass).

    Parameters
    ----------
    raw : ndarray, shape (n, Y, X)
    model : BlockModel
    params : DetectParams
    pixel_size_um : float
    margin : int
        Pixels added on every side of an active coarse region's box (its *core*).

    Returns
    -------
    ndarray of int, shape (m, 9)
        ``t, y0, y1, x0, x1`` (the crop) and ``cy0, cy1, cx0, cx1`` (its core), sorted by
        frame. Crops may overlap; :func:`_owned` removes the duplicate detections.
    """
    f, k = COARSE_FACTOR, _coarse_box(params, pixel_size_um)
    coarse = _box(_bin(raw, f) - model.coarse_background, k)
    thr = COARSE_THRESHOLD_FRACTION * params.threshold_sigma * model.coarse_sigma
    struct = np.zeros((3, 3, 3), bool)
    struct[1] = True  # connect within a frame only
    lab, n = ndi.label(coarse > thr, structure=struct)
    if n == 0:
        return np.zeros((0, 9), int)
    box = np.array([(s[0].start, s[1].start, s[1].stop, s[2].start, s[2].stop)
                    for s in ndi.find_objects(lab)])
    ny, nx = raw.shape[-2:]
    core = np.column_stack([box[:, 1] * f, np.minimum((box[:, 2] + k - 1) * f, ny),
                            box[:, 3] * f, np.minimum((box[:, 4] + k - 1) * f, nx)])
    crops = np.column_stack([
        box[:, 0],
        np.maximum(core[:, 0] - margin, 0), np.minimum(core[:, 1] + margin, ny),
        np.maximum(core[:, 2] - margin, 0), np.minimum(core[:, 3] + margin, nx), core,
    ])
    return crops[np.argsort(crops[:, 0], kind="stable")]


def _full_crops(n: int, ny: int, nx: int) -> np.ndarray:
    """One crop (and core) per whole frame: the full pass, same format as _active_crops."""
    z, y, x = np.zeros(n, int), np.full(n, ny), np.full(n, nx)
    return np.column_stack([np.arange(n), z, y, z, x, z, y, z, x])


def _owned(frame: np.ndarray, crop: np.ndarray, x: np.ndarray, y: np.ndarray,
           crops: np.ndarray) -> np.ndarray:
    """Which detections to keep when crops overlap: one copy per object.

    A detection is kept by the first crop (lowest index) of its frame whose core contains
    its centre, or whose whole box does when no core does.

    Parameters
    ----------
    frame, crop : ndarray of int, shape (N,)
        Frame (within the chunk) and crop index of each detection.
    x, y : ndarray, shape (N,)
        Centre (px).
    crops : ndarray of int, shape (m, 9)
        Sorted by frame.

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    if len(frame) == 0:
        return np.zeros(0, bool)
    lo = np.searchsorted(crops[:, 0], frame, "left")
    hi = np.searchsorted(crops[:, 0], frame, "right")
    cand = lo[:, None] + np.arange(int((hi - lo).max()))
    valid = cand < hi[:, None]
    c = crops[np.minimum(cand, len(crops) - 1)]
    yy, xx = y[:, None] + 0.5, x[:, None] + 0.5

    def inside(j: int) -> np.ndarray:
        return valid & (yy >= c[..., j]) & (yy < c[..., j + 1]) & (xx >= c[..., j + 2]) & \
            (xx < c[..., j + 3])

    in_core, in_box = inside(5), inside(1)
    use = np.where(in_core.any(axis=1)[:, None], in_core, in_box)
    first = np.where(use.any(axis=1), cand[np.arange(len(frame)), use.argmax(axis=1)], crop)
    return first == crop


def _layout(crops: np.ndarray, gap: int, width: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Shelf-pack crops (tallest first) into a mosaic ``width`` wide.

    Returns the (m, 2) mosaic origins (row, column) and the mosaic shape.
    """
    h = crops[:, 2] - crops[:, 1]
    w = crops[:, 4] - crops[:, 3]
    origin = np.zeros((len(crops), 2), int)
    y = x = gap
    shelf = 0
    for i in np.argsort(-h, kind="stable"):
        if x + w[i] + gap > width:
            y, x, shelf = y + shelf + gap, gap, 0
        origin[i] = (y, x)
        x += w[i] + gap
        shelf = max(shelf, h[i])
    return origin, (y + shelf + gap, width)


def _batches(crops: np.ndarray, gap: int) -> list[np.ndarray]:
    """Split crops into groups whose mosaic stays below ``MAX_CANVAS_PX``."""
    area = (crops[:, 2] - crops[:, 1] + gap) * (crops[:, 4] - crops[:, 3] + gap)
    groups, cur, tot = [], [], 0
    for i, a in enumerate(area):
        if cur and tot + a > MAX_CANVAS_PX:
            groups.append(crops[cur])
            cur, tot = [], 0
        cur.append(i)
        tot += a
    if cur:
        groups.append(crops[cur])
    return groups


def _mosaic(raw: np.ndarray, background: np.ndarray, crops: np.ndarray,
            gap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual crops packed into one image separated by zero gaps.

    Returns
    -------
    canvas : ndarray, shape (H, W), float32
        Background-subtracted crops; zeros (= background level) in the gaps.
    owner : ndarray, shape (H, W), int32
        Index of the crop each pixel belongs to; -1 in the gaps.
    origin : ndarray, shape (m, 2)
        Mosaic (row, column) of each crop's first pixel.
    """
    area = int(((crops[:, 2] - crops[:, 1] + gap) * (crops[:, 4] - crops[:, 3] + gap)).sum())
    width = max(int(np.ceil(np.sqrt(area))), int((crops[:, 4] - crops[:, 3]).max()) + 2 * gap)
    origin, shape = _layout(crops, gap, width)
    canvas = np.zeros(shape, np.float32)
    owner = np.full(shape, -1, np.int32)
    for i, (t, y0, y1, x0, x1) in enumerate(crops[:, :5]):
        oy, ox = origin[i]
        dst = canvas[oy:oy + y1 - y0, ox:ox + x1 - x0]
        np.subtract(raw[t, y0:y1, x0:x1], background[y0:y1, x0:x1], out=dst, dtype=np.float32)
        owner[oy:oy + y1 - y0, ox:ox + x1 - x0] = i
    return canvas, owner, origin


def _separated(filt: np.ndarray, p: np.ndarray, q: np.ndarray, depth: float) -> bool:
    """True when the filtered profile between maxima p and q (row, col) dips below
    ``depth`` x the lower of the two peaks (the two are distinct objects)."""
    n = int(np.abs(p - q).max()) + 1
    t = np.linspace(0.0, 1.0, n)
    rr = np.rint(p[0] + t * (q[0] - p[0])).astype(int)
    cc = np.rint(p[1] + t * (q[1] - p[1])).astype(int)
    return bool(filt[rr, cc].min() < depth * min(filt[p[0], p[1]], filt[q[0], q[1]]))


def _split_region(filt: np.ndarray, lab: np.ndarray, region: int, sl: tuple[slice, ...],
                  peaks: np.ndarray, next_label: int) -> int:
    """Split one region by watershed from its well-separated maxima; returns next label.

    ``peaks`` (k, 2) are the region's local maxima, brightest first; a maximum becomes a
    marker when the profile to every accepted marker dips below ``SPLIT_DEPTH``.
    """
    markers = [peaks[0]]
    for pk in peaks[1:]:
        if all(_separated(filt, pk, m, SPLIT_DEPTH) for m in markers):
            markers.append(pk)
    if len(markers) < 2:
        return next_label
    mask = lab[sl] == region
    seeds = np.zeros(mask.shape, np.int32)
    for i, (r, c) in enumerate(markers):
        seeds[r - sl[0].start, c - sl[1].start] = i + 1
    ws = watershed(-filt[sl], seeds, mask=mask)
    sub = lab[sl]
    for i in range(2, len(markers) + 1):
        sub[ws == i] = next_label
        next_label += 1
    return next_label


def _split_merged(filt: np.ndarray, lab: np.ndarray, n: int, *, high: float,
                  size: int) -> int:
    """Split regions holding several distinct objects (touching cells); in place.

    Local maxima are pixels equal to the ``size`` x ``size`` maximum and above ``high``;
    only regions with two or more are examined. Returns the new number of labels.
    """
    is_max = (filt == ndi.maximum_filter(filt, size=size)) & (lab > 0) & (filt > high)
    my, mx = np.nonzero(is_max)
    if my.size < 2:
        return n
    ml = lab[my, mx]
    counts = np.bincount(ml, minlength=n + 1)
    next_label = n + 1
    multi = np.flatnonzero(counts >= 2)
    if multi.size == 0:
        return n
    boxes = ndi.find_objects(lab, max_label=n)
    for region in multi:
        sel = np.flatnonzero(ml == region)
        sel = sel[np.argsort(-filt[my[sel], mx[sel]], kind="stable")]
        next_label = _split_region(filt, lab, region, boxes[region - 1],
                                   np.column_stack([my[sel], mx[sel]]), next_label)
    return next_label - 1


def _regions(filt: np.ndarray, owner: np.ndarray, *, high: float, low: float,
             min_area: int, max_area: int,
             split_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hysteresis regions of a filtered mosaic, merged objects split, area-filtered.

    Returns
    -------
    idx : ndarray of int
        Flat mosaic indices of the kept regions' pixels.
    lab : ndarray of int
        Region number (0..n-1) of each pixel in ``idx``.
    peak : ndarray, shape (n,)
        Peak filtered value of each region.
    """
    lab, n = ndi.label((filt > low) & (owner >= 0))
    if n == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.float32)
    n = _split_merged(filt, lab, n, high=high, size=split_size)
    idx = np.flatnonzero(lab)
    lab_idx = lab.ravel()[idx]
    peak = np.full(n + 1, -np.inf, np.float32)
    np.maximum.at(peak, lab_idx, filt.ravel()[idx])
    peak = peak[1:]
    area = np.bincount(lab_idx, minlength=n + 1)[1:]
    keep = (peak > high) & (area >= min_area) & (area <= max_area)
    new = np.full(n + 1, -1)
    new[1:][keep] = np.arange(int(keep.sum()))
    lab_idx = new[lab_idx]
    sel = lab_idx >= 0
    return idx[sel], lab_idx[sel], peak[keep]


def _moments(yy: np.ndarray, xx: np.ndarray, lab: np.ndarray, w_centre: np.ndarray,
             w_shape: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """Weighted centre and second-moment ellipse of n regions, vectorised with bincount.

    Parameters
    ----------
    yy, xx : ndarray, shape (p,)
        Pixel coordinates.
    lab : ndarray of int, shape (p,)
        Region number 0..n-1 of each pixel.
    w_centre : ndarray, shape (p,)
        Weights of the centre (may be negative: unclipped residual).
    w_shape : ndarray, shape (p,)
        Non-negative weights of the second moments.
    n : int

    Returns
    -------
    dict
        ``y``, ``x``; ``major``, ``minor`` (4 sqrt(eigenvalue), as skimage's
        ``axis_major_length``); ``orientation_deg`` (major axis, from +x towards +y, in
        (-90, 90]). The centre falls back to the pixels' mean where the weights sum to <= 0.
    """
    cnt = np.maximum(np.bincount(lab, minlength=n), 1).astype(np.float64)
    ref_y, ref_x = np.bincount(lab, yy, n) / cnt, np.bincount(lab, xx, n) / cnt
    dy, dx = yy - ref_y[lab], xx - ref_x[lab]
    wc = w_centre.astype(np.float64)
    sc = np.bincount(lab, wc, n)
    ok = sc > 0
    sc = np.where(ok, sc, 1.0)
    cy = ref_y + np.where(ok, np.bincount(lab, wc * dy, n) / sc, 0.0)
    cx = ref_x + np.where(ok, np.bincount(lab, wc * dx, n) / sc, 0.0)
    ws = w_shape.astype(np.float64)
    ss = np.maximum(np.bincount(lab, ws, n), 1e-12)
    my, mx = np.bincount(lab, ws * dy, n) / ss, np.bincount(lab, ws * dx, n) / ss
    cyy = np.bincount(lab, ws * dy * dy, n) / ss - my**2
    cxx = np.bincount(lab, ws * dx * dx, n) / ss - mx**2
    cxy = np.bincount(lab, ws * dx * dy, n) / ss - mx * my
    mean, diff = 0.5 * (cxx + cyy), np.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy**2)
    ang = np.degrees(0.5 * np.arctan2(2 * cxy, cxx - cyy))
    return {"y": cy, "x": cx,
            "major": 4 * np.sqrt(np.clip(mean + diff, 0, None)),
            "minor": 4 * np.sqrt(np.clip(mean - diff, 0, None)),
            "orientation_deg": np.where(ang <= -90, ang + 180, ang)}


def _measure_mosaic(canvas: np.ndarray, owner: np.ndarray, origin: np.ndarray,
                    crops: np.ndarray, model: BlockModel, *, params: DetectParams,
                    sigma: float) -> dict[str, np.ndarray]:
    """Filter, threshold, label and measure one mosaic; image coordinates out.

    The centre is the mean of the *unclipped* residual over the region's core, the pixels
    above ``CENTROID_FRACTION`` of its filtered peak: on synthetic rods at per-pixel SNR
    2-4 this gave 0.04-0.08 µm RMSE, 10-35 % lower than the whole hysteresis region,
    clipped (>= 0) weights, the filtered or a lightly (sigma 1 px) filtered image,
    Gaussian-windowed centroids or the filtered peak.
    """
    filt = matched_filter(canvas, sigma)
    fs = model.filtered_sigma
    low = min(params.low_threshold_sigma, params.threshold_sigma) * fs
    idx, lab, peak = _regions(filt, owner, high=params.threshold_sigma * fs, low=low,
                              min_area=params.min_area_px, max_area=params.max_area_px,
                              split_size=2 * int(round(sigma)) + 1)
    n = len(peak)
    resid = canvas.ravel()[idx]
    core = filt.ravel()[idx] > CENTROID_FRACTION * peak[lab]
    yy, xx = np.divmod(idx[core], canvas.shape[1])
    w = resid[core]
    mom = _moments(yy.astype(np.float64), xx.astype(np.float64), lab[core], w,
                   np.clip(w, 0, None), n)
    crop_of = np.zeros(n, int)
    crop_of[lab] = owner.ravel()[idx]
    c = crops[crop_of]
    return {
        "frame": c[:, 0], "crop": crop_of,
        "x_px": mom["x"] - origin[crop_of, 1] + c[:, 3],
        "y_px": mom["y"] - origin[crop_of, 0] + c[:, 1],
        "intensity": np.bincount(lab, resid.astype(np.float64), n),
        "area_px": np.bincount(lab, minlength=n),
        "major_px": mom["major"], "minor_px": mom["minor"],
        "orientation_deg": mom["orientation_deg"], "snr": peak / fs,
    }


def _detect_chunk(raw: np.ndarray, model: BlockModel, *, params: DetectParams,
                  pixel_size_um: float) -> dict[str, np.ndarray]:
    """Detections of one chunk (n, Y, X) of raw frames; ``frame`` relative to the chunk."""
    sigma = matched_sigma_px(params, pixel_size_um)
    gap = int(np.ceil(TRUNCATE * sigma))
    if params.tile_skip:
        # margin: the filter radius plus one coarse pixel for regions that grow past the
        # active coarse pixels, so the filtered values there equal the full pass's
        crops = _active_crops(raw, model, params=params, pixel_size_um=pixel_size_um,
                              margin=gap + COARSE_FACTOR)
    else:
        crops = _full_crops(*raw.shape)
    parts, first = [], 0
    for group in _batches(crops, gap) if len(crops) else []:
        canvas, owner, origin = _mosaic(raw, model.background, group, gap)
        part = _measure_mosaic(canvas, owner, origin, group, model, params=params,
                               sigma=sigma)
        part["crop"] = part["crop"] + first
        first += len(group)
        parts.append(part)
    if not parts:
        return {}
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    keep = _owned(d["frame"], d.pop("crop"), d["x_px"], d["y_px"], crops)
    return {k: v[keep] for k, v in d.items()}


def _to_table(parts: Sequence[dict[str, np.ndarray]], pixel_size_um: float) -> pd.DataFrame:
    """Assemble chunk results into the detections table (see ``DETECTION_COLUMNS``)."""
    parts = [p for p in parts if p and len(p["frame"])]
    if not parts:
        return empty_detections()
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    df = pd.DataFrame({
        "frame": d["frame"].astype(np.int64),
        "x_um": d["x_px"] * pixel_size_um, "y_um": d["y_px"] * pixel_size_um,
        "x_px": d["x_px"], "y_px": d["y_px"],
        "intensity": d["intensity"], "area_px": d["area_px"].astype(np.int64),
        "major_um": d["major_px"] * pixel_size_um, "minor_um": d["minor_px"] * pixel_size_um,
        "orientation_deg": d["orientation_deg"], "snr": d["snr"],
    })
    return df.sort_values(["frame", "y_px", "x_px"], kind="stable").reset_index(drop=True)


def empty_detections() -> pd.DataFrame:
    """A detections table with no rows and the right columns and dtypes."""
    ints = {"frame", "area_px"}
    return pd.DataFrame({c: pd.Series(dtype=np.int64 if c in ints else np.float64)
                         for c in DETECTION_COLUMNS})


def _check_stack(frames: Any) -> tuple[int, int, int]:
    """(T, Y, X) of a stack, or InputError when it is not a 3-D stack."""
    shape = tuple(getattr(frames, "shape", ()))
    if len(shape) != 3:
        raise InputError(f"expected a (T, Y, X) stack of one channel, got shape {shape}")
    return int(shape[0]), int(shape[1]), int(shape[2])


def detect_channel(frames: Any, *, params: DetectParams, pixel_size_um: float,
                   progress: Callable[[int, int], None] | None = None) -> pd.DataFrame:
    """Detect the objects of one channel in every frame.

    Parameters
    ----------
    frames : lazy stack, shape (T, Y, X)
        Anything with ``len()``, ``.shape`` and slicing ``frames[a:b]`` -> (n, Y, X)
        ndarray (a numpy array, ``bacttrack.stack.ChannelStack``). It is read
        ``params.chunk_frames`` frames at a time and never converted whole to float.
    params : DetectParams
        Use ``DetectParams.red()`` / ``DetectParams.green()``.
    pixel_size_um : float
        µm per pixel.
    progress : callable, optional
        Called as ``progress(frames_done, n_frames)`` after every chunk.

    Returns
    -------
    pandas.DataFrame
        One row per object and frame, columns ``DETECTION_COLUMNS``: ``frame``, ``x_um``,
        ``y_um``, ``x_px``, ``y_px`` (intensity-weighted centre; pixel (0, 0) centre is
        (0, 0)), ``intensity`` (background-subtracted integrated counts), ``area_px``,
        ``major_um``, ``minor_um``, ``orientation_deg``, ``snr``. Sorted by frame.
    """
    n_frames, _, _ = _check_stack(frames)
    if not pixel_size_um > 0:
        raise InputError(f"pixel size must be > 0 µm, got {pixel_size_um}")
    parts = []
    for b0 in range(0, n_frames, params.background_block_frames):
        b1 = min(n_frames, b0 + params.background_block_frames)
        model = block_model(frames, params=params, pixel_size_um=pixel_size_um,
                            start=b0, stop=b1)
        for c0 in range(b0, b1, params.chunk_frames):
            c1 = min(b1, c0 + params.chunk_frames)
            raw = _fix_hot_pixels(np.asarray(frames[c0:c1]), model)
            part = _detect_chunk(raw, model, params=params, pixel_size_um=pixel_size_um)
            if part:
                part["frame"] = part["frame"] + c0
            parts.append(part)
            if progress is not None:
                progress(c1, n_frames)
    return drop_edge_objects(_to_table(parts, pixel_size_um), shape=frames.shape[1:],
                             margin_um=edge_margin_um(params), pixel_size_um=pixel_size_um)


def edge_margin_um(params: DetectParams) -> float:
    """Half the object length unless set: objects cut by the border have biased centres."""
    return 0.5 * params.object_length_um if params.edge_margin_um is None \
        else params.edge_margin_um


def drop_edge_objects(det: pd.DataFrame, *, shape: tuple[int, int], margin_um: float,
                      pixel_size_um: float) -> pd.DataFrame:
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
