"""Crocker–Grier linking (trackpy) of one channel's detections into tracks.

With ``LinkParams.predictive`` and a drift velocity, positions are linked in the frame
co-moving with the flow (drift x t subtracted, restored afterwards), so the search
range only has to cover the swimming speed relative to the flow.

After trackpy's frame-to-frame linking, three steps in the manner of LAP trackers
(Jaqaman et al. 2008; TrackMate, laptrack):

1. **Crossings**: where two tracks come closer than ``crossing_distance_um``, both are
   cut at their closest approach, so that which cell continues where is decided again
   below, by motion and appearance rather than by the frame-to-frame distance alone.
2. **Gap closing**: a linear assignment (:func:`scipy.optimize.linear_sum_assignment`)
   between track ends and track starts up to ``gap_close_frames`` + 1 frames later. The
   cost of joining end A to start B is the squared residual of B's first position from
   A's extrapolated end (and of A's end from B's back-extrapolated start; velocities
   fitted over ``gap_fit_frames``) in units of a gate that widens with the gap
   (``gap_base_um + gap_speed_um_s x gap``), plus appearance terms: integrated intensity
   and area ratios (log) and the body orientation difference. Joins with a cost above 1
   (outside the gate, or too unlike) are not made. A second assignment then joins ends
   and starts dimmer than ``dim_intensity_fraction`` x the median detection (a cell out
   of focus) over gaps up to ``dim_gap_frames``.
3. **Merges**: a cell touching another is detected with it as one blob; its track ends
   beside the blob's track and a new one starts where they part, up to
   ``merge_bridge_frames`` later. The two are joined, with which cell leaves the blob on
   which track decided by motion and appearance (:func:`bacttrack.gaps.bridge_merges`).

4. **Long gaps**: a cell out of focus for longer than the gap closing reaches comes back
   as a new track. An end and a start up to ``long_gap_s`` later are joined only when
   each is the other's clearly likeliest candidate within the cell's swimming reach
   (:func:`bacttrack.gaps.close_long_gaps`); where cells crowd, nothing is.

Gap closing, merge bridging and the long gaps live in :mod:`bacttrack.gaps`.
"""

from __future__ import annotations

import threading

import numpy as np
import pandas as pd

from ._imports import import_trackpy
from .detect import DETECTION_COLUMNS
from .errors import InputError
from .gaps import (
    _line,
    _look,
    _mismatch,
    _seg,
    _unlike,
    bridge_merges,
    close_gaps_lap,
    close_long_gaps,
)
from .params import DEFAULT_FPS, LinkParams

__all__ = ["TRACK_COLUMNS", "empty_tracks", "link_channel"]

TRACK_COLUMNS = ["track_id", "frame", "x_um", "y_um", "x_px", "y_px", "intensity", "area_px"]

# Dense scenes: trackpy shrinks the search range by this factor until subnetworks are
# small enough, down to ADAPTIVE_STOP x search range.
ADAPTIVE_STEP = 0.9
ADAPTIVE_STOP_FRACTION = 0.05

trackpy = import_trackpy()
SubnetOversizeException = trackpy.linking.SubnetOversizeException
trackpy.quiet()


def empty_tracks(detections: pd.DataFrame | None = None) -> pd.DataFrame:
    """A tracks table with no rows: contract columns first, then the detection columns."""
    extra = [
        c
        for c in (detections.columns if detections is not None else DETECTION_COLUMNS)
        if c not in TRACK_COLUMNS
    ]
    ints = {"track_id", "frame", "area_px"}
    return pd.DataFrame(
        {c: pd.Series(dtype=np.int64 if c in ints else np.float64) for c in TRACK_COLUMNS + extra}
    )


# trackpy's linker keeps module-level state: two channels linked at once in threads gave
# different tracks from run to run, so linking is serialised (it is ~5 % of the run time)
_TRACKPY_LOCK = threading.Lock()


def _link(df: pd.DataFrame, search_range: float, memory: int) -> pd.DataFrame:
    """trackpy.link on co-moving columns ``_x, _y``; adaptive search when too dense."""
    kw = dict(search_range=search_range, memory=memory, pos_columns=["_x", "_y"], t_column="frame")
    with _TRACKPY_LOCK:
        try:
            return trackpy.link(df, **kw)
        except SubnetOversizeException:
            return trackpy.link(
                df,
                adaptive_stop=ADAPTIVE_STOP_FRACTION * search_range,
                adaptive_step=ADAPTIVE_STEP,
                **kw,
            )


