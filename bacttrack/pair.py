"""Pair cell-body tracks (red) with flagellar-bundle tracks (green), frame by frame.

No single guessed distance decides a pair. Every bundle detection within a generous
``search_radius_um`` (body length + the longest plausible bundle) of a body in the same
frame is a candidate, scored by a log-likelihood ratio

``ll = log p(|P|) + log N(d_axis; sigma(|P|)) - log 2 - log rho``

against "a bundle that happens to lie there": ``p`` is the distribution of the
body-bundle distance |P|, ``d_axis`` the bundle's distance from the body's long axis
(from the red detections' ``orientation_deg``; a push/pull bundle continues the body
axis, a wrapped one sits on the body), ``sigma`` grows with |P| as the orientation error
does, the 2 counts the two poles, and ``rho`` is the density of other bundles around the
bodies (per µm², at least one per search disc). Without an orientation the angle is
uniform (``1 / (2 pi |P|)``); with one, the axis density is mixed with that uniform one,
the axis weighing ``axis_weight`` for a body ``axis_full_aspect`` times as long as wide
or more and less for rounder ones, nothing for a round blob (two touching bodies, a tilted
or defocused cell), whose measured orientation means nothing. The bundle's own long axis
(green ``orientation_deg``) adds a second, independent cue: a push or pull helix is
coaxial with its body, so its axis points back along P, while a neighbour's bundle beside
the body points anywhere (``bundle_axis_*``; it holds for a round merged body too).
A third cue is over time: a cell's own bundle moves with its body, so P changes little
over ``motion_lag_frames`` along the body track and the bundle track, while a
neighbour's bundle beside the body moves with the neighbour (``motion_weight``,
:func:`bacttrack.pair_motion.co_motion_ll`). It is what tells a cell's bundle from a
neighbour's at the same distance where the body gives no axis (round, defocused) or the
field is crowded.

0. **Merged bundles split.** A bundle detection more than ``split_merged_ratio`` times
   its track's running median intensity is two bundles seen as one blob; it is replaced
   by the two halves of its ellipse, and each body chooses between them as between any
   bundles (:func:`bacttrack.pair_merges.split_merged_bundles`; ``flag_split``,
   ``green_track_id`` the blob's track). A merge that is a track of its own (a
   neighbour's bundle and this cell's, one blob from the moment they touch) has the
   blob's median; so after a first pass, a paired detection more than
   ``cell_split_ratio`` times the running median of the bundles paired with the same
   cell is split too, and everything is paired again. The filters of merged blobs live
   in :mod:`bacttrack.pair_merges`.
1. **Prior of |P| per recording.** A physics prior (wrapped ~0.5 µm; attached from body
   half-length, out of focus, to body half-length + half the longest bundle, in focus)
   is refined by the |P| of the recording's *unambiguous* pairs (one candidate on each
   side within the radius, on the body axis), measured per recording; it is returned
   (:class:`LengthPrior`, quantiles in the info dict) so that the summary can show it.
2. **Per frame, one-to-one**: each frame is solved as an assignment
   (:func:`scipy.optimize.linear_sum_assignment`) maximising the summed ``ll`` over
   pairs with ``ll > min_log_ratio``; a body whose best option is worse stays unpaired.
3. **The cell's own |P|**: a second assignment adds, per body track with enough
   attached pairs in the first, the log ratio of the cell's own |P| density (median and
   spread of its pairs; a cell's bundle length is its own) to the recording's prior,
   mixed by ``cell_p_weight`` (:func:`cell_p_term`).
4. **Smoothing over the cell's track**: a second assignment adds a track term from the
   first: over ±``track_window_frames`` frames, the share of the bundle track's
   assignments that went to this body and the share of this body's assignments that went
   to that bundle track (``track_weight`` x log of each). A neighbour's bundle that
   passes close is not taken (it belongs to the neighbour on both sides of the crossing),
   and a bundle track broken by the detector keeps its cell: pairs are made per frame,
   so the next fragment takes over as soon as it appears. The body's pairs with other
   bundle tracks count only over the frames this bundle track exists (and the bundle
   track's with other bodies over the body track's frames), so the fragment before
   does not count against the next one.
5. Pairs of a (body track, bundle track) shorter than ``min_cooccurrence_frames`` are
   dropped (brief blips); merged blobs of two bundles (``merged_intensity_ratio``) are
   left unpaired. Rows whose best alternative (another bundle for the body, another body
   for the bundle) scores within ``ambiguity_margin`` of the chosen pair are flagged
   ``pair_ambiguous`` (counted by :mod:`bacttrack.quality`) and, with
   ``unpair_ambiguous`` (the default), get no detection: a coin flip between two cells
   is left to steps 7 and 8, which bridge it with the cell's own P. On the suite this
   traded 0.7 points of paired frames for +0.4 of own bundle and +0.15 of frame labels.
   ``merged_body_ratio`` optionally unpairs bodies whose area is far above the
   recording's median (two touching cells seen as one blob; off by default).
6. Gaps of at most ``body_gap_frames`` inside a body track (bridged by gap closing:
   the body hidden under a neighbour, out of focus, missed) get rows with the body
   position interpolated (``body_interpolated``, :func:`interpolate_body_gaps`), never
   paired with a detection (the bundles beside a hidden body are as likely a
   neighbour's); steps 7 and 8 may bridge their bundle.
7. A paired bundle track missed by the detector for at most ``fill_gap_frames`` frames
   (and detected on both sides) is interpolated over the gap (``flag_interpolated``).
8. Longer unpaired stretches of a cell, up to ``carry_gap_frames`` (a bundle merged with
   a neighbour's, lost out of focus, taken by another body), are bridged in the body's
   frame: P on each side is turned with the body axis (its turn between the two pairs
   spread evenly over the gap) and blended, when the two sides agree within
   ``carry_agree_um`` (:func:`carry_bundle`; ``flag_interpolated``, no
   ``green_track_id``). A bundle stays at its pole through a push/pull reversal, so P
   carries over while the velocity decides the mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from ._schema import require_columns
from .pair_bridge import carry_bundle, fill_bundle_gaps, interpolate_body_gaps
from .pair_merges import (
    ambiguous,
    merged_body,
    merged_bundle,
    merged_for_cell,
    parent_ids,
    split_merged_bundles,
)
from .pair_motion import co_motion_ll, swim_step_um
from .params import PairParams

__all__ = [
    "PAIRED_COLUMNS",
    "LengthPrior",
    "default_prior",
    "measure_prior",
    "pair_tracks",
    "split_merged_bundles",
]

_TRACK_COLS = ["track_id", "frame", "x_um", "y_um"]
PAIRED_COLUMNS = [
    "cell_id",
    "frame",
    "x_um",
    "y_um",
    "green_track_id",
    "flag_x_um",
    "flag_y_um",
    "pair_ambiguous",
    "flag_interpolated",
    "flag_split",
    "body_interpolated",
]

PRIOR_BIN_UM = 0.1
# position noise of a bundle centre across the axis: helix radius 0.35 µm blurred by
# rotation, plus localisation; the body axis error adds |P| x angle error
AXIS_SIGMA_UM = 0.35
# wrapped bundle centre: 0.45 µm from the body centre (coiled around the body)
WRAPPED_P_UM, WRAPPED_SPREAD_UM = 0.5, 0.35
PRIOR_EDGE_UM = 0.3  # smoothing of the attached range's edges
# share of a flat density over [0, body half-length + longest bundle] (a partly detected
# long bundle's centre can lie anywhere up to its far end): no plausible |P| is ruled out
PRIOR_FLOOR = 0.1
PRIOR_KERNEL_UM = 0.3  # smoothing of the measured histogram
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


# --------------------------------------------------------------------------- prior


@dataclass(frozen=True)
class LengthPrior:
    """Distribution of |P| on bins of ``PRIOR_BIN_UM`` over [0, radius] (density per µm).

    Attributes
    ----------
    edges_um : (k + 1,) ndarray
    density : (k,) ndarray
        Integrates to 1 over the bins.
    n_pairs : int
        Unambiguous pairs measured (0: the physics prior alone).
    measured : (k,) ndarray or None
        The smoothed histogram of the unambiguous pairs alone.
    """

    edges_um: np.ndarray
    density: np.ndarray
    n_pairs: int = 0
    measured: np.ndarray | None = None

    def logpdf(self, d_um: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.edges_um, np.asarray(d_um, float), side="right") - 1
        return np.log(self.density[np.clip(idx, 0, len(self.density) - 1)])

    def quantiles(self, qs=QUANTILES, *, measured: bool = True) -> dict[str, float]:
        """Quantiles (µm) of the measured histogram (or of the prior when none)."""
        dens = self.measured if measured and self.measured is not None else self.density
        cdf = np.concatenate([[0.0], np.cumsum(dens * np.diff(self.edges_um))])
        cdf /= cdf[-1]
        return {f"q{int(round(100 * q)):02d}": float(np.interp(q, cdf, self.edges_um)) for q in qs}


def _grid(radius: float) -> tuple[np.ndarray, np.ndarray]:
    edges = np.arange(0.0, radius + PRIOR_BIN_UM, PRIOR_BIN_UM)
    return edges, 0.5 * (edges[1:] + edges[:-1])


def _normalise(dens: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return dens / np.sum(dens * np.diff(edges))


def default_prior(params: PairParams) -> LengthPrior:
    """The physics prior of |P| from the body and bundle geometry in ``params``.

    Wrapped: a bump at ~0.5 µm. Attached (push, pull, passive): flat from the body
    half-length (bundle tilted out of the focal plane, projected short) to body
    half-length + half the longest bundle (in focus), edges smoothed. A small flat floor
    over the whole radius.
    """
    from scipy.special import erf

    edges, mid = _grid(params.search_radius_um)
    lo = params.body_length_um / 2.0
    hi = lo + params.max_bundle_length_um / 2.0
    s = PRIOR_EDGE_UM * np.sqrt(2.0)
    attached = 0.5 * (erf((mid - lo) / s) - erf((mid - hi) / s))
    wrapped = np.exp(-0.5 * ((mid - WRAPPED_P_UM) / WRAPPED_SPREAD_UM) ** 2)
    w_wrap = params.prior_wrapped_share
    dens = (1 - w_wrap) * _normalise(attached, edges) + w_wrap * _normalise(wrapped, edges)
    flat = _normalise(0.5 * (1 - erf((mid - lo - params.max_bundle_length_um) / s)), edges)
    floor = PRIOR_FLOOR * flat + 1e-3 / params.search_radius_um
    return LengthPrior(edges, _normalise((1 - PRIOR_FLOOR) * dens + floor, edges))


def measure_prior(p_len_um: np.ndarray, params: PairParams) -> LengthPrior:
    """The recording's prior: the unambiguous pairs' |P| histogram mixed with the default.

    The histogram (smoothed by ``PRIOR_KERNEL_UM``) weighs as many pairs as it holds, the
    physics prior as ``prior_pseudo_pairs``: a recording with few clean pairs keeps the
    physics, one with many is described by its own cells.
    """
    base = default_prior(params)
    d = np.asarray(p_len_um, float)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return base
    edges = base.edges_um
    hist, _ = np.histogram(np.clip(d, 0, edges[-1] - 1e-9), bins=edges)
    k = int(np.ceil(3 * PRIOR_KERNEL_UM / PRIOR_BIN_UM))
    x = np.arange(-k, k + 1) * PRIOR_BIN_UM
    kern = np.exp(-0.5 * (x / PRIOR_KERNEL_UM) ** 2)
    smooth = np.convolve(hist.astype(float), kern / kern.sum(), mode="same")
    measured = _normalise(smooth + 1e-12, edges)
    n, n0 = len(d), float(params.prior_pseudo_pairs)
    dens = (n * measured + n0 * base.density) / (n + n0)
    # the floor of the physics prior stays whatever the measurement says
    dens = (1 - PRIOR_FLOOR) * dens + PRIOR_FLOOR * base.density
    return LengthPrior(edges, _normalise(dens, edges), n_pairs=n, measured=measured)


# --------------------------------------------------------------------------- candidates


def _clean(tracks: pd.DataFrame, what: str) -> pd.DataFrame:
    require_columns(tracks, _TRACK_COLS, what)
    wanted = ("orientation_deg", "intensity", "area_px", "major_um", "minor_um")
    extra = [c for c in wanted if c in tracks.columns]
    out = tracks[_TRACK_COLS + extra].dropna(subset=_TRACK_COLS)
    out = out.drop_duplicates(["track_id", "frame"]).reset_index(drop=True)
    return out.astype({"track_id": np.int64, "frame": np.int64})


@dataclass
class _Candidates:
    """Every (body row, bundle row) of one frame within the radius, with geometry."""

    ri: np.ndarray
    gj: np.ndarray
    d: np.ndarray  # |P| (µm)
    geo: np.ndarray  # log-likelihood ratio less log p(|P|)
    frame: np.ndarray
    unambiguous: np.ndarray  # one candidate on each side, on the body axis


def _candidates(
    red: pd.DataFrame, green: pd.DataFrame, params: PairParams, *, neighbour_um: float = 0.0
) -> _Candidates:
    radius = params.search_radius_um
    sep = 2.0 * radius + 1.0
    r3 = np.column_stack([red["x_um"], red["y_um"], red["frame"] * sep])
    g3 = np.column_stack([green["x_um"], green["y_um"], green["frame"] * sep])
    sdm = cKDTree(r3).sparse_distance_matrix(cKDTree(g3), radius, output_type="ndarray")
    ri, gj, d = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64), sdm["v"]
    rho = _bundle_density(ri, len(red), radius)
    uniform = -np.log(2.0 * np.pi) - np.log(np.maximum(d, 0.3))
    geo = uniform
    on_axis = np.ones(len(ri), dtype=bool)
    if "orientation_deg" in red.columns and len(ri):
        a = np.radians(red["orientation_deg"].to_numpy(float)[ri])
        px = green["x_um"].to_numpy()[gj] - red["x_um"].to_numpy()[ri]
        py = green["y_um"].to_numpy()[gj] - red["y_um"].to_numpy()[ri]
        off = np.abs(px * np.sin(a) - py * np.cos(a))
        sig = np.hypot(AXIS_SIGMA_UM, d * np.radians(params.axis_sigma_deg))
        axis_ll = -0.5 * (off / sig) ** 2 - np.log(sig * np.sqrt(2 * np.pi)) - np.log(2.0)
        known = np.isfinite(off)
        # a mixture of the axis model and a uniform angle, weighted by how well the body's
        # shape gives its axis: none for a round blob (two touching bodies, a tilted or
        # defocused cell), axis_weight from axis_full_aspect x as long as wide
        w = np.full(len(ri), params.axis_weight)
        if {"major_um", "minor_um"} <= set(red.columns) and params.axis_full_aspect > 1:
            aspect = (red["major_um"].to_numpy(float) / red["minor_um"].to_numpy(float))[ri]
            trust = np.clip((aspect - 1.0) / (params.axis_full_aspect - 1.0), 0.0, 1.0)
            w = np.where(np.isfinite(trust), w * trust, w)
        with np.errstate(divide="ignore"):
            mixed = np.logaddexp(np.log(w) + axis_ll, np.log1p(-w) + uniform)
        geo = np.where(known, mixed, uniform)
        on_axis = ~known | (off <= 2.0 * sig)
    if params.bundle_axis_weight > 0 and "orientation_deg" in green.columns and len(ri):
        geo = geo + _bundle_axis_ll(red, green, ri, gj, d, params)
    if params.motion_weight > 0 and len(ri):
        geo = geo + params.motion_weight * co_motion_ll(
            red, green, ri, gj, d, lag=params.motion_lag_frames, neighbour_um=neighbour_um
        )
    geo = geo - np.log(rho)
    deg_r = np.bincount(ri, minlength=len(red))
    deg_g = np.bincount(gj, minlength=len(green))
    unamb = (deg_r[ri] == 1) & (deg_g[gj] == 1) & on_axis
    frame = red["frame"].to_numpy()[ri]
    return _Candidates(ri, gj, d, geo, frame, unamb)


def _bundle_axis_ll(
    red: pd.DataFrame,
    green: pd.DataFrame,
    ri: np.ndarray,
    gj: np.ndarray,
    d: np.ndarray,
    params: PairParams,
) -> np.ndarray:
    """Log-likelihood ratio of the bundle's own axis pointing back at the body.

    A push or pull bundle is a helix coaxial with its body, so the long axis of its
    detection (``orientation_deg``) lies along P; a neighbour's bundle beside the body
    points anywhere. The angle phi in [0, pi/2] between the bundle axis and P is
    half-normal (``bundle_axis_sigma_deg``, widened by the bundle centre's across-axis
    spread over |P|: no information at a wrapped cell's short P) against uniform
    (``2 / pi``), mixed by how elongated the detection is: ``bundle_axis_weight`` from
    ``bundle_axis_full_aspect`` x as long as wide, nothing for a round blob. The body's
    own shape does not enter, so a round merged body still gets this cue.
    """
    b = np.radians(green["orientation_deg"].to_numpy(float)[gj])
    px = green["x_um"].to_numpy()[gj] - red["x_um"].to_numpy()[ri]
    py = green["y_um"].to_numpy()[gj] - red["y_um"].to_numpy()[ri]
    phi = np.abs(np.arctan2(py, px) - b) % np.pi
    phi = np.minimum(phi, np.pi - phi)
    sig = np.hypot(
        np.radians(params.bundle_axis_sigma_deg), np.arctan2(AXIS_SIGMA_UM, np.maximum(d, 1e-6))
    )
    half_normal = np.sqrt(2.0 / np.pi) / sig * np.exp(-0.5 * (phi / sig) ** 2)
    uniform = 2.0 / np.pi
    w = np.full(len(ri), params.bundle_axis_weight)
    if {"major_um", "minor_um"} <= set(green.columns):
        aspect = (green["major_um"].to_numpy(float) / green["minor_um"].to_numpy(float))[gj]
        trust = np.clip((aspect - 1.0) / (params.bundle_axis_full_aspect - 1.0), 0.0, 1.0)
        w = w * np.where(np.isfinite(trust), trust, 0.0)
    ll = np.log(w * half_normal + (1.0 - w) * uniform) - np.log(uniform)
    return np.where(np.isfinite(ll), ll, 0.0)


def _bundle_density(ri: np.ndarray, n_red: int, radius: float) -> float:
    """Density (per µm²) of bundles other than a body's own around the bodies.

    The mean number of candidates per body beyond the first, over the search disc; at
    least one bundle per disc, so that a lone cell is not paired on any bundle at all.
    """
    n_cand = np.bincount(ri, minlength=n_red)
    extra = float(np.maximum(n_cand - 1, 0).mean()) if n_red else 0.0
    return max(extra, 1.0) / (np.pi * radius**2)


# --------------------------------------------------------------------------- assignment


def _solve_frames(
    frame: np.ndarray, ri: np.ndarray, gj: np.ndarray, gain: np.ndarray
) -> np.ndarray:
    """Indices of the one-to-one pairs of largest summed gain, frame by frame.

    The candidates (``gain`` > 0: a zero entry means "not a pair", so any body or bundle
    may stay unpaired) come sorted by ``frame``; each (``ri``, ``gj``) occurs once.
    Within a frame the matrix has a row per body and a column per bundle, in ascending
    index order, numbered for all frames at once.
    """
    cuts = np.flatnonzero(np.diff(frame)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [len(frame)]])

    def local(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # dense numbers, contiguous within each frame, in ascending id order there
        span = int(ids.max()) + 1
        _, dense = np.unique(frame.astype(np.int64) * span + ids, return_inverse=True)
        first = np.minimum.reduceat(dense, starts)
        size = np.maximum.reduceat(dense, starts) - first + 1
        return dense - np.repeat(first, ends - starts), size

    lr, n_rows = local(ri)
    lc, n_cols = local(gj)
    col_of = np.empty(int(n_rows.max()), dtype=np.int64)
    chosen = []
    for s0, s1, nr, nc in zip(starts, ends, n_rows, n_cols, strict=True):
        r, c = lr[s0:s1], lc[s0:s1]
        mat = np.zeros((nr, nc))
        mat[r, c] = gain[s0:s1]
        a, b = linear_sum_assignment(mat, maximize=True)
        col_of[:nr] = -1
        col_of[a] = b
        chosen.append(s0 + np.flatnonzero(col_of[r] == c))
    return np.concatenate(chosen)


def assign(cand: _Candidates, ll: np.ndarray, *, min_log_ratio: float) -> np.ndarray:
    """Boolean mask of the candidates chosen by the per-frame one-to-one assignments."""
    keep = np.zeros(len(ll), dtype=bool)
    ok = np.flatnonzero(ll > min_log_ratio)
    if not len(ok):
        return keep
    ri, gj = cand.ri[ok], cand.gj[ok]
    deg_r = np.bincount(ri, minlength=ri.max() + 1)
    deg_g = np.bincount(gj, minlength=gj.max() + 1)
    easy = (deg_r[ri] == 1) & (deg_g[gj] == 1)
    keep[ok[easy]] = True
    hard = ok[~easy]
    if len(hard):
        hard = hard[np.argsort(cand.frame[hard], kind="stable")]
        gain = ll[hard] - min_log_ratio
        keep[hard[_solve_frames(cand.frame[hard], cand.ri[hard], cand.gj[hard], gain)]] = True
    return keep


def cell_p_term(
    cand: _Candidates,
    chosen: np.ndarray,
    red_ids: np.ndarray,
    prior: LengthPrior,
    params: PairParams,
) -> np.ndarray:
    """Log-likelihood ratio of |P| under the cell's own |P| against the recording's prior.

    A cell's bundle length is its own: its attached |P| (push, pull) keeps near one value,
    while the recording's prior spans every cell's (2.5-5 µm bundles). Per body track with
    at least ``cell_p_min_pairs`` chosen attached pairs (|P| above the body half-length),
    the median and robust spread (at least the bundle centre's spread,
    ``AXIS_SIGMA_UM``) of their |P| give a normal density, mixed into the prior with
    weight ``cell_p_weight``. Wrapped candidates (|P| up to the half-length) are left to
    the prior, so a cell that wraps keeps its wrapped pairs.
    """
    lo = params.body_length_um / 2.0
    r_all = red_ids[cand.ri]
    att = chosen & (cand.d > lo)
    df = pd.DataFrame({"r": r_all[att], "d": cand.d[att]})
    if not len(df):
        return np.zeros(len(cand.d))
    g = df.groupby("r")["d"]
    med = g.transform("median")
    stats = pd.DataFrame(
        {
            "m": g.median(),
            "s": (df["d"] - med).abs().groupby(df["r"]).median() * 1.4826,
            "n": g.size(),
        }
    )
    stats = stats[stats["n"] >= params.cell_p_min_pairs]
    m = stats["m"].reindex(r_all).to_numpy()
    sd = np.maximum(stats["s"].reindex(r_all).to_numpy(), AXIS_SIGMA_UM)
    use = np.isfinite(m) & (cand.d > lo)
    pr = np.exp(prior.logpdf(cand.d))
    with np.errstate(invalid="ignore"):
        own = np.exp(-0.5 * ((cand.d - m) / sd) ** 2) / (sd * np.sqrt(2.0 * np.pi))
    w = params.cell_p_weight
    term = np.log(w * np.where(use, own, 0.0) + (1.0 - w) * pr) - np.log(pr)
    return np.where(use, term, 0.0)


def _window_counts(keys: np.ndarray, frames: np.ndarray, qkeys, qframes, w: int) -> np.ndarray:
    """Per query, events with the same key within ±w frames, the query's own frame excluded."""
    return _span_counts(keys, frames, qkeys, qframes, np.maximum(qframes - w, 0), qframes + w)


def _span_counts(
    keys: np.ndarray, frames: np.ndarray, qkeys, qframes, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Per query, events with the same key in frames ``[lo, hi]`` (frames >= 0), its own
    frame excluded."""
    if len(keys) == 0:
        return np.zeros(len(qkeys))
    span = int(max(frames.max(), qframes.max(), hi.max())) + 2
    code = np.sort(keys * span + frames)
    base = qkeys * span
    n = np.searchsorted(code, base + hi, side="right") - np.searchsorted(code, base + lo, "left")
    own = np.searchsorted(code, base + qframes, side="right") - np.searchsorted(
        code, base + qframes, side="left"
    )
    return (n - own).astype(float)


def _spans(ids: np.ndarray, frames: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, ...]:
    """First and last frame of the tracks ``query`` (ids of the rows ``ids``, ``frames``)."""
    s = pd.DataFrame({"i": ids, "f": frames}).groupby("i")["f"].agg(["min", "max"])
    return s["min"].reindex(query).to_numpy(), s["max"].reindex(query).to_numpy()


def track_term(
    cand: _Candidates,
    chosen: np.ndarray,
    red_ids: np.ndarray,
    green_ids: np.ndarray,
    w: int,
    *,
    red_frames: np.ndarray | None = None,
    green_frames: np.ndarray | None = None,
) -> np.ndarray:
    """log share of the bundle track's and of the body's nearby assignments to this pair.

    With ``red_frames`` and ``green_frames`` (the frame of every row), the body's
    assignments to other bundle tracks count only over the frames this bundle track
    exists, and the bundle track's to other bodies only over the body track's frames: a
    fragment of a bundle track broken by the detector does not compete with the fragment
    before it, so it is not held against the new one (nor a new body fragment against
    the old one).
    """
    r = red_ids[cand.ri]
    g = green_ids[cand.gj]
    big = int(max(g.max(initial=0), 0)) + 1
    pair = r * big + g
    f = cand.frame
    c = chosen
    both = _window_counts(pair[c], f[c], pair, f, w)
    if red_frames is None or green_frames is None:
        of_green = _window_counts(g[c], f[c], g, f, w)
        of_red = _window_counts(r[c], f[c], r, f, w)
    else:
        r0, r1 = _spans(red_ids, red_frames, r)
        g0, g1 = _spans(green_ids, green_frames, g)
        of_green = _span_counts(g[c], f[c], g, f, np.maximum(f - w, r0), np.minimum(f + w, r1))
        of_red = _span_counts(r[c], f[c], r, f, np.maximum(f - w, g0), np.minimum(f + w, g1))
    return np.log((both + 1) / (of_green + 1)) + np.log((both + 1) / (of_red + 1))


# --------------------------------------------------------------------------- alternatives


def _best_alternative(cand: _Candidates, ll: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Per chosen candidate: the best ll of another bundle for its body or body for its bundle."""
    n_r = int(cand.ri.max()) + 1 if len(cand.ri) else 0
    n_g = int(cand.gj.max()) + 1 if len(cand.gj) else 0
    alt = np.full(len(ll), -np.inf)
    for idx, n in ((cand.ri, n_r), (cand.gj, n_g)):
        # best and second best ll per body (or bundle): the alternative is the best other
        order = np.lexsort((-ll, idx))
        first = np.r_[True, idx[order][1:] != idx[order][:-1]]
        best = np.full(n, -np.inf)
        second = np.full(n, -np.inf)
        best[idx[order][first]] = ll[order][first]
        nxt = np.r_[False, first[:-1]] & ~first
        second[idx[order][nxt]] = ll[order][nxt]
        mine_is_best = ll >= best[idx]
        alt = np.maximum(alt, np.where(mine_is_best, second[idx], best[idx]))
    return np.where(chosen, alt, -np.inf)


# --------------------------------------------------------------------------- main


def _cell_merges(first: pd.DataFrame, green_tracks: pd.DataFrame, ratio: float) -> pd.MultiIndex:
    """(green track, frame) of the detections paired in ``first`` that are ``ratio`` x
    brighter than the bundles paired with the same cell around them and were not split:
    two bundles in one blob that is a track of its own, whose median is the blob's."""
    det = first["green_track_id"].notna().to_numpy() & ~first["flag_split"].to_numpy(bool)
    det &= ~first["flag_interpolated"].to_numpy(bool)
    key = green_tracks.drop_duplicates(["track_id", "frame"]).set_index(["track_id", "frame"])
    gid = first["green_track_id"].to_numpy(dtype=float, na_value=np.nan)
    q = pd.MultiIndex.from_arrays(
        [np.where(det, gid, -1).astype(np.int64), first["frame"].to_numpy()]
    )
    inten = key["intensity"].reindex(q).to_numpy(float).copy()
    inten[~det] = np.nan
    hit = merged_for_cell(
        first["cell_id"].to_numpy(), first["frame"].to_numpy(), inten, ratio=ratio
    )
    return q[hit]


def _empty_paired() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "cell_id": np.empty(0, np.int64),
            "frame": np.empty(0, np.int64),
            "x_um": np.empty(0),
            "y_um": np.empty(0),
            "green_track_id": pd.array([], dtype="Int64"),
            "flag_x_um": np.empty(0),
            "flag_y_um": np.empty(0),
            "pair_ambiguous": np.empty(0, dtype=bool),
            "flag_interpolated": np.empty(0, dtype=bool),
            "flag_split": np.empty(0, dtype=bool),
            "body_interpolated": np.empty(0, dtype=bool),
        }
    )


