"""Gap closing and merge bridging of linked tracks (the steps after trackpy's linking).

``close_gaps_lap``: a linear assignment between track ends and later track starts (see
:mod:`bacttrack.link`). ``bridge_merges``: a cell that touches another one is seen with it
as one blob, so its own track ends there and a new one starts where the two part; the end
and the start are joined across the blob (see its docstring). The line fits and appearance
summaries here are shared with the crossing resolution in :mod:`bacttrack.link`.
"""

from __future__ import annotations

import heapq

import numpy as np
import pandas as pd

from .params import LinkParams

__all__ = ["bridge_merges", "close_gaps_lap", "close_long_gaps"]

# motion residual scale of the encounter test (µm): localisation and swimming jitter
ENCOUNTER_SIGMA_UM = 0.2


LOOK_COLUMNS = ("intensity", "area_px", "orientation_deg")


def _fit_line(frames: np.ndarray, xy: np.ndarray, t_ref: float, fps: float) -> np.ndarray | None:
    """Least-squares line of positions (n, 2) against time; position and velocity at t_ref."""
    if len(frames) < 3:
        return None
    t = (np.asarray(frames, float) - t_ref) / fps
    A = np.column_stack([np.ones_like(t), t])
    coef, *_ = np.linalg.lstsq(A, xy, rcond=None)
    return coef  # [[x0, y0], [vx, vy]]


def _summary(values: dict[str, np.ndarray]) -> dict[str, float]:
    """Appearance from :data:`LOOK_COLUMNS` arrays: median intensity and area, mean axis."""
    out: dict[str, float] = {}
    if not values or not len(next(iter(values.values()))):
        return out
    for col in ("intensity", "area_px"):
        if col in values:
            out[col] = float(np.nanmedian(values[col]))
    if "orientation_deg" in values:
        z = np.nanmean(np.exp(2j * np.radians(values["orientation_deg"])))
        out["orient"] = float(np.degrees(np.angle(z)) / 2.0)
    return out


def _line(rows: pd.DataFrame, t_ref: float, fps: float) -> np.ndarray | None:
    """Least-squares line of ``_x, _y`` against time; position and velocity at t_ref."""
    return _fit_line(rows["frame"].to_numpy(), rows[["_x", "_y"]].to_numpy(float), t_ref, fps)


def _look(rows: pd.DataFrame) -> dict[str, float]:
    """Appearance of a stretch of track (:func:`_summary`)."""
    return _summary({c: rows[c].to_numpy(float) for c in LOOK_COLUMNS if c in rows})


def _unlike(a: dict[str, float], b: dict[str, float]) -> float:
    """Squared appearance change: factor 2 in intensity or area, or 30° of axis, cost 1."""
    cost = 0.0
    for col in ("intensity", "area_px"):
        if col in a and col in b and a[col] > 0 and b[col] > 0:
            cost += (np.log(a[col] / b[col]) / np.log(2.0)) ** 2
    if "orient" in a and "orient" in b and np.isfinite(a["orient"]) and np.isfinite(b["orient"]):
        dth = abs(((a["orient"] - b["orient"]) + 90.0) % 180.0 - 90.0)
        cost += (dth / 30.0) ** 2
    return cost


def _seg(df: pd.DataFrame, idx: np.ndarray, fr: np.ndarray, a: int, b: int) -> pd.DataFrame:
    """Rows ``idx`` (frames ``fr``) in frames a..b, less any ``_blob`` rows where three
    others remain (a line through a blob of two cells points neither cell's way)."""
    rows = df.iloc[idx[(fr >= a) & (fr <= b)]]
    if "_blob" in rows:
        clean = rows[~rows["_blob"].to_numpy(bool)]
        if len(clean) >= 3:
            return clean
    return rows


