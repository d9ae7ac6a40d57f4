"""Accuracy of an analysis against ground truth (from :mod:`bacttrack.synth`).

Used by the tests and by ``bacttrack bench``. Every figure is computed on cell-frames
matched one-to-one to the truth by position, so a wrong track cannot score by luck.

The validation suite's scorer lives here too: :func:`score_condition` draws one named
condition of :mod:`bacttrack.synth.conditions`, runs the pipeline on it and returns every
figure with its target; :func:`score_analysis` scores any pipeline result against a
recording's truth.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from ._schema import SWIM_MODES

MODES = SWIM_MODES  # old name


def match_positions(
    found: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    max_dist_um: float = 1.0,
    found_id: str = "cell_id",
    truth_id: str = "cell_id",
    found_xy: tuple[str, str] = ("x_um", "y_um"),
    truth_xy: tuple[str, str] = ("x_um", "y_um"),
) -> pd.DataFrame:
    """Match rows of ``found`` to ``truth`` per frame, one-to-one, within a distance.

    Returns
    -------
    matches : DataFrame
        ``frame, found_id, truth_id, dist_um, dx_um, dy_um`` (columns named ``found`` and
        ``truth`` for the ids), one row per matched pair.
    """
    cols = ["frame", "found", "truth", "dist_um", "dx_um", "dy_um"]
    f_frame = found["frame"].to_numpy()
    t_frame = truth["frame"].to_numpy()
    fxy_all = found[list(found_xy)].to_numpy(float)
    txy_all = truth[list(truth_xy)].to_numpy(float)
    f_ids, t_ids = found[found_id].to_numpy(), truth[truth_id].to_numpy()
    ok = np.isfinite(fxy_all).all(1)
    f_order = np.flatnonzero(ok)[np.argsort(f_frame[ok], kind="stable")]
    t_order = np.argsort(t_frame, kind="stable")
    f_sorted, t_sorted = f_frame[f_order], t_frame[t_order]
    frames = np.unique(f_sorted)
    f_lo = np.searchsorted(f_sorted, frames, "left")
    f_hi = np.searchsorted(f_sorted, frames, "right")
    t_lo = np.searchsorted(t_sorted, frames, "left")
    t_hi = np.searchsorted(t_sorted, frames, "right")
    out: list[tuple[np.ndarray, ...]] = []
    for k, frame in enumerate(frames):
        if t_hi[k] == t_lo[k]:
            continue
        fi = f_order[f_lo[k] : f_hi[k]]
        ti = t_order[t_lo[k] : t_hi[k]]
        fxy, txy = fxy_all[fi], txy_all[ti]
        sparse = cKDTree(fxy).sparse_distance_matrix(
            cKDTree(txy), max_dist_um, output_type="coo_matrix"
        )
        if sparse.nnz == 0:
            continue
        cost = np.full((len(fxy), len(txy)), 1e6)
        cost[sparse.row, sparse.col] = sparse.data
        r, c = linear_sum_assignment(cost)
        keep = cost[r, c] <= max_dist_um
        r, c = r[keep], c[keep]
        d = fxy[r] - txy[c]
        out.append((np.full(len(r), frame), f_ids[fi[r]], t_ids[ti[c]], d[:, 0], d[:, 1]))
    if not out:
        return pd.DataFrame(columns=cols)
    fr, fo, tr, dx, dy = (np.concatenate(v) for v in zip(*out, strict=True))
    return pd.DataFrame(
        {
            "frame": fr,
            "found": fo,
            "truth": tr,
            "dist_um": np.hypot(dx, dy),
            "dx_um": dx,
            "dy_um": dy,
        }
    )


def detection_scores(
    found: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    xy: tuple[str, str],
    max_dist_um: float = 1.0,
    false_dist_um: float = 1.5,
    field_um: tuple[float, float] | None = None,
    inset_um: float = 1.0,
    isolation_um: float | None = None,
) -> dict[str, float]:
    """Recall on visible in-focus truth, false-detection rate, RMSE on isolated cells.

    ``visible`` in the truth refers to the cell body; for another object (``xy`` the
    bundle columns) pass ``field_um = (height, width)`` so that objects whose own centre
    lies outside the field (less ``inset_um``) are not counted as missed.
    """
    found = found.reset_index(drop=True).assign(_row=lambda d: np.arange(len(d)))
    vis = truth[truth["visible"].astype(bool)]
    if field_um is not None:
        h, w = field_um
        x, y = vis[xy[0]], vis[xy[1]]
        vis = vis[(x >= inset_um) & (y >= inset_um) & (x <= w - inset_um) & (y <= h - inset_um)]
    good = vis[vis["in_focus"].astype(bool)]
    m = match_positions(found, good, max_dist_um=max_dist_um, found_id="_row", truth_xy=xy)
    recall = len(m) / max(len(good), 1)
    # false: nothing of the truth (any visibility or focus) within false_dist_um
    allm = match_positions(found, truth, max_dist_um=false_dist_um, found_id="_row", truth_xy=xy)
    false_rate = 1.0 - len(allm) / max(len(found), 1)
    iso_truth = good[["frame", "cell_id", "isolated"]]
    if isolation_um is not None:
        iso_truth = iso_truth.assign(
            isolated=iso_truth["isolated"].astype(bool) & _alone(good, xy, isolation_um)
        )
    iso = m.merge(iso_truth, left_on=["frame", "truth"], right_on=["frame", "cell_id"])
    iso = iso[iso["isolated"].astype(bool)]
    rmse = float(np.sqrt(np.mean(iso["dist_um"] ** 2))) if len(iso) else np.nan
    p95 = float(np.percentile(m["dist_um"], 95)) if len(m) else np.nan
    return {
        "recall": recall,
        "false_rate": false_rate,
        "rmse_isolated_um": rmse,
        "p95_error_um": p95,
        "n_truth": len(good),
        "n_found": len(found),
    }


def _alone(objs: pd.DataFrame, xy: tuple[str, str], radius_um: float) -> np.ndarray:
    """True where no other object of the same frame lies within ``radius_um``."""
    out = np.ones(len(objs), dtype=bool)
    pos = objs[list(xy)].to_numpy(float)
    frames = objs["frame"].to_numpy()
    for f in np.unique(frames):
        idx = np.flatnonzero(frames == f)
        if len(idx) < 2:
            continue
        pairs = cKDTree(pos[idx]).query_pairs(radius_um, output_type="ndarray")
        out[idx[np.unique(pairs)]] = False
    return out


def match_persistent(
    found: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    max_dist_um: float = 1.0,
    found_id: str = "track_id",
    truth_id: str = "cell_id",
) -> pd.DataFrame:
    """One-to-one matching per frame that keeps last frame's pairs while they still hold.

    As in the CLEAR MOT metrics: a truth cell matched to track h stays matched to h in the
    next frame when h is there within ``max_dist_um``; only the rest is assigned afresh
    (minimum total distance). Two cells overlapping for a few frames then cannot make the
    match flip between them frame by frame, which would count identity errors the tracker
    did not make. Returns ``frame, found, truth, dist_um`` rows.
    """
    cols = ["frame", "found", "truth", "dist_um"]
    fsorted = found.sort_values("frame", kind="stable")
    tsorted = truth.sort_values("frame", kind="stable")
    f_frame, t_frame = fsorted["frame"].to_numpy(), tsorted["frame"].to_numpy()
    fxy_all = fsorted[["x_um", "y_um"]].to_numpy(float)
    txy_all = tsorted[["x_um", "y_um"]].to_numpy(float)
    f_ids, t_ids = fsorted[found_id].to_numpy(), tsorted[truth_id].to_numpy()
    frames = np.unique(f_frame)
    f_lo, f_hi = np.searchsorted(f_frame, frames), np.searchsorted(f_frame, frames, "right")
    t_lo, t_hi = np.searchsorted(t_frame, frames), np.searchsorted(t_frame, frames, "right")
    last: dict[Any, Any] = {}  # truth id -> found id of its latest match
    rows: list[tuple] = []
    for k, frame in enumerate(frames):
        fxy, fid = fxy_all[f_lo[k] : f_hi[k]], f_ids[f_lo[k] : f_hi[k]]
        txy, tid = txy_all[t_lo[k] : t_hi[k]], t_ids[t_lo[k] : t_hi[k]]
        ok = np.isfinite(fxy).all(1)
        fxy, fid = fxy[ok], fid[ok]
        if not len(fxy) or not len(txy):
            continue
        d = np.hypot(*(txy[:, None, :] - fxy[None, :, :]).transpose(2, 0, 1))  # (nt, nf)
        pos = {v: j for j, v in enumerate(fid)}
        t_used, f_used = np.zeros(len(tid), bool), np.zeros(len(fid), bool)
        here: list[tuple] = []
        for i, t in enumerate(tid):
            j = pos.get(last.get(t))
            if j is not None and not f_used[j] and d[i, j] <= max_dist_um:
                t_used[i] = f_used[j] = True
                here.append((frame, fid[j], t, d[i, j]))
        ti, fj = np.flatnonzero(~t_used), np.flatnonzero(~f_used)
        if len(ti) and len(fj):
            sub = d[np.ix_(ti, fj)]
            cost = np.where(sub <= max_dist_um, sub, 1e6)
            r, c = linear_sum_assignment(cost)
            keep = cost[r, c] <= max_dist_um
            for a, b in zip(ti[r[keep]], fj[c[keep]], strict=True):
                here.append((frame, fid[b], tid[a], d[a, b]))
        last.update({t: fo for _, fo, t, _ in here})
        rows.extend(here)
    return pd.DataFrame(rows, columns=cols)


def identity_switches(
    tracks: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    max_dist_um: float = 1.0,
    persistent: bool = False,
) -> dict[str, float]:
    """Identity errors of linked tracks against the truth (per 1000 matched cell-frames).

    - ``swaps``: a track that continues on a different truth cell (the identity switch
      proper: the track now carries another cell);
    - ``fragments``: a truth cell whose matched track id changes (a broken track picked
      up by a new one; a lost identity, not a wrong one);
    - ``switches``: their sum.

    ``persistent=True`` (the validation suite's measure) matches with
    :func:`match_persistent` (CLEAR MOT style: a match holds while it stays within
    ``max_dist_um``) instead of afresh in every frame, and counts a fragment only where the
    truth cell stayed in view between the two tracks (a cell that leaves the field and
    comes back may get a new track).
    """
    vis = truth[truth["visible"].astype(bool)]
    if persistent:
        m = match_persistent(tracks, vis, max_dist_um=max_dist_um)
    else:
        m = match_positions(tracks, vis, max_dist_um=max_dist_um, found_id="track_id")
    m = m.sort_values(["truth", "frame"])
    same_cell = m["truth"].to_numpy()[1:] == m["truth"].to_numpy()[:-1]
    changed = m["found"].to_numpy()[1:] != m["found"].to_numpy()[:-1]
    mt = m.sort_values(["found", "frame"])
    same_trk = mt["found"].to_numpy()[1:] == mt["found"].to_numpy()[:-1]
    jumped = mt["truth"].to_numpy()[1:] != mt["truth"].to_numpy()[:-1]
    frag_at = same_cell & changed
    if persistent:
        # a new track after the cell left the field and came back is no tracking error:
        # count a fragment only when the cell stayed in view all the way between
        fr = m["frame"].to_numpy()
        tr = m["truth"].to_numpy()
        key = pd.MultiIndex.from_arrays([truth["cell_id"].to_numpy(), truth["frame"].to_numpy()])
        seen = pd.Series(truth["visible"].astype(bool).to_numpy(), index=key).sort_index()
        n_vis = seen.groupby(level=0).cumsum()  # visible frames up to and including each
        i = np.flatnonzero(frag_at)
        before = n_vis.reindex(pd.MultiIndex.from_arrays([tr[i], fr[i]])).to_numpy()
        after = n_vis.reindex(pd.MultiIndex.from_arrays([tr[i + 1], fr[i + 1]])).to_numpy()
        frag_at[i] = (after - before) == (fr[i + 1] - fr[i])
    frag = int(frag_at.sum())
    swaps = int((same_trk & jumped).sum())
    n = max(len(m), 1)
    return {
        "swaps": swaps,
        "fragments": frag,
        "switches": swaps + frag,
        "cell_frames": len(m),
        "swaps_per_1000": 1000.0 * swaps / n,
        "fragments_per_1000": 1000.0 * frag / n,
        "per_1000": 1000.0 * (swaps + frag) / n,
    }


def _matched_frames(frames: pd.DataFrame, truth: pd.DataFrame, max_dist_um: float):
    m = match_positions(frames, truth[truth["visible"].astype(bool)], max_dist_um=max_dist_um)
    m = m.rename(columns={"found": "cell_id", "truth": "truth_cell"})
    out = m.merge(
        frames.drop(columns=["in_focus"], errors="ignore"), on=["frame", "cell_id"], how="left"
    )
    t = truth.rename(
        columns={
            "cell_id": "truth_cell",
            "mode": "truth_mode",
            "run_id": "truth_run",
            "x_um": "tx_um",
            "y_um": "ty_um",
            "flag_x_um": "tflag_x_um",
            "flag_y_um": "tflag_y_um",
        }
    )
    keep = [
        "frame",
        "truth_cell",
        "truth_mode",
        "truth_run",
        "tx_um",
        "ty_um",
        "tflag_x_um",
        "tflag_y_um",
        "in_focus",
    ]
    return out.merge(t[keep], on=["frame", "truth_cell"], how="left")


def bundle_position_scores(mf: pd.DataFrame, *, near_um: float = 0.5) -> dict[str, float]:
    """Accuracy of the paired bundle's position in matched frames.

    ``bundle_error_median_um``: median distance of the paired bundle from the cell's true
    bundle centre; ``bundle_within_0_5um``: the share of paired frames where it lies within
    ``near_um``; ``p_len_error_median_um``: median | |P| - true |P| |. Over the rows of
    ``mf`` (:func:`_matched_frames`) that have a bundle.
    """
    p = mf[mf["flag_x_um"].notna()]
    if not len(p):
        nan = float("nan")
        return {
            "bundle_error_median_um": nan,
            "bundle_within_0_5um": nan,
            "p_len_error_median_um": nan,
        }
    err = np.hypot(p["flag_x_um"] - p["tflag_x_um"], p["flag_y_um"] - p["tflag_y_um"])
    p_len = np.hypot(p["x_um"] - p["flag_x_um"], p["y_um"] - p["flag_y_um"])
    true_len = np.hypot(p["tx_um"] - p["tflag_x_um"], p["ty_um"] - p["tflag_y_um"])
    return {
        "bundle_error_median_um": float(np.median(err)),
        "bundle_within_0_5um": float((err <= near_um).mean()),
        "p_len_error_median_um": float(np.median(np.abs(p_len - true_len))),
    }


def own_bundle_fraction(mf: pd.DataFrame, truth: pd.DataFrame) -> float:
    """Of paired matched frames, the fraction whose bundle is the cell's own (nearest truth)."""
    p = mf[mf["flag_x_um"].notna()]
    if not len(p):
        return np.nan
    own = 0
    tg = dict(tuple(truth.groupby("frame")))
    for frame, g in p.groupby("frame"):
        t = tg[frame]
        txy = t[["flag_x_um", "flag_y_um"]].to_numpy(float)
        _, idx = cKDTree(txy).query(g[["flag_x_um", "flag_y_um"]].to_numpy(float))
        own += int((t["cell_id"].to_numpy()[idx] == g["truth_cell"].to_numpy()).sum())
    return own / len(p)


def apart_from_others(mf: pd.DataFrame, truth: pd.DataFrame, *, within_um: float) -> np.ndarray:
    """Which matched frames show a cell away from every other cell.

    True where no other cell's true body lies within ``within_um`` of the cell's true
    body and no other cell's true bundle within ``within_um`` of its true bundle. With
    ``within_um`` = :data:`bacttrack.quality.ENCOUNTER_UM` this is the self-check's
    notion of an encounter, seen from the truth.

    Parameters
    ----------
    mf : DataFrame
        Matched frames (:func:`_matched_frames`: ``frame, tx_um, ty_um, tflag_x_um,
        tflag_y_um``).
    truth : DataFrame
        Truth per cell and frame, every cell (in the field or not).

    Returns
    -------
    (N,) bool ndarray
        In the order of ``mf``'s rows.
    """
    out = np.zeros(len(mf), dtype=bool)
    pos = mf.groupby("frame").indices
    for frame, t in truth.groupby("frame"):
        rows = pos.get(frame)
        if rows is None:
            continue
        if len(t) < 2:
            out[rows] = True
            continue
        g = mf.iloc[rows]
        far = np.ones(len(rows), dtype=bool)
        for xy, txy in (
            (("x_um", "y_um"), ("tx_um", "ty_um")),
            (("flag_x_um", "flag_y_um"), ("tflag_x_um", "tflag_y_um")),
        ):
            # the nearest truth object is the cell's own (distance 0): look at the second
            d, _ = cKDTree(t[list(xy)].to_numpy(float)).query(g[list(txy)].to_numpy(float), k=2)
            far &= d[:, 1] > within_um
        out[rows] = far
    return out


def mode_scores(
    frames: pd.DataFrame,
    runs: pd.DataFrame,
    truth: pd.DataFrame,
    truth_runs: pd.DataFrame | None = None,
    *,
    max_dist_um: float = 1.0,
    min_run_frames: int = 10,
    tol_frames: int = 3,
    resolvable_run_frames: int = 5,
) -> dict[str, float]:
    """Pairing, per-frame and per-run mode accuracy and switch detection.

    - ``paired_fraction``: in-focus matched cell-frames that have a bundle partner;
    - ``frame_accuracy``: per-frame mode equals the truth, over paired in-focus frames
      with a defined mode (not unknown);
    - ``run_accuracy``: runs of >= ``min_run_frames`` with a label (not ``unknown``: no
      paired frame, no decision) whose label equals the truth majority over their matched
      frames; ``unknown_runs`` is the fraction of such runs left undecided;
    - ``own_bundle``: paired frames carrying the cell's own bundle;
    - ``switch_recall``: true mode switches (inside one truth cell, both sides observed)
      with a detected run boundary of the matched cell within ±``tol_frames``;
    - ``switch_recall_resolvable``: the same over switches whose two adjoining truth runs
      both last >= ``resolvable_run_frames`` frames (shorter runs — 10–40 ms at 100 fps —
      are below what a label must persist to split a run, and are reported, not hidden);
    - ``spurious_boundaries``: detected boundaries with no true switch within tolerance.
    """
    mf = _matched_frames(frames, truth, max_dist_um)
    focus = mf[mf["in_focus"].astype(bool)]
    paired = focus[focus["flag_x_um"].notna()]
    labelled = paired[paired["mode"] != "unknown"]
    out: dict[str, float] = {
        "matched_frames": len(mf),
        "paired_fraction": len(paired) / max(len(focus), 1),
        "frame_accuracy": float((labelled["mode"] == labelled["truth_mode"]).mean())
        if len(labelled)
        else np.nan,
        "own_bundle": own_bundle_fraction(mf, truth),
    }
    # runs: majority truth mode over the run's matched frames
    rf = mf[mf["run_id"].notna()]
    if len(runs) and len(rf):
        maj = rf.groupby("run_id")["truth_mode"].agg(lambda s: s.value_counts().index[0])
        r = runs.set_index("run_id").join(maj.rename("truth_major"), how="inner")
        r = r[r["n_frames"] >= min_run_frames]
        decided = r[r["mode"] != "unknown"]
        out["run_accuracy"] = (
            float((decided["mode"] == decided["truth_major"]).mean()) if len(decided) else np.nan
        )
        out["n_runs_scored"] = len(decided)
        out["unknown_runs"] = 1.0 - len(decided) / len(r) if len(r) else np.nan
    else:
        out["run_accuracy"], out["n_runs_scored"], out["unknown_runs"] = np.nan, 0, np.nan
    run_len = truth.groupby("run_id").size()
    out.update(_switch_scores(mf, runs, tol_frames))
    long_runs = set(run_len[run_len >= resolvable_run_frames].index)
    res = _switch_scores(mf, runs, tol_frames, keep_runs=long_runs)
    out["switch_recall_resolvable"] = res["switch_recall"]
    out["true_switches_resolvable"] = res["true_switches"]
    return out


def _switch_scores(
    mf: pd.DataFrame, runs: pd.DataFrame, tol: int, keep_runs: set | None = None
) -> dict[str, float]:
    found_b: dict[int, np.ndarray] = {}
    if len(runs):
        r = runs.sort_values(["cell_id", "start_frame"])
        for cid, g in r.groupby("cell_id"):
            found_b[cid] = g["start_frame"].to_numpy()[1:]
    hits = total = 0
    matched_found: set[tuple[int, int]] = set()
    n_found = sum(len(v) for v in found_b.values())
    for _truth_cell, g in mf.sort_values("frame").groupby("truth_cell"):
        fr = g["frame"].to_numpy()
        tm = g["truth_run"].to_numpy()
        cells = g["cell_id"].to_numpy()
        for i in np.flatnonzero((tm[1:] != tm[:-1]) & (fr[1:] - fr[:-1] == 1)):
            if keep_runs is not None and not (tm[i] in keep_runs and tm[i + 1] in keep_runs):
                continue
            total += 1
            cid = cells[i + 1]
            b = found_b.get(cid, np.array([]))
            near = b[np.abs(b - fr[i + 1]) <= tol]
            if len(near):
                hits += 1
                matched_found.update((cid, int(x)) for x in near)
    # boundaries of the found runs not explained by a true switch
    spurious = n_found - len(matched_found)
    return {
        "true_switches": total,
        "switch_recall": hits / total if total else np.nan,
        "found_boundaries": n_found,
        "spurious_boundaries": spurious / n_found if n_found else 0.0,
    }


# ----------------------------------------------------------------------------- suite scores


def run_share_scores(
    runs: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    min_run_frames: int = 10,
) -> dict[str, float]:
    """Share of runs per swim mode, found vs truth, in percent of runs.

    Found runs: ``runs.csv`` rows of >= ``min_run_frames`` frames with a swim-mode label.
    True runs: truth runs with >= ``min_run_frames`` visible frames (the part a recording
    can show). ``run_share_max_diff_pp`` is the largest absolute difference over the modes,
    in percentage points (NaN when either side has no run).
    """
    vis = truth[truth["visible"].astype(bool)]
    n_vis = vis.groupby("run_id").size()
    t_mode = vis.groupby("run_id")["mode"].first()[n_vis[n_vis >= min_run_frames].index]
    if len(runs):
        f_mode = runs.loc[
            (runs["n_frames"] >= min_run_frames) & runs["mode"].isin(SWIM_MODES), "mode"
        ]
    else:
        f_mode = pd.Series([], dtype=object)
    out: dict[str, float] = {"n_runs_truth": int(len(t_mode)), "n_runs_found": int(len(f_mode))}
    diffs = []
    for m in SWIM_MODES:
        st = 100.0 * float((t_mode == m).mean()) if len(t_mode) else np.nan
        sf = 100.0 * float((f_mode == m).mean()) if len(f_mode) else np.nan
        out[f"share_truth_{m}_pct"], out[f"share_found_{m}_pct"] = st, sf
        diffs.append(abs(sf - st))
    out["run_share_max_diff_pp"] = float(np.max(diffs)) if len(t_mode) and len(f_mode) else np.nan
    return out


def _inside(x: pd.Series, y: pd.Series, field_um: tuple[float, float], inset_um: float):
    h, w = field_um
    return (x >= inset_um) & (y >= inset_um) & (x <= w - inset_um) & (y <= h - inset_um)


def score_analysis(
    result,
    truth: pd.DataFrame,
    *,
    field_um: tuple[float, float] | None = None,
    max_dist_um: float = 1.0,
    min_run_frames: int = 10,
    body_inset_um: float = 1.5,
    bundle_inset_um: float = 2.0,
) -> dict[str, float]:
    """The suite's figures for one pipeline result against the truth.

    Parameters
    ----------
    result : bacttrack.pipeline.Analysis
        What :func:`bacttrack.pipeline.analyse` returned (``frames``, ``runs``).
    truth : DataFrame
        Truth per cell and frame (``bacttrack.synth`` ``frames``).
    field_um : (float, float), optional
        (height, width) of the field of view in µm (from ``pixel 0`` to the last pixel
        centre). With it, the recall counts only bodies whose centre lies
        ``body_inset_um`` inside the field, and the paired fraction only cell-frames whose
        true bundle centre lies ``bundle_inset_um`` inside: the detector drops objects cut
        by the image border, so no analysis can find or pair those.

    Returns
    -------
    dict
        ``body_recall`` (visible in-focus truth cell-frames with a found body within
        ``max_dist_um``), ``paired_fraction`` (in-focus matched cell-frames with a bundle
        partner), ``own_bundle`` (of those paired, the frames with the cell's own bundle;
        ``own_bundle_all``: over every paired matched frame, out of focus too),
        ``bundle_error_median_um``, ``bundle_within_0_5um`` and ``p_len_error_median_um``
        (where the paired bundle lies, same frames; :func:`bundle_position_scores`),
        ``frame_accuracy`` (per-frame mode over paired in-focus frames), ``run_accuracy``
        (label of runs >= ``min_run_frames`` vs the true mode of most of their frames),
        ``encounter_share``, ``paired_fraction_apart|encounter`` and
        ``own_bundle_apart|encounter`` (the two figures split by encounters with other
        cells; :func:`encounter_scores`),
        ``swaps_per_1000``, ``fragments_per_1000``, ``identity_per_1000`` (their sum, per
        1000 matched cell-frames; :func:`identity_switches` with ``persistent=True``), the
        run shares (:func:`run_share_scores`), the counts behind them, and per true mode
        ``paired_fraction_<mode>`` and ``frame_accuracy_<mode>`` (diagnostics).
    """
    frames, runs = result.frames, result.runs
    det_kw: dict = {"max_dist_um": max_dist_um}
    if field_um is not None:
        det_kw.update(field_um=field_um, inset_um=body_inset_um)
    body = detection_scores(frames, truth, xy=("x_um", "y_um"), **det_kw)
    modes = mode_scores(frames, runs, truth, max_dist_um=max_dist_um, min_run_frames=min_run_frames)
    mf = _matched_frames(frames, truth, max_dist_um)
    focus = mf[mf["in_focus"].astype(bool)]
    if field_um is not None:
        focus = focus[_inside(focus["tflag_x_um"], focus["tflag_y_um"], field_um, bundle_inset_um)]
    ident = identity_switches(
        frames.rename(columns={"cell_id": "track_id"}),
        truth,
        max_dist_um=max_dist_um,
        persistent=True,
    )
    vis_focus = truth["visible"].astype(bool) & truth["in_focus"].astype(bool)
    out: dict[str, float] = {
        "body_recall": body["recall"],
        "body_rmse_um": body["rmse_isolated_um"],
        "paired_fraction": float(focus["flag_x_um"].notna().mean()) if len(focus) else np.nan,
        # own bundle over the frames the paired fraction and frame labels are scored on
        # (in focus, bundle inside the field); over every paired frame as own_bundle_all
        "own_bundle": own_bundle_fraction(focus, truth),
        # where the paired bundle lies: P's own accuracy, which frame labels hide (a bundle
        # split in two still gives the right label with a P 0.8 µm short)
        **bundle_position_scores(focus),
        "own_bundle_all": modes["own_bundle"],
        # the same two figures split by encounters (another cell's body within
        # ENCOUNTER_UM of the body, or its bundle of the bundle): where pairing fails
        **encounter_scores(focus, truth),
        "frame_accuracy": modes["frame_accuracy"],
        "run_accuracy": modes["run_accuracy"],
        "unknown_runs": modes["unknown_runs"],
        "n_runs_scored": modes["n_runs_scored"],
        "swaps_per_1000": ident["swaps_per_1000"],
        "fragments_per_1000": ident["fragments_per_1000"],
        "identity_per_1000": ident["per_1000"],
        "matched_cell_frames": ident["cell_frames"],
        "pairable_cell_frames": len(focus),
        "truth_in_focus_cell_frames": int(vis_focus.sum()),
        "truth_cells_visible": int(truth.loc[truth["visible"].astype(bool), "cell_id"].nunique()),
    }
    # where it goes wrong: pairing and labels per true mode (diagnostics, no targets)
    lab = focus[focus["flag_x_um"].notna() & (focus["mode"] != "unknown")]
    for m in ("push", "pull", "wrapped"):
        fm, lm = focus[focus["truth_mode"] == m], lab[lab["truth_mode"] == m]
        out[f"paired_fraction_{m}"] = float(fm["flag_x_um"].notna().mean()) if len(fm) else np.nan
        out[f"frame_accuracy_{m}"] = float((lm["mode"] == m).mean()) if len(lm) else np.nan
    out.update(run_share_scores(runs, truth, min_run_frames=min_run_frames))
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in out.items()}