def link_channel(
    detections: pd.DataFrame,
    *,
    params: LinkParams,
    fps: float,
    drift_um_s: tuple[float, float] | None = (0.0, 0.0),
    pixel_size_um: float | None = None,
    merged_factor: float | None = None,
) -> pd.DataFrame:
    """Link detections into tracks.

    Parameters
    ----------
    detections : pandas.DataFrame
        The detections table (``frame``, ``x_um``, ``y_um``, ...), shape (n, k).
    params : LinkParams
        ``max_speed_um_s`` (relative to the prediction: the lab frame without drift, the
        flow's frame with it), ``memory_frames``, ``min_track_frames``, ``predictive``.
    fps : float
        Frames per second; search range = ``max_speed_um_s / fps`` µm.
    drift_um_s : (vx, vy) or None
        Flow drift (µm/s) used for prediction when ``params.predictive``.
    pixel_size_um : float, optional
        Fills ``x_px``, ``y_px`` when the detections lack them.
    merged_factor : float, optional
        Detections more than this many times the median area and the median intensity
        are taken for two cells seen as one blob, and gap closing fits no line through
        them (the body channel: ``DetectParams.split_area_factor``). None: every
        detection counts.

    Returns
    -------
    pandas.DataFrame
        ``track_id, frame, x_um, y_um, x_px, y_px, intensity, area_px`` and the other
        detection columns; tracks shorter than ``min_track_frames`` dropped; ``track_id``
        0..n-1 in order of first frame; sorted by track_id, frame.
    """
    if not fps > 0:
        raise InputError(f"frame rate must be > 0, got {fps}")
    missing = {"frame", "x_um", "y_um"} - set(detections.columns)
    if missing:
        raise InputError(f"detections lack columns {sorted(missing)}")
    if len(detections) == 0:
        return empty_tracks(detections)
    df = detections.reset_index(drop=True).copy()
    if pixel_size_um is not None:
        for axis in ("x", "y"):
            if f"{axis}_px" not in df:
                df[f"{axis}_px"] = df[f"{axis}_um"] / pixel_size_um
    t = df["frame"].to_numpy(float) / fps
    if not params.predictive:
        return _link_in_frame(
            df, t, (0.0, 0.0), params.max_speed_um_s / fps, params, fps=fps, merged=merged_factor
        )
    if drift_um_s is None or not any(drift_um_s):
        # no drift given: a wide first pass measures the common motion of all objects
        # (the flow), then the narrow co-moving pass below links without swaps
        first = _link_in_frame(
            df, t, (0.0, 0.0), params.max_speed_um_s / fps, params, close_gaps=False
        )
        drift_um_s = common_velocity(first, fps=fps)
    return _link_in_frame(
        df, t, drift_um_s, params.max_swim_speed_um_s / fps, params, fps=fps, merged=merged_factor
    )


def _link_in_frame(
    df: pd.DataFrame,
    t: np.ndarray,
    drift_um_s: tuple[float, float],
    search_range: float,
    params: LinkParams,
    *,
    fps: float = 1.0,
    close_gaps: bool = True,
    merged: float | None = None,
) -> pd.DataFrame:
    """Link in the frame moving at ``drift_um_s``; positions restored afterwards."""
    vx, vy = drift_um_s
    work = df.copy()
    work["_x"] = work["x_um"].to_numpy(float) - vx * t
    work["_y"] = work["y_um"].to_numpy(float) - vy * t
    linked = _link(work, search_range, params.memory_frames)
    if close_gaps and params.gap_close_frames > 0:
        linked["_orig"] = linked["particle"]
        if merged is not None:
            linked["_blob"] = _blobs(linked, merged)
        if params.crossing_distance_um > 0:
            linked = cut_crossings(
                linked,
                distance_um=params.crossing_distance_um,
                fit_frames=params.gap_fit_frames,
                fps=fps,
                cut_um=merge_cut_um(params.crossing_distance_um, fps),
            )
        linked = close_gaps_lap(linked, params=params, fps=fps).drop(columns="_orig")
        linked = bridge_merges(
            linked,
            max_frames=params.merge_bridge_frames,
            radius_um=params.merge_radius_um,
            fit_frames=params.gap_fit_frames,
            fps=fps,
        )
        if params.long_gap_s > 0:
            linked = close_long_gaps(
                linked,
                max_gap_frames=int(round(params.long_gap_s * fps)),
                min_gap_frames=params.gap_close_frames + 2,
                min_frames=params.min_track_frames,
                fps=fps,
            )
    return _finish(
        linked.drop(columns=["_x", "_y", "_blob"], errors="ignore"), params.min_track_frames
    )