def _mismatch(p: np.ndarray, q: np.ndarray, span_s: float) -> float:
    """Squared mismatch of two fitted lines at their common reference time.

    Position difference plus the velocity difference times ``span_s`` (the time over
    which the lines were extrapolated), in units of :data:`ENCOUNTER_SIGMA_UM`.
    """
    dp = np.hypot(*(p[0] - q[0]))
    dv = np.hypot(*(p[1] - q[1])) * span_s
    return float((dp**2 + dv**2) / ENCOUNTER_SIGMA_UM**2)


# --------------------------------------------------------------------------- gap closing


def _end_states(df: pd.DataFrame, k: int, fps: float, *, tail: bool) -> pd.DataFrame:
    """Per particle: end (or start) frame, fitted position and velocity, appearance.

    Rows flagged ``_blob`` (two cells seen as one) are left out of the fit where the
    particle has at least two others: a blob's centre lies between the cells, so a line
    through it points neither cell's way.
    """
    g = df.groupby("particle", sort=True)
    ref = g["frame"].max() if tail else g["frame"].min()
    if "_blob" in df:
        clean = df[~df["_blob"].to_numpy(bool)]
        n_clean = clean.groupby("particle").size().reindex(ref.index, fill_value=0)
        use = df[~df["_blob"].to_numpy(bool) | (df["particle"].map(n_clean) < 2).to_numpy()]
        g = use.groupby("particle", sort=True)
    part = g.tail(k) if tail else g.head(k)
    t = (part["frame"].to_numpy() - ref.reindex(part["particle"]).to_numpy()) / fps
    s = pd.DataFrame(
        {
            "particle": part["particle"].to_numpy(),
            "t": t,
            "tt": t * t,
            "x": part["_x"].to_numpy(float),
            "y": part["_y"].to_numpy(float),
            "tx": t * part["_x"].to_numpy(float),
            "ty": t * part["_y"].to_numpy(float),
        }
    )
    m = s.groupby("particle").agg(
        n=("t", "size"),
        t=("t", "mean"),
        tt=("tt", "mean"),
        x=("x", "mean"),
        y=("y", "mean"),
        tx=("tx", "mean"),
        ty=("ty", "mean"),
    )
    var = m["tt"] - m["t"] ** 2
    ok = (m["n"] >= 2) & (var > 0)
    safe = var.where(ok, 1.0)
    vx = ((m["tx"] - m["t"] * m["x"]) / safe).where(ok, 0.0)
    vy = ((m["ty"] - m["t"] * m["y"]) / safe).where(ok, 0.0)
    out = pd.DataFrame(
        {
            "frame": ref.reindex(m.index).to_numpy(),
            "x": (m["x"] - vx * m["t"]).to_numpy(),  # fitted position at the end frame
            "y": (m["y"] - vy * m["t"]).to_numpy(),
            "vx": vx.to_numpy(),
            "vy": vy.to_numpy(),
            "n": m["n"].to_numpy(),
        },
        index=m.index,
    )
    for col in ("intensity", "area_px"):
        if col in part:
            out[col] = part.groupby("particle")[col].median().reindex(m.index).to_numpy()
    if "orientation_deg" in part:
        dbl = np.exp(2j * np.radians(part["orientation_deg"].to_numpy(float)))
        mean = pd.Series(dbl, index=part["particle"].to_numpy()).groupby(level=0).mean()
        out["orient"] = np.degrees(np.angle(mean.reindex(m.index).to_numpy())) / 2.0
    return out


def _appearance_cost(a: pd.DataFrame, b: pd.DataFrame) -> np.ndarray:
    """Unlikeness of two track ends: log intensity and area ratios, orientation change.

    Scales: a factor 2 in intensity or area costs 0.25 each (focus changes dim a cell by
    that much within a few frames, and two touching cells are one blob of twice the
    size); a 90° orientation change costs 0.5.
    """
    cost = np.zeros(len(a))
    for col in ("intensity", "area_px"):
        if col in a and col in b:
            ra = np.abs(
                np.log(
                    np.clip(a[col].to_numpy(float), 1e-9, None)
                    / np.clip(b[col].to_numpy(float), 1e-9, None)
                )
            )
            cost += np.where(np.isfinite(ra), 0.25 * ra / np.log(2.0), 0.0)
    if "orient" in a and "orient" in b:
        dth = np.abs(((a["orient"].to_numpy() - b["orient"].to_numpy()) + 90.0) % 180.0 - 90.0)
        cost += np.where(np.isfinite(dth), 0.5 * dth / 90.0, 0.0)
    return cost