def encounter_scores(focus: pd.DataFrame, truth: pd.DataFrame) -> dict[str, float]:
    """Paired fraction and own bundle of the cells away from others and of those in an
    encounter (:func:`apart_from_others` at :data:`bacttrack.quality.ENCOUNTER_UM`).

    ``encounter_share`` is the share of ``focus`` rows in an encounter;
    ``paired_fraction_apart``, ``own_bundle_apart``, ``paired_fraction_encounter`` and
    ``own_bundle_encounter`` are the two figures over each part (NaN where empty).
    """
    from .quality import ENCOUNTER_UM

    apart = apart_from_others(focus, truth, within_um=ENCOUNTER_UM)
    out: dict[str, float] = {"encounter_share": float(1 - apart.mean()) if len(apart) else np.nan}
    for name, sel in (("apart", apart), ("encounter", ~apart)):
        part = focus[sel]
        paired = part["flag_x_um"].notna()
        out[f"paired_fraction_{name}"] = float(paired.mean()) if len(part) else np.nan
        out[f"own_bundle_{name}"] = own_bundle_fraction(part, truth)
    return out


def check_targets(scores: dict[str, float], targets: str) -> dict[str, dict]:
    """Each target of class ``targets`` with the value reached and whether it passes.

    A NaN figure (nothing to score) does not pass.
    """
    from .synth.conditions import TARGETS

    out = {}
    for metric, (op, bound) in TARGETS[targets].items():
        v = scores.get(metric, np.nan)
        ok = bool(np.isfinite(v) and (v >= bound if op == ">=" else v <= bound))
        out[metric] = {"op": op, "bound": bound, "value": v, "pass": ok}
    return out


