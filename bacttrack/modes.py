"""Relative velocity of the cell body and the per-frame swim mode.

Velocity
--------
At 100 frames/s the frame-to-frame displacement of a swimming cell (0.2-0.4 µm) is comparable
to the localisation noise of a blurred body (~0.05 µm per axis, i.e. ~7 µm/s of velocity
noise per axis), so :func:`add_velocity` does not difference adjacent frames. For every row
it fits a straight line to the body positions of the same cell within a centred window of
``velocity_window_frames`` frames (``frame - h .. frame + h`` with ``h = (w - 1) // 2``, at
least 1, so the window is rounded up to an odd number >= 3) by least squares against the
actual times (``frame / fps``). This is the Savitzky-Golay first derivative where the track
is complete; frames missing from the track simply drop out of the fit, and at track ends the
window shrinks to the frames that exist (a one-sided fit). The slope is NaN where fewer than
two points are available. The drift velocity is then subtracted: v_rel = v - v_drift.

With ``velocity_method = "edge-preserving"`` (the default) each frame takes the best
fitting of the centred, a backward and a forward window of the same length
(:func:`edge_preserving_velocity`), so a reversal stays sharp. At the turn itself both
one-sided windows fit; where the frame's bundle state (wrapped or not, from |P|) differs
from one neighbour's and not the other's, the window on the side of its own state wins:
the image and the motion of one frame belong to one swimming state. Over the validation
suite (13 conditions, seeds 0-2) this raised the per-frame accuracy in every condition,
0.9792 -> 0.9811 on average.

Otherwise, where the backward and the forward velocity point apart (a reversal, after
the drift is taken off), the frame's side of the turn comes from :func:`reversal_sides`:
one continuous path of two lines, fitted over both windows with the turn between frames
(``modes.locate_reversals``). Comparing the two residuals alone puts 13-20 % of the
frames next to a reversal on the wrong side at the real localisation noise; the joint
fit 4-8 % (tests/test_modes.py). A Brownian cell's two windows point apart half the
time, so the fit is vectorised: every complete window shares one projection per turn
position.

A motor reversal shorter than the window (1-3 frames: push -> pull -> push) is averaged
away by any of the windows; :func:`brief_reversals` finds it from the body's backward
step where that is unmistakable, the frames inside it take the velocity of their own
displacement, and the run is cut there (``modes.brief_reversal_frames``). Runs of such a
cell were counted as one where the truth has two: over the suite this moved the share of
runs per mode 2.12 -> 1.93 points from the truth (means of 13 conditions, seeds 0-2).

Modes
-----
:func:`label_frames` computes P = r_body - r_bundle (``px_um, py_um, p_len_um``) and labels
every row, in this order of precedence:

1. ``unknown`` where the body has no paired bundle in that frame or v_rel is undefined;
2. ``passive`` where a calibration spread is available (``drift.has_spread``) and
   ``|v_rel| < passive_spread_factor * drift.spread_um_s``: a cell that does not move relative
   to the flow has no swim mode, whatever its bundle looks like, so passive wins over wrapped;
3. ``wrapped`` where ``|P| < wrap_threshold_um``;
4. ``push`` where ``P . v_rel > 0``, otherwise ``pull``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._schema import require_columns, shifted_rows
from .drift import Drift
from .params import ModeParams


def _window_half_width(window_frames: int) -> int:
    return max(1, (int(window_frames) - 1) // 2)


class RowShifts:
    """``shifted_rows(group, frame, k)`` for any offset ``k``, each computed once."""

    def __init__(self, group: np.ndarray, frame: np.ndarray) -> None:
        self.group, self.frame = group, frame
        self._rows: dict[int, np.ndarray] = {}

    def __call__(self, k: int) -> np.ndarray:
        if k not in self._rows:
            self._rows[k] = shifted_rows(self.group, self.frame, k)
        return self._rows[k]


def _window_sums(
    values: np.ndarray, shifts: RowShifts, *, fps: float, lo: int, hi: int
) -> np.ndarray:
    """(6, N) sums n, t, tt, d, td, dd over offsets lo..hi (d = value there - value here)."""
    sums = np.zeros((6, len(values)))
    for k in range(lo, hi + 1):
        j = shifts(k)
        ok = j >= 0
        d = np.where(ok, values[np.where(ok, j, 0)] - values, np.nan)
        ok &= np.isfinite(d)
        d0 = np.where(ok, d, 0.0)
        t = k / fps
        sums[0] += ok
        sums[1] += ok * t
        sums[2] += ok * t * t
        sums[3] += d0
        sums[4] += t * d0
        sums[5] += d0 * d0
    return sums


def window_fit(
    group: np.ndarray,
    frame: np.ndarray,
    values: np.ndarray,
    *,
    fps: float,
    lo: int,
    hi: int,
    shifts: RowShifts | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares line of ``values`` against time over frames ``f+lo .. f+hi``.

    Parameters
    ----------
    group, frame : numpy.ndarray
        Group code and integer frame of each row.
    values : numpy.ndarray
        Positions (µm), one per row; NaN values are left out of the fits.
    fps : float
        Frame rate; times are ``frame / fps``.
    lo, hi : int
        Frame offsets (inclusive) of the window, e.g. ``-2, 2`` centred.
    shifts : RowShifts, optional
        The row lookups of ``group, frame``, shared between calls.

    Returns
    -------
    slope, rss, n : numpy.ndarray
        Slope (units of ``values`` per second; NaN where fewer than two points), residual
        sum of squares of the fit and number of points, per row.
    """
    values = np.asarray(values, dtype=float)
    shifts = shifts or RowShifts(group, frame)
    slope, rss, n, _ = _fit_sums(values, _window_sums(values, shifts, fps=fps, lo=lo, hi=hi))
    return slope, rss, n


