"""Co-motion of a body and a bundle: the pairing's evidence over time (see :mod:`bacttrack.pair`).

A cell's bundle moves with its body: P = bundle - body changes between frames only by
localisation noise and the cell's slow turning. A neighbour's bundle that happens to lie
beside the body moves with the neighbour, so P changes by the two cells' relative
displacement, about ``v x lag`` for swimmers of speed ``v``. One frame's geometry cannot
tell a lone bundle at the right distance from a neighbour's, which is why a crowded field
or a round (defocused, tilted) body left so many frames unpaired; the change of P over
``lag`` frames, along the body track and the bundle track, can.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["co_motion_ll", "swim_step_um"]

#: Spread (µm, per axis) of the change of a cell's own P over the lag (50 ms by default,
#: at any frame rate): localisation, plus the cell's turning, which moves the bundle by
#: |P| x the angle turned. Own pairs of the suite's scenes over 5 frames at 100 frames/s:
#: median |dP| 0.10 µm for wrapped bundles (|P| < 1 µm), 0.36-0.40 µm at |P| 2.5-3.5 µm
#: (a 2-D normal of sigma s has median 1.18 s).
OWN_SIGMA_UM = 0.08
OWN_TURN_RAD = 0.11
#: Share of a cell's own frames whose P jumps anyway (a detector glitch, a split blob, a
#: reversal): the own model is mixed with the neighbour's.
OUTLIER_SHARE = 0.2
#: The least a candidate is given: a jump of P may be one of the tracks at f +- lag
#: taking another object, not this pair's fault. Suite, 13 strict conditions and
#: crowded_120, seeds 0-2: without it (log 0.2 = -1.6) crowded_120 lost 1.7 points of
#: paired frames; at 0 (evidence for, never against) own bundle gained half as much.
FLOOR_LL = -0.7


def swim_step_um(red: pd.DataFrame, lag: int, *, radius_um: float = 7.2) -> float:
    """Spread (µm, per axis) of how two bodies within ``radius_um`` of each other move
    against each other over ``lag`` frames: the median change of their separation / 1.18
    (a 2-D normal of sigma s has median 1.18 s). A neighbour's bundle moves like the
    neighbour, so this is how far it moves against a body; a flow that carries both
    alike, or a shear, enters only as far as it separates neighbours."""
    from scipy.spatial import cKDTree

    fr, tid = red["frame"].to_numpy(), red["track_id"].to_numpy()
    if not len(red):
        return 0.0
    later = _lookup(tid, fr, tid, fr + lag)
    ok = later >= 0
    xy = red[["x_um", "y_um"]].to_numpy(float)
    pts = np.column_stack([xy[ok], fr[ok] * (10.0 * radius_um)])
    if len(pts) < 2:
        return 0.0
    pairs = cKDTree(pts).query_pairs(radius_um, output_type="ndarray")
    if not len(pairs):
        return 0.0
    idx, nxt = np.flatnonzero(ok), later[ok]
    i, j = pairs[:, 0], pairs[:, 1]
    change = (xy[nxt[i]] - xy[nxt[j]]) - (xy[idx[i]] - xy[idx[j]])
    return float(np.median(np.hypot(*change.T)) / 1.18)


def _lookup(track: np.ndarray, frame: np.ndarray, q_track: np.ndarray, q_frame: np.ndarray):
    """Row of each (q_track, q_frame) in (track, frame) (unique pairs), or -1."""
    if not len(track):
        return np.full(len(q_track), -1)
    span = int(max(frame.max(), q_frame.max())) + 1
    key = track.astype(np.int64) * span + frame
    order = np.argsort(key, kind="stable")
    sk = key[order]
    qk = q_track.astype(np.int64) * span + q_frame
    pos = np.clip(np.searchsorted(sk, qk), 0, len(sk) - 1)
    hit = (sk[pos] == qk) & (q_frame >= 0)
    return np.where(hit, order[pos], -1)


def co_motion_ll(
    red: pd.DataFrame,
    green: pd.DataFrame,
    ri: np.ndarray,
    gj: np.ndarray,
    d: np.ndarray,
    *,
    lag: int,
    neighbour_um: float,
) -> np.ndarray:
    """Log-likelihood ratio of each candidate's P staying put over ``lag`` frames.

    For candidate (body row ``ri``, bundle row ``gj``) of frame f, P is compared with P of
    the same body track and the same bundle track at f - lag and f + lag, where both are
    there (``d``: the candidates' |P|; ``neighbour_um``: :func:`swim_step_um` of the
    recording, the neighbour model's spread). Each change dP is scored under "own" (normal of
    :data:`OWN_SIGMA_UM` and :data:`OWN_TURN_RAD` x |P| per axis, mixed with
    :data:`OUTLIER_SHARE` of the neighbour model) against "a neighbour's" (normal of how far
    neighbouring bodies move against each other over the lag, :func:`swim_step_um`, at
    least 2 x the own spread, so that a field of slow cells gets no evidence either way);
    the two sides are averaged. A candidate with neither side gets 0.

    Returns one value per candidate, at least :data:`FLOOR_LL`.
    """
    n = len(ri)
    out = np.zeros(n)
    if n == 0 or lag < 1:
        return out
    s_own = np.hypot(OWN_SIGMA_UM, OWN_TURN_RAD * np.asarray(d, float))
    s_rand = np.maximum(np.nan_to_num(neighbour_um), 2.0 * s_own)
    rt, rf = red["track_id"].to_numpy(), red["frame"].to_numpy()
    gt, gf = green["track_id"].to_numpy(), green["frame"].to_numpy()
    rxy, gxy = red[["x_um", "y_um"]].to_numpy(float), green[["x_um", "y_um"]].to_numpy(float)
    p0 = gxy[gj] - rxy[ri]
    total, count = np.zeros(n), np.zeros(n)
    for step in (-lag, lag):
        f = rf[ri] + step
        rk = _lookup(rt, rf, rt[ri], f)
        gk = _lookup(gt, gf, gt[gj], f)
        ok = (rk >= 0) & (gk >= 0)
        if not ok.any():
            continue
        dp2 = np.sum((gxy[gk[ok]] - rxy[rk[ok]] - p0[ok]) ** 2, axis=1)
        # 2-D normal log densities (the 1 / 2 pi cancels)
        so, sr = s_own[ok], s_rand[ok]
        own = -np.log(so**2) - 0.5 * dp2 / so**2
        rand = -np.log(sr**2) - 0.5 * dp2 / sr**2
        mixed = np.logaddexp(np.log1p(-OUTLIER_SHARE) + own, np.log(OUTLIER_SHARE) + rand)
        total[ok] += mixed - rand
        count[ok] += 1
    return np.maximum(np.where(count > 0, total / np.maximum(count, 1), 0.0), FLOOR_LL)
