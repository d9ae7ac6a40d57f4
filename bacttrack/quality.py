"""Self-check of one analysis: figures that reveal a pairing or tracking problem.

Computed from the final ``frames`` table alone (no ground truth), so it runs on every
real recording: the paired fraction, the |P| distribution of the pairs, the fragment rate
(track ends inside the field and before the recording's end, per 1000 cell-frames), and
the share of paired frames whose pairing was ambiguous or interpolated. Each figure has a
range; outside it a one-line warning says what it means and what to check.

Ranges
------
Chosen from the validation suite's 16 conditions (:mod:`bacttrack.synth.conditions`, run at
320² px x 150 frames, seeds 0 and 1, by ``experiments/pairing/measure.py``; results in
``experiments/pairing/RESULTS.md``), with margin:

- paired fraction (all cell-frames, in and out of focus): 0.83-0.94 in the ``strict``
  conditions (<= 60 cells per 512², peak SNR >= 2), 0.63 at 120 and 0.51 at 150 cells per
  512² -> warn below ``MIN_PAIRED_FRACTION`` = 0.6;
- |P| of the pairs: medians 2.4 µm (2.5-3 µm bundles) to 3.2 µm (4-5 µm bundles), 1.8 µm
  when crowded; 95th percentiles <= 3.7 µm. A median above body half-length + half the
  longest bundle (``MAX_MEDIAN_P_UM`` = 3.8 µm) means bundles paired with the wrong body;
  95th percentile warned above ``MAX_P95_UM`` = 4.8 µm;
- fragment rate: 1.0-7.2 per 1000 cell-frames in the strict conditions, 11-15 crowded
  (most from cells drifting out of focus or touching) -> ``MAX_FRAGMENTS_PER_1000`` = 20;
- ambiguous pairings: 0-2 % of the frames given a pairing (strict), 6-6.5 % crowded
  (since 0.2.0.dev12 they get no detection, so the share is of paired + ambiguous) ->
  ``MAX_AMBIGUOUS_FRACTION`` = 0.08;
- interpolated bundles (dropouts bridged, and unpaired stretches carried in the body's
  frame, :func:`bacttrack.pair_bridge.carry_bundle`; suite at 512² px x 200 frames, seed 0):
  1-4 % in the sparse-to-ordinary strict conditions, 5 % with touching cells, 7 % at 60
  and 11 % at 120 cells per 512² -> ``MAX_INTERPOLATED_FRACTION`` = 0.12;
- the frame rate: the suite draws its scenes at 50, 100 and 200 frames/s
  (``VALIDATED_FPS``); at 25 frames/s its baseline has 4-12 identity changes per 1000
  cell-frames (seeds 0-2, 0.2.0.dev25; 0.0-0.8 at 100).

- encounters: the share of detected body positions with another cell's body centre
  within ``ENCOUNTER_UM`` = 2.5 µm (just over a body length: touching, overlapping or
  passing side by side, where identities swap and bundles are confused). On the suite
  at 0.2.0.dev22 (512² x 200 frames, seeds 0-2) it is 0.03-0.11 in the ordinary strict
  conditions (<= 20 cells per 512²), 0.13-0.16 with crossing cells, 0.18-0.27 with
  touching cells, 0.19-0.25 at 60 and 0.33-0.34 at 120 cells per 512². Every scene
  above 0.15 misses a strict target (identity changes 2.6-12 per 1000, or own bundle
  0.92-0.97, or paired 0.83-0.94) -> ``MAX_ENCOUNTER_FRACTION`` = 0.15. The other
  figures stay inside their ranges at 60 cells per 512², so this is the one that says so.

Re-derive them when the suite's scenes or the detector change. Checked again for 0.2.0.dev1
(``detect.settings.SPLIT_DEPTH`` 0.85; 512² x 200 frames, seed 0): strict conditions
paired 0.86-0.95, fragments <= 2.4 per 1000, ambiguous <= 2.4 %, interpolated 1.4-7.2 %
(10.7 % at 120 cells per 512², 15 % at 150, which warns): inside every range. And for
0.2.0.dev2 (green objects split for length, ``detect_green.split_length_factor`` 1.6;
P carried over up to 30 frames, ``pair.carry_gap_frames``; seeds 0-2, 39 strict scenes):
paired 0.88-0.98, fragments <= 4.0 per 1000, ambiguous <= 3.0 %, interpolated 0.5-9.7 %,
median |P| 2.38-3.19 µm; none warns. Crowded, seed 0: interpolated 13.6 % at 120 cells
per 512² and 18 % at 150, which warn. And for 0.2.0.dev3 (merged bundles split,
``pair.split_merged_ratio`` 1.6, the shape-weighted body axis, the median-streak length
split; seeds 0-2, 39 strict scenes): paired 0.90-0.98, fragments <= 4.0 per 1000,
ambiguous <= 3.5 %, interpolated 0.4-7.7 %, median |P| 2.37-3.19 µm, none warns; split
bundles 0.2-7.4 % of the paired frames (crowded, seed 0: 7.4 % and 5.3 %) ->
``MAX_SPLIT_FRACTION`` = 0.12. And for 0.2.0.dev5 (touching bodies taken for two, their
merged bundle split as they lie; seeds 0-2): split bundles 0.2-8.1 % of the paired frames
in the strict conditions but touching cells, 9.3-19.6 % with touching cells (4 pairs per
512², side by side all the time), where the paired bundle still lies 0.05 µm (median) from
the true one and 95-97 % are the cell's own -> ``MAX_SPLIT_FRACTION`` = 0.22. And for
0.2.0.dev10 (body rows interpolated over gaps of <= 10 frames, ``pair.body_gap_frames``;
seeds 0-2): 0.3-2.6 % of the rows in the strict conditions but touching cells, 3.3-5.3 %
with touching cells, 2.4-3.5 % crowded -> ``MAX_BODY_INTERPOLATED_FRACTION`` = 0.08. And
for 0.2.0.dev14 (merged blobs also split by the cell's own bundle brightness,
``pair.cell_split_ratio``; seeds 0-2, the suite's scenes and a second draw of them with
the legacy switching): split bundles 0.5-11.7 % of the paired frames in the strict
conditions but touching cells, 10.4-23.5 % with touching cells, 12-15 % crowded ->
``MAX_SPLIT_FRACTION`` = 0.25; interpolated 0.6-11.3 %, body rows interpolated
0.3-5.3 %, fragments <= 3.9 per 1000, ambiguous <= 3.1 %, median |P| 2.38-3.20 µm:
inside the other ranges.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from ._schema import require_columns

__all__ = ["encounter_fraction", "encounter_rows", "fragment_ends", "quality_check"]

MIN_PAIRED_FRACTION = 0.6
MAX_MEDIAN_P_UM = 3.8
MAX_P95_UM = 4.8
MAX_FRAGMENTS_PER_1000 = 20.0
MAX_AMBIGUOUS_FRACTION = 0.08
MAX_INTERPOLATED_FRACTION = 0.12
MAX_SPLIT_FRACTION = 0.25
MAX_BODY_INTERPOLATED_FRACTION = 0.08
MAX_ENCOUNTER_FRACTION = 0.15
ENCOUNTER_UM = 2.5
#: frame rates of the suite's scenes (fps_50, the paper's 100, fps_200)
VALIDATED_FPS = (50.0, 200.0)
# an end this close to the field's edge is a cell leaving the field, not a lost track
BORDER_UM = 2.0
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def fragment_ends(
    frames: pd.DataFrame,
    *,
    field_um: tuple[float, float] | None = None,
    last_frame: int | None = None,
    border_um: float = BORDER_UM,
) -> pd.DataFrame:
    """Track ends inside the field and before the recording's last frame.

    Parameters
    ----------
    frames : pandas.DataFrame
        ``cell_id, frame, x_um, y_um`` (the ``frames`` table).
    field_um : (height, width), optional
        Field of view in µm; default: the extent of the cell positions.
    last_frame : int, optional
        Last frame of the recording; default: the last frame in ``frames``.
    border_um : float
        Ends within this distance of the field's edge are not fragments.

    Returns
    -------
    pandas.DataFrame
        One row per interior end: ``cell_id, frame, x_um, y_um``.
    """
    require_columns(frames, ["cell_id", "frame", "x_um", "y_um"], "frames")
    if not len(frames):
        return frames[["cell_id", "frame", "x_um", "y_um"]].iloc[:0]
    last = frames.sort_values(["cell_id", "frame"]).groupby("cell_id").tail(1)
    if field_um is None:
        x0, x1 = frames["x_um"].min(), frames["x_um"].max()
        y0, y1 = frames["y_um"].min(), frames["y_um"].max()
    else:
        x0, y0, y1, x1 = 0.0, 0.0, float(field_um[0]), float(field_um[1])
    end = int(frames["frame"].max()) if last_frame is None else int(last_frame)
    inside = (
        (last["x_um"] > x0 + border_um)
        & (last["x_um"] < x1 - border_um)
        & (last["y_um"] > y0 + border_um)
        & (last["y_um"] < y1 - border_um)
    )
    return last.loc[inside & (last["frame"] < end), ["cell_id", "frame", "x_um", "y_um"]]


def _detected(frames: pd.DataFrame) -> np.ndarray:
    """Rows with a body position that was detected (finite, not ``body_interpolated``)."""
    use = np.isfinite(frames[["x_um", "y_um"]].to_numpy(float)).all(axis=1)
    if "body_interpolated" in frames:
        use &= ~frames["body_interpolated"].fillna(False).to_numpy(bool)
    return use


def encounter_rows(frames: pd.DataFrame, *, radius_um: float = ENCOUNTER_UM) -> np.ndarray:
    """Which rows have another cell's detected body within ``radius_um`` of theirs.

    Parameters
    ----------
    frames : pandas.DataFrame
        ``cell_id, frame, x_um, y_um``; rows with ``body_interpolated`` True (no
        detection there) neither count nor are counted: they are False.
    radius_um : float
        Centre-to-centre distance (µm) that counts as an encounter.

    Returns
    -------
    (N,) bool ndarray
        In the order of ``frames``'s rows.
    """
    require_columns(frames, ["cell_id", "frame", "x_um", "y_um"], "frames")
    xyz = np.column_stack(
        [frames["x_um"], frames["y_um"], frames["frame"].to_numpy(float) * (2.0 * radius_um + 1.0)]
    )  # frames far apart on a third axis: one tree, pairs within a frame only
    hit = np.zeros(len(frames), dtype=bool)
    idx = np.flatnonzero(_detected(frames) & np.isfinite(xyz[:, 2]))
    if len(idx) < 2:
        return hit
    from scipy.spatial import cKDTree

    pairs = cKDTree(xyz[idx]).query_pairs(radius_um, output_type="ndarray")
    ids = frames["cell_id"].to_numpy()[idx]
    pairs = pairs[ids[pairs[:, 0]] != ids[pairs[:, 1]]]
    hit[idx[pairs.ravel()]] = True
    return hit


def encounter_fraction(frames: pd.DataFrame, *, radius_um: float = ENCOUNTER_UM) -> float:
    """Share of detected body positions with another cell's body within ``radius_um``
    (:func:`encounter_rows` over the rows with a detected body); NaN without rows."""
    require_columns(frames, ["cell_id", "frame", "x_um", "y_um"], "frames")
    use = _detected(frames)
    if not use.any():
        return float("nan")
    return float(encounter_rows(frames, radius_um=radius_um)[use].mean())


def _share(mask: pd.Series, among: pd.Series) -> float:
    n = int(among.sum())
    return float((mask & among).sum() / n) if n else float("nan")


def quality_check(
    frames: pd.DataFrame,
    *,
    field_um: tuple[float, float] | None = None,
    last_frame: int | None = None,
    pairing: dict[str, Any] | None = None,
    bleed: dict[str, Any] | None = None,
    fps: float | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """Quality figures of one analysis and warnings where they leave the validated range.

    Parameters
    ----------
    frames : pandas.DataFrame
        The final ``frames`` table (``cell_id, frame, x_um, y_um, flag_x_um, p_len_um``;
        ``pair_ambiguous``, ``flag_interpolated`` and ``flag_split`` are used when
        present).
    field_um : (height, width), optional
        Field of view in µm (default: the extent of the positions).
    last_frame : int, optional
        Last frame index of the recording (default: the last one in ``frames``).
    pairing : dict, optional
        The info dict of :func:`bacttrack.pair.pair_tracks` (``return_info=True``); its
        |P| distribution of the unambiguous pairs is passed through.
    bleed : dict, optional
        The bleed-through measure of :func:`bacttrack.detect.unmix.bleed_correction`;
        passed through as ``green_in_red`` (no warning: an estimate too unclean to apply
        is as often a body under every bundle as green light in the red channel).
    fps : float, optional
        The recording's frame rate, checked against :data:`VALIDATED_FPS`.

    Returns
    -------
    figures : dict
        For ``summary.json`` (``quality`` section): ``cell_frames``, ``cells``,
        ``paired_fraction``, ``p_len_quantiles_um``, ``fragments``,
        ``fragments_per_1000``, ``ambiguous_fraction``, ``interpolated_fraction``,
        ``split_fraction`` (paired frames whose bundle is half of a split merged blob),
        ``body_interpolated_fraction`` (rows whose body position is interpolated over a
        gap of its track), ``encounter_fraction`` (:func:`encounter_fraction`) and the
        ``ranges`` checked.
    warnings : list of str
        One line per figure outside its range (empty when all are within).
    """
    require_columns(frames, ["cell_id", "frame", "x_um", "y_um"], "frames")
    n = len(frames)
    paired = (
        frames["flag_x_um"].notna()
        if "flag_x_um" in frames
        else pd.Series(False, index=frames.index)
    )
    p = frames.loc[paired, "p_len_um"].to_numpy(float) if "p_len_um" in frames else np.array([])
    p = p[np.isfinite(p)]
    quant = (
        {f"q{int(round(100 * q)):02d}": float(np.quantile(p, q)) for q in QUANTILES}
        if len(p)
        else {}
    )
    ends = fragment_ends(frames, field_um=field_um, last_frame=last_frame)

    def flag(col: str) -> pd.Series:  # a boolean column, all False when absent
        if col not in frames:
            return pd.Series(False, index=frames.index)
        return frames[col].fillna(False).astype(bool)

    amb, interp = flag("pair_ambiguous"), flag("flag_interpolated")
    split, body_interp = flag("flag_split"), flag("body_interpolated")
    figures: dict[str, Any] = {
        "cell_frames": n,
        "cells": int(frames["cell_id"].nunique()) if n else 0,
        "paired_fraction": float(paired.mean()) if n else float("nan"),
        "p_len_quantiles_um": quant,
        "fragments": len(ends),
        "fragments_per_1000": 1000.0 * len(ends) / n if n else float("nan"),
        # among the frames a pairing was chosen for: ambiguous ones are left to the carry
        "ambiguous_fraction": _share(amb, paired | amb),
        "interpolated_fraction": _share(interp, paired),
        "split_fraction": _share(split, paired),
        # rows of a body interpolated over a gap of its track (no detection there)
        "body_interpolated_fraction": float(body_interp.mean()) if n else float("nan"),
        # bodies within ENCOUNTER_UM of another: how crowded the analysis found the field
        "encounter_fraction": encounter_fraction(frames) if n else float("nan"),
        "ranges": {
            "min_paired_fraction": MIN_PAIRED_FRACTION,
            "max_median_p_um": MAX_MEDIAN_P_UM,
            "max_p95_um": MAX_P95_UM,
            "max_fragments_per_1000": MAX_FRAGMENTS_PER_1000,
            "max_ambiguous_fraction": MAX_AMBIGUOUS_FRACTION,
            "max_interpolated_fraction": MAX_INTERPOLATED_FRACTION,
            "max_split_fraction": MAX_SPLIT_FRACTION,
            "max_body_interpolated_fraction": MAX_BODY_INTERPOLATED_FRACTION,
            "max_encounter_fraction": MAX_ENCOUNTER_FRACTION,
            "encounter_um": ENCOUNTER_UM,
            "validated_fps": list(VALIDATED_FPS),
        },
    }
    if fps is not None:
        figures["fps"] = float(fps)
    if pairing:
        figures["unambiguous_pairs"] = pairing.get("n_unambiguous_pairs")
        figures["unambiguous_p_len_quantiles_um"] = pairing.get("p_len_quantiles_um")
    if bleed:
        figures["green_in_red"] = dict(bleed)
    return figures, _warnings(figures)


def _warnings(f: dict[str, Any]) -> list[str]:
    out = []
    fps, (lo, hi) = f.get("fps"), VALIDATED_FPS
    if fps is not None and not lo <= fps <= hi:
        out.append(
            f"quality: {fps:g} frames/s lies outside the frame rates the suite validated "
            f"({lo:g}-{hi:g}); "
            + (
                "cells move far between frames, so identity and frame labels are less "
                "certain (25 frames/s: 4-12 identity changes per 1000 cell-frames)"
                if fps < lo
                else "the durations scaled to it are untested (bacttrack.frame_rate)"
            )
        )
    if not f["cell_frames"]:
        return [*out, "quality: no cell-frames (nothing detected or linked)"]
    if f["paired_fraction"] < MIN_PAIRED_FRACTION:
        out.append(
            f"quality: only {f['paired_fraction']:.0%} of cell-frames have a bundle "
            f"(validated >= {MIN_PAIRED_FRACTION:.0%}): check the green channel's detection "
            "or [pair] search_radius_um / max_bundle_length_um"
        )
    q = f["p_len_quantiles_um"]
    if q and q["q50"] > MAX_MEDIAN_P_UM:
        out.append(
            f"quality: median |P| {q['q50']:.2f} µm exceeds body half-length + half the "
            f"longest bundle ({MAX_MEDIAN_P_UM} µm): bundles may be paired with the wrong body"
        )
    if q and q["q95"] > MAX_P95_UM:
        out.append(
            f"quality: 5 % of pairs have |P| > {q['q95']:.2f} µm (validated <= "
            f"{MAX_P95_UM} µm): check the pixel size and for neighbours' bundles"
        )
    if f["fragments_per_1000"] > MAX_FRAGMENTS_PER_1000:
        out.append(
            f"quality: {f['fragments_per_1000']:.0f} track ends inside the field per 1000 "
            f"cell-frames (validated <= {MAX_FRAGMENTS_PER_1000:.0f}): tracks break; check "
            "the red detection, [link] max_swim_speed_um_s and gap_close_frames"
        )
    if np.isfinite(f["ambiguous_fraction"]) and f["ambiguous_fraction"] > MAX_AMBIGUOUS_FRACTION:
        out.append(
            f"quality: {f['ambiguous_fraction']:.0%} of pairs are ambiguous (validated <= "
            f"{MAX_AMBIGUOUS_FRACTION:.0%}): the field is crowded; modes of touching cells "
            "are less certain"
        )
    if (
        np.isfinite(f["interpolated_fraction"])
        and f["interpolated_fraction"] > MAX_INTERPOLATED_FRACTION
    ):
        out.append(
            f"quality: {f['interpolated_fraction']:.0%} of bundle positions are interpolated "
            f"or carried over gaps (validated <= {MAX_INTERPOLATED_FRACTION:.0%}): the green "
            "signal is weak or bundles merge; check the green detection"
        )
    if np.isfinite(f["split_fraction"]) and f["split_fraction"] > MAX_SPLIT_FRACTION:
        out.append(
            f"quality: {f['split_fraction']:.0%} of bundle positions are halves of blobs split "
            f"as two merged bundles (validated <= {MAX_SPLIT_FRACTION:.0%}): bundles touch "
            "often (a crowded field) or their brightness jumps (focus); P of those frames is "
            "less certain ([pair] split_merged_ratio, cell_split_ratio)"
        )
    enc = f.get("encounter_fraction", float("nan"))
    if np.isfinite(enc) and enc > MAX_ENCOUNTER_FRACTION:
        out.append(
            f"quality: {enc:.1%} of detected bodies have another cell's body within "
            f"{ENCOUNTER_UM:g} µm (validated <= {MAX_ENCOUNTER_FRACTION:.0%}): a crowded "
            "field; expect more identity changes and bundles paired with a neighbour (the "
            "suite at 60 cells per 512²: 4-5 identity changes per 1000 cell-frames, "
            "own bundle 0.96-0.98)"
        )
    bi = f.get("body_interpolated_fraction", float("nan"))
    if np.isfinite(bi) and bi > MAX_BODY_INTERPOLATED_FRACTION:
        out.append(
            f"quality: {bi:.0%} of body positions are interpolated over gaps of their tracks "
            f"(validated <= {MAX_BODY_INTERPOLATED_FRACTION:.0%}): bodies are often lost "
            "(dim or defocused red channel, touching cells); check the red detection"
        )
    return out