def _fit_sums(values: np.ndarray, sums: np.ndarray):
    """Slope, rss, n and the line's value at offset 0 from :func:`_window_sums`."""
    n, st, stt, sd, std, sdd = sums
    den = n * stt - st * st
    good = (n >= 2) & (den > 0) & np.isfinite(values)
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (n * std - st * sd) / den
        sxy = std - st * sd / n
        rss = (sdd - sd * sd / n) - slope * sxy
        at0 = values + (sd - slope * st) / n
    nan = np.nan
    return (
        np.where(good, slope, nan),
        np.where(good, np.maximum(rss, 0.0), nan),
        n,
        np.where(good, at0, nan),
    )


def local_slope(
    group: np.ndarray, frame: np.ndarray, values: np.ndarray, *, fps: float, half_width: int
) -> np.ndarray:
    """Least-squares slope of ``values`` against time in a centred window, per group.

    Rows with ``|frame' - frame| <= half_width`` of the same group enter the fit; NaN
    where fewer than two points (see :func:`window_fit`).
    """
    return window_fit(group, frame, values, fps=fps, lo=-half_width, hi=half_width)[0]


def edge_preserving_velocity(
    group: np.ndarray,
    frame: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    *,
    fps: float,
    half_width: int,
    state: np.ndarray | None = None,
    shifts: RowShifts | None = None,
    reversal_drift_um_s: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """2-D velocity from the best of a centred, a backward and a forward window.

    All three windows span ``2 * half_width`` frames, so they have the same noise on a
    straight run; at a reversal the centred window straddles the turn and returns a
    velocity near zero, while one of the one-sided windows lies wholly on one side and
    fits a line with a small residual. Picking, per frame, the window with the smallest
    residual per degree of freedom keeps reversals sharp (a Kuwahara filter on the
    derivative). One-sided windows need at least 3 points to compete.

    ``state`` (optional, one small integer per row, negative where unknown) is what the
    image says of each frame, e.g. whether its bundle is wrapped. Where it changes on one
    side of a frame and not on the other, the frame's velocity comes from the window on
    the unchanged side: the motion and the image of one frame belong to one swimming state.

    ``reversal_drift_um_s`` (optional): where the two one-sided velocities, less this
    drift, point apart (a reversal) and ``state`` does not decide, the frame takes the
    side :func:`reversal_sides` puts it on, not the one with the smaller residual.
    """
    h = half_width
    shifts = shifts or RowShifts(group, frame)
    side = np.zeros(len(x), np.int8)  # -1: backward only, +1: forward only
    if state is not None:
        state = np.asarray(state)
        before, after = shifts(-1), shifts(1)
        known = state >= 0
        sb = np.where(before >= 0, state[np.maximum(before, 0)], -1)
        sa = np.where(after >= 0, state[np.maximum(after, 0)], -1)
        same_b = known & (sb == state)
        same_a = known & (sa == state)
        side[same_b & (sa >= 0) & ~same_a] = -1
        side[same_a & (sb >= 0) & ~same_b] = 1
    best_vx = best_vy = best_cost = None
    one_sided = []
    for lo, hi in ((-h, h), (-2 * h, 0), (0, 2 * h)):
        vx, rx, n = window_fit(group, frame, x, fps=fps, lo=lo, hi=hi, shifts=shifts)
        vy, ry, _ = window_fit(group, frame, y, fps=fps, lo=lo, hi=hi, shifts=shifts)
        with np.errstate(invalid="ignore", divide="ignore"):
            cost = (rx + ry) / np.maximum(n - 2, 0)
        cost = np.where((n >= 3) & np.isfinite(vx) & np.isfinite(vy), cost, np.inf)
        if lo == 0 or hi == 0:
            one_sided.append((vx, vy, cost))
        if lo < 0 < hi:  # centred: straddles the change
            cost = np.where(side != 0, np.inf, cost)
        else:
            cost = np.where((side == (-1 if lo < 0 else 1)) & np.isfinite(cost), -np.inf, cost)
        if best_cost is None:
            best_vx, best_vy = vx.copy(), vy.copy()  # centred: the fallback (n >= 2)
            best_cost = cost
            continue
        take = cost < best_cost
        best_vx = np.where(take, vx, best_vx)
        best_vy = np.where(take, vy, best_vy)
        best_cost = np.where(take, cost, best_cost)
    if reversal_drift_um_s is not None:
        (bx, by, b_cost), (fx, fy, f_cost) = one_sided
        dx, dy = reversal_drift_um_s
        apart = (bx - dx) * (fx - dx) + (by - dy) * (fy - dy) < 0
        with np.errstate(invalid="ignore", divide="ignore"):
            # where one side fits far worse (another turn inside it), its residual decides
            close = np.maximum(b_cost, f_cost) <= KINK_COST_RATIO * np.minimum(b_cost, f_cost)
        ok = np.isfinite(b_cost) & np.isfinite(f_cost)
        rows = np.flatnonzero((side == 0) & ok & apart & close)
        fwd = reversal_sides(x, y, rows, shifts, width=2 * h)
        best_vx[rows] = np.where(fwd, fx[rows], bx[rows])
        best_vy[rows] = np.where(fwd, fy[rows], by[rows])
    return best_vx, best_vy


# the residual per degree of freedom of two straight windows is F(6, 6)-distributed: above
# its 99.5th percentile (about 11) one window holds more than noise and the kink fit of
# reversal_sides, which assumes one turn, is not asked
KINK_COST_RATIO = 10.0

# sub-frame positions of the turn tried by reversal_sides, in frames from the frame itself
_KINK_OFFSETS = np.linspace(-0.95, 0.95, 20)


def reversal_sides(
    x: np.ndarray, y: np.ndarray, rows: np.ndarray, shifts: RowShifts, *, width: int
) -> np.ndarray:
    """Whether each frame of ``rows`` lies after the turn next to it (True) or before it.

    A motor reversal happens at some moment between two frames, not on one. Around each
    row's frame, the body positions over offsets ``-width .. width`` are fitted by one
    continuous path of two straight lines that meet at a turn ``tau`` frames from the
    frame, ``-1 < tau < 1`` (least squares, both axes at once, ``tau`` on a grid of
    0.1 frame). The frame lies after the turn where the best ``tau`` is negative. The
    fit uses every point on both sides and the path's continuity at the turn, where
    two separate one-sided fits compare residuals that often differ by noise alone.

    Parameters
    ----------
    x, y : (N,) float ndarray
        Body positions (µm), NaN where unknown.
    rows : (M,) int ndarray
        The rows to decide.
    shifts : RowShifts
        Same-track row lookups of the table.
    width : int
        Frames each side that enter the fit.

    Returns
    -------
    (M,) bool ndarray
    """
    if not len(rows):
        return np.zeros(0, bool)
    k = np.arange(-width, width + 1)
    idx = np.stack([shifts(int(o))[rows] for o in k], axis=1)  # (M, K)
    ok = idx >= 0
    safe = np.where(ok, idx, 0)
    px, py = x[safe] - x[rows, None], y[safe] - y[rows, None]
    ok &= np.isfinite(px) & np.isfinite(py)
    w = ok.astype(float)
    px, py = np.where(ok, px, 0.0), np.where(ok, py, 0.0)
    kf = k.astype(float)
    full = ok.all(axis=1)  # most rows: one projection per tau serves them all
    part = ~full
    best = np.full(len(rows), np.inf)
    best_tau = np.zeros(len(rows))
    for tau in _KINK_OFFSETS:
        basis = np.stack([np.ones_like(kf), kf, np.maximum(kf - tau, 0.0)])  # (3, K)
        rss = np.zeros(len(rows))
        resid = np.eye(len(kf)) - basis.T @ np.linalg.solve(basis @ basis.T, basis)
        for p in (px, py):
            rss[full] += ((p[full] @ resid) ** 2).sum(axis=1)
        if part.any():
            wp = w[part]
            gram = np.einsum("ak,mk,bk->mab", basis, wp, basis) + 1e-9 * np.eye(3)
            for p in (px[part], py[part]):
                rhs = np.einsum("ak,mk->ma", basis, wp * p)
                coef = np.linalg.solve(gram, rhs[..., None])[..., 0]
                rss[part] += (wp * (p - coef @ basis) ** 2).sum(axis=1)
        better = rss < best
        best = np.where(better, rss, best)
        best_tau = np.where(better, tau, best_tau)
    return best_tau < 0


# brief reversals (:func:`brief_reversals`): the clean line fits each side, in frames
BRIEF_FIT_FRAMES = 4
# a brief reversal must back up by at least this many sigmas of the displacement noise ...
BRIEF_BACK_SIGMAS = 2.0
# ... its backward speed lie within this factor of the speed around it (push and pull
# speeds differ by about 1.5; a jump of the position by a merge or a glitch does not) ...
BRIEF_SPEED_FACTOR = 3.0
# ... and the two sides agree in heading (a longer reversal is a turn of runs.py)
BRIEF_MIN_COS = 0.5
# median of chi-square with 6 degrees of freedom over 6: the per-row noise estimates
# (two 5-point fits of 3 degrees of freedom) are pooled by their median
_CHI2_6_MEDIAN_RATIO = 0.8914


# noise of the difference of two 4-point lines each extrapolated one frame, over that of
# two positions: sqrt((1/4 + 2.5**2 / 5) / 1) = sqrt(1.5)
_LINE_NOISE_RATIO = float(np.sqrt(1.5))


def _line_at_end(values, shifts, *, fps, lo, hi):
    """Slope of the line over offsets ``lo..hi`` and its value at offset 0, per row."""
    values = np.asarray(values, float)
    slope, _, n, at0 = _fit_sums(values, _window_sums(values, shifts, fps=fps, lo=lo, hi=hi))
    return slope, at0, n


def brief_reversals(
    group: np.ndarray,
    frame: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    *,
    fps: float,
    max_frames: int,
    sigmas: float,
    clear_um: float = 3.0,
    shifts: RowShifts | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reversals shorter than the velocity window: ``(rows, lengths)``.

    A cell whose motor reverses for a few frames and back (push -> pull -> push) backs up
    by a fraction of a micrometre; a velocity window of 5 frames averages that away. A
    brief reversal of ``m`` (1..``max_frames``) frames starts at the row ``s`` where the
    displacement from frame ``s`` to ``s + m`` points against the heading that straight
    line fits over :data:`BRIEF_FIT_FRAMES` frames before ``s`` and after ``s + m``
    agree on. It is taken only where that is unmistakable:

    - the backward displacement ``D`` exceeds :data:`BRIEF_BACK_SIGMAS` times the
      displacement noise ``sigma_D`` (``sqrt(2)`` x the track's localisation noise, the
      median over its rows of the residuals of 5-frame line fits), and lies ``sigmas`` x
      ``sigma_D`` or more below the forward displacement the cell's speed predicts
      (without a reversal, such a backward step is a ``sigmas``-sigma event);
    - its backward speed is within :data:`BRIEF_SPEED_FACTOR` of the speed around it;
    - the frames ``s - 4 .. s + m + 4`` are all there, and in none of them is another
      cell within ``clear_um`` + 1 µm of where the cell is at ``s`` (touching bodies
      are one blob whose centre jumps; the extra 1 µm is about how far a swimmer moves
      in the 4 frames either side).

    Overlapping candidates keep the one that backs up furthest. ``x, y`` are positions
    relative to the flow (µm); rows need not be sorted. Returns the rows ``s`` and the
    lengths ``m`` (int64 arrays).
    """
    n_rows = len(x)
    empty = (np.empty(0, np.int64), np.empty(0, np.int64))
    if max_frames < 1 or n_rows == 0:
        return empty
    w = BRIEF_FIT_FRAMES
    shifts = shifts or RowShifts(group, frame)
    # lines over the w frames before s and after s + m, the turning frames left out (a
    # glitch of one position there moves neither), each evaluated at its turning frame
    bx, bx0, nb = _line_at_end(x, shifts, fps=fps, lo=-w, hi=-1)
    by, by0, _ = _line_at_end(y, shifts, fps=fps, lo=-w, hi=-1)
    fx, fx0, nf = _line_at_end(x, shifts, fps=fps, lo=1, hi=w)
    fy, fy0, _ = _line_at_end(y, shifts, fps=fps, lo=1, hi=w)
    _, rx, nc = window_fit(group, frame, x, fps=fps, lo=-2, hi=2, shifts=shifts)
    _, ry, _ = window_fit(group, frame, y, fps=fps, lo=-2, hi=2, shifts=shifts)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.where(nc == 5, (rx + ry) / 6.0, np.nan)
    noise = pd.Series(var).groupby(group).transform("median").to_numpy() / _CHI2_6_MEDIAN_RATIO
    sigma_d = np.sqrt(2.0 * noise)
    cands = []
    step_ok = np.ones(n_rows, bool)
    for m in range(1, max_frames + 1):
        j = shifts(m)
        step_ok &= j >= 0  # every frame s+1 .. s+m is there
        ok = step_ok & (nb == w)
        jj = np.where(ok, j, 0)
        ok &= nf[jj] == w
        ux, uy = bx + fx[jj], by + fy[jj]
        norm = np.hypot(ux, uy)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = (bx * fx[jj] + by * fy[jj]) / (np.hypot(bx, by) * np.hypot(fx[jj], fy[jj]))
            d = ((x[jj] - x) * ux + (y[jj] - y) * uy) / norm
            d_lines = ((fx0[jj] - bx0) * ux + (fy0[jj] - by0) * uy) / norm
        speed = 0.5 * norm
        back_speed = -d * fps / m
        ok &= np.isfinite(d) & np.isfinite(sigma_d) & (cos > BRIEF_MIN_COS)
        for back, sd in ((d, sigma_d), (d_lines, sigma_d * _LINE_NOISE_RATIO)):
            ok &= back < -BRIEF_BACK_SIGMAS * sd
            ok &= m * speed / fps - back > sigmas * sd
        ok &= (back_speed <= BRIEF_SPEED_FACTOR * speed) & (
            back_speed * BRIEF_SPEED_FACTOR >= speed
        )
        rows = np.flatnonzero(ok)
        cands.extend(zip(d[rows], rows, np.full(len(rows), m), strict=True))
    if not cands:
        return empty
    by_frame = np.argsort(frame, kind="stable")
    sorted_frames = frame[by_frame]
    taken: dict[int, list[tuple[int, int]]] = {}
    out_rows, out_m = [], []
    for _, r, m in sorted(cands):
        g, f0 = int(group[r]), int(frame[r])
        spans = taken.setdefault(g, [])
        if any(f0 <= b and a <= f0 + m for a, b in spans):
            continue
        # beside another cell the two bodies blur into one blob and its centre jumps
        lo, hi = np.searchsorted(sorted_frames, [f0 - w, f0 + m + w + 1])
        near = by_frame[lo:hi]
        near = near[group[near] != g]
        if len(near) and np.hypot(x[near] - x[r], y[near] - y[r]).min() < clear_um + 1.0:
            continue
        spans.append((f0, f0 + int(m)))
        out_rows.append(int(r))
        out_m.append(int(m))
    order = np.argsort(out_rows)
    return np.asarray(out_rows, np.int64)[order], np.asarray(out_m, np.int64)[order]


#: private column of :func:`add_velocity`: True where a run must start (the frames after
#: the two turns of a brief reversal); :func:`bacttrack.runs.split_runs` consumes it
RUN_CUT_COLUMN = "_run_cut"


def _apply_brief(group, frame, x, y, vx, vy, rows, lengths, *, fps, shifts=None):
    """Velocities inside brief reversals from their own displacement, and the run cuts.

    The frames strictly inside a reversal of ``m`` frames (``s + 1 .. s + m - 1``) move
    backwards on both sides, whatever convention dates a displacement; the turning frames
    ``s`` and ``s + m`` keep their windows' velocity. Runs start at ``s + 1`` and ``s + m``.
    """
    vx, vy = vx.copy(), vy.copy()
    cut = np.zeros(len(x), bool)
    if not len(rows):
        return vx, vy, cut
    shifts = shifts or RowShifts(group, frame)
    ahead = [shifts(k)[rows] for k in range(int(lengths.max()) + 1)]
    for i, (s, m) in enumerate(zip(rows, lengths, strict=True)):
        j = ahead[m][i]
        v = ((x[j] - x[s]) * fps / m, (y[j] - y[s]) * fps / m)
        for k in range(1, int(m)):
            vx[ahead[k][i]], vy[ahead[k][i]] = v
        cut[ahead[1][i]] = True
        cut[j] = True
    return vx, vy, cut


def add_velocity(
    paired: pd.DataFrame, *, fps: float, drift: Drift, params: ModeParams
) -> pd.DataFrame:
    """Add the drift-subtracted body velocity ``vx_um_s, vy_um_s, speed_um_s``.

    Parameters
    ----------
    paired : pandas.DataFrame
        Table with ``cell_id, frame, x_um, y_um`` (one row per cell and frame). Where it
        has ``flag_x_um, flag_y_um`` too, the bundle state of each frame (wrapped when
        |P| < ``params.wrap_threshold_um``) guides the edge-preserving window at a turn.
    fps : float
        Frame rate (frames per second).
    drift : Drift
        Drift velocity to subtract.
    params : ModeParams
        ``velocity_window_frames`` sets the fitting window (see module docstring).

    Returns
    -------
    pandas.DataFrame
        A copy of ``paired`` (same row order) with ``time_s`` (if absent), ``vx_um_s``,
        ``vy_um_s`` and ``speed_um_s``.
    """
    require_columns(paired, ["cell_id", "frame", "x_um", "y_um"], "paired")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps!r}")
    out = paired.copy()
    group = pd.factorize(out["cell_id"])[0]
    frame = out["frame"].to_numpy(dtype=np.int64)
    h = _window_half_width(params.velocity_window_frames)
    x, y = out["x_um"].to_numpy(float), out["y_um"].to_numpy(float)
    shifts = RowShifts(group, frame)  # every fit below looks rows up through it
    if params.velocity_method == "edge-preserving":
        state = None
        if {"flag_x_um", "flag_y_um"} <= set(out.columns):
            p_len = np.hypot(
                x - out["flag_x_um"].to_numpy(float), y - out["flag_y_um"].to_numpy(float)
            )
            state = np.where(
                np.isfinite(p_len), (p_len < params.wrap_threshold_um).astype(np.int8), -1
            )
        vx, vy = edge_preserving_velocity(
            group,
            frame,
            x,
            y,
            fps=fps,
            half_width=h,
            state=state,
            shifts=shifts,
            reversal_drift_um_s=(drift.vx_um_s, drift.vy_um_s) if params.locate_reversals else None,
        )
    else:
        vx = window_fit(group, frame, x, fps=fps, lo=-h, hi=h, shifts=shifts)[0]
        vy = window_fit(group, frame, y, fps=fps, lo=-h, hi=h, shifts=shifts)[0]
    if params.brief_reversal_frames > 0:
        t = frame / fps
        rows, lengths = brief_reversals(
            group,
            frame,
            x - drift.vx_um_s * t,
            y - drift.vy_um_s * t,
            fps=fps,
            max_frames=params.brief_reversal_frames,
            sigmas=params.brief_reversal_sigmas,
            shifts=shifts,
        )
        vx, vy, cut = _apply_brief(
            group, frame, x, y, vx, vy, rows, lengths, fps=fps, shifts=shifts
        )
        out[RUN_CUT_COLUMN] = cut
    if "time_s" not in out.columns:
        out["time_s"] = frame / fps
    out["vx_um_s"] = vx - drift.vx_um_s
    out["vy_um_s"] = vy - drift.vy_um_s
    out["speed_um_s"] = np.hypot(out["vx_um_s"], out["vy_um_s"])
    return out


def classify(
    px: np.ndarray,
    py: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    *,
    wrap_threshold_um: float,
    passive_below_um_s: float | None,
) -> np.ndarray:
    """Per-frame mode from P and v_rel arrays (precedence as in the module docstring).

    Parameters
    ----------
    px, py : numpy.ndarray
        Pointing vector P = r_body - r_bundle (NaN where unpaired).
    vx, vy : numpy.ndarray
        Relative velocity (NaN where undefined).
    wrap_threshold_um : float
        ``wrapped`` below this |P|.
    passive_below_um_s : float or None
        ``passive`` below this |v_rel|; None disables the passive label.

    Returns
    -------
    numpy.ndarray
        Object array of mode strings.
    """
    p_len = np.hypot(px, py)
    speed = np.hypot(vx, vy)
    dot = px * vx + py * vy
    mode = np.where(dot > 0, "push", "pull").astype(object)
    mode[p_len < wrap_threshold_um] = "wrapped"
    if passive_below_um_s is not None:
        mode[speed < passive_below_um_s] = "passive"
    defined = np.isfinite(p_len) & np.isfinite(speed)
    mode[~defined] = "unknown"
    return mode


def label_frames(table: pd.DataFrame, *, drift: Drift, params: ModeParams) -> pd.DataFrame:
    """Add ``px_um, py_um, p_len_um`` and the per-frame ``mode``.

    Parameters
    ----------
    table : pandas.DataFrame
        Output of :func:`add_velocity` (needs ``x_um, y_um, flag_x_um, flag_y_um,
        vx_um_s, vy_um_s``).
    drift : Drift
        Its spread enables the ``passive`` label (see module docstring).
    params : ModeParams
        Wrap threshold and passive factor.

    Returns
    -------
    pandas.DataFrame
        A copy with the new columns.
    """
    cols = ["x_um", "y_um", "flag_x_um", "flag_y_um", "vx_um_s", "vy_um_s"]
    require_columns(table, cols, "frames")
    out = table.copy()
    px = (out["x_um"] - out["flag_x_um"]).to_numpy(float)
    py = (out["y_um"] - out["flag_y_um"]).to_numpy(float)
    passive_below = None
    if drift.has_spread and params.passive_spread_factor > 0:
        passive_below = params.passive_spread_factor * drift.spread_um_s
    mode = classify(
        px,
        py,
        out["vx_um_s"].to_numpy(float),
        out["vy_um_s"].to_numpy(float),
        wrap_threshold_um=params.wrap_threshold_um,
        passive_below_um_s=passive_below,
    )
    out["px_um"] = px
    out["py_um"] = py
    out["p_len_um"] = np.hypot(px, py)
    out["mode"] = pd.Series(mode, index=out.index, dtype="str")
    return out