def _blobs(df: pd.DataFrame, factor: float) -> np.ndarray:
    """Rows that look like two cells in one blob: area and intensity both more than
    ``factor`` x their medians over every detection (the test of
    :func:`bacttrack.detect.merged.merged_body_halves`, which takes the medians of the
    single bodies only: 1-2 % more blobs, e.g. 639 against 627 in dense_60, seed 0)."""
    if not {"area_px", "intensity"} <= set(df.columns) or len(df) < 20:
        return np.zeros(len(df), dtype=bool)
    area = df["area_px"].to_numpy(float)
    inten = df["intensity"].to_numpy(float)
    return (area > factor * np.nanmedian(area)) & (inten > factor * np.nanmedian(inten))


# --------------------------------------------------------------------------- crossings


#: a cell's swimming speed (µm/s) for how far it moves between frames: a little above the
#: paper's fastest mean, 25.8 µm/s in push mode (Table S4)
SWIM_SPEED_UM_S = 30.0


def merge_cut_um(distance_um: float, fps: float, *, reference_fps: float = DEFAULT_FPS) -> float:
    """How far from a track's end (start) another track's detection one frame later
    (earlier) may lie for the track to be cut there (:func:`_merge_cuts`).

    ``distance_um`` at ``reference_fps``; at a lower frame rate the cell swims further in
    the frame between, ``SWIM_SPEED_UM_S * (1 / fps - 1 / reference_fps)`` more (0.3 µm
    at 50 frames/s). A higher frame rate keeps ``distance_um``: the blob of two cells, not
    the step, sets it there.
    """
    return distance_um + SWIM_SPEED_UM_S * max(0.0, 1.0 / fps - 1.0 / reference_fps)


def cut_crossings(
    linked: pd.DataFrame,
    *,
    distance_um: float,
    fit_frames: int = 6,
    fps: float = 100.0,
    cut_um: float | None = None,
) -> pd.DataFrame:
    """Resolve close encounters, then cut tracks running through merges.

    ``linked`` has ``particle, frame, _x, _y`` (and optionally ``intensity``,
    ``area_px``, ``orientation_deg``). An encounter is a run of frames in which two
    tracks are closer than ``distance_um`` (:func:`resolve_encounters`). A track that
    goes on where another one ends or starts (two touching cells seen as one blob), its
    detection one frame later (earlier) within ``cut_um`` of the end (start; default
    ``distance_um``, see :func:`merge_cut_um`), is cut there, for the gap closing to
    decide who continues (:func:`_merge_cuts`).
    """
    if len(linked) < 2:
        return linked
    df = resolve_encounters(
        linked.reset_index(drop=True), distance_um=distance_um, fit_frames=fit_frames, fps=fps
    )
    cuts = _merge_cuts(df, distance_um if cut_um is None else cut_um).drop_duplicates()
    if not len(cuts):
        return df
    return _apply_cuts(df, cuts.astype(np.int64))


def _encounters(df: pd.DataFrame, distance_um: float) -> pd.DataFrame:
    """Runs of frames in which two tracks are closer than ``distance_um``.

    One row per encounter: ``lo, hi`` (particles), ``first, last`` (frames), ``best``
    (frame of closest approach), sorted by ``best``.
    """
    from scipy.spatial import cKDTree

    cols = ["lo", "hi", "first", "last", "best"]
    sep = 10.0 * distance_um + 1.0
    pts = np.column_stack([df["_x"], df["_y"], df["frame"].to_numpy(float) * sep])
    pairs = cKDTree(pts).query_pairs(distance_um, output_type="ndarray")
    part = df["particle"].to_numpy()
    if len(pairs):
        pairs = pairs[part[pairs[:, 0]] != part[pairs[:, 1]]]
    if not len(pairs):
        return pd.DataFrame({c: pd.Series(dtype=np.int64) for c in cols})
    a, b = part[pairs[:, 0]], part[pairs[:, 1]]
    enc = pd.DataFrame(
        {
            "lo": np.minimum(a, b),
            "hi": np.maximum(a, b),
            "frame": df["frame"].to_numpy()[pairs[:, 0]],
            "d": np.hypot(*(pts[pairs[:, 0], :2] - pts[pairs[:, 1], :2]).T),
        }
    ).sort_values(["lo", "hi", "frame"], ignore_index=True)
    new = (enc["lo"].diff() != 0) | (enc["hi"].diff() != 0) | (enc["frame"].diff() > 1)
    enc["enc"] = np.cumsum(new.to_numpy())
    g = enc.groupby("enc")
    out = pd.DataFrame(
        {
            "lo": g["lo"].first(),
            "hi": g["hi"].first(),
            "first": g["frame"].min(),
            "last": g["frame"].max(),
            "best": enc.loc[g["d"].idxmin(), "frame"].to_numpy(),
        }
    )
    return out.sort_values("best", ignore_index=True)[cols]


