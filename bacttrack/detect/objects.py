"""Objects of a filtered mosaic: hysteresis regions, splitting of touching objects,
centres and second-moment shapes (:func:`_measure_mosaic`)."""

from __future__ import annotations

import functools

import numpy as np
from scipy import ndimage as ndi
from skimage.segmentation import watershed

from ..params import DetectParams
from . import settings
from .background import BlockModel
from .crops import _HotPixels, _packed
from .filter import matched_filter


def _separated_pairs(filt: np.ndarray, p: np.ndarray, q: np.ndarray, depth: float) -> np.ndarray:
    """For maxima pairs ``p[i]``, ``q[i]`` (m, 2) (row, col): True where the filtered
    profile from p to q dips below ``depth`` x the lower of the two peaks (two distinct
    objects).

    The profile is sampled at ``max(|p - q|) + 1`` points of ``np.linspace(0, 1, n)``,
    rounded to pixels; pairs with the same ``n`` are done together.
    """
    out = np.zeros(len(p), bool)
    d = q - p
    n = np.abs(d).max(axis=1) + 1
    lower = depth * np.minimum(filt[p[:, 0], p[:, 1]], filt[q[:, 0], q[:, 1]])
    for k in np.unique(n).tolist():
        i = np.flatnonzero(n == k)
        t = np.linspace(0.0, 1.0, k)
        rr = np.rint(p[i, 0, None] + t * d[i, 0, None]).astype(int)
        cc = np.rint(p[i, 1, None] + t * d[i, 1, None]).astype(int)
        out[i] = filt[rr, cc].min(axis=1) < lower[i]
    return out


