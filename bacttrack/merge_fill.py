"""Two cells in one blob: the hidden cell's body put back into its track after linking.

Two touching bodies are detected as one blob (:mod:`bacttrack.detect.merged` finds such
blobs and where their two bodies lie). Identity is decided on the blobs as detected: the
blob carries one cell's track, and the other cell's track ends beside it and is joined
across the merge by gap closing and merge bridging (:mod:`bacttrack.gaps`), which weigh
motion and appearance. Splitting the blobs before linking would hand the frame-to-frame
linker two bodies 1 µm apart and lose that: on the validation suite it doubled the
identity changes while raising body recall.

So the bodies go back after linking:

1. **A bridged gap.** A track B with no row at the blob's frame, but rows before and
   after, whose straight line between them passes within ``reach_um`` of the blob,
   is the hidden cell: B gets the body nearer its prediction, the blob's own track the
   other, in the frames where walking the gap from its start and from its end give B
   the same body. Where two such tracks pass through a blob (the linker made the blob a track of
   its own while both cells' tracks were bridged across it), each takes one body and the
   blob's row is dropped.
2. **A cell never seen alone** (two cells swimming side by side all the time they are in
   view): a run of at least ``min_frames`` split blobs on one track (at most
   ``max_gap_frames`` apart) that no track was bridged across, and beside which no track
   ends just before or starts just after it, becomes a new track; the two bodies are
   handed on frame to frame so that each cell's last body, moved on with the blob, is
   nearer its own. (Where a track does end or start beside the run, the merge bridging
   has had its say; handing it the bodies put the wrong cell on it in about half the
   runs of a crowded field.) Blobs whose bodies lie end to end are
   left whole here: a cell twice as long as the others (dividing, or filamentous) reads
   the same.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["fill_merged_bodies"]


def _gaps(tracks: pd.DataFrame) -> pd.DataFrame:
    """One row per gap inside a track: ``track_id, f0, f1, x0, y0, x1, y1``."""
    tid = tracks["track_id"].to_numpy()
    fr = tracks["frame"].to_numpy()
    x, y = tracks["x_um"].to_numpy(float), tracks["y_um"].to_numpy(float)
    i = np.flatnonzero((tid[1:] == tid[:-1]) & (fr[1:] - fr[:-1] > 1))
    return pd.DataFrame(
        {
            "track_id": tid[i],
            "f0": fr[i],
            "f1": fr[i + 1],
            "x0": x[i],
            "y0": y[i],
            "x1": x[i + 1],
            "y1": y[i + 1],
        }
    )


def _bridged(
    halves: pd.DataFrame, owner: np.ndarray, gaps: pd.DataFrame, reach_um: float
) -> list[tuple[int, int]]:
    """(half index, gap index) for blobs a gap of another track passes within
    ``reach_um`` of (its straight line); each gap-frame at most once and each blob at
    most twice (both cells' tracks bridged across a blob that is a track of its own),
    nearest first."""
    cand = []
    hf = halves["frame"].to_numpy()
    hx, hy = halves["x_um"].to_numpy(float), halves["y_um"].to_numpy(float)
    order = np.argsort(hf, kind="stable")
    sorted_f = hf[order]
    for gi, g in enumerate(gaps.itertuples(index=False)):
        lo, hi = np.searchsorted(sorted_f, [g.f0 + 1, g.f1])
        if lo == hi:
            continue
        k = order[lo:hi]
        k = k[owner[k] != g.track_id]
        if not len(k):
            continue
        s = (hf[k] - g.f0) / (g.f1 - g.f0)
        px, py = g.x0 + s * (g.x1 - g.x0), g.y0 + s * (g.y1 - g.y0)
        d = np.hypot(px - hx[k], py - hy[k])
        for j in np.flatnonzero(d <= reach_um).tolist():
            cand.append((float(d[j]), int(k[j]), gi))
    cand.sort()
    n_h: dict[int, int] = {}
    used_gf = set()
    out = []
    for _, h, gi in cand:
        if n_h.get(h, 0) >= 2 or (gi, int(hf[h])) in used_gf:
            continue
        n_h[h] = n_h.get(h, 0) + 1
        used_gf.add((gi, int(hf[h])))
        out.append((h, gi))
    return out


def fill_merged_bodies(
    tracks: pd.DataFrame,
    halves: pd.DataFrame,
    *,
    reach_um: float = 1.5,
    min_frames: int = 10,
    margin_um: float = 0.3,
    max_gap_frames: int = 20,
) -> pd.DataFrame:
    """Put the bodies of split blobs back into the tracks of their two cells.

    Parameters
    ----------
    tracks : DataFrame
        Linked body tracks (:func:`bacttrack.link.link_channel`), sorted by track, frame.
    halves : DataFrame
        :func:`bacttrack.detect.merged.merged_body_halves` of the detections the tracks
        were linked from (matched to the tracks' rows by frame and position).
    reach_um : float
        Largest distance from the blob of a bridged track's straight line across its gap.
    min_frames : int
        Shortest run of split blobs made into a track of its own (step 2 above).
    max_gap_frames : int
        Split blobs of one track this many frames apart or fewer (frames where the blob
        was left whole) belong to one run of step 2.
    margin_um : float
        A bridged track takes a body only where it is this much nearer its prediction
        than the other body; otherwise the blob stays whole in that frame.

    Returns
    -------
    DataFrame
        ``tracks`` with the blob rows moved to one body and rows added for the other
        (half the blob's intensity and area each, the body's shape); ``track_id``
        renumbered 0..n-1 by first frame; sorted by track, frame.
    """
    if not len(halves) or not len(tracks):
        return tracks
    key = pd.MultiIndex.from_arrays(
        [tracks["frame"].to_numpy(), tracks["x_um"].to_numpy(), tracks["y_um"].to_numpy()]
    )
    pos = pd.Series(np.arange(len(tracks)), index=key)
    pos = pos[~pos.index.duplicated()]
    hkey = pd.MultiIndex.from_arrays(
        [halves["frame"].to_numpy(), halves["x_um"].to_numpy(), halves["y_um"].to_numpy()]
    )
    trow = pos.reindex(hkey).to_numpy()
    halves = halves[~np.isnan(trow)].reset_index(drop=True)
    trow = trow[~np.isnan(trow)].astype(np.intp)
    if not len(halves):
        return tracks
    owner = tracks["track_id"].to_numpy()[trow]
    out = tracks.copy()
    new_rows: list[pd.DataFrame] = []
    ex, ey = halves["dx_um"].to_numpy(float), halves["dy_um"].to_numpy(float)
    bx, by = halves["x_um"].to_numpy(float), halves["y_um"].to_numpy(float)
    used = np.zeros(len(halves), bool)
    # 1. the hidden cell's track was bridged across the blob: B takes the body nearer
    # its prediction, where the two bodies differ clearly in that distance. The gap is
    # walked from both ends (B's body there, moved on at the gap's mean velocity) and a
    # blob is filled only where the two walks give B the same body: a pair turning
    # about itself inside the blob reads wrong from one end.
    # Where both cells' tracks were bridged across it (the linker made the blob a track
    # of its own), each takes one body and the blob's row goes.
    hf = halves["frame"].to_numpy()
    gaps = _gaps(tracks)
    by_gap: dict[int, list[int]] = {}
    for h, gi in _bridged(halves, owner, gaps, reach_um):
        by_gap.setdefault(gi, []).append(h)
        used[h] = True
    votes: dict[int, list[tuple[float, float, int]]] = {}  # h: (confidence, sign, track)
    for gi, items in by_gap.items():
        g = gaps.iloc[gi]
        vx, vy = (g.x1 - g.x0) / (g.f1 - g.f0), (g.y1 - g.y0) / (g.f1 - g.f0)
        items.sort(key=lambda h: hf[h])
        fwd = _walk(items, (g.f0, g.x0, g.y0), (vx, vy), hf, bx, by, ex, ey, margin_um)
        bwd = _walk(items[::-1], (g.f1, g.x1, g.y1), (vx, vy), hf, bx, by, ex, ey, margin_um)
        for h in items:
            # kept where the walks from both ends of the gap agree
            if h in fwd and h in bwd and fwd[h][1] == bwd[h][1]:
                conf = min(fwd[h][0], bwd[h][0])
                votes.setdefault(h, []).append((conf, fwd[h][1], int(g.track_id)))
    assign_h, assign_b, assign_sign, drop_h = [], [], [], []
    for h, v in votes.items():
        v.sort(reverse=True)
        assign_h.append(h)
        assign_b.append(v[0][2])
        assign_sign.append(v[0][1])
        if len(v) == 2:  # the second track takes the other body; the blob's row goes
            assign_h.append(h)
            assign_b.append(v[1][2])
            assign_sign.append(-v[0][1])
            drop_h.append(h)
    if assign_h:
        h = np.asarray(assign_h)
        new_rows.append(_move(out, halves, trow, h, np.asarray(assign_sign), np.asarray(assign_b)))
    # 2. runs of split blobs on one track that no track was bridged across, and beside
    # which no track ends just before or starts just after (the merge bridging's case):
    # a cell never seen alone, given a track of its own
    next_id = int(tracks["track_id"].max()) + 1
    free = ~used & ~halves["end_to_end"].to_numpy(bool)
    ends = _track_ends(tracks)
    for a in np.unique(owner[free]).tolist():
        k = np.flatnonzero(free & (owner == a))
        k = k[np.argsort(hf[k], kind="stable")]
        # a few frames left whole (or lost) inside a long merge do not end it
        breaks = np.flatnonzero(np.diff(hf[k]) > 1 + max_gap_frames) + 1
        for run in np.split(k, breaks):
            if len(run) < min_frames:
                continue
            if _beside(ends, a, run, hf, bx, by, reach_um, max_gap_frames):
                continue
            signs = -_hand_on(run, _own_ref(tracks, a, run, hf), bx, by, ex, ey)
            new_rows.append(_move(out, halves, trow, run, signs, np.full(len(run), next_id)))
            next_id += 1
    if not new_rows:
        return tracks
    if drop_h:
        out = out.drop(index=out.index[trow[np.asarray(drop_h)]])
    res = pd.concat([out, *new_rows], ignore_index=True)
    first = res.groupby("track_id")["frame"].min().reset_index()
    first = first.sort_values(["frame", "track_id"], kind="stable")
    new_id = pd.Series(np.arange(len(first)), index=first["track_id"].to_numpy())
    res["track_id"] = new_id.loc[res["track_id"].to_numpy()].to_numpy().astype(np.int64)
    return res.sort_values(["track_id", "frame"], kind="stable").reset_index(drop=True)


def _walk(items, start, v, hf, bx, by, ex, ey, margin_um: float) -> dict:
    """Along blobs ``items`` (in walking order) from B's body ``start`` = (frame, x, y):
    {blob: (confidence, sign of B's body)} where one body is clearly nearer B's
    prediction (its last body moved on at the gap's mean velocity ``v``)."""
    out = {}
    last = start
    for h in items:
        dt = hf[h] - last[0]
        px, py = last[1] + v[0] * dt, last[2] + v[1] * dt
        plus = np.hypot(bx[h] + ex[h] - px, by[h] + ey[h] - py)
        minus = np.hypot(bx[h] - ex[h] - px, by[h] - ey[h] - py)
        if abs(plus - minus) < margin_um:
            continue  # too close to call
        sign = 1.0 if plus < minus else -1.0
        out[h] = (abs(plus - minus), sign)
        last = (hf[h], bx[h] + sign * ex[h], by[h] + sign * ey[h])
    return out


def _track_ends(tracks: pd.DataFrame) -> pd.DataFrame:
    """First and last frame and position of every track."""
    g = tracks.groupby("track_id", sort=True)
    first, last = g.head(1).set_index("track_id"), g.tail(1).set_index("track_id")
    return pd.DataFrame(
        {
            "f_first": first["frame"],
            "x_first": first["x_um"],
            "y_first": first["y_um"],
            "f_last": last["frame"],
            "x_last": last["x_um"],
            "y_last": last["y_um"],
        }
    )


def _beside(ends, a, run, hf, bx, by, reach_um: float, max_gap: int) -> bool:
    """Whether another track ends at most ``max_gap`` frames before the run within
    ``reach_um`` of its first blob, or starts as soon after its last one."""
    h0, h1 = run[0], run[-1]
    e = ends[ends.index != a]
    before = e[(e["f_last"] < hf[h0]) & (e["f_last"] >= hf[h0] - max_gap)]
    if (np.hypot(before["x_last"] - bx[h0], before["y_last"] - by[h0]) <= reach_um).any():
        return True
    after = e[(e["f_first"] > hf[h1]) & (e["f_first"] <= hf[h1] + max_gap)]
    return bool((np.hypot(after["x_first"] - bx[h1], after["y_first"] - by[h1]) <= reach_um).any())


def _own_ref(tracks: pd.DataFrame, a: int, run: np.ndarray, hf: np.ndarray):
    """Track ``a``'s position just before the run (else just after it), or None."""
    rows = tracks[tracks["track_id"].to_numpy() == a]
    f = rows["frame"].to_numpy()
    before, after = f < hf[run[0]], f > hf[run[-1]]
    if not (before.any() or after.any()):
        return None
    r = rows[before].iloc[-1] if before.any() else rows[after].iloc[0]
    return np.array([r["x_um"], r["y_um"]], float)


def _hand_on(
    run: np.ndarray,
    ref: np.ndarray | None,
    bx: np.ndarray,
    by: np.ndarray,
    ex: np.ndarray,
    ey: np.ndarray,
) -> np.ndarray:
    """Sign (+1: centre + c) of one cell's body in each blob of ``run``, in its order.

    The cell starts on the body nearer ``ref`` (its position next to the run; None:
    centre + c); then each blob gives it the body that keeps both cells nearer their
    bodies of the blob before, moved on with the blob."""
    signs = np.ones(len(run))
    prev_a = prev_b = prev_c = None
    for n, h in enumerate(run.tolist()):
        p_plus = np.array([bx[h] + ex[h], by[h] + ey[h]])
        p_minus = np.array([bx[h] - ex[h], by[h] - ey[h]])
        if prev_a is None:
            if ref is not None:
                near_plus = np.hypot(*(p_plus - ref)) <= np.hypot(*(p_minus - ref))
                signs[n] = 1.0 if near_plus else -1.0
        else:
            shift = np.array([bx[h], by[h]]) - prev_c
            qa, qb = prev_a + shift, prev_b + shift
            keep = np.hypot(*(p_plus - qa)) + np.hypot(*(p_minus - qb))
            swap = np.hypot(*(p_minus - qa)) + np.hypot(*(p_plus - qb))
            signs[n] = 1.0 if keep <= swap else -1.0
        prev_a, prev_b = (p_plus, p_minus) if signs[n] > 0 else (p_minus, p_plus)
        prev_c = np.array([bx[h], by[h]])
    return signs


def _move(
    out: pd.DataFrame,
    halves: pd.DataFrame,
    trow: np.ndarray,
    h: np.ndarray,
    sign_b: np.ndarray,
    b_ids: np.ndarray,
) -> pd.DataFrame:
    """Move the blob rows ``trow[h]`` of ``out`` (in place) onto the body at
    ``centre - sign_b * c`` and return new rows for tracks ``b_ids`` at ``+ sign_b * c``."""
    r = trow[h]
    hh = halves.iloc[h]
    cx, cy = hh["dx_um"].to_numpy(float), hh["dy_um"].to_numpy(float)
    x0, y0 = hh["x_um"].to_numpy(float), hh["y_um"].to_numpy(float)
    blob = out.iloc[r].copy()
    # pixels per µm of these rows (the tracks carry both)
    with np.errstate(divide="ignore", invalid="ignore"):
        kx = blob["x_px"].to_numpy(float) / blob["x_um"].to_numpy(float)
        ky = blob["y_px"].to_numpy(float) / blob["y_um"].to_numpy(float)
    k = np.where(np.isfinite(kx), kx, ky)
    cols = out.columns
    ix = {c: cols.get_loc(c) for c in cols}
    new = blob.copy()
    for rows_df, s in ((None, -sign_b), (new, sign_b)):
        xs, ys = x0 + s * cx, y0 + s * cy
        vals = {
            "x_um": xs,
            "y_um": ys,
            "x_px": xs * k,
            "y_px": ys * k,
            "intensity": blob["intensity"].to_numpy(float) / 2.0,
            "area_px": blob["area_px"].to_numpy() // 2,
        }
        for c in ("major_um", "minor_um", "orientation_deg"):
            if c in ix:
                vals[c] = hh[c].to_numpy(float)
        for c, v in vals.items():
            if c not in ix:
                continue
            if rows_df is None:
                out.iloc[r, ix[c]] = v.astype(out[c].dtype, copy=False)
            else:
                rows_df[c] = v.astype(out[c].dtype, copy=False)
    new["track_id"] = b_ids.astype(np.int64)
    return new
