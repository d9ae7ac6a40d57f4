"""Blobs of two bodies that touch, and where their two bodies lie.

Two cell bodies closer than about their width (side by side, or passing in a crowded
field) form one region whose filtered profile does not dip between them, so the split of
touching objects (:mod:`bacttrack.detect.objects`) keeps it whole. Such a blob is about
1.6 x the area and 2 x the integrated intensity of the recording's typical body, while
under 1 % of single bodies reach 1.4 x both (the validation suite's scenes, seed 0).

The halves are placed from the blob's second moments. Two bodies of the recording's
typical shape ``S`` (the median second moments of its single bodies, so nothing assumes a
cell size) at ``centre +- c`` with a shared orientation have the covariance
``S_rot + c c^T``. Its trace gives ``|c|``, its determinant the angle of ``c`` from the
blob's major axis, up to a sign: side by side (``c`` along the minor axis) and end to end
(along the major axis) have one answer; at an oblique angle the mirror image fits as
well, and the one whose centres lie nearer the previous frame's bodies is kept (the two
cells were apart before they touched). A round blob (two bodies side by side) does not
say which way its bodies lie; its motion through the fluid does (cells swim along their
axis).

Nothing here changes the detections: :func:`bacttrack.merge_fill.fill_merged_bodies`
puts the two bodies into the cells' tracks after linking, which decides identity on the
blobs as detected.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from . import settings

__all__ = ["merged_body_halves"]


def _cov(major: np.ndarray, minor: np.ndarray, orientation_deg: np.ndarray):
    """(cxx, cyy, cxy) of second-moment ellipses (major = 4 sqrt(eigenvalue))."""
    th = np.radians(orientation_deg)
    l1, l2 = (major / 4.0) ** 2, (minor / 4.0) ** 2
    c, s = np.cos(th), np.sin(th)
    return l1 * c * c + l2 * s * s, l1 * s * s + l2 * c * c, (l1 - l2) * c * s


def _reference(det: pd.DataFrame) -> tuple[float, float, float, float] | None:
    """Median area, intensity and eigenvalues (l1, l2) of the single bodies, or None."""
    area = det["area_px"].to_numpy(float)
    inten = det["intensity"].to_numpy(float)
    med_a = float(np.median(area))
    single = area <= settings.MERGED_SINGLE_AREA_FACTOR * med_a
    if single.sum() < settings.SPLIT_LENGTH_MIN_OBJECTS:
        return None
    l1 = float(np.median((det["major_um"].to_numpy(float)[single] / 4.0) ** 2))
    l2 = float(np.median((det["minor_um"].to_numpy(float)[single] / 4.0) ** 2))
    return med_a, float(np.median(inten[single])), l1, l2


def _offsets(det: pd.DataFrame, l1s: float, l2s: float):
    """Half-separation vectors (cx, cy) of both mirror solutions, whether each blob fits
    the two-body model, and the blobs' covariances (cxx, cyy, cxy)."""
    cxx, cyy, cxy = _cov(
        det["major_um"].to_numpy(float),
        det["minor_um"].to_numpy(float),
        det["orientation_deg"].to_numpy(float),
    )
    tr = cxx + cyy
    det_s = cxx * cyy - cxy * cxy
    c2 = tr - (l1s + l2s)
    mean = 0.5 * tr
    diff = np.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy**2)
    mu1, mu2 = mean + diff, np.maximum(mean - diff, 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = (1.0 - l1s * l2s / np.maximum(det_s, 1e-12)) / c2
        s2 = (k - 1.0 / mu1) / (1.0 / mu2 - 1.0 / mu1)
    # one shared shape is a model: allow a margin either side before calling it a misfit
    ok = (c2 >= settings.MERGED_MIN_HALF_SEP_UM**2) & (s2 > -0.3) & (s2 < 1.3)
    s2 = np.clip(np.nan_to_num(s2, nan=0.5), 0.0, 1.0)
    phi = np.arcsin(np.sqrt(s2))
    th = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # major axis of the blob
    c = np.sqrt(np.clip(c2, 0.0, None))
    sols = []
    for sign in (1.0, -1.0):
        a = th + sign * phi
        sols.append((c * np.cos(a), c * np.sin(a)))
    return sols, ok, (cxx, cyy, cxy)


def merged_body_halves(det: pd.DataFrame, *, factor: float | None) -> pd.DataFrame:
    """The two bodies of each blob of two touching bodies.

    Parameters
    ----------
    det : DataFrame
        Detections of the body channel (``DETECTION_COLUMNS``), sorted by frame.
    factor : float or None
        A blob counts as two bodies when its area and its integrated intensity both
        exceed ``factor`` x the median of the recording's single bodies (objects of at
        most ``settings.MERGED_SINGLE_AREA_FACTOR`` x the median area) and its second
        moments fit two such bodies at least ``2 * settings.MERGED_MIN_HALF_SEP_UM``
        apart. None: no blob.

    Returns
    -------
    DataFrame
        One row per such blob: ``row`` (its position in ``det``), ``frame``, ``x_um``,
        ``y_um`` (the blob's centre), ``dx_um``, ``dy_um`` (the half-separation ``c``: the
        bodies lie at centre +- c), ``end_to_end`` (c within 30° of the blob's long axis:
        two bodies in a line, or one long cell), and each body's ``major_um``,
        ``minor_um``, ``orientation_deg`` (the blob's moments less ``c c^T``). Empty
        with fewer than ``settings.SPLIT_LENGTH_MIN_OBJECTS`` single bodies.
    """
    cols = ["row", "frame", "x_um", "y_um", "dx_um", "dy_um", "end_to_end"]
    cols += ["major_um", "minor_um", "orientation_deg"]
    empty = pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    if factor is None or len(det) < settings.SPLIT_LENGTH_MIN_OBJECTS:
        return empty
    ref = _reference(det)
    if ref is None:
        return empty
    med_a, med_i, l1s, l2s = ref
    area = det["area_px"].to_numpy(float)
    big = (area > factor * med_a) & (det["intensity"].to_numpy(float) > factor * med_i)
    big &= area <= settings.MERGED_MAX_AREA_FACTOR * med_a  # more than two bodies
    if not big.any():
        return empty
    cand = det[big]
    sols, ok, (cxx, cyy, cxy) = _offsets(cand, l1s, l2s)
    _round_blobs(det, big, cand, sols, ok, (cxx, cyy, cxy), l1s, l2s)
    if not ok.any():
        return empty
    cand = cand[ok]
    ax, ay = sols[0][0][ok], sols[0][1][ok]
    bx, by = sols[1][0][ok], sols[1][1][ok]
    cxx, cyy, cxy = cxx[ok], cyy[ok], cxy[ok]
    x, y = cand["x_um"].to_numpy(float), cand["y_um"].to_numpy(float)
    use_b = _choose_mirror(det, big, ok, cand["frame"].to_numpy(), x, y, (ax, ay), (bx, by))
    cx = np.where(use_b, bx, ax)
    cy = np.where(use_b, by, ay)
    # the shape of each body: the blob's moments less the separation
    hxx, hyy, hxy = cxx - cx * cx, cyy - cy * cy, cxy - cx * cy
    mean = 0.5 * (hxx + hyy)
    diff = np.sqrt((0.5 * (hxx - hyy)) ** 2 + hxy**2)
    ang = np.degrees(0.5 * np.arctan2(2 * hxy, hxx - hyy))
    blob_axis = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    along = np.abs(np.cos(np.arctan2(cy, cx) - blob_axis)) > np.cos(np.radians(30.0))
    return pd.DataFrame(
        {
            "row": np.flatnonzero(big)[ok],
            "frame": cand["frame"].to_numpy(),
            "x_um": x,
            "y_um": y,
            "dx_um": cx,
            "dy_um": cy,
            "end_to_end": along,
            # a blob that fits the model loosely can leave a degenerate shape: never
            # less than half the typical body's axes
            "major_um": 4.0 * np.sqrt(np.maximum(mean + diff, 0.25 * l1s)),
            "minor_um": 4.0 * np.sqrt(np.maximum(mean - diff, 0.25 * l2s)),
            "orientation_deg": np.where(ang <= -90, ang + 180, ang),
        }
    )


def _round_blobs(det, big, cand, sols, ok, cov, l1s, l2s) -> None:
    """Separations of round blobs from their motion (``sols`` and ``ok`` in place).

    Two bodies side by side make a blob about as wide as long: its moments no longer say
    which way the bodies lie. Cells swim along their long axis through the fluid, so the
    axis is taken from the blob's displacement between ``settings.MERGED_MOTION_FRAMES``
    frames before and after, less the recording's common motion (a flow carries every
    object alike, whatever its axis: :func:`_common_motion`), and ``c c^T = Sigma -
    S(axis)`` (its leading eigenvector). A round blob that does not move far enough
    through the fluid (a non-motile pair) is left whole.
    """
    cxx, cyy, cxy = cov
    mean = 0.5 * (cxx + cyy)
    diff = np.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy**2)
    rnd = (mean + diff) < settings.MERGED_ROUND_RATIO * np.maximum(mean - diff, 1e-12)
    if not rnd.any():
        return
    k = settings.MERGED_MOTION_FRAMES
    fx = det["frame"].to_numpy()
    xy = det[["x_um", "y_um"]].to_numpy(float)
    frames = cand["frame"].to_numpy()
    cxy_c = cand[["x_um", "y_um"]].to_numpy(float)
    trees: dict[int, tuple[cKDTree, np.ndarray]] = {}
    flow = _common_motion(fx, xy, k * settings.MERGED_MOTION_REACH_UM)  # µm per frame

    def near(f: int, p: np.ndarray) -> np.ndarray | None:
        if f not in trees:
            m = fx == f
            if not m.any():
                return None
            trees[f] = (cKDTree(xy[m]), xy[m])
        tree, pts = trees[f]
        d, j = tree.query(p, distance_upper_bound=k * settings.MERGED_MOTION_REACH_UM)
        return pts[j] if np.isfinite(d) else None

    for i in np.flatnonzero(rnd).tolist():
        a = near(int(frames[i]) - k, cxy_c[i])
        b = near(int(frames[i]) + k, cxy_c[i])
        ok[i] = False
        if a is None and b is None:
            continue
        # at the ends of a recording (or of a cell's stay), one side and the blob itself
        dx, dy = (cxy_c[i] if b is None else b) - (cxy_c[i] if a is None else a)
        if a is None or b is None:
            dx, dy = 2 * dx, 2 * dy
        dx, dy = dx - 2 * k * flow[0], dy - 2 * k * flow[1]
        if np.hypot(dx, dy) < settings.MERGED_MIN_MOTION_UM:
            continue
        e = np.arctan2(dy, dx)
        c, s_ = np.cos(e), np.sin(e)
        mxx = cxx[i] - (l1s * c * c + l2s * s_ * s_)
        myy = cyy[i] - (l1s * s_ * s_ + l2s * c * c)
        mxy = cxy[i] - (l1s - l2s) * c * s_
        m_mean = 0.5 * (mxx + myy)
        m_diff = np.sqrt((0.5 * (mxx - myy)) ** 2 + mxy**2)
        nu = m_mean + m_diff
        if nu < settings.MERGED_MIN_HALF_SEP_UM**2:
            continue
        ang = 0.5 * np.arctan2(2 * mxy, mxx - myy)
        for sol in sols:
            sol[0][i], sol[1][i] = np.sqrt(nu) * np.cos(ang), np.sqrt(nu) * np.sin(ang)
        ok[i] = True