def _info(prior: LengthPrior, n_rows: int, paired: np.ndarray, amb: np.ndarray) -> dict:
    return {
        "n_unambiguous_pairs": int(prior.n_pairs),
        "p_len_quantiles_um": prior.quantiles() if prior.n_pairs else {},
        "p_len_median_um": prior.quantiles()["q50"] if prior.n_pairs else float("nan"),
        "p_len_histogram": {
            "edges_um": [round(float(e), 4) for e in prior.edges_um],
            "density": [
                float(v) for v in (prior.measured if prior.measured is not None else prior.density)
            ],
        },
        "paired_fraction": float(paired.mean()) if n_rows else float("nan"),
        # of the frames given a pairing, ambiguous ones too (left unpaired or bridged)
        "ambiguous_fraction": float(amb[paired | amb].mean()) if (paired | amb).any() else 0.0,
    }


def pair_tracks(
    red_tracks: pd.DataFrame,
    green_tracks: pd.DataFrame,
    *,
    params: PairParams,
    return_info: bool = False,
) -> pd.DataFrame | tuple[pd.DataFrame, dict]:
    """Pair every cell-body track with its flagellar-bundle track(s), frame by frame.

    Parameters
    ----------
    red_tracks, green_tracks : pandas.DataFrame
        Linked tracks with ``track_id, frame, x_um, y_um``; ``orientation_deg`` of the
        red detections (body axis) and ``intensity`` of the green are used when present.
    params : PairParams
        Radius, geometry, prior and track-smoothing settings (see the module docstring).
    return_info : bool
        Also return a dict for ``summary.json``: the |P| distribution measured on the
        recording's unambiguous pairs (quantiles and histogram), their number, the paired
        and the ambiguous fractions.

    Returns
    -------
    paired : pandas.DataFrame
        One row per frame of every red track, sorted by ``cell_id, frame``: ``cell_id``
        (= red ``track_id``), ``frame``, ``x_um``, ``y_um``, ``green_track_id`` (Int64,
        <NA> where unpaired), ``flag_x_um``, ``flag_y_um`` (NaN where unpaired),
        ``pair_ambiguous`` (bool), ``flag_interpolated`` (bool: bundle interpolated over
        a detector dropout of at most ``fill_gap_frames``, or carried in the body's frame
        over an unpaired stretch of at most ``carry_gap_frames``), ``flag_split`` (bool:
        the bundle is one half of a blob split as two merged bundles).
    info : dict
        Only with ``return_info``.
    """
    out, info = _pair_once(red_tracks, green_tracks, params, force=None)
    if params.cell_split_ratio > 0 and "intensity" in green_tracks.columns and len(out):
        force = _cell_merges(out, green_tracks, params.cell_split_ratio)
        if len(force):
            out, info = _pair_once(red_tracks, green_tracks, params, force=force)
    return (out, info) if return_info else out