def scored_run_frames(fps: float) -> int:
    """Frames a run needs to be scored: 10 at the paper's 100 frames/s, 0.1 s at any rate."""
    return max(2, int(round(10 * fps / 100.0)))


def score_recording(rec, *, params=None, workdir=None) -> tuple[dict[str, float], object]:
    """Write a synthetic recording to a TIFF, run the pipeline on it, score it.

    The flow drift given to the pipeline is the scene's own (as a calibration would
    measure it). Runs are scored from 0.1 s on (10 frames at 100 frames/s, 20 at 200).
    Returns ``(scores, analysis)``; ``scores`` also holds the stage times.
    """
    import tempfile
    import time
    from pathlib import Path

    from .drift import Drift
    from .params import PipelineParams
    from .pipeline import analyse, open_input
    from .synth import write_recording

    params = params or PipelineParams()
    with tempfile.TemporaryDirectory(prefix="bacttrack-suite-", dir=workdir) as tmp:
        t0 = time.perf_counter()
        paths = write_recording(rec, Path(tmp) / "scene")
        t1 = time.perf_counter()
        recording = open_input(paths["tif"], params=params.stack)
        drift = Drift(vx_um_s=float(rec.drift_um_s[0]), vy_um_s=float(rec.drift_um_s[1]))
        result = analyse(recording, params=params, drift=drift, with_stats=False)
        t2 = time.perf_counter()
    ny, nx = rec.shape
    field = ((ny - 1) * rec.pixel_size_um, (nx - 1) * rec.pixel_size_um)
    scores = score_analysis(
        result, rec.frames, field_um=field, min_run_frames=scored_run_frames(rec.fps)
    )
    scores["write_s"], scores["pipeline_s"] = t1 - t0, t2 - t1
    return scores, result


