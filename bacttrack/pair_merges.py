"""Merged blobs and crowded pairs: the pairing's filters (see :mod:`bacttrack.pair`).

Two bundles that touch are one green blob of about twice the intensity; two bodies that
touch are one red blob of about twice the area. Here they are found (against a track's or
a cell's running median, or the recording's median body) and, for bundles, split into the
halves of their ellipse before the assignment (:func:`split_merged_bundles`), or left
unpaired afterwards (:func:`merged_bundle`, :func:`merged_for_cell`, :func:`merged_body`,
:func:`ambiguous`).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from ._halves import half_offsets

__all__ = [
    "ambiguous",
    "merged_body",
    "merged_bundle",
    "merged_for_cell",
    "parent_ids",
    "split_merged_bundles",
]


MERGE_WINDOW_FRAMES = 21


def _running_median(df: pd.DataFrame, by: str, col: str, window: int) -> pd.Series:
    """Centred running median of ``col`` within each ``by`` group (rows sorted by group and
    frame), aligned with ``df``'s index."""
    return (
        df.groupby(by)[col]
        .rolling(window, center=True, min_periods=1)
        .median()
        .reset_index(level=0, drop=True)
        .reindex(df.index)
    )


def merged_bundle(
    green_id: np.ndarray, frame: np.ndarray, green_tracks: pd.DataFrame, *, ratio: float
) -> np.ndarray:
    """Rows whose bundle detection is far brighter than its track's running median.

    Two bundles that touch are detected as one blob of about twice the integrated
    intensity, centred between them: its centre belongs to neither cell, so such frames
    stay unpaired instead of giving both cells a wrong pointing vector.
    """
    g = green_tracks[["track_id", "frame", "intensity"]].dropna()
    out = np.zeros(len(green_id), dtype=bool)
    if not len(g):
        return out
    # a rolling median follows slow focus changes; merges are brief events
    g = g.sort_values(["track_id", "frame"])
    ref = _running_median(g, "track_id", "intensity", MERGE_WINDOW_FRAMES)
    key = pd.MultiIndex.from_frame(g[["track_id", "frame"]].astype(np.int64))
    level = pd.Series((g["intensity"] / ref).to_numpy(), index=key)
    level = level[~level.index.duplicated()]
    has = green_id >= 0
    if has.any():
        q = pd.MultiIndex.from_arrays([green_id[has], frame[has]])
        out[has] = level.reindex(q).to_numpy() > ratio
    return out


#: Two bodies this close (µm, centre to centre) touch: their bundles may be one blob.
TOUCH_UM = 1.6
#: ... the blob nearest their midpoint is looked for this far (µm) from it.
TOUCH_BUNDLE_UM = 4.5