@functools.lru_cache(maxsize=64)
def _pairs(k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(j, i)`` of every pair ``i < j`` of ``k`` items (read-only arrays)."""
    jj, ii = np.tril_indices(k, -1)
    jj.flags.writeable = ii.flags.writeable = False
    return jj, ii


def _markers(filt: np.ndarray, peaks: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The watershed markers among the local maxima of several regions.

    ``peaks`` (k, 2) holds the maxima grouped by region, brightest first within a region;
    ``starts`` the first index of each group. A maximum is accepted when the profile to
    every accepted marker of its region dips below ``SPLIT_DEPTH`` (the brightest always
    is). Returns the indices of the accepted maxima, in ``peaks`` order.
    """
    ends = np.r_[starts[1:], len(peaks)]
    k = ends - starts
    # every pair (later j, earlier i) within a region, tested at once; the pairs of a
    # region start at base and (j, i) is its pair j (j - 1) / 2 + i (np.tril_indices order)
    base = np.r_[0, np.cumsum(k * (k - 1) // 2)[:-1]]
    pairs = [(_pairs(n), a) for a, n in zip(starts.tolist(), k.tolist(), strict=True)]
    pj = np.concatenate([jj + a for (jj, _), a in pairs])
    pi = np.concatenate([ii + a for (_, ii), a in pairs])
    sep = _separated_pairs(filt, peaks[pj], peaks[pi], settings.SPLIT_DEPTH)
    accept = np.zeros(len(peaks), bool)
    accept[starts] = True
    two = k == 2  # most regions: the second maximum is a marker when the profile dips
    accept[starts[two] + 1] = sep[base[two]]
    sep_list = sep.tolist()
    for a, n, b0 in zip(starts[~two].tolist(), k[~two].tolist(), base[~two].tolist(), strict=True):
        markers = [0]
        for j in range(1, n):
            row = b0 + j * (j - 1) // 2
            if all(sep_list[row + m] for m in markers):
                markers.append(j)
        accept[[a + m for m in markers]] = True
    return np.flatnonzero(accept)


def _local_maxima(fv: np.ndarray, cand: np.ndarray, width: int, size: int) -> np.ndarray:
    """Of flat indices ``cand`` of an image ``width`` wide (flattened: ``fv``), those equal
    to the maximum of their ``size`` x ``size`` neighbourhood.

    Same result as ``filt == maximum_filter(filt, size)`` at those pixels, but by gathers
    of the candidates' neighbours only (the candidates lie at least ``size // 2`` pixels
    inside the image). The nearest neighbours are compared first, so most candidates are
    rejected after a few gathers.
    """
    r = size // 2
    offs = sorted(
        ((dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy or dx),
        key=lambda o: o[0] ** 2 + o[1] ** 2,
    )
    v = np.take(fv, cand)
    for dy, dx in offs:
        keep = v >= np.take(fv, cand + (dy * width + dx))
        cand, v = cand[keep], v[keep]
        if cand.size == 0:
            break
    return cand


def _split_merged(
    filt: np.ndarray,
    lab: np.ndarray,
    idx: np.ndarray,
    lab_idx: np.ndarray,
    n: int,
    *,
    high: float,
    size: int,
) -> int:
    """Split regions holding several distinct objects (touching cells); ``lab`` in place.

    ``idx`` are the flat indices of the labelled pixels, ``lab_idx`` their labels. Local
    maxima are pixels equal to the ``size`` x ``size`` maximum and above ``high``; only
    regions with two or more are examined. Returns the new number of labels.
    """
    fv = filt.ravel()
    cand = idx[np.take(fv, idx) > high]
    if cand.size < 2:
        return n
    mxs = _local_maxima(fv, cand, filt.shape[1], size)
    if mxs.size < 2:
        return n
    ml = lab.ravel()[mxs]
    counts = np.bincount(ml, minlength=n + 1)
    multi = np.flatnonzero(counts >= 2)
    if multi.size == 0:
        return n
    # all regions to split are flooded by one watershed call (one call per region costs
    # ~0.5 ms of overhead) on one image of their bounding boxes, one empty pixel apart
    # the maxima of those regions grouped by region (ascending), brightest first within
    # a region (ties in index order)
    s = np.flatnonzero(counts[ml] >= 2)
    s = s[np.lexsort((-fv[mxs[s]], ml[s]))]
    g_region = ml[s]
    peaks = np.column_stack(np.divmod(mxs[s], filt.shape[1]))
    starts = np.flatnonzero(np.r_[True, g_region[1:] != g_region[:-1]])
    chosen = _markers(filt, peaks, starts)
    # only regions with two or more markers are split
    per_region = np.bincount(g_region[chosen], minlength=n + 1)
    chosen = chosen[per_region[g_region[chosen]] >= 2]
    if chosen.size == 0:
        return n
    seed_region = g_region[chosen]
    pos = peaks[chosen]
    split = np.unique(seed_region)
    # region ordinal of every label (-1: not split); lookups, no sort of the pixels
    ordinal = np.full(n + 1, -1, np.intp)
    ordinal[split] = np.arange(len(split))
    reg = ordinal[lab_idx]
    inside = reg >= 0
    sel, reg = idx[inside], reg[inside]
    rows, cols = np.divmod(sel, filt.shape[1])
    big = np.iinfo(np.intp).max
    r0, c0 = np.full(len(split), big), np.full(len(split), big)
    r1, c1 = np.full(len(split), -1), np.full(len(split), -1)
    np.minimum.at(r0, reg, rows)
    np.minimum.at(c0, reg, cols)
    np.maximum.at(r1, reg, rows)
    np.maximum.at(c1, reg, cols)
    h, w = r1 - r0 + 1, c1 - c0 + 1
    # the boxes shelf-packed one empty pixel apart (a single row of boxes is mostly empty
    # when one region is tall); the watershed of each box does not depend on its place
    z = np.zeros_like(h)
    origin, shape = _packed(np.column_stack([z, z, h, z, w]), 1)
    # flat indices into the strip: one shift per region added to the pixels' own
    sw = shape[1]
    shift = (origin[:, 0] - r0) * sw + (origin[:, 1] - c0)
    at = rows * sw + cols + shift[reg]
    strip = np.zeros(shape[0] * sw)  # float64: what watershed works in
    mask = np.zeros(strip.shape, bool)
    strip[at] = -np.take(fv, sel)
    mask[at] = True
    seeds = np.zeros(strip.shape, np.int32)
    seeds[pos[:, 0] * sw + pos[:, 1] + shift[ordinal[seed_region]]] = np.arange(1, len(pos) + 1)
    ws = watershed(strip.reshape(shape), seeds.reshape(shape), mask=mask.reshape(shape))
    # the first (brightest) marker of a region keeps its label; the others get new ones
    first = np.r_[True, seed_region[1:] != seed_region[:-1]]
    new = np.zeros(len(pos) + 1, lab.dtype)
    new[1:] = seed_region
    new[1:][~first] = n + 1 + np.arange(int((~first).sum()))
    np.put(lab, sel, new[np.take(ws, at)])
    return n + int((~first).sum())


def _regions(
    filt: np.ndarray,
    owner: np.ndarray,
    *,
    high: float,
    low: float,
    min_area: float,
    max_area: float,
    split_size: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    mask = filt > low
    mask &= owner >= 0
    lab, n = ndi.label(mask)
    if n == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.float32)
    idx = np.flatnonzero(mask)  # a bool scan: several times faster than one of the labels
    lab_idx = np.take(lab, idx)  # np.take: the fastest 1-D gather
    n_split = _split_merged(filt, lab, idx, lab_idx, n, high=high, size=split_size)
    if n_split != n:
        lab_idx = np.take(lab, idx)
        n = n_split
    fi = np.take(filt, idx)
    peak = np.full(n + 1, -np.inf, np.float32)
    np.maximum.at(peak, lab_idx, fi)
    peak = peak[1:]
    area = np.bincount(lab_idx, minlength=n + 1)[1:]
    keep = (peak > high) & (area >= min_area) & (area <= max_area)
    new = np.full(n + 1, -1)
    new[1:][keep] = np.arange(int(keep.sum()))
    lab_idx = new[lab_idx]
    sel = lab_idx >= 0
    return idx[sel], lab_idx[sel], peak[keep]


def _child_sums(w: np.ndarray, coefs: list[np.ndarray]) -> list[np.ndarray]:
    """``sum_k coef[k] * w[k]`` (p,) float64 for each (c,) coefficient vector of whole
    numbers; plain row adds (no BLAS call: its threads would compete with the chunks')."""
    out, seen = [], {}
    for coef in coefs:
        key = tuple(coef.tolist())
        if key not in seen:
            rows = np.flatnonzero(coef).tolist()
            if not rows:
                acc = np.zeros(w.shape[1])
            elif len(rows) == len(coef) and (coef == 1).all():
                acc = w.sum(axis=0)
            else:
                acc = w[rows[0]] * coef[rows[0]] if coef[rows[0]] != 1 else w[rows[0]].copy()
                for k in rows[1:]:
                    acc += w[k] if coef[k] == 1 else coef[k] * w[k]
            seen[key] = acc
        out.append(seen[key])
    return out


def _moments(
    py: np.ndarray,
    px: np.ndarray,
    dys: np.ndarray,
    dxs: np.ndarray,
    lab: np.ndarray,
    w: np.ndarray,
    core: np.ndarray,
    n: int,
) -> dict[str, np.ndarray]:
    """Weighted centre and second-moment ellipse of n regions, vectorised with bincount.

    The pixels are the children ``(py[i] + dys[k], px[i] + dxs[k])`` of parent pixels i
    (all children of a parent belong to its region); only the children with ``core[k, i]``
    count. The sums are taken per parent first (the children's offsets are small whole
    numbers: ``sum w (y0 + dy) = y0 sum w + sum w dy``, and so on) and then per region with
    ``np.bincount`` over the parents, so the cost grows with the parents, not with their
    children.

    Parameters
    ----------
    py, px : ndarray of int, shape (p,)
        Coordinates of each parent's first child (offsets 0, 0).
    dys, dxs : ndarray of int, shape (c,)
        Offsets of the children.
    lab : ndarray of int, shape (p,)
        Region number 0..n-1 of each parent.
    w : ndarray, shape (c, p)
        Weight of each child (may be negative: unclipped residual). The centre uses
        ``w``, the second moments ``max(w, 0)``.
    core : ndarray of bool, shape (c, p)
        Which children are measured.
    n : int

    Returns
    -------
    dict
        ``y``, ``x``; ``major``, ``minor`` (4 sqrt(eigenvalue), as skimage's
        ``axis_major_length``); ``orientation_deg`` (major axis, from +x towards +y, in
        (-90, 90]). The centre falls back to the mean of the core pixels where the
        weights sum to <= 0.
    """
    first = [np.ones_like(dys), dys, dxs]
    second = first + [dys * dys, dxs * dxs, dys * dxs]
    wc = np.multiply(w, core, dtype=np.float64)  # 0 outside the core
    # raw sums (no reference point): coordinates are < 1e5 px, float64 keeps ~1e-6 px
    y0, x0 = py.astype(np.float64), px.astype(np.float64)

    def sums(wv: np.ndarray, coefs: list[np.ndarray]) -> list[np.ndarray]:
        """Per region: sum w, sum w y, sum w x (and sum w y y, w x x, w x y)."""
        rows = _child_sums(wv, coefs)
        s, sy, sx = rows[0], rows[1], rows[2]
        out = [s, y0 * s + sy, x0 * s + sx]
        if len(rows) > 3:
            out += [
                y0 * (y0 * s + 2 * sy) + rows[3],
                x0 * (x0 * s + 2 * sx) + rows[4],
                y0 * (x0 * s + sx) + x0 * sy + rows[5],
            ]
        return [np.bincount(lab, v, n) for v in out]

    sc, scy, scx = sums(wc, first)
    ok = sc > 0
    sc = np.where(ok, sc, 1.0)
    cy, cx = scy / sc, scx / sc
    if not ok.all():
        cnt, sy, sx = sums(core.astype(np.float64), first)
        cnt = np.maximum(cnt, 1)
        cy, cx = np.where(ok, cy, sy / cnt), np.where(ok, cx, sx / cnt)
    wc = np.maximum(wc, 0, out=wc)
    ss, sy, sx, syy, sxx, sxy = sums(wc, second)
    ss = np.maximum(ss, 1e-12)
    my, mx = sy / ss, sx / ss
    cyy = syy / ss - my**2
    cxx = sxx / ss - mx**2
    cxy = sxy / ss - mx * my
    mean, diff = 0.5 * (cxx + cyy), np.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy**2)
    ang = np.degrees(0.5 * np.arctan2(2 * cxy, cxx - cyy))
    return {
        "y": cy,
        "x": cx,
        "major": 4 * np.sqrt(np.clip(mean + diff, 0, None)),
        "minor": 4 * np.sqrt(np.clip(mean - diff, 0, None)),
        "orientation_deg": np.where(ang <= -90, ang + 180, ang),
    }


def _children(
    filt: np.ndarray, idx: np.ndarray, b: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The b x b full-resolution pixels of binned mosaic pixels ``idx`` and the filtered
    image bilinearly interpolated at their centres.

    Returns ``dy, dx`` (b * b,) offsets of the children within their binned pixel and
    ``value`` (b * b, len(idx)), float32. The interpolation reads the 8 neighbours of each
    binned pixel (``idx`` lie inside the mosaic, away from its border); each neighbour is
    gathered once and shared by the children next to it.
    """
    fv = filt.ravel()
    width = filt.shape[1]
    d = np.arange(b)
    off = (d + 0.5) / b - 0.5  # child centre in binned px, relative to its parent's
    a = np.abs(off).astype(np.float32)
    step = np.sign(off).astype(int)
    f0 = np.take(fv, idx)
    near: dict[int, np.ndarray] = {}

    def at(o: int) -> np.ndarray:
        if o not in near:
            near[o] = np.take(fv, idx + o)
        return near[o]

    vals = np.empty((b * b, len(idx)), np.float32)
    for iy in range(b):
        for ix in range(b):
            ay, ax, sy, sx = a[iy], a[ix], step[iy] * width, step[ix]
            v = (1 - ay) * (1 - ax) * f0
            if ay:
                v = v + ay * (1 - ax) * at(sy)
            if ax:
                v = v + (1 - ay) * ax * at(sx)
            if ay and ax:
                v = v + ay * ax * at(sy + sx)
            vals[iy * b + ix] = v
    return np.repeat(d, b), np.tile(d, b), vals


def _measure_mosaic(
    canvas: np.ndarray,
    owner: np.ndarray,
    origin: np.ndarray,
    crops: np.ndarray,
    raw: np.ndarray,
    hot: _HotPixels,
    model: BlockModel,
    *,
    params: DetectParams,
    sigma: float,
    area_px: tuple[float, float],
) -> dict[str, np.ndarray]:
    """Filter, threshold, label and measure one (binned) mosaic; image coordinates out.

    The mosaic holds the residual block-summed ``BIN`` x ``BIN``; ``sigma`` is the matched
    filter's sigma in binned pixels and ``crops`` are in binned pixels. Thresholds and
    labels are found on the binned image; each region's pixels are then mapped back to
    their ``BIN`` x ``BIN`` full-resolution children, whose filtered value is bilinearly
    interpolated from the binned filtered image.

    The centre is the mean of the *unclipped* full-resolution residual (``raw`` minus
    the background, hot pixels corrected) over the region's core, the children above
    ``CENTROID_FRACTION`` of its filtered peak: on synthetic rods at per-pixel SNR 2-4
    this gave 0.04-0.08 µm RMSE, 10-35 % lower than the whole hysteresis region, clipped
    (>= 0) weights, the filtered or a lightly (sigma 1 px) filtered image,
    Gaussian-windowed centroids or the filtered peak.
    """
    b = settings.BIN
    filt = matched_filter(canvas, sigma)
    fs = model.filtered_sigma
    low = min(params.low_threshold_sigma, params.threshold_sigma) * fs
    idx, lab, peak = _regions(
        filt,
        owner,
        high=params.threshold_sigma * fs,
        low=low,
        min_area=area_px[0] / b**2,
        max_area=area_px[1] / b**2,
        split_size=2 * int(round(sigma)) + 1,
    )
    n = len(peak)
    crop_of_px = np.take(owner, idx)
    my, mx = np.divmod(idx, canvas.shape[1])
    # mosaic -> image: one shift per crop, gathered per pixel from 1-D arrays
    hy = my + (crops[:, 1] - origin[:, 0])[crop_of_px]
    hx = mx + (crops[:, 3] - origin[:, 1])[crop_of_px]
    if b == 1:
        val = np.take(filt, idx)[None]
        dys = dxs = np.zeros(1, int)
    else:
        dys, dxs, val = _children(filt, idx, b)
    core = val > settings.CENTROID_FRACTION * peak[lab]
    w = hot.children(crops[:, 0][crop_of_px], hy, hx, dys, dxs)
    mom = _moments(b * hy, b * hx, dys, dxs, lab, w, core, n)
    crop_of = np.zeros(n, int)
    crop_of[lab] = crop_of_px
    return {
        "frame": crops[crop_of, 0],
        "crop": crop_of,
        "x_px": mom["x"],
        "y_px": mom["y"],
        "intensity": np.bincount(lab, np.take(canvas, idx).astype(np.float64), n),
        "area_px": b * b * np.bincount(lab, minlength=n),
        "major_px": mom["major"],
        "minor_px": mom["minor"],
        "orientation_deg": mom["orientation_deg"],
        "snr": peak / fs,
    }