def score_condition(
    name: str,
    *,
    quick: bool = False,
    seed: int = 0,
    params=None,
    workdir=None,
    keep=None,
    **overrides,
) -> dict:
    """Draw suite condition ``name``, run the pipeline on it and score it against truth.

    Parameters
    ----------
    name : str
        A name of :data:`bacttrack.synth.conditions.CONDITIONS`.
    quick : bool
        The small version (256² x 60 frames instead of 512² x 200).
    seed : int
        Seed of the scene.
    params : bacttrack.params.PipelineParams, optional
        Pipeline parameters (default: the defaults).
    workdir : path, optional
        Folder for the temporary TIFF (default: the system's temporary folder).
    keep : path, optional
        Folder to keep the analysis in for a closer look: ``<name>_frames.csv``,
        ``<name>_runs.csv`` and the truth ``<name>_truth_frames.csv``.
    **overrides
        SceneSpec fields applied on top of the condition (e.g. ``n_frames=40``).

    Returns
    -------
    dict
        ``condition``, ``description``, ``quick``, ``seed``, ``target_class``, ``scores``
        (see :func:`score_analysis`), ``targets`` (see :func:`check_targets`) and
        ``pass`` (every target met; None for a condition without targets).
    """
    import time

    from .synth import draw_recording
    from .synth.conditions import CONDITIONS, condition_spec

    spec = condition_spec(name, quick=quick, **overrides)
    t0 = time.perf_counter()
    rec = draw_recording(scene=spec, seed=seed, render=False)
    synth_s = time.perf_counter() - t0
    scores, result = score_recording(rec, params=params, workdir=workdir)
    if keep is not None:
        from pathlib import Path

        from ._io import write_csv

        Path(keep).mkdir(parents=True, exist_ok=True)
        write_csv(result.frames, Path(keep) / f"{name}_frames.csv")
        write_csv(result.runs, Path(keep) / f"{name}_runs.csv")
        write_csv(rec.frames, Path(keep) / f"{name}_truth_frames.csv")
    scores["synth_s"] = synth_s
    cond = CONDITIONS[name]
    targets = check_targets(scores, cond.targets)
    return {
        "condition": name,
        "description": cond.description,
        "quick": bool(quick),
        "seed": int(seed),
        "shape": list(spec.shape),
        "n_frames": int(spec.n_frames),
        "cells_per_512": cond.cells_per_512,
        "n_slots": int(rec.params["n_slots"]),
        "target_class": cond.targets,
        "scores": scores,
        "targets": targets,
        "pass": all(t["pass"] for t in targets.values()) if targets else None,
    }