def _side_by_side(
    g: pd.DataFrame, bodies: pd.DataFrame | None, ratio: float, *, exclude: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows of ``g`` (sorted by track, frame) that are the merged bundle of two touching
    bodies, and their half offsets ``(body_lo - body_hi) / 2`` (lower track id first)."""
    none = np.zeros(0, np.intp), np.zeros(0), np.zeros(0)
    if bodies is None or len(bodies) < 2 or not len(g):
        return none
    inten = g["intensity"].to_numpy(float)
    bright = inten > ratio * float(np.nanmedian(inten))
    bright[exclude] = False
    if not bright.any():
        return none
    gf = g["frame"].to_numpy()
    gxy = g[["x_um", "y_um"]].to_numpy(float)
    b = bodies.sort_values(["frame", "track_id"], kind="stable")
    bf = b["frame"].to_numpy()
    bxy = b[["x_um", "y_um"]].to_numpy(float)
    bid = b["track_id"].to_numpy()
    pts = np.column_stack([bxy, bf * (10.0 * TOUCH_BUNDLE_UM)])
    pairs = cKDTree(pts).query_pairs(TOUCH_UM, output_type="ndarray")
    if not len(pairs):
        return none
    i, j = pairs[:, 0], pairs[:, 1]
    swap = bid[i] > bid[j]
    i, j = np.where(swap, j, i), np.where(swap, i, j)
    cand = np.flatnonzero(bright)
    tree = cKDTree(np.column_stack([gxy[cand], gf[cand] * (10.0 * TOUCH_BUNDLE_UM)]))
    mid = 0.5 * (pts[i] + pts[j])
    d, k = tree.query(mid, distance_upper_bound=TOUCH_BUNDLE_UM)
    hit = np.isfinite(d)
    if not hit.any():
        return none
    rows = cand[k[hit]]
    half = 0.5 * (bxy[i[hit]] - bxy[j[hit]])
    # a blob nearest to two pairs is split for the nearer one
    order = np.argsort(d[hit], kind="stable")
    rows, half = rows[order], half[order]
    _, first = np.unique(rows, return_index=True)
    return rows[first], half[first, 0], half[first, 1]


#: Window (frames) of the running median a bundle's intensity is compared with before it
#: is split as two merged bundles: ~1 s, longer than the merges (a wrapped cell's bundle
#: lying on a passing neighbour's stays merged for 20-40 frames), short of bleaching.
SPLIT_WINDOW_FRAMES = 101
#: A half follows the same side of its track's merge over gaps of up to this many frames.
SPLIT_SIDE_GAP_FRAMES = 3


def split_merged_bundles(
    green: pd.DataFrame,
    *,
    ratio: float,
    bodies: pd.DataFrame | None = None,
    force: pd.MultiIndex | None = None,
) -> tuple[pd.DataFrame, int]:
    """Replace each bundle detection far brighter than its track's usual by its two halves.

    Two bundles that touch or overlap are one blob of about twice the integrated
    intensity, centred between them; neither cell's pointing vector should end there.
    Where a bundle track's ``intensity`` exceeds ``ratio`` x its running median over
    :data:`SPLIT_WINDOW_FRAMES` frames, the row is replaced by the two halves of its
    second-moment ellipse (:func:`bacttrack._halves.half_offsets`: centres ``0.83 x
    major / 4`` either side along the major axis, half the intensity), and each body
    then chooses between the halves as between any bundles. Each half gets a track id
    of its own (``first_id + 2 x parent_id + side``), the side kept from frame to frame
    by nearness, so that the track term and the co-occurrence count treat each half of
    a merge as one bundle.

    Parameters
    ----------
    green : DataFrame
        Cleaned bundle tracks: ``track_id, frame, x_um, y_um, intensity, major_um,
        orientation_deg`` (without the last three nothing is split).
    ratio : float
        Intensity ratio above which a detection counts as two bundles; 0 disables.
    bodies : DataFrame, optional
        Body tracks (``track_id, frame, x_um, y_um``). Two cells that swim side by side
        the whole time have a merged bundle track of their own, never brighter than its
        median: where two bodies lie within :data:`TOUCH_UM` of each other, the
        detection nearest their midpoint (within :data:`TOUCH_BUNDLE_UM`) brighter than
        ``ratio`` x the recording's median bundle is split too, its halves displaced
        like the bodies (``centre +- (body_1 - body_2) / 2``): side by side, the two
        bundles lie as the two bodies do.
    force : MultiIndex, optional
        (``track_id``, ``frame``) of rows to split whatever their brightness (the second
        pass of :func:`bacttrack.pair.pair_tracks`, ``pair.cell_split_ratio``).

    Returns
    -------
    green : DataFrame
        The tracks with every such row replaced by two.
    first_id : int
        The smallest half id (larger than every original id); ``-1`` when nothing was
        split. A half id ``h`` belongs to the track ``(h - first_id) // 2``.
    """
    need = {"intensity", "major_um", "orientation_deg"}
    forced = force is not None and len(force) > 0
    if (ratio <= 0 and not forced) or not len(green) or not need <= set(green.columns):
        return green, -1
    g = green.sort_values(["track_id", "frame"], kind="stable").reset_index(drop=True)
    over = np.zeros(len(g), dtype=bool)
    if ratio > 0:
        ref = _running_median(g, "track_id", "intensity", SPLIT_WINDOW_FRAMES).to_numpy()
        # a track whose median is not positive (background-level objects) has no "twice"
        over = (g["intensity"].to_numpy(float) > ratio * ref) & (ref > 0)
    if forced:
        over |= pd.MultiIndex.from_arrays([g["track_id"], g["frame"]]).isin(force)
    sel = np.flatnonzero(over)
    sel = sel[np.isfinite(g["major_um"].to_numpy(float)[sel])]
    sel = sel[np.isfinite(g["orientation_deg"].to_numpy(float)[sel])]
    p_sel, p_dx, p_dy = (
        _side_by_side(g, bodies, ratio, exclude=sel) if ratio > 0 else (sel[:0], [], [])
    )
    if not len(sel) and not len(p_sel):
        return green, -1
    dx, dy = half_offsets(
        g["major_um"].to_numpy(float)[sel], g["orientation_deg"].to_numpy(float)[sel]
    )
    order = np.argsort(np.r_[sel, p_sel], kind="stable")
    sel = np.r_[sel, p_sel][order]
    dx, dy = np.r_[dx, p_dx][order], np.r_[dy, p_dy][order]
    a = g.iloc[sel]
    x, y = a["x_um"].to_numpy(float), a["y_um"].to_numpy(float)
    tid, fr = a["track_id"].to_numpy(), a["frame"].to_numpy()
    # orientation is defined modulo 180 degrees: keep each side on the half nearest the
    # same side in the track's previous split frame
    for i in range(1, len(a)):
        if tid[i] == tid[i - 1] and fr[i] - fr[i - 1] <= SPLIT_SIDE_GAP_FRAMES:
            px, py = x[i - 1] + dx[i - 1], y[i - 1] + dy[i - 1]
            if np.hypot(x[i] - dx[i] - px, y[i] - dy[i] - py) < np.hypot(
                x[i] + dx[i] - px, y[i] + dy[i] - py
            ):
                dx[i], dy[i] = -dx[i], -dy[i]
    first_id = int(g["track_id"].max()) + 1
    halves = []
    for side, sign in ((0, 1.0), (1, -1.0)):
        h = a.copy()
        h["track_id"] = first_id + 2 * tid + side
        h["x_um"], h["y_um"] = x + sign * dx, y + sign * dy
        h["intensity"] = a["intensity"].to_numpy(float) / 2.0
        h["major_um"] = a["major_um"].to_numpy(float) / 2.0
        halves.append(h)
    keep = np.ones(len(g), dtype=bool)
    keep[sel] = False
    out = pd.concat([g[keep], *halves], ignore_index=True)
    return out.sort_values(["frame", "track_id"], kind="stable").reset_index(drop=True), first_id


CELL_MERGE_WINDOW_FRAMES = 51  # ~0.5 s: longer than most merges, short of focus drifts


def merged_for_cell(
    body_id: np.ndarray, frame: np.ndarray, intensity: np.ndarray, *, ratio: float
) -> np.ndarray:
    """Rows whose paired bundle is far brighter than the cell's own bundles around it.

    :func:`merged_bundle` compares a detection with its bundle track, which misses a merge
    that is a track of its own (a neighbour's bundle and this cell's, one blob from the
    moment they touch). Here the reference is the running median of the intensities of
    the bundles paired with this body over ``CELL_MERGE_WINDOW_FRAMES`` frames
    (``pair.cell_merged_intensity_ratio``; off by default: the merges it finds often last
    longer than the carry bridges, so it trades paired frames for own-bundle accuracy,
    see docs/validation.md).
    """
    out = np.zeros(len(body_id), dtype=bool)
    ok = np.isfinite(intensity)
    if not ok.any():
        return out
    df = pd.DataFrame(
        {"b": body_id[ok], "f": frame[ok], "i": intensity[ok]}, index=np.flatnonzero(ok)
    )
    df = df.sort_values(["b", "f"])
    ref = _running_median(df, "b", "i", CELL_MERGE_WINDOW_FRAMES)
    out[df.index.to_numpy()] = (df["i"] / ref).to_numpy() > ratio
    return out


def merged_body(red: pd.DataFrame, *, ratio: float) -> np.ndarray:
    """Body detections far larger than the recording's median body.

    Two cells that touch or overlap in projection are one red blob: its centre is
    neither cell's, so its P (and the bundle it takes) would be wrong. True where the
    area exceeds ``ratio`` x the median over all bodies (the area, not the intensity:
    brightness varies from cell to cell and across the field far more than size).
    """
    out = np.zeros(len(red), dtype=bool)
    for col in ("area_px",):
        if col in red.columns:
            v = red[col].to_numpy(float)
            med = np.nanmedian(v) if np.isfinite(v).any() else np.nan
            if np.isfinite(med) and med > 0:
                out |= v > ratio * med
    return out


def ambiguous(
    rows: pd.DataFrame, gx: np.ndarray, gy: np.ndarray, dist: np.ndarray, *, ratio: float
) -> np.ndarray:
    """Rows whose bundle lies nearly as close to another cell body as to their own.

    True where another body in the same frame is within ``ratio * d_own`` of the bundle
    (the legacy distance test of ``PairParams.ambiguity_ratio``).
    """
    out = np.zeros(len(rows), dtype=bool)
    ok = np.isfinite(gx)
    if not ok.any():
        return out
    frame = rows["frame"].to_numpy()
    bx, by = rows["x_um"].to_numpy(float), rows["y_um"].to_numpy(float)
    order = np.argsort(frame, kind="stable")
    bounds = np.flatnonzero(np.diff(frame[order])) + 1
    for idx in np.split(order, bounds):
        if len(idx) < 2:
            continue
        sel = idx[ok[idx]]
        if not len(sel):
            continue
        tree = cKDTree(np.column_stack([bx[idx], by[idx]]))
        d2, j2 = tree.query(np.column_stack([gx[sel], gy[sel]]), k=2)
        other = np.where(idx[j2[:, 0]] == sel, d2[:, 1], d2[:, 0])
        out[sel] = other < ratio * dist[sel]
    return out


def parent_ids(out: pd.DataFrame, first_half_id: int) -> pd.DataFrame:
    """``flag_split`` where a half of a split blob was paired; half ids back to the
    bundle track they came from (the ``track_id`` of the green tracks table)."""
    gid = out["green_track_id"]
    if first_half_id < 0:
        return out.assign(flag_split=np.zeros(len(out), dtype=bool))
    half = (gid >= first_half_id).fillna(False).to_numpy(bool)
    parent = gid.copy()
    parent[half] = (gid[half] - first_half_id) // 2
    return out.assign(green_track_id=parent, flag_split=half)
