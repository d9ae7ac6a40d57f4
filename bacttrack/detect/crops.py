"""Where to look in a chunk (tile-skip crops), the mosaic the crops are packed into, and
the hot-pixel corrections of the raw chunk."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from ..params import DetectParams
from . import settings
from .background import _NEIGHBOURS, BlockModel
from .filter import _bin, _box, _coarse_box


def _hot_pixel_deltas(raw: np.ndarray, model: BlockModel) -> np.ndarray:
    """Corrections (n, n_hot), float32, of the hot pixels of a raw chunk (n, Y, X).

    A hot pixel's value is replaced by the background plus the median residual of its
    eight neighbours (rounded and clipped to the raw dtype); the correction is that value
    minus the raw one. ``raw`` itself is left untouched: the corrections are added to the
    binned chunk and to the full-resolution pixels read for the centres.
    """
    hy, hx = model.hot_y, model.hot_x
    if hy.size == 0:
        return np.zeros((raw.shape[0], 0), np.float32)
    yy = np.clip(hy[:, None] + _NEIGHBOURS[:, 0], 0, raw.shape[-2] - 1)
    xx = np.clip(hx[:, None] + _NEIGHBOURS[:, 1], 0, raw.shape[-1] - 1)
    nb = raw[:, yy, xx].astype(np.float32) - model.background[yy, xx]
    val = np.rint(np.median(nb, axis=-1) + model.background[hy, hx])
    info = np.iinfo(raw.dtype) if raw.dtype.kind in "ui" else None
    if info is not None:
        val = np.clip(val, info.min, info.max)
    return val.astype(raw.dtype).astype(np.float32) - raw[:, hy, hx].astype(np.float32)


def _active_crops(
    braw: np.ndarray,
    model: BlockModel,
    *,
    params: DetectParams,
    pixel_size_um: float,
    margin: int,
    shape: tuple[int, int],
) -> np.ndarray:
    """Crops of a chunk around the coarse pixels with signal (the tile-skip first pass).

    Parameters
    ----------
    braw : ndarray, shape (n, Y // BIN, X // BIN), float32
        The raw chunk block-summed ``BIN`` x ``BIN``.
    model : BlockModel
    params : DetectParams
    pixel_size_um : float
    margin : int
        Pixels added on every side of an active coarse region's box (its *core*); a
        multiple of ``BIN``.
    shape : (int, int)
        (Y, X) of the full-resolution frames.

    Returns
    -------
    ndarray of int, shape (m, 9)
        ``t, y0, y1, x0, x1`` (the crop) and ``cy0, cy1, cx0, cx1`` (its core), sorted by
        frame, in full-resolution pixels, multiples of ``BIN``. Crops may overlap;
        :func:`_owned` removes the duplicate detections.
    """
    f, k = settings.COARSE_FACTOR, _coarse_box(params, pixel_size_um)
    coarse = _bin(braw, f // settings.BIN)
    coarse -= model.coarse_background
    coarse = _box(coarse, k)
    thr = settings.COARSE_THRESHOLD_FRACTION * params.threshold_sigma * model.coarse_sigma
    struct = np.zeros((3, 3, 3), bool)
    struct[1] = True  # connect within a frame only
    active = coarse > thr
    lab, n = ndi.label(active, structure=struct)
    if n == 0:
        return np.zeros((0, 9), int)
    box = _frame_boxes(active, lab, n)
    ny, nx = shape[0] - shape[0] % settings.BIN, shape[1] - shape[1] % settings.BIN
    core = np.column_stack(
        [
            box[:, 1] * f,
            np.minimum((box[:, 2] + k - 1) * f, ny),
            box[:, 3] * f,
            np.minimum((box[:, 4] + k - 1) * f, nx),
        ]
    )
    crops = np.column_stack(
        [
            box[:, 0],
            np.maximum(core[:, 0] - margin, 0),
            np.minimum(core[:, 1] + margin, ny),
            np.maximum(core[:, 2] - margin, 0),
            np.minimum(core[:, 3] + margin, nx),
            core,
        ]
    )
    return crops[np.argsort(crops[:, 0], kind="stable")]


def _frame_boxes(active: np.ndarray, lab: np.ndarray, n: int) -> np.ndarray:
    """``t, y0, y1, x0, x1`` (n, 5) of labels 1..n of ``lab`` (n_frames, Y, X), each
    within one frame, ``active`` = ``lab > 0``: what ``ndi.find_objects`` gives, by
    ``ufunc.at`` over the active pixels instead of a slice object per label."""
    at = np.flatnonzero(active)  # then divmod: several times faster than a 3-D nonzero
    j = np.take(lab, at) - 1
    t, yx = np.divmod(at, active.shape[1] * active.shape[2])
    y, x = np.divmod(yx, active.shape[2])
    box = np.zeros((n, 5), int)
    box[j, 0] = t
    box[:, 1] = box[:, 3] = np.iinfo(int).max
    np.minimum.at(box[:, 1], j, y)
    np.maximum.at(box[:, 2], j, y + 1)
    np.minimum.at(box[:, 3], j, x)
    np.maximum.at(box[:, 4], j, x + 1)
    return box


def _full_crops(n: int, ny: int, nx: int) -> np.ndarray:
    """One crop (and core) per whole frame: the full pass, same format as _active_crops."""
    z, y, x = np.zeros(n, int), np.full(n, ny), np.full(n, nx)
    return np.column_stack([np.arange(n), z, y, z, x, z, y, z, x])


def _whole_dense_frames(crops: np.ndarray, n: int, ny: int, nx: int) -> np.ndarray:
    """Replace the crops of crowded frames by one whole-frame crop each.

    A frame whose crops cover at least ``settings.DENSE_CROP_FRACTION`` of its ``ny`` x
    ``nx`` pixels gets the crop of the full pass instead (its detections are then those
    of ``tile_skip=False``), because its overlapping crops cost more than the frame.
    Same format and frame order as :func:`_active_crops`.
    """
    fraction = settings.DENSE_CROP_FRACTION
    if fraction is None or not len(crops):
        return crops
    area = (crops[:, 2] - crops[:, 1]) * (crops[:, 4] - crops[:, 3])
    dense = np.bincount(crops[:, 0], weights=area, minlength=n) >= fraction * ny * nx
    if not dense.any():
        return crops
    out = np.concatenate([crops[~dense[crops[:, 0]]], _full_crops(n, ny, nx)[dense]])
    return out[np.argsort(out[:, 0], kind="stable")]


def _owned(
    frame: np.ndarray, crop: np.ndarray, x: np.ndarray, y: np.ndarray, crops: np.ndarray
) -> np.ndarray:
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
        return (
            valid
            & (yy >= c[..., j])
            & (yy < c[..., j + 1])
            & (xx >= c[..., j + 2])
            & (xx < c[..., j + 3])
        )

    in_core, in_box = inside(5), inside(1)
    use = np.where(in_core.any(axis=1)[:, None], in_core, in_box)
    first = np.where(use.any(axis=1), cand[np.arange(len(frame)), use.argmax(axis=1)], crop)
    return first == crop


def _layout(crops: np.ndarray, gap: int, width: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Shelf-pack crops (tallest first) into a mosaic ``width`` wide.

    Crops go left to right onto a shelf, ``gap`` apart, until the next one would pass
    ``width``; then a new shelf starts ``gap`` below the tallest crop of the last one
    (``width`` must hold the widest crop and two gaps). One step per shelf, not per crop.

    Returns the (m, 2) mosaic origins (row, column) and the mosaic shape.
    """
    h = crops[:, 2] - crops[:, 1]
    w = crops[:, 4] - crops[:, 3]
    order = np.argsort(-h, kind="stable")
    end = np.cumsum(w[order] + gap)  # right end (+ gap) of each crop if all were on one shelf
    origin = np.zeros((len(crops), 2), int)
    y, i, m, shelf = gap, 0, len(order), 0
    while i < m:
        before = end[i - 1] if i else 0
        # the crops i..j-1 fit: gap + (end[k] - before) <= width for k < j
        j = max(i + 1, int(np.searchsorted(end, width - gap + before, side="right")))
        sel = order[i:j]
        origin[sel, 0] = y
        origin[sel, 1] = end[i:j] - before - w[sel]
        shelf = int(h[order[i]])
        if j < m:
            y += shelf + gap
        i = j
    return origin, (y + shelf + gap, width)


def _packed(crops: np.ndarray, gap: int) -> tuple[np.ndarray, tuple[int, int]]:
    """:func:`_layout` of crops about as wide as the square root of their area; for up to
    64 crops, the smallest of that mosaic and those whose width holds a whole number of the
    widest crops (equal crops, e.g. the whole frames of a crowded chunk, then leave no
    ragged shelves: 16 frames of 256 x 256 px filled 2/3 of the square-root mosaic).
    """
    area = int(((crops[:, 2] - crops[:, 1] + gap) * (crops[:, 4] - crops[:, 3] + gap)).sum())
    wmax = int((crops[:, 4] - crops[:, 3]).max()) + gap
    side = max(int(np.ceil(np.sqrt(area))), wmax + gap)
    widths = [side]
    if len(crops) <= 64:  # few crops: ragged shelves waste much, two more layouts cost little
        widths += [gap + k * wmax for k in (side // wmax, side // wmax + 1) if k >= 1]
    best = None
    for width in dict.fromkeys(widths):
        origin, shape = _layout(crops, gap, max(width, wmax + gap))
        if best is None or shape[0] * shape[1] < best[1][0] * best[1][1]:
            best = (origin, shape)
    return best


def _batches(crops: np.ndarray, gap: int) -> list[np.ndarray]:
    """Split crops into groups (index arrays) whose mosaic stays below ``MAX_CANVAS_PX``."""
    area = (crops[:, 2] - crops[:, 1] + gap) * (crops[:, 4] - crops[:, 3] + gap)
    groups, cur, tot = [], [], 0
    for i, a in enumerate(area.tolist()):
        if cur and tot + a > settings.MAX_CANVAS_PX:
            groups.append(np.array(cur))
            cur, tot = [], 0
        cur.append(i)
        tot += a
    if cur:
        groups.append(np.array(cur))
    return groups


def _mosaic(
    resid: np.ndarray, crops: np.ndarray, gap: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual crops packed into one image separated by zero gaps.

    Parameters
    ----------
    resid : ndarray, shape (n, Yb, Xb), float32
        Binned background-subtracted chunk.
    crops : ndarray of int, shape (m, >= 5)
        ``t, y0, y1, x0, x1`` in binned pixels.

    Returns
    -------
    canvas : ndarray, shape (H, W), float32
        Background-subtracted crops; zeros (= background level) in the gaps.
    owner : ndarray, shape (H, W), int32
        Index of the crop each pixel belongs to; -1 in the gaps.
    origin : ndarray, shape (m, 2)
        Mosaic (row, column) of each crop's first pixel.
    """
    origin, shape = _packed(crops, gap)
    canvas = np.zeros(shape, np.float32)
    owner = np.full(shape, -1, np.int32)
    for i, ((t, y0, y1, x0, x1), (oy, ox)) in enumerate(
        zip(crops[:, :5].tolist(), origin.tolist(), strict=True)
    ):
        canvas[oy : oy + y1 - y0, ox : ox + x1 - x0] = resid[t, y0:y1, x0:x1]
        owner[oy : oy + y1 - y0, ox : ox + x1 - x0] = i
    return canvas, owner, origin


class _HotPixels:
    """Hot-pixel corrections of a raw chunk: added to its binned copy ``braw`` (in place)
    and, by :meth:`children`, to full-resolution pixels read from ``raw``."""

    def __init__(self, raw: np.ndarray, model: BlockModel, b: int, braw: np.ndarray):
        self.raw, self.background, self.b = raw, model.background, b
        self.flat = raw.reshape(-1) if raw.flags.c_contiguous else None
        self.delta = _hot_pixel_deltas(raw, model)
        self.ids = self.hot_parent = None
        if self.delta.shape[1]:
            hy, hx = model.hot_y, model.hot_x
            ok = (hy // b < braw.shape[1]) & (hx // b < braw.shape[2])
            np.add.at(braw, (slice(None), hy[ok] // b, hx[ok] // b), self.delta[:, ok])
            self.ids = np.full(raw.shape[1:], -1, np.int32)
            self.ids[hy, hx] = np.arange(hy.size)
            # binned pixels with a hot child: only their children look the corrections up
            self.hot_parent = np.zeros(braw.shape[1:], bool)
            self.hot_parent[hy[ok] // b, hx[ok] // b] = True

    def children(
        self, t: np.ndarray, hy: np.ndarray, hx: np.ndarray, dys: np.ndarray, dxs: np.ndarray
    ) -> np.ndarray:
        """Background-subtracted, hot-pixel corrected values of the full-resolution children
        ``(t, b hy + dys[k], b hx + dxs[k])`` of binned pixels ``(t, hy, hx)`` (p,):
        (c, p) float32 for ``c = len(dys)`` offsets."""
        n, ny, nx = self.raw.shape
        # np.take with intp indices: the fastest gather (other index types are converted)
        pix = (self.b * hy) * nx + self.b * hx
        off = (dys * nx + dxs).astype(np.intp)[:, None]
        at = pix[None] + off  # (c, p) flat indices within a frame
        if self.flat is not None:
            v = np.take(self.flat, (pix + t * (ny * nx))[None] + off)
        else:
            v = self.raw[t[None], at // nx, at % nx]
        w = v.astype(np.float32)
        w -= np.take(self.background.ravel(), at)
        if self.ids is not None:
            m = np.flatnonzero(self.hot_parent.ravel()[hy * self.hot_parent.shape[1] + hx])
            if m.size:
                h = self.ids.ravel()[at[:, m]]
                k, j = np.nonzero(h >= 0)
                w[k, m[j]] += self.delta[t[m[j]], h[k, j]]
        return w
