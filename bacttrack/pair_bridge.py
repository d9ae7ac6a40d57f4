"""Bridging in the paired table: the frames a body or its bundle was not detected.

Three steps of :func:`bacttrack.pair.pair_tracks` that add or fill rows after the
assignment, on the table sorted by ``cell_id, frame``:

- :func:`interpolate_body_gaps`: rows for the frames inside a body track's short gaps
  (``body_interpolated``), never paired with a detection;
- :func:`fill_bundle_gaps`: the bundle interpolated over a detector dropout of its track;
- :func:`carry_bundle`: P carried in the body's frame over longer unpaired stretches.

numpy and pandas only; the pairing's candidates and assignment live in
:mod:`bacttrack.pair`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["carry_bundle", "fill_bundle_gaps", "interpolate_body_gaps"]


def fill_bundle_gaps(paired: pd.DataFrame, green: pd.DataFrame, *, max_gap_frames: int):
    """Interpolate the bundle over short detector dropouts of a paired bundle track.

    Where a body is paired with the same bundle track before and after a gap of at most
    ``max_gap_frames`` frames, and that bundle track has no detection inside the gap (it
    was missed, not given to another body), the bundle position is interpolated
    linearly and the rows are marked ``flag_interpolated``.
    """
    out = paired.copy()
    has = np.flatnonzero(out["flag_x_um"].notna().to_numpy())
    if len(has) < 2:
        return out
    cell = out["cell_id"].to_numpy()
    frame = out["frame"].to_numpy()
    gid = out["green_track_id"].to_numpy(dtype=float, na_value=np.nan)
    i, j = has[:-1], has[1:]
    gap = frame[j] - frame[i] - 1
    cand = (cell[i] == cell[j]) & (gid[i] == gid[j]) & (gap >= 1) & (gap <= max_gap_frames)
    if not cand.any():
        return out
    gk = np.sort(green["track_id"].to_numpy() * (int(frame.max()) + 2) + green["frame"].to_numpy())
    span = int(frame.max()) + 2
    fx, fy = out["flag_x_um"].to_numpy().copy(), out["flag_y_um"].to_numpy().copy()
    interp = out["flag_interpolated"].to_numpy().copy()
    gid_out = out["green_track_id"].copy()
    for a, b in zip(i[cand], j[cand], strict=True):
        g = int(gid[a])
        lo = np.searchsorted(gk, g * span + frame[a] + 1)
        hi = np.searchsorted(gk, g * span + frame[b])
        if hi > lo:  # the bundle was detected in the gap: not a dropout
            continue
        rows = np.arange(a + 1, b)
        w = (frame[rows] - frame[a]) / (frame[b] - frame[a])
        fx[rows] = fx[a] + w * (fx[b] - fx[a])
        fy[rows] = fy[a] + w * (fy[b] - fy[a])
        interp[rows] = True
        gid_out.iloc[rows] = g
    return out.assign(flag_x_um=fx, flag_y_um=fy, flag_interpolated=interp, green_track_id=gid_out)


def interpolate_body_gaps(
    paired: pd.DataFrame, *, max_gap_frames: int
) -> tuple[pd.DataFrame, np.ndarray]:
    """Rows for the frames inside a body track's gaps of at most ``max_gap_frames``.

    Gap closing joins a track across frames in which the body was not detected (hidden
    under a neighbour's blob, out of focus, missed). Over a gap of up to 10 frames the
    straight line between its two ends lies within 1 µm of the true body in 98-100 % of
    the frames of the validation suite, so those frames get rows, ``body_interpolated``
    True, unpaired (the bundles beside a hidden body are as likely a neighbour's):
    :func:`fill_bundle_gaps` and :func:`carry_bundle` may bridge their bundle as for any
    unpaired frame.

    Parameters
    ----------
    paired : DataFrame
        Rows sorted by ``cell_id, frame`` with the :data:`bacttrack.pair.PAIRED_COLUMNS` but
        ``body_interpolated``.

    Returns
    -------
    paired : DataFrame
        With the new rows, sorted again, and ``body_interpolated``.
    new : (N,) bool ndarray
        Which rows are new.
    """
    out = paired.assign(body_interpolated=False)
    cell, frame = out["cell_id"].to_numpy(), out["frame"].to_numpy()
    gap = frame[1:] - frame[:-1] - 1
    i = np.flatnonzero((cell[1:] == cell[:-1]) & (gap >= 1) & (gap <= max_gap_frames))
    if max_gap_frames <= 0 or not len(i):
        return out, np.zeros(len(out), dtype=bool)
    n = gap[i]
    src = np.repeat(i, n)
    step = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n) + 1
    w = step / np.repeat(n + 1, n)
    x, y = out["x_um"].to_numpy(float), out["y_um"].to_numpy(float)
    new = pd.DataFrame(
        {
            "cell_id": cell[src],
            "frame": frame[src] + step,
            "x_um": x[src] + w * (x[src + 1] - x[src]),
            "y_um": y[src] + w * (y[src + 1] - y[src]),
            "green_track_id": pd.array([pd.NA] * len(src), dtype="Int64"),
            "flag_x_um": np.nan,
            "flag_y_um": np.nan,
            "pair_ambiguous": False,
            "flag_interpolated": False,
            "body_interpolated": True,
        }
    )
    extra = [c for c in out.columns if c not in new.columns]
    for c in extra:  # e.g. the private columns of pair_tracks
        new[c] = np.zeros(len(new), dtype=out[c].dtype) if out[c].dtype == bool else np.nan
    both = pd.concat([out, new[out.columns]], ignore_index=True)
    both = both.sort_values(["cell_id", "frame"], kind="stable").reset_index(drop=True)
    return both, both["body_interpolated"].to_numpy(bool)


def _rotate(px: np.ndarray, py: np.ndarray, deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.radians(deg)
    c, s = np.cos(t), np.sin(t)
    return c * px - s * py, s * px + c * py


def _axis_turn(to_deg: np.ndarray, from_deg: np.ndarray) -> np.ndarray:
    """Turn of the body axis (an angle mod 180°) in (-90°, 90°]; 0 where unknown."""
    d = (np.asarray(to_deg, float) - from_deg + 90.0) % 180.0 - 90.0
    return np.nan_to_num(d)


def carry_bundle(
    paired: pd.DataFrame,
    orientation_deg: np.ndarray | None,
    *,
    max_gap_frames: int,
    agree_um: float,
    held: np.ndarray | None = None,
) -> pd.DataFrame:
    """Carry the bundle over longer gaps in the body's own frame of reference.

    A bundle stays at its pole (a push/pull reversal flips the velocity, not P), so
    where a cell is paired before and after a stretch of at most ``max_gap_frames``
    unpaired frames (a bundle merged with a neighbour's, missed out of focus, or given
    to another body), P of each side is turned with the body axis and the two are
    blended linearly. The body axis turns from its angle at the last pair to its angle
    at the next at a steady rate; the angles measured inside the gap are not used, as
    there the body is most often merged with a neighbour's. The gap is filled only when
    the two sides agree: P of the frame before, turned to the frame after, lies within
    ``agree_um`` of P there (no wrapping or unwrapping, no pole change inside). Filled
    rows are marked ``flag_interpolated`` and keep an empty ``green_track_id`` (no
    detection was seen there); nothing is extrapolated past a track's first or last
    pair.

    Parameters
    ----------
    paired : DataFrame
        :func:`pair_tracks` rows sorted by ``cell_id, frame``.
    orientation_deg : (N,) float ndarray or None
        Body axis angle of every row (NaN where unknown; None: no turning). Only the
        paired rows' angles are used.
    held : (N,) bool ndarray, optional
        Rows to leave unpaired whatever their neighbours (e.g. merged bodies).
    """
    fx = paired["flag_x_um"].to_numpy(float).copy()
    has = np.isfinite(fx)
    if has.all() or has.sum() < 2:
        return paired
    fy = paired["flag_y_um"].to_numpy(float).copy()
    bx, by = paired["x_um"].to_numpy(float), paired["y_um"].to_numpy(float)
    cell, frame = paired["cell_id"].to_numpy(), paired["frame"].to_numpy()
    ori = np.zeros(len(fx)) if orientation_deg is None else np.asarray(orientation_deg, float)
    px, py = fx - bx, fy - by
    idx = np.flatnonzero(has)
    a, b = idx[:-1], idx[1:]
    gap = frame[b] - frame[a] - 1
    ok = (cell[a] == cell[b]) & (b - a > 1) & (gap <= max_gap_frames)
    turn = _axis_turn(ori[b], ori[a])
    qx, qy = _rotate(px[a], py[a], turn)
    ok &= np.hypot(qx - px[b], qy - py[b]) <= agree_um
    interp = paired["flag_interpolated"].to_numpy(bool).copy()
    for k in np.flatnonzero(ok):
        i, j = a[k], b[k]
        rows = np.arange(i + 1, j)  # unpaired: i and j are consecutive pairs
        if held is not None:
            rows = rows[~held[rows]]
        w = (frame[rows] - frame[i]) / (frame[j] - frame[i])
        # the turn from one end to the other, spread linearly over the gap: the rows'
        # own axis is most often a merged blob's (an encounter is why the cell is
        # unpaired), which turned P by up to 90 degrees
        ax, ay = _rotate(px[i], py[i], w * turn[k])
        cx, cy = _rotate(px[j], py[j], -(1 - w) * turn[k])
        fx[rows] = bx[rows] + (1 - w) * ax + w * cx
        fy[rows] = by[rows] + (1 - w) * ay + w * cy
        interp[rows] = True
    return paired.assign(flag_x_um=fx, flag_y_um=fy, flag_interpolated=interp)