KEEP_COST = 0.5


def close_gaps_lap(linked: pd.DataFrame, *, params: LinkParams, fps: float) -> pd.DataFrame:
    """Join track ends to later track starts by linear assignment (see module doc).

    Gaps up to ``gap_close_frames`` first; then, on what is left, gaps up to
    ``dim_gap_frames`` between ends and starts dimmer than ``dim_intensity_fraction`` x
    the median detection: a cell swimming out of focus fades and is lost for longer than
    a missed detection. Short gaps go first so that a long join cannot jump over the
    pieces of the same cell in between (two tracks taking turns on one cell).
    """
    out = _close_gaps(linked, params=params, fps=fps, gaps=(1, params.gap_close_frames + 1))
    if params.dim_gap_frames > params.gap_close_frames and "intensity" in out:
        dim = params.dim_intensity_fraction * float(np.nanmedian(out["intensity"]))
        gaps = (params.gap_close_frames + 2, params.dim_gap_frames + 1)
        out = _close_gaps(out, params=params, fps=fps, gaps=gaps, dim_intensity=dim)
    return out


def _close_gaps(
    linked: pd.DataFrame,
    *,
    params: LinkParams,
    fps: float,
    gaps: tuple[int, int],
    dim_intensity: float | None = None,
) -> pd.DataFrame:
    """One assignment over gaps of ``gaps[0]..gaps[1]`` frames (ends and starts dimmer
    than ``dim_intensity`` only, when given)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if linked["particle"].nunique() < 2 or gaps[1] < gaps[0]:
        return linked
    df = linked.sort_values(["particle", "frame"], kind="stable")
    ends = _end_states(df, params.gap_fit_frames, fps, tail=True)
    starts = _end_states(df, params.gap_fit_frames, fps, tail=False)
    if dim_intensity is not None:
        ends = ends[ends["intensity"] < dim_intensity]
        starts = starts[starts["intensity"] < dim_intensity]
    cand = []
    for gap in range(gaps[0], gaps[1] + 1):
        e = ends.reset_index().assign(frame=lambda d, g=gap: d["frame"] + g)
        c = e.merge(starts.reset_index(), on="frame", suffixes=("_a", "_b"))
        c = c[c["particle_a"] != c["particle_b"]]
        if len(c):
            cand.append(c.assign(gap=gap))
    if not cand:
        return linked
    c = pd.concat(cand, ignore_index=True)
    dt = c["gap"].to_numpy() / fps
    fx = c["x_a"] + c["vx_a"] * dt - c["x_b"]
    fy = c["y_a"] + c["vy_a"] * dt - c["y_b"]
    bx = c["x_b"] - c["vx_b"] * dt - c["x_a"]
    by = c["y_b"] - c["vy_b"] * dt - c["y_a"]
    res = 0.5 * (np.hypot(fx, fy) + np.hypot(bx, by)).to_numpy()
    gate = params.gap_base_um + params.gap_speed_um_s * dt
    a_side = c.filter(like="_a").rename(columns=lambda n: n[:-2])
    b_side = c.filter(like="_b").rename(columns=lambda n: n[:-2])
    cost = (res / gate) ** 2 + _appearance_cost(a_side, b_side)
    if "_orig" in df:
        # pieces of one trackpy track that a cut separated: trackpy's link is kept unless
        # the swapped joins are better (cost of the original join at most KEEP_COST)
        orig = df.groupby("particle")["_orig"].first()
        same = orig.reindex(c["particle_a"]).to_numpy() == orig.reindex(c["particle_b"]).to_numpy()
        cost = np.where(same, np.minimum(cost, KEEP_COST), cost)
    ok = cost < 1.0
    if not ok.any():
        return linked
    c, gain = c[ok].reset_index(drop=True), 1.0 - cost[ok]
    ra, ia = np.unique(c["particle_a"].to_numpy(), return_inverse=True)
    rb, ib = np.unique(c["particle_b"].to_numpy(), return_inverse=True)
    graph = coo_matrix((np.ones(len(c)), (ia, len(ra) + ib)), shape=(len(ra) + len(rb),) * 2)
    _, comp = connected_components(graph, directed=False)
    joins = {}
    edge_comp = comp[ia]
    for k in np.unique(edge_comp):
        idx = np.flatnonzero(edge_comp == k)
        ua, ua_inv = np.unique(ia[idx], return_inverse=True)
        ub, ub_inv = np.unique(ib[idx], return_inverse=True)
        mat = np.zeros((len(ua), len(ub)))
        mat[ua_inv, ub_inv] = gain[idx]
        r, q = linear_sum_assignment(mat, maximize=True)
        for i, j in zip(r, q, strict=True):
            if mat[i, j] > 0:
                joins[int(rb[ub[j]])] = int(ra[ua[i]])
    return _apply_joins(linked, joins, starts["frame"])


def _apply_joins(linked: pd.DataFrame, joins: dict[int, int], start_frame: pd.Series):
    """``linked`` with each start particle ``b`` relabelled as the end ``joins[b]`` it was
    joined to, chains ``a <- b <- c`` followed back to their first track
    (``start_frame``: each particle's first frame)."""
    root: dict[int, int] = {}
    for b in sorted(joins, key=lambda p: start_frame.loc[p]):
        a = joins[b]
        root[b] = root.get(a, a)
    part = linked["particle"].to_numpy()
    mapped = pd.Series(part).map(root).fillna(pd.Series(part)).to_numpy(np.int64)
    return linked.assign(particle=mapped)


# --------------------------------------------------------------------------- merges

# share of the blob's frames the carrier track must be seen in
MERGE_COVER_FRACTION = 0.8
# largest appearance change (squared, :func:`_unlike` units) between the two ends of a
# bridge: a factor 4 in intensity or area (focus drift over a long merge), or 60° of axis
MERGE_MAX_UNLIKE = 4.0

# where a cell is inside a blob is known to about a body length, its velocity to about a
# swimming speed (a reversal changes it by two); looks count as in _unlike
MERGE_POS_SIGMA_UM = 2.2
MERGE_VEL_SIGMA_UM_S = 20.0
# the costs are -2 log likelihood: bridge only when one reading is 3x likelier than the
# other (a wrong bridge exchanges two cells, four identity errors; no bridge costs one)
MERGE_MIN_MARGIN = 2.0 * np.log(3.0)
# nor when even the better reading is unlikely (per part four motion terms and looks;
# two parts: about the 75th percentile of chi-square with 8 degrees of freedom): the
# wrong end or start
MERGE_MAX_COST_PER_PART = 5.0
# a cell may reverse inside the blob: its run ends within the merge with chance
# 1 - exp(-duration / MERGE_RUN_TIME_S), the paper's mean run time (0.25-0.62 s per
# mode and condition), and its velocity turns about. A reading may have one of its two
# cells reverse (both at once, a head-on pass read as a bounce, is left out)
MERGE_RUN_TIME_S = 0.4


def _part_cost(
    before: np.ndarray, after: np.ndarray, look_before: dict, look_after: dict
) -> tuple[float, float]:
    """Unlikeness of a track entering a blob and one leaving it being the same cell:
    ``(straight on, reversed)``, the second with the leaving velocity turned about.

    ``before``, ``after``: fitted lines ([[x, y], [vx, vy]]) at the middle of the merge.
    """
    dp = np.hypot(*(before[0] - after[0])) / MERGE_POS_SIGMA_UM
    dv = np.hypot(*(before[1] - after[1])) / MERGE_VEL_SIGMA_UM_S
    rv = np.hypot(*(before[1] + after[1])) / MERGE_VEL_SIGMA_UM_S
    rest = dp**2 + _unlike(look_before, look_after)
    return float(rest + dv**2), float(rest + rv**2)


def _reading_cost(parts: list[tuple[float, float]], p_reverse: float) -> float:
    """-2 log likelihood of a reading of its parts' costs, at most one cell reversed."""
    if p_reverse <= 0:
        return sum(c for c, _ in parts)
    keep, turn = -2.0 * np.log1p(-p_reverse), -2.0 * np.log(p_reverse)
    straight = sum(c for c, _ in parts) + keep * len(parts)
    best = straight
    for c, r in parts:
        best = min(best, straight - c - keep + r + turn)
    return float(best)


def bridge_merges(
    linked: pd.DataFrame,
    *,
    max_frames: int,
    radius_um: float,
    fit_frames: int = 6,
    fps: float = 100.0,
) -> pd.DataFrame:
    """Join a track that ends in a merged blob to the track that starts where it parts.

    Two touching (or overlapping, or one defocused beside the other) cells are detected
    as one blob, which one track carries; the other cell's track ends there (end A within
    ``radius_um`` of the carrier M one frame later) and a new one starts where the cells
    part (start B within ``radius_um`` of M one frame before), up to ``max_frames``
    later. Such an end and start are the same cell: B takes A's label. Which of the two
    tracks leaving the blob is A's cell and which is M's is decided as for a crossing:
    by lines fitted over ``fit_frames`` frames before the merge (A, M) and after the
    parting (B, M), compared at the middle of the merge (:func:`_part_cost`), and by
    appearance. Either reading may have one of its cells reverse inside the blob, with
    the chance that its run ends within the merge (:data:`MERGE_RUN_TIME_S`,
    :func:`_reading_cost`). Where the carrier is seen on one side only, the comparison
    is with that side alone.

    A bridge is left open (a fragment, one identity error, rather than a possible
    exchange of two cells, four) when the two readings are within
    :data:`MERGE_MIN_MARGIN`, when the better one costs more than
    :data:`MERGE_MAX_COST_PER_PART` per part, when two candidate starts are as good,
    or when a third track beside the blob was already joined across it.

    ``linked`` has ``particle, frame, _x, _y`` (and optionally ``intensity``,
    ``area_px``, ``orientation_deg``); returns it with ``particle`` relabelled.
    """
    if max_frames <= 0 or linked["particle"].nunique() < 2:
        return linked
    df = linked.sort_values(["particle", "frame"], kind="stable").reset_index(drop=True)
    part = df["particle"].to_numpy().copy()
    frame = df["frame"].to_numpy()
    xy = df[["_x", "_y"]].to_numpy(float)
    looks = {c: df[c].to_numpy(float) for c in LOOK_COLUMNS if c in df}
    blob = df["_blob"].to_numpy(bool) if "_blob" in df else None
    f_min, f_max = int(frame.min()), int(frame.max())
    by_frame = np.argsort(frame, kind="stable")
    bounds = np.searchsorted(frame[by_frame], np.arange(f_min, f_max + 2))
    rows_of = {int(p): np.asarray(ix) for p, ix in df.groupby("particle").indices.items()}
    first = {p: int(frame[ix[0]]) for p, ix in rows_of.items()}
    last = {p: int(frame[ix[-1]]) for p, ix in rows_of.items()}
    ends = sorted((f, p) for p, f in last.items() if f < f_max)  # a heap (sorted)
    starts = sorted((f, p) for p, f in first.items() if f > f_min)
    start_frames = np.array([f for f, _ in starts])
    k = fit_frames

    def at(p: int, f: int) -> int | None:
        ix = rows_of[p]
        j = np.searchsorted(frame[ix], f)
        return int(ix[j]) if j < len(ix) and frame[ix[j]] == f else None

    def crowded(a: int, m: int, b: int, fa: int, fb: int) -> bool:
        """A third cell lost in the blob and already joined across it: a track beside
        the blob that misses frames while it lasts. Which cell leaves where is then a
        guess between three, and that join has made it already."""
        im = rows_of[m][(frame[rows_of[m]] > fa) & (frame[rows_of[m]] < fb)]
        others = set()
        for r in im:
            f = frame[r]
            here = by_frame[bounds[f - f_min] : bounds[f + 1 - f_min]]
            near = np.hypot(*(xy[here] - xy[r]).T) <= radius_um
            others.update(int(q) for q in part[here[near]])
        for q in others - {a, m, b}:
            fq = frame[rows_of[q]]
            jump = (np.diff(fq) > 1) & (fq[:-1] >= fa) & (fq[1:] <= fb)
            if jump.any():
                return True
        return False

    def decide(a: int, m: int, b: int, fa: int, fb: int) -> tuple[float, bool] | None:
        """(cost per part, swapped) of the better reading of A, M -> B, M; None: unsure."""

        def seg(p: int, lo: int, hi: int) -> np.ndarray:
            ix = rows_of[p]
            ix = ix[(frame[ix] >= lo) & (frame[ix] <= hi)]
            if blob is not None and np.count_nonzero(~blob[ix]) >= 3:
                ix = ix[~blob[ix]]
            return ix

        segs = [seg(a, fa - k + 1, fa), seg(m, fa - k + 1, fa), seg(b, fb, fb + k - 1)]
        segs.append(seg(m, fb, fb + k - 1))
        t_mid = 0.5 * (fa + fb)
        la, lm, lb, ln = (_fit_line(frame[ix], xy[ix], t_mid, fps) for ix in segs)
        if la is None or lb is None:
            return None
        look_a, look_m, look_b, look_n = (
            _summary({c: v[ix] for c, v in looks.items()}) for ix in segs
        )
        pr = 1.0 - np.exp(-(fb - fa) / fps / MERGE_RUN_TIME_S)
        s_parts = [_part_cost(la, lb, look_a, look_b)]
        w_parts: list[tuple[float, float]] = []
        parts = 1
        # where the carrier is seen on both sides, its own continuity counts too; where
        # only on one side, that side is the alternative
        if lm is not None and ln is not None:
            s_parts.append(_part_cost(lm, ln, look_m, look_n))
            w_parts = [_part_cost(la, ln, look_a, look_n), _part_cost(lm, lb, look_m, look_b)]
            parts = 2
        elif ln is not None:
            w_parts = [_part_cost(la, ln, look_a, look_n)]
        elif lm is not None:
            w_parts = [_part_cost(lm, lb, look_m, look_b)]
        straight = _reading_cost(s_parts, pr)
        swapped = _reading_cost(w_parts, pr) if w_parts else np.inf
        if abs(swapped - straight) < MERGE_MIN_MARGIN:
            return None  # a wrong guess costs two swaps and two fragments; leave it
        swap = swapped < straight
        cost = min(straight, swapped) / parts
        if cost > MERGE_MAX_COST_PER_PART:
            return None
        if _unlike(look_a, look_n if swap else look_b) > MERGE_MAX_UNLIKE:
            return None
        return cost, swap

    while ends:
        fa, a = heapq.heappop(ends)
        if a not in rows_of or last[a] != fa or fa + 1 > f_max:
            continue  # label extended (or gone) by an earlier bridge
        ia = int(rows_of[a][-1])
        here = by_frame[bounds[fa + 1 - f_min] : bounds[fa + 2 - f_min]]
        d = np.hypot(*(xy[here] - xy[ia]).T)
        carriers = {int(part[r]) for r in here[(d <= radius_um) & (part[here] != a)]}
        lo, hi = np.searchsorted(start_frames, [fa + 2, fa + max_frames + 2])
        options = []
        for m in sorted(carriers):
            mf = frame[rows_of[m]]
            for fb, b in starts[lo:hi]:
                if b in (a, m) or b not in rows_of or first[b] != fb:
                    continue
                im = at(m, fb - 1)
                if im is None or np.hypot(*(xy[rows_of[b][0]] - xy[im])) > radius_um:
                    continue
                if np.count_nonzero((mf > fa) & (mf < fb)) < MERGE_COVER_FRACTION * (fb - fa - 1):
                    continue
                got = None if crowded(a, m, b, fa, fb) else decide(a, m, b, fa, fb)
                if got is not None:
                    options.append((got[0], got[1], m, b, fb))
        options.sort()
        if not options or (len(options) > 1 and options[1][0] - options[0][0] < MERGE_MIN_MARGIN):
            continue  # no reading, or two as good (three cells in one blob): leave it
        _, swap, m, b, fb = options[0]
        ib_rows = rows_of.pop(b)
        if swap:  # A's cell leaves the blob on the carrier's track, M's on B's
            im_rows = rows_of[m]
            after = im_rows[frame[im_rows] >= fb]
            part[after], part[ib_rows] = a, m
            rows_of[a] = np.concatenate([rows_of[a], after])
            rows_of[m] = np.concatenate([im_rows[frame[im_rows] < fb], ib_rows])
        else:
            part[ib_rows] = a
            rows_of[a] = np.concatenate([rows_of[a], ib_rows])
        for p in (a, m):  # their new ends may meet the next blob
            last[p] = int(frame[rows_of[p][-1]])
            heapq.heappush(ends, (last[p], p))
    return df.assign(particle=part)


# --------------------------------------------------------------------------- long gaps

# frames over which a track's swimming speed is measured (longer than the localisation
# noise's reach: 5 frames at 100 fps move a 25 µm/s cell 1.25 µm against ~0.07 µm of noise)
LONG_GAP_LAG_FRAMES = 5
# an end or a start this close (µm) to the outermost detections may be a cell leaving or
# entering the field: never joined over a long gap
LONG_GAP_EDGE_UM = 1.5
# a long-gap join must score this many times the next best reading of its end and of its
# start (1: the best wins, however close the runner-up; two cells lost together then swap)
LONG_GAP_RATIO = 4.0


def _best_of_groups(key: np.ndarray, score: np.ndarray, ratio: float) -> np.ndarray:
    """Per entry: whether it is its ``key`` group's best by ``ratio`` x the runner-up
    (a lone entry always is)."""
    order = np.lexsort((-score, key))
    k, sc = key[order], score[order]
    head = np.r_[True, k[1:] != k[:-1]]
    nxt_same = np.r_[k[1:] == k[:-1], False]
    second = np.where(nxt_same, np.r_[sc[1:], 0.0], 0.0)
    ok = np.zeros(len(key), dtype=bool)
    ok[order] = head & (sc >= ratio * second)
    return ok


def _swim_speed(df: pd.DataFrame, lag: int, fps: float) -> pd.Series:
    """Per particle: median speed (µm/s) over ``lag``-detection steps, in ``_x, _y``."""
    g = df.groupby("particle", sort=True)
    dx = df["_x"] - g["_x"].shift(lag)
    dy = df["_y"] - g["_y"].shift(lag)
    dt = (df["frame"] - g["frame"].shift(lag)) / fps
    speed = np.hypot(dx, dy) / dt
    return speed.groupby(df["particle"]).median()


def close_long_gaps(
    linked: pd.DataFrame,
    *,
    max_gap_frames: int,
    min_gap_frames: int,
    min_frames: int,
    fps: float,
    base_um: float = 1.0,
) -> pd.DataFrame:
    """Join a track end to a later track start where nothing else could be that cell.

    A cell that swims out of focus for longer than gap closing reaches (a dim cell, a
    cell drifting in z) comes back as a new track. Over ``min_gap_frames`` to
    ``max_gap_frames`` frames a cell swimming at ``v`` lies within ``base_um + v x gap``
    of where it was lost, ``v`` the larger of the two tracks' median swimming speeds. A
    start in that disc scores ``exp(-2 (d / reach)^2) / reach^2``; the end and the start
    are joined only when that score is :data:`LONG_GAP_RATIO` x the next best reading of
    the end (its other starts) and of the start (its other ends). Where cells crowd, the
    reach holds several alike and nothing is joined; a cell's track is then broken,
    never swapped. Ends and starts by the field's border (a cell leaving or entering) and
    tracks shorter than ``min_frames`` take no part.

    ``linked``: trackpy's output with ``particle``, ``frame``, co-moving ``_x``, ``_y``
    and lab ``x_um``, ``y_um``; returned with ``particle`` merged along the joins.
    """
    if max_gap_frames < min_gap_frames or linked["particle"].nunique() < 2:
        return linked
    df = linked.sort_values(["particle", "frame"], kind="stable")
    size = df.groupby("particle")["frame"].transform("size")
    df = df[size >= min_frames]
    if df["particle"].nunique() < 2:
        return linked
    speed = _swim_speed(df, LONG_GAP_LAG_FRAMES, fps).fillna(0.0)
    g = df.groupby("particle", sort=True)
    last, first = g.tail(1).set_index("particle"), g.head(1).set_index("particle")
    x0, x1 = df["x_um"].min() + LONG_GAP_EDGE_UM, df["x_um"].max() - LONG_GAP_EDGE_UM
    y0, y1 = df["y_um"].min() + LONG_GAP_EDGE_UM, df["y_um"].max() - LONG_GAP_EDGE_UM

    def inner(t: pd.DataFrame) -> pd.DataFrame:
        x, y = t["x_um"], t["y_um"]
        return t[(x > x0) & (x < x1) & (y > y0) & (y < y1)]

    ends, starts = inner(last), inner(first)
    if not len(ends) or not len(starts):
        return linked
    starts = starts.sort_values("frame", kind="stable")
    fs = starts["frame"].to_numpy()
    fe = ends["frame"].to_numpy()
    # candidate pairs: each end with the starts min_gap..max_gap frames after it
    lo = np.searchsorted(fs, fe + min_gap_frames, side="left")
    hi = np.searchsorted(fs, fe + max_gap_frames, side="right")
    n = np.maximum(hi - lo, 0)
    ie = np.repeat(np.arange(len(fe)), n)
    js = np.repeat(lo, n) + np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    gap = fs[js] - fe[ie]
    dist = np.hypot(
        starts["_x"].to_numpy()[js] - ends["_x"].to_numpy()[ie],
        starts["_y"].to_numpy()[js] - ends["_y"].to_numpy()[ie],
    )
    v = np.maximum(
        speed.reindex(ends.index).to_numpy()[ie], speed.reindex(starts.index).to_numpy()[js]
    )
    reach = base_um + v * gap / fps
    keep = (dist <= reach) & (ends.index.to_numpy()[ie] != starts.index.to_numpy()[js])
    ie, js, dist, reach = ie[keep], js[keep], dist[keep], reach[keep]
    # the start lies in the disc the cell could reach, nearer its middle the likelier
    # (cells seldom swim straight for the whole gap): the join must be LONG_GAP_RATIO x
    # likelier than the next best reading, for the end (other starts) and for the start
    # (other ends) alike
    dens = np.exp(-2.0 * (dist / reach) ** 2) / reach**2
    ok = _best_of_groups(ie, dens, LONG_GAP_RATIO) & _best_of_groups(js, dens, LONG_GAP_RATIO)
    ie, js = ie[ok], js[ok]
    if not len(ie):
        return linked
    new, old = starts.index.to_numpy()[js].tolist(), ends.index.to_numpy()[ie].tolist()
    return _apply_joins(linked, dict(zip(new, old, strict=True)), first["frame"])