def resolve_encounters(
    df: pd.DataFrame, *, distance_um: float, fit_frames: int = 6, fps: float = 100.0
) -> pd.DataFrame:
    """Give each cell of a close encounter its own continuation, by motion and looks.

    For two tracks A and B closer than ``distance_um`` over frames [first, last], lines
    are fitted over ``fit_frames`` frames before and after the encounter; the straight
    continuation (A before -> A after) and the exchanged one are compared by the mismatch
    of the extrapolated lines at the closest approach (position and velocity) plus the
    change of appearance (intensity, area, axis). If exchanged is cheaper, the labels
    after the closest approach are swapped. Inside the encounter each frame's two
    detections go to the track whose line predicts them better.
    """
    enc = _encounters(df, distance_um)
    if not len(enc):
        return df
    part = df["particle"].to_numpy().copy()
    frame = df["frame"].to_numpy()
    xy = df[["_x", "_y"]].to_numpy(float)
    # rows of each particle, kept up to date as labels move (no full scan per encounter)
    rows_of = {int(p): np.asarray(ix) for p, ix in df.groupby("particle").indices.items()}
    k = fit_frames
    for lo, hi, f1, f2, fb in enc.itertuples(index=False):
        ia, ib = rows_of[lo], rows_of[hi]
        fa, fbb = frame[ia], frame[ib]
        pre_a, pre_b = _seg(df, ia, fa, f1 - k, f1 - 1), _seg(df, ib, fbb, f1 - k, f1 - 1)
        post_a, post_b = _seg(df, ia, fa, f2 + 1, f2 + k), _seg(df, ib, fbb, f2 + 1, f2 + k)
        lines = [_line(x, fb, fps) for x in (pre_a, pre_b, post_a, post_b)]
        if any(line is None for line in lines):
            continue
        la, lb, ma, mb = lines
        span = max(f2 - f1 + 2, 2) / fps  # velocity mismatch weighed over the encounter

        def mismatch(p, q, span=span):
            return _mismatch(p, q, span)

        looks = [_look(x) for x in (pre_a, pre_b, post_a, post_b)]
        straight = mismatch(la, ma) + mismatch(lb, mb)
        straight += _unlike(looks[0], looks[2]) + _unlike(looks[1], looks[3])
        swapped = mismatch(la, mb) + mismatch(lb, ma)
        swapped += _unlike(looks[0], looks[3]) + _unlike(looks[1], looks[2])
        if swapped < straight:
            part[ia[fa > fb]], part[ib[fbb > fb]] = hi, lo
            ma, mb = mb, ma
        # inside the encounter: each frame's pair of detections to the better prediction
        both = np.concatenate([ia, ib])
        ia, ib = both[part[both] == lo], both[part[both] == hi]
        common = np.intersect1d(frame[ia], frame[ib])
        for f in common[(common >= f1) & (common <= f2)]:
            i = ia[frame[ia] == f][0]
            j = ib[frame[ib] == f][0]
            ref_a, ref_b = (la, lb) if f <= fb else (ma, mb)
            dt = (f - fb) / fps
            pa, pb = ref_a[0] + ref_a[1] * dt, ref_b[0] + ref_b[1] * dt
            keep = np.sum((xy[i] - pa) ** 2) + np.sum((xy[j] - pb) ** 2)
            swap = np.sum((xy[j] - pa) ** 2) + np.sum((xy[i] - pb) ** 2)
            if swap < keep:
                part[i], part[j] = hi, lo
        rows_of[lo] = np.sort(both[part[both] == lo])
        rows_of[hi] = np.sort(both[part[both] == hi])
    return df.assign(particle=part)


