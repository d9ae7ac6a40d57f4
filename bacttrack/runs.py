"""Split each cell's trajectory into runs, then label every run.

A cell's rows (sorted by frame) are cut into runs *before* any run's mode is decided, at:

1. **Gaps**: more than ``max_gap_frames`` frames missing between consecutive rows. Gaps cut
   first; the two criteria below work inside each gap-free segment.
2. **Turns and reversals** of v_rel: at every frame ``f`` the mean velocity over the
   ``W = turn_window_frames`` frames before (``f - G - W .. f - G - 1``) is compared with the
   mean over the ``W`` frames from ``f + G`` on, where ``G = turn_guard_frames`` (default 2)
   leaves out the frames whose windowed velocity straddles the turn (the velocity fit of
   :func:`bacttrack.modes.add_velocity` smears a kink over +-2 frames, which would pull the
   two means towards each other); each window needs at least
   ``min(2, W)`` usable velocities (finite and not labelled ``passive``: a passive cell's
   direction is noise). Where the angle between the two means exceeds
   ``reversal_angle_deg``, consecutive such frames form one turn, and the run is cut at the
   middle of the frames of that stretch where the change ``|mean_after - mean_before|`` is
   within 90 % of its largest value. (The angle itself saturates at 180° over the whole
   window of a reversal, so its maximum is ill-defined; the change of a clean kink is flat
   over ``2 * G + 1`` frames centred on the turning frame, so its first maximum cuts early.)
3. **Persistent label changes**: the per-frame labels other than ``unknown`` are run-length
   encoded and smoothed: repeatedly, the shortest block shorter than ``min_label_frames``
   takes the label of its longer neighbour (the earlier one on ties) and merges with it,
   until every block is at least ``min_label_frames`` long. A cut is made at the first
   frame of every remaining block. Flickers shorter than ``min_label_frames`` therefore
   never cut a run; ``unknown`` frames never cut one either. A label cut within
   ``turn_window_frames`` frames of a turn cut is dropped (the turn cut locates the same
   event, e.g. a reversal that turns a pusher into a puller).

4. **Brief reversals**: where :func:`bacttrack.modes.add_velocity` found a reversal shorter
   than its velocity window (its private column ``_run_cut``, consumed here), runs start
   after each of its two turning frames.

A gap cut is undone where the cell was only lost for a while: two runs either side of a
gap of at most ``max_bridge_frames`` frames, with the same label and mean velocities within
``reversal_angle_deg`` of each other, are one run (:func:`bridge_gaps`).

Each run is then labelled with the majority of its frames' labels other than ``unknown``
(ties go to the first of push, pull, wrapped, passive; ``unknown`` if it has fewer than
``min_labelled_frames`` such frames: one paired frame at a run's edge is no evidence);
``mode_agreement`` is the fraction of its observed frames whose per-frame mode equals the run
label. ``n_frames = end_frame - start_frame + 1`` (frames spanned, including short gaps;
``n_observed`` counts the rows whose body was detected, not ``body_interpolated`` over a
gap of its track; ``mode_agreement`` is over those, and so is ``encounter_fraction``, the
share with another cell's body within 2.5 µm: :func:`bacttrack.quality.encounter_rows`),
``duration_s = n_frames / fps``,
``speed_um_s`` is the mean per-frame speed. Runs with ``n_frames < min_run_frames`` are
dropped and their frames get an empty ``run_id``. Run ids are 0..n-1 in order of
``cell_id, start_frame``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._schema import MODES, require_columns, shifted_rows
from ._schema import RUN_TABLE_COLUMNS as RUN_COLUMNS
from .modes import RUN_CUT_COLUMN
from .params import RunParams
from .quality import encounter_rows

_UNKNOWN = MODES.index("unknown")
_PASSIVE = MODES.index("passive")
# a turn is cut at the middle of the rows whose velocity change is within this fraction
# of the turn's largest (turn_cuts)
PLATEAU_FRACTION = 0.9


def _mode_codes(mode: pd.Series) -> np.ndarray:
    codes = pd.Categorical(mode.astype(object).fillna("unknown"), categories=list(MODES)).codes
    return np.where(codes < 0, _UNKNOWN, codes).astype(np.int64)


def _window_means(
    seg: np.ndarray, frame: np.ndarray, vx: np.ndarray, vy: np.ndarray, offsets: range
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sx = np.zeros(len(frame))
    sy = np.zeros(len(frame))
    n = np.zeros(len(frame))
    for k in offsets:
        j = shifted_rows(seg, frame, k)
        ok = j >= 0
        js = np.where(ok, j, 0)
        ok &= np.isfinite(vx[js]) & np.isfinite(vy[js])
        sx += np.where(ok, vx[js], 0.0)
        sy += np.where(ok, vy[js], 0.0)
        n += ok
    with np.errstate(invalid="ignore", divide="ignore"):
        return sx / n, sy / n, n


def turn_cuts(
    seg: np.ndarray, frame: np.ndarray, vx: np.ndarray, vy: np.ndarray, params: RunParams
) -> np.ndarray:
    """Rows (positions) where a turn or reversal starts a new run.

    Parameters
    ----------
    seg : numpy.ndarray
        Gap-free segment code per row (rows sorted by segment, frame).
    frame : numpy.ndarray
        Frame per row.
    vx, vy : numpy.ndarray
        Relative velocity per row; NaN where it must not be used.
    params : RunParams
        ``turn_window_frames`` and ``reversal_angle_deg``.

    Returns
    -------
    numpy.ndarray
        Sorted row positions of the cuts.
    """
    w, g = params.turn_window_frames, params.turn_guard_frames
    bx, by, nb = _window_means(seg, frame, vx, vy, range(-g - w, -g))
    ax, ay, na = _window_means(seg, frame, vx, vy, range(g, g + w))
    angle = np.degrees(np.abs(np.arctan2(bx * ay - by * ax, bx * ax + by * ay)))
    need = min(2, w)
    cand = (nb >= need) & (na >= need) & (angle > params.reversal_angle_deg)
    if not cand.any():
        return np.empty(0, dtype=np.int64)
    change = np.hypot(ax - bx, ay - by)
    new_stretch = cand & ~np.r_[False, cand[:-1] & (seg[1:] == seg[:-1])]
    stretch = np.cumsum(new_stretch)
    rows = np.flatnonzero(cand)
    # a clean kink gives a plateau of 2 * guard + 1 rows of equal change centred on the
    # turning frame: cut at the middle of the rows within PLATEAU_FRACTION of the maximum
    st = stretch[rows]
    top = pd.Series(change[rows]).groupby(st).transform("max").to_numpy()
    near = rows[change[rows] >= PLATEAU_FRACTION * top]
    g_near = pd.Series(near).groupby(stretch[near])
    mid = ((g_near.min() + g_near.max()) // 2).to_numpy(np.int64)
    return np.sort(mid)


def smooth_blocks(labels: np.ndarray, min_len: int) -> np.ndarray:
    """Start positions of label blocks after run-length smoothing (see module docstring).

    Parameters
    ----------
    labels : numpy.ndarray
        Integer label per (known) frame, in order.
    min_len : int
        Shortest block that survives.

    Returns
    -------
    numpy.ndarray
        Start positions (into ``labels``) of the blocks after the first.
    """
    if len(labels) == 0:
        return np.empty(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
    lens = np.diff(np.r_[starts, len(labels)])
    vals = labels[starts].copy()
    while len(lens) > 1 and lens.min() < min_len:
        k = int(np.argmin(lens))
        if k == 0:
            vals[k] = vals[1]
        elif k == len(lens) - 1 or lens[k - 1] >= lens[k + 1]:
            vals[k] = vals[k - 1]
        else:
            vals[k] = vals[k + 1]
        keep = np.r_[True, vals[1:] != vals[:-1]]
        lens = np.bincount(np.cumsum(keep) - 1, weights=lens).astype(np.int64)
        starts, vals = starts[keep], vals[keep]
    return starts[1:]


def label_cuts(seg: np.ndarray, codes: np.ndarray, min_len: int) -> np.ndarray:
    """Rows (positions) where a persistent label change starts a new run.

    Parameters
    ----------
    seg : numpy.ndarray
        Segment code per row (rows sorted by segment, frame).
    codes : numpy.ndarray
        Mode code per row (index into :data:`bacttrack.modes.MODES`).
    min_len : int
        ``min_label_frames``.

    Returns
    -------
    numpy.ndarray
        Row positions of the cuts.
    """
    known = np.flatnonzero(codes != _UNKNOWN)
    if len(known) == 0:
        return np.empty(0, dtype=np.int64)
    kseg = seg[known]
    bounds = np.flatnonzero(np.diff(kseg)) + 1
    cuts = [
        rows[smooth_blocks(codes[rows], min_len)] for rows in np.split(known, bounds) if len(rows)
    ]
    return np.concatenate(cuts) if cuts else np.empty(0, dtype=np.int64)


def _drop_near(cuts: np.ndarray, turns: np.ndarray, seg: np.ndarray, frame: np.ndarray, w: int):
    """Label cuts not within ``w`` frames of a turn cut of the same segment."""
    if len(turns) == 0 or len(cuts) == 0:
        return cuts
    span = int(frame.max()) + 2 * w + 2
    tkeys = np.sort(seg[turns] * span + frame[turns])
    ckeys = seg[cuts] * span + frame[cuts]
    pos = np.searchsorted(tkeys, ckeys)
    lo = np.abs(ckeys - tkeys[np.clip(pos - 1, 0, len(tkeys) - 1)])
    hi = np.abs(tkeys[np.clip(pos, 0, len(tkeys) - 1)] - ckeys)
    return cuts[np.minimum(lo, hi) > w]


def _marked(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """Bool array of ``n`` rows, True at the positions in ``a`` and in ``b``."""
    out = np.zeros(n, dtype=bool)
    out[a] = True
    out[b] = True
    return out


def _mean_vector(vx: np.ndarray, vy: np.ndarray) -> np.ndarray | None:
    ok = np.isfinite(vx) & np.isfinite(vy)
    return np.array([vx[ok].mean(), vy[ok].mean()]) if ok.any() else None


def bridge_gaps(
    run: np.ndarray,
    frame: np.ndarray,
    run_mode: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    gap_start: np.ndarray,
    *,
    params: RunParams,
) -> np.ndarray:
    """Rows where a gap cut is undone: the runs either side are one run seen twice.

    A detector loses a cell for a few frames (out of focus, a crossing) far more often
    than a cell switches mode and back while unseen, so a gap of at most
    ``max_bridge_frames`` between two runs of the same label (not ``unknown``) whose mean
    velocities over ``turn_window_frames`` rows either side differ by no more than
    ``reversal_angle_deg`` does not end the run.

    Parameters
    ----------
    run : numpy.ndarray
        Run code per row (rows sorted by cell, frame; codes consecutive).
    frame : numpy.ndarray
        Frame per row.
    run_mode : numpy.ndarray
        Label per run code.
    vx, vy : numpy.ndarray
        Relative velocity per row.
    gap_start : numpy.ndarray
        Bool per row: the row starts a run only because of a gap before it.
    params : RunParams
        ``max_bridge_frames``, ``turn_window_frames``, ``reversal_angle_deg``.

    Returns
    -------
    numpy.ndarray
        Row positions whose run start is undone.
    """
    rows = np.flatnonzero(gap_start)
    if params.max_bridge_frames <= params.max_gap_frames or len(rows) == 0:
        return np.empty(0, dtype=np.int64)
    rows = rows[frame[rows] - frame[rows - 1] - 1 <= params.max_bridge_frames]
    a, b = run_mode[run[rows - 1]], run_mode[run[rows]]
    rows = rows[(a == b) & (a != "unknown")]
    w = params.turn_window_frames
    keep = []
    for i in rows:
        lo = max(i - w, int(np.searchsorted(run, run[i - 1])))
        hi = min(i + w, int(np.searchsorted(run, run[i], side="right")))
        before, after = _mean_vector(vx[lo:i], vy[lo:i]), _mean_vector(vx[i:hi], vy[i:hi])
        if before is None or after is None:
            continue
        cross = before[0] * after[1] - before[1] * after[0]
        angle = np.degrees(abs(np.arctan2(cross, before @ after)))
        if angle <= params.reversal_angle_deg:
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def _run_table(
    run: np.ndarray,
    cell: np.ndarray,
    frame: np.ndarray,
    codes: np.ndarray,
    speed: np.ndarray,
    *,
    fps: float,
    min_known: int = 1,
    observed: np.ndarray | None = None,
    encounter: np.ndarray | None = None,
) -> pd.DataFrame:
    n_runs = int(run.max()) + 1
    counts = np.zeros((n_runs, len(MODES)), dtype=np.int64)
    np.add.at(counts, (run, codes), 1)
    known = counts[:, :_UNKNOWN]
    label = np.where(known.sum(axis=1) >= min_known, np.argmax(known, axis=1), _UNKNOWN)
    # rows whose body was interpolated over a gap vote like any (their bundle, if any, is
    # carried as for a detected body) but are not observed frames
    seen = counts
    if observed is not None:
        seen = np.zeros_like(counts)
        np.add.at(seen, (run[observed], codes[observed]), 1)
    n_obs = seen.sum(axis=1)
    met = np.full(n_runs, np.nan)
    if encounter is not None:
        hit = encounter if observed is None else encounter & observed
        met = np.bincount(run, weights=hit.astype(float), minlength=n_runs)
        with np.errstate(invalid="ignore", divide="ignore"):
            met = np.where(n_obs > 0, met / n_obs, np.nan)
    good = np.isfinite(speed)
    sp_sum = np.bincount(run, weights=np.where(good, speed, 0.0), minlength=n_runs)
    sp_n = np.bincount(run, weights=good.astype(float), minlength=n_runs)
    start = np.full(n_runs, np.iinfo(np.int64).max)
    end = np.full(n_runs, np.iinfo(np.int64).min)
    np.minimum.at(start, run, frame)
    np.maximum.at(end, run, frame)
    first = np.flatnonzero(np.r_[True, run[1:] != run[:-1]])
    n_frames = end - start + 1
    with np.errstate(invalid="ignore", divide="ignore"):
        speed_mean = np.where(sp_n > 0, sp_sum / sp_n, np.nan)
    return pd.DataFrame(
        {
            "cell_id": cell[first],
            "mode": np.asarray(MODES, dtype=object)[label],
            "start_frame": start,
            "end_frame": end,
            "n_frames": n_frames,
            "duration_s": n_frames / fps,
            "speed_um_s": speed_mean,
            "mode_agreement": seen[np.arange(n_runs), label] / np.maximum(n_obs, 1),
            "n_observed": n_obs,
            "encounter_fraction": met,
        }
    )


def _empty_runs() -> pd.DataFrame:
    dtypes = {"mode": "str", "duration_s": float, "speed_um_s": float, "mode_agreement": float}
    dtypes |= {"encounter_fraction": float}
    return pd.DataFrame({c: pd.Series(dtype=dtypes.get(c, np.int64)) for c in RUN_COLUMNS})


def split_runs(
    frames: pd.DataFrame, *, fps: float, params: RunParams
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Split trajectories into runs and label each run (criteria in the module docstring).

    Parameters
    ----------
    frames : pandas.DataFrame
        Per-frame table with ``cell_id, frame, vx_um_s, vy_um_s, mode`` (and
        ``speed_um_s``, else computed); one row per cell and frame.
    fps : float
        Frame rate.
    params : RunParams
        Splitting thresholds.

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        ``frames`` (same row order) with ``run_id`` (Int64, <NA> outside kept runs), and the
        runs table (``run_id, cell_id, mode, start_frame, end_frame, n_frames, duration_s,
        speed_um_s, mode_agreement, n_observed, encounter_fraction``).
    """
    require_columns(frames, ["cell_id", "frame", "vx_um_s", "vy_um_s", "mode"], "frames")
    if len(frames) == 0:
        out = frames.copy()
        out["run_id"] = pd.array([], dtype="Int64")
        return out, _empty_runs()
    cell_code = pd.factorize(frames["cell_id"], sort=True)[0]
    order = np.lexsort((frames["frame"].to_numpy(), cell_code))
    f = frames.iloc[order]
    cell = f["cell_id"].to_numpy()
    frame = f["frame"].to_numpy(np.int64)
    codes = _mode_codes(f["mode"])
    vx = f["vx_um_s"].to_numpy(float)
    vy = f["vy_um_s"].to_numpy(float)
    speed = f["speed_um_s"].to_numpy(float) if "speed_um_s" in f else np.hypot(vx, vy)
    observed = None
    if "body_interpolated" in f:
        observed = ~f["body_interpolated"].fillna(False).to_numpy(bool)
    # how much of the run the cell spent beside another (the self-check's encounter):
    # where the suite's pairing and identity errors are
    encounter = encounter_rows(f) if {"x_um", "y_um"} <= set(f.columns) else None

    new_cell = np.r_[True, cell[1:] != cell[:-1]]
    gap = np.r_[False, np.diff(frame) - 1 > params.max_gap_frames]
    seg = np.cumsum(new_cell | gap) - 1
    active = codes != _PASSIVE
    turns = turn_cuts(
        seg, frame, np.where(active, vx, np.nan), np.where(active, vy, np.nan), params
    )
    labels = _drop_near(
        label_cuts(seg, codes, params.min_label_frames),
        turns,
        seg,
        frame,
        params.turn_window_frames,
    )
    is_start = new_cell | gap
    is_start[turns] = True
    is_start[labels] = True
    if RUN_CUT_COLUMN in f:  # brief reversals (bacttrack.modes.brief_reversals)
        is_start |= f[RUN_CUT_COLUMN].fillna(False).to_numpy(bool)

    def table(run: np.ndarray) -> pd.DataFrame:
        return _run_table(
            run,
            cell,
            frame,
            codes,
            speed,
            fps=fps,
            min_known=params.min_labelled_frames,
            observed=observed,
            encounter=encounter,
        )

    run = np.cumsum(is_start) - 1
    runs = table(run)

    bridged = bridge_gaps(
        run,
        frame,
        runs["mode"].to_numpy(),
        vx,
        vy,
        gap & ~new_cell & ~_marked(turns, labels, len(run)),
        params=params,
    )
    if len(bridged):
        is_start[bridged] = False
        run = np.cumsum(is_start) - 1
        runs = table(run)
    keep = (runs["n_frames"] >= params.min_run_frames).to_numpy()
    new_id = np.full(len(runs), -1, dtype=np.int64)
    new_id[keep] = np.arange(int(keep.sum()))
    runs = runs[keep].reset_index(drop=True)
    runs.insert(0, "run_id", np.arange(len(runs), dtype=np.int64))

    rid = np.full(len(frames), -1, dtype=np.int64)
    rid[order] = new_id[run] if len(run) else rid[order]
    run_id = pd.array(rid, dtype="Int64")
    run_id[rid < 0] = pd.NA
    out = frames.drop(columns=[RUN_CUT_COLUMN], errors="ignore")
    out["run_id"] = run_id
    return out, runs[RUN_COLUMNS]