def _common_motion(frame: np.ndarray, xy: np.ndarray, reach_um: float) -> np.ndarray:
    """Median displacement per frame (µm) of every object to its nearest neighbour in the
    next frame, within ``reach_um``: the flow, where there is one (swimmers in all
    directions cancel out in the median)."""
    order = np.argsort(frame, kind="stable")
    f, p = frame[order], xy[order]
    starts = np.flatnonzero(np.r_[True, f[1:] != f[:-1]])
    ends = np.r_[starts[1:], len(f)]
    steps = []
    for a0, a1, b0, b1 in zip(starts[:-1], ends[:-1], starts[1:], ends[1:], strict=True):
        if f[b0] != f[a0] + 1:
            continue
        d, j = cKDTree(p[b0:b1]).query(p[a0:a1], distance_upper_bound=reach_um)
        hit = np.isfinite(d)
        steps.append(p[b0:b1][j[hit]] - p[a0:a1][hit])
    if not steps:
        return np.zeros(2)
    return np.median(np.concatenate(steps), axis=0)


def _choose_mirror(
    det: pd.DataFrame,
    big: np.ndarray,
    ok: np.ndarray,
    frame: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    a: tuple[np.ndarray, np.ndarray],
    b: tuple[np.ndarray, np.ndarray],
) -> np.ndarray:
    """True where mirror solution ``b`` lies nearer the bodies of the frame before.

    The frame before is taken as split already (frames in order), so a merge that lasts
    several frames follows the two cells from the frame in which they were apart. With
    no earlier body within reach, the frame after is asked; ties keep ``a``.
    """
    use_b = np.zeros(len(frame), bool)
    ambiguous = np.hypot(a[0] - b[0], a[1] - b[1]) > settings.MERGED_MIRROR_TOL_UM
    if not ambiguous.any():
        return use_b
    kept = ~big.copy()
    kept[np.flatnonzero(big)[~ok]] = True  # misfits stay as they are
    fx = det["frame"].to_numpy()
    base_x, base_y = det["x_um"].to_numpy(float), det["y_um"].to_numpy(float)
    by_frame: dict[int, list[np.ndarray]] = {}
    for f in np.unique(fx[kept]).tolist():
        m = kept & (fx == f)
        by_frame[f] = [np.column_stack([base_x[m], base_y[m]])]
    order = np.argsort(frame, kind="stable")
    reach = settings.MERGED_MIRROR_REACH_UM
    for i in order.tolist():
        f = int(frame[i])
        pa = np.array([[x[i] + a[0][i], y[i] + a[1][i]], [x[i] - a[0][i], y[i] - a[1][i]]])
        pb = np.array([[x[i] + b[0][i], y[i] + b[1][i]], [x[i] - b[0][i], y[i] - b[1][i]]])
        if ambiguous[i]:
            for g in (f - 1, f + 1):
                pts = by_frame.get(g)
                if not pts:
                    continue
                tree = cKDTree(np.concatenate(pts))
                da, _ = tree.query(pa, distance_upper_bound=reach)
                db, _ = tree.query(pb, distance_upper_bound=reach)
                if np.isfinite(da).all() or np.isfinite(db).all():
                    da = np.where(np.isfinite(da), da, reach).sum()
                    db = np.where(np.isfinite(db), db, reach).sum()
                    use_b[i] = db < da
                    break
        by_frame.setdefault(f, []).append(pb if use_b[i] else pa)
    return use_b
