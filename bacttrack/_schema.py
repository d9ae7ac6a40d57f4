"""The one place for bacttrack's table schema and conventions.

Column lists of every table the project writes, the swim modes, the mode palette, table
checks (:func:`require_columns`), the same-track row lookup (:func:`shifted_rows`) and the
flow direction. Every other module imports these; none defines its own copy.

This module imports nothing from bacttrack except :mod:`bacttrack.errors`, so any module may
import it without an import circle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from .errors import InputError

# ----------------------------------------------------------------------------- modes

#: Per-frame labels, in code order (``runs`` stores them as indices into this tuple).
MODES: tuple[str, ...] = ("push", "pull", "wrapped", "passive", "unknown")
#: The labels a run or a table row can carry (``unknown`` is not a swim mode).
SWIM_MODES: tuple[str, ...] = ("push", "pull", "wrapped", "passive")
#: Rows of the pooled tables: every swim mode, then ``all``.
ROW_MODES: tuple[str, ...] = (*SWIM_MODES, "all")
#: Modes for which ψ (the angle of P) is defined.
PSI_MODES: tuple[str, ...] = ("push", "pull", "passive")

#: One palette for every figure, overlay and report (Okabe–Ito, colour-blind safe).
MODE_COLORS: dict[str, str] = {
    "push": "#0072B2",  # blue
    "pull": "#D55E00",  # vermillion
    "wrapped": "#009E73",  # bluish green
    "passive": "#999999",  # grey
    "unknown": "#CC79A7",  # reddish purple
    "all": "#000000",
}


def mode_rgb(mode: str) -> tuple[int, int, int]:
    """The mode's colour as 0–255 RGB (unknown modes get the ``unknown`` colour)."""
    hexstr = MODE_COLORS.get(mode, MODE_COLORS["unknown"]).lstrip("#")
    return tuple(int(hexstr[i : i + 2], 16) for i in (0, 2, 4))


# ----------------------------------------------------------------------------- columns

#: ``frames.csv`` of a run folder (the contract's columns, in order).
FRAME_COLUMNS: list[str] = [
    "cell_id",
    "frame",
    "time_s",
    "x_um",
    "y_um",
    "flag_x_um",
    "flag_y_um",
    "p_len_um",
    "vx_um_s",
    "vy_um_s",
    "speed_um_s",
    "mode",
    "run_id",
    "theta_deg",
    "psi_deg",
]
#: ``runs.csv`` of a run folder: the contract's columns.
RUN_COLUMNS: list[str] = [
    "run_id",
    "cell_id",
    "mode",
    "start_frame",
    "end_frame",
    "n_frames",
    "duration_s",
    "speed_um_s",
    "mode_agreement",
]
#: What :func:`bacttrack.runs.split_runs` returns: the contract's columns plus the number
#: of frames in which the cell was actually observed, and the share of those beside
#: another cell (an encounter).
RUN_TABLE_COLUMNS: list[str] = [*RUN_COLUMNS, "n_observed", "encounter_fraction"]
#: ``tracks_red.csv`` / ``tracks_green.csv``.
TRACK_COLUMNS: list[str] = [
    "track_id",
    "frame",
    "x_um",
    "y_um",
    "x_px",
    "y_px",
    "intensity",
    "area_px",
]


def require_columns(table: pd.DataFrame, columns: Sequence[str], what: str) -> None:
    """Raise :class:`InputError` when ``table`` lacks any of ``columns``.

    Parameters
    ----------
    table : pandas.DataFrame
        Table to check.
    columns : sequence of str
        Required column names.
    what : str
        Name of the table for the message.
    """
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise InputError(f"{what} table lacks column(s) {', '.join(missing)}")


def shifted_rows(group: np.ndarray, frame: np.ndarray, offset: int) -> np.ndarray:
    """Row index of the same group at ``frame + offset``, or -1 where there is none.

    Parameters
    ----------
    group : (N,) int ndarray
        Integer group code per row (e.g. from :func:`pandas.factorize` of ``cell_id``).
    frame : (N,) int ndarray
        Integer frame per row; (group, frame) must be unique.
    offset : int
        Frame offset to look up.

    Returns
    -------
    (N,) int64 ndarray
        Row indices into the input arrays, -1 where the frame is absent.
    """
    group = np.asarray(group, dtype=np.int64)
    frame = np.asarray(frame, dtype=np.int64)
    n = len(frame)
    if n == 0:
        return np.empty(0, dtype=np.int64)
    fmin, fmax = int(frame.min()), int(frame.max())
    span = fmax - fmin + 1
    keys = group * span + (frame - fmin)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    target_frame = frame + offset
    inside = (target_frame >= fmin) & (target_frame <= fmax)
    target = group * span + (target_frame - fmin)
    pos = np.clip(np.searchsorted(sorted_keys, target), 0, n - 1)
    found = inside & (sorted_keys[pos] == target)
    return np.where(found, order[pos], -1)


# ----------------------------------------------------------------------------- flow

#: The flow direction when there is no drift: the +y image axis (the contract).
DEFAULT_FLOW: tuple[float, float] = (0.0, 1.0)


def flow_direction(vector: Sequence[float] | None) -> tuple[float, float]:
    """Unit vector of a drift velocity or direction; +y when it is absent, zero or not finite.

    Parameters
    ----------
    vector : (2,) sequence of float or None
        ``(vx, vy)`` in any unit.

    Returns
    -------
    (float, float)
        The unit vector ``(fx, fy)``.
    """
    if vector is None:
        return DEFAULT_FLOW
    vx, vy = (float(v) for v in vector)
    norm = math.hypot(vx, vy)
    if norm == 0.0 or not math.isfinite(norm):
        return DEFAULT_FLOW
    return (vx / norm, vy / norm)


def flow_normal(flow_dir: Sequence[float] = DEFAULT_FLOW) -> tuple[np.ndarray, np.ndarray]:
    """Unit flow direction f and its normal n = (−f_y, f_x) (the θ = +90° direction)."""
    f = np.asarray(flow_direction(flow_dir), dtype=np.float64)
    return f, np.array([-f[1], f[0]])