def _pair_once(
    red_tracks: pd.DataFrame,
    green_tracks: pd.DataFrame,
    params: PairParams,
    *,
    force: pd.MultiIndex | None,
) -> tuple[pd.DataFrame, dict]:
    """One pass of :func:`pair_tracks`; ``force``: (green track, frame) rows to split."""
    red = _clean(red_tracks, "red tracks")
    green, first_half_id = split_merged_bundles(
        _clean(green_tracks, "green tracks"),
        ratio=params.split_merged_ratio,
        bodies=red,
        force=force,
    )
    if len(red) == 0:
        out = _empty_paired()
        return out, _info(default_prior(params), 0, np.zeros(0, bool), np.zeros(0, bool))
    n = len(red)
    gsel = np.full(n, -1, dtype=np.int64)
    amb = np.zeros(n, dtype=bool)
    prior = default_prior(params)
    neighbour_um = float("nan")
    if params.motion_weight > 0 and len(green):
        neighbour_um = swim_step_um(
            red, params.motion_lag_frames, radius_um=params.search_radius_um
        )
    if len(green):
        cand = _candidates(red, green, params, neighbour_um=neighbour_um)
        prior = measure_prior(cand.d[cand.unambiguous], params)
        ll = cand.geo + prior.logpdf(cand.d)
        chosen = assign(cand, ll, min_log_ratio=params.min_log_ratio)
        rid, gid = red["track_id"].to_numpy(), green["track_id"].to_numpy()
        if params.cell_p_weight > 0:
            ll = ll + cell_p_term(cand, chosen, rid, prior, params)
            chosen = assign(cand, ll, min_log_ratio=params.min_log_ratio)
        if params.track_weight > 0:
            for _ in range(params.track_passes):
                ll_t = ll + params.track_weight * track_term(
                    cand,
                    chosen,
                    rid,
                    gid,
                    params.track_window_frames,
                    red_frames=red["frame"].to_numpy(),
                    green_frames=green["frame"].to_numpy(),
                )
                chosen = assign(cand, ll_t, min_log_ratio=params.min_log_ratio)
            ll = ll_t
        alt = _best_alternative(cand, ll, chosen)
        gsel[cand.ri[chosen]] = cand.gj[chosen]
        amb[cand.ri[chosen]] = alt[chosen] > ll[chosen] - params.ambiguity_margin
    paired = gsel >= 0
    js = np.where(paired, gsel, 0)
    green_id = np.where(paired, green["track_id"].to_numpy()[js] if len(green) else -1, -1)
    frame = red["frame"].to_numpy()
    if paired.any():
        # brief blips with a bundle track: fewer than min_cooccurrence_frames together
        key = pd.Series(red["track_id"].to_numpy() * (int(green_id.max()) + 1) + green_id)
        count = key.map(key[paired].value_counts()).fillna(0).to_numpy()
        paired &= count >= params.min_cooccurrence_frames
    if params.merged_intensity_ratio > 0 and "intensity" in green.columns:
        paired &= ~merged_bundle(
            np.where(paired, green_id, -1), frame, green, ratio=params.merged_intensity_ratio
        )
        if params.cell_merged_intensity_ratio > 0:
            paired &= ~merged_for_cell(
                red["track_id"].to_numpy(),
                frame,
                np.where(paired, green["intensity"].to_numpy(float)[js], np.nan),
                ratio=params.cell_merged_intensity_ratio,
            )
    # rows the opt-in filters leave unpaired are not bridged by carry_bundle either
    held = np.zeros(n, dtype=bool)
    if params.merged_body_ratio > 0:
        held |= merged_body(red, ratio=params.merged_body_ratio)
    paired &= ~held
    amb &= paired  # flagged whether or not the pair is then made
    if params.unpair_ambiguous:
        # a coin flip between two pairings: no detection, and open to the fill and the
        # carry, which bridge it with the cell's own P from the frames around it
        paired &= ~amb
    gx = np.where(paired, green["x_um"].to_numpy()[js] if len(green) else np.nan, np.nan)
    gy = np.where(paired, green["y_um"].to_numpy()[js] if len(green) else np.nan, np.nan)
    if params.ambiguity_ratio > 0:
        dist = np.hypot(gx - red["x_um"].to_numpy(), gy - red["y_um"].to_numpy())
        near = ambiguous(red, gx, gy, dist, ratio=params.ambiguity_ratio)
        held |= near
        paired &= ~near
        gx, gy = np.where(paired, gx, np.nan), np.where(paired, gy, np.nan)
    gid_out = pd.array(np.where(paired, green_id, 0), dtype="Int64")
    gid_out[~paired] = pd.NA
    out = pd.DataFrame(
        {
            "cell_id": red["track_id"].to_numpy(np.int64),
            "frame": frame.astype(np.int64),
            "x_um": red["x_um"].to_numpy(float),
            "y_um": red["y_um"].to_numpy(float),
            "green_track_id": gid_out,
            "flag_x_um": gx,
            "flag_y_um": gy,
            "pair_ambiguous": amb,
            "flag_interpolated": np.zeros(n, dtype=bool),
            "_held": held,
        }
    )
    out = out.sort_values(["cell_id", "frame"], kind="stable").reset_index(drop=True)
    out, _ = interpolate_body_gaps(out, max_gap_frames=params.body_gap_frames)
    held = out.pop("_held").to_numpy()
    if params.fill_gap_frames > 0:
        out = fill_bundle_gaps(out, green, max_gap_frames=params.fill_gap_frames)
    if params.carry_gap_frames > 0:
        ori = None
        if "orientation_deg" in red.columns:
            key = red[["track_id", "frame", "orientation_deg"]].rename(
                columns={"track_id": "cell_id"}
            )
            ori = out[["cell_id", "frame"]].merge(key, on=["cell_id", "frame"], how="left")
            ori = ori["orientation_deg"].to_numpy(float)
        out = carry_bundle(
            out,
            ori,
            max_gap_frames=params.carry_gap_frames,
            agree_um=params.carry_agree_um,
            held=held,
        )
    out = parent_ids(out, first_half_id)[PAIRED_COLUMNS]
    info = _info(prior, n, out["flag_x_um"].notna().to_numpy(), out["pair_ambiguous"].to_numpy())
    info["neighbour_step_um"] = neighbour_um
    return out, info