def _merge_cuts(df: pd.DataFrame, distance_um: float) -> pd.DataFrame:
    """Cuts of the tracks that run through the place where another track ends or starts.

    Two touching cells are one detection: one track ends (or starts, when they part)
    beside a track that goes on. Which cell that track carries on the other side is a
    guess of the frame-to-frame linker; cutting it there lets the gap closing decide.
    """
    from scipy.spatial import cKDTree

    g = df.groupby("particle")
    first, last = g["frame"].transform("min"), g["frame"].transform("max")
    f_max, f_min = df["frame"].max(), df["frame"].min()
    out = []
    for is_end, mask, step in ((True, df["frame"] == last, 1), (False, df["frame"] == first, -1)):
        ev = df[mask & ((df["frame"] < f_max) if is_end else (df["frame"] > f_min))]
        if not len(ev):
            continue
        # the other tracks' detections one frame after the end (before the start)
        look = df[df["frame"].isin(ev["frame"] + step)]
        if not len(look):
            continue
        sep = 10.0 * distance_um + 1.0
        tree = cKDTree(
            np.column_stack([look["_x"], look["_y"], look["frame"].to_numpy(float) * sep])
        )
        q = np.column_stack([ev["_x"], ev["_y"], (ev["frame"] + step).to_numpy(float) * sep])
        hits = tree.query_ball_point(q, distance_um)
        for i, js in enumerate(hits):
            for j in js:
                pid = int(look["particle"].iloc[j])
                if pid == int(ev["particle"].iloc[i]):
                    continue
                fr = int(ev["frame"].iloc[i])  # cut after the end frame / before the start
                out.append((pid, fr if is_end else fr - 1))
    if not out:
        return pd.DataFrame({"particle": [], "frame": []}, dtype=np.int64)
    cuts = pd.DataFrame(out, columns=["particle", "frame"])
    # only where the track has rows on both sides of the cut
    lo = g["frame"].min().reindex(cuts["particle"]).to_numpy()
    hi = g["frame"].max().reindex(cuts["particle"]).to_numpy()
    return cuts[(cuts["frame"].to_numpy() >= lo) & (cuts["frame"].to_numpy() < hi)]


def _apply_cuts(df: pd.DataFrame, cuts: pd.DataFrame) -> pd.DataFrame:
    """New particle ids for the rows after each (particle, frame) cut."""
    span = int(max(df["frame"].max(), cuts["frame"].max())) + 2
    ckey = np.sort(cuts["particle"].to_numpy(np.int64) * span + cuts["frame"].to_numpy() + 1)
    part = df["particle"].to_numpy(np.int64)
    rkey = part * span + df["frame"].to_numpy() + 1
    # cuts of the row's particle at frames before the row's frame
    piece = np.searchsorted(ckey, rkey, side="left") - np.searchsorted(ckey, part * span)
    key = pd.MultiIndex.from_arrays([df["particle"].to_numpy(), piece])
    return df.assign(particle=pd.factorize(key)[0].astype(np.int64))


def common_velocity(tracks: pd.DataFrame, *, fps: float) -> tuple[float, float]:
    """Median frame-to-frame velocity over all linked steps (µm/s); (0, 0) if too few.

    Swimmers' own directions average out in the median; what remains is the motion that
    every object shares, the flow drift.
    """
    if len(tracks) < 2:
        return (0.0, 0.0)
    tr = tracks.sort_values(["track_id", "frame"])
    same = tr["track_id"].to_numpy()[1:] == tr["track_id"].to_numpy()[:-1]
    dt = np.diff(tr["frame"].to_numpy()) / fps
    ok = same & (dt > 0)
    if ok.sum() < 10:
        return (0.0, 0.0)
    vx = np.diff(tr["x_um"].to_numpy())[ok] / dt[ok]
    vy = np.diff(tr["y_um"].to_numpy())[ok] / dt[ok]
    return (float(np.median(vx)), float(np.median(vy)))


def _finish(linked: pd.DataFrame, min_frames: int) -> pd.DataFrame:
    """Drop short tracks, renumber 0..n-1 by first frame, order the columns."""
    size = linked.groupby("particle")["frame"].transform("size")
    linked = linked[size >= min_frames]
    if len(linked) == 0:
        return empty_tracks(linked.drop(columns="particle"))
    first = linked.groupby("particle")["frame"].min()
    first = first.reset_index().sort_values(["frame", "particle"], kind="stable")
    new_id = pd.Series(np.arange(len(first)), index=first["particle"].to_numpy())
    out = linked.assign(track_id=new_id.loc[linked["particle"].to_numpy()].to_numpy())
    out = out.drop(columns="particle")
    cols = [c for c in TRACK_COLUMNS if c in out] + [
        c for c in out.columns if c not in TRACK_COLUMNS
    ]
    out = out[cols].sort_values(["track_id", "frame"], kind="stable").reset_index(drop=True)
    out["track_id"] = out["track_id"].astype(np.int64)
    return out
