"""Splitting objects far longer than the recording's typical one: two bundles end to end.

Two bundles that line up end to end (cells swimming in file, or crossing at a shallow
angle) form one continuous streak; the filtered profile along it does not dip, so the
split of touching objects (:mod:`bacttrack.detect.objects`) keeps it whole, and its centre
lies between the two bundles, ~1 µm from each. Bundle length varies from cell to cell
by about ±25 % (axial length 2.5–5 µm over the paper's range), so a streak whose major
axis exceeds ``factor`` times the median of the recording's streaks is taken for two,
each centred on one half of its second-moment ellipse. The median is the recording's own:
nothing here assumes a bundle length. It is the median of the streaks (objects at least
``settings.SPLIT_LENGTH_MIN_ASPECT`` times as long as wide), not of every object: wrapped
and defocused bundles are round and short, and with them in the median a recording's
mode mix moved the threshold (0.2.0.dev2 split 76 % of the isolated, single attached
bundles of the long-bundle condition, and 13 % in the baseline).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .._halves import HALF_OFFSET_SIGMA, half_offsets
from . import settings

__all__ = ["HALF_OFFSET_SIGMA", "split_elongated"]


def split_elongated(
    det: pd.DataFrame, *, factor: float | None, pixel_size_um: float
) -> pd.DataFrame:
    """Replace each streak longer than ``factor`` x the median streak by its two halves.

    Parameters
    ----------
    det : DataFrame
        Detections (``DETECTION_COLUMNS``), sorted by frame.
    factor : float or None
        Length ratio above which an object counts as two; None leaves ``det`` as it is.
    pixel_size_um : float
        µm per pixel (the halves' pixel coordinates).

    Returns
    -------
    DataFrame
        ``det`` with every such object replaced by two rows: centres
        ``HALF_OFFSET_SIGMA * major / 4`` either side along the major axis, half the
        intensity, area and major axis; minor axis, orientation and SNR kept. Only
        streaks are split: objects at least ``settings.SPLIT_LENGTH_MIN_ASPECT`` times as
        long as wide, and the median is over those streaks. Sorted by frame (stable). With
        fewer than ``settings.SPLIT_LENGTH_MIN_OBJECTS`` streaks the median says too little
        and nothing is split.
    """
    if factor is None or len(det) < settings.SPLIT_LENGTH_MIN_OBJECTS:
        return det
    major = det["major_um"].to_numpy(float)
    minor = det["minor_um"].to_numpy(float)
    # the reference is the median streak: round objects (wrapped bundles, defocused ones)
    # are not what a streak is compared with, and their share varies from recording to
    # recording
    streak = major >= settings.SPLIT_LENGTH_MIN_ASPECT * minor
    if streak.sum() < settings.SPLIT_LENGTH_MIN_OBJECTS:
        return det
    long = (major > factor * float(np.median(major[streak]))) & streak
    if not long.any():
        return det
    a = det[long]
    dx, dy = half_offsets(a["major_um"].to_numpy(float), a["orientation_deg"].to_numpy(float))
    halves = []
    for sign in (-1.0, 1.0):
        h = a.copy()
        h["x_um"] = a["x_um"] + sign * dx
        h["y_um"] = a["y_um"] + sign * dy
        h["x_px"] = a["x_px"] + sign * dx / pixel_size_um
        h["y_px"] = a["y_px"] + sign * dy / pixel_size_um
        h["intensity"] = a["intensity"] / 2.0
        h["area_px"] = (a["area_px"] // 2).astype(det["area_px"].dtype)
        h["major_um"] = a["major_um"] / 2.0
        halves.append(h)
    out = pd.concat([det[~long], *halves], ignore_index=True)
    return out.sort_values("frame", kind="stable").reset_index(drop=True)
