"""Frame-counted defaults at the recording's frame rate (:func:`for_frame_rate`).

Most ``*_frames`` defaults are durations at the paper's 100 frames/s: how long a cell may
be hidden (gap closing, 50 ms), how long two bundles stay merged (the carry, 0.3 s), the
velocity window (50 ms), the turn windows and how long a label must last. At 50 frames/s
the same counts would span twice the time, at 200 half of it. :func:`for_frame_rate` turns
those of :data:`DURATION_FIELDS` that are left at their defaults into the same durations at
the recording's ``fps``.

Counts that are numbers of samples rather than durations are kept: how many detections a
track needs to be more than noise (``link.min_track_frames``), the frames a body and a
bundle track must share (``pair.min_cooccurrence_frames``), the frames of the track term's
vote (``pair.track_window_frames``), the points of a velocity fit at a gap
(``link.gap_fit_frames``), a detector dropout (``link.memory_frames``) and the labelled
frames a run needs.

The velocity window is the exception among durations: it keeps the velocity noise of 5
frames at 100 frames/s (n as fps**(2/3)), so a faster camera also sharpens reversals.

Over the suite's 13 strict conditions drawn at 200 frames/s (the same 2 s, seed 0) this
moved body recall 0.988 -> 0.994, frame labels 0.986 -> 0.989 and identity changes
2.1 -> 1.3 per 1000; at 50 frames/s frame labels 0.967 -> 0.973 (``docs/validation.md``).
At 100 frames/s nothing changes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from .params import DEFAULT_FPS, PipelineParams

__all__ = ["DURATION_FIELDS", "describe_scaled", "for_frame_rate"]

#: section -> {field: smallest value it is scaled to}
DURATION_FIELDS: dict[str, dict[str, int]] = {
    "link": {"gap_close_frames": 1, "merge_bridge_frames": 1, "dim_gap_frames": 1},
    "pair": {
        "fill_gap_frames": 1,
        "carry_gap_frames": 1,
        "body_gap_frames": 1,
        "motion_lag_frames": 1,
    },
    "drift": {"step_frames": 1},
    "modes": {"velocity_window_frames": 3, "brief_reversal_frames": 1},
    "runs": {
        "turn_window_frames": 2,
        "turn_guard_frames": 1,
        "min_label_frames": 2,
        "max_gap_frames": 1,
        "max_bridge_frames": 1,
    },
}


def _round(x: float) -> int:
    return int(math.floor(x + 0.5))


def _odd(x: float) -> int:
    """The odd whole number nearest ``x`` (the larger one on a tie)."""
    return 2 * int(math.floor((x - 1) / 2 + 0.5)) + 1


def for_frame_rate(
    params: PipelineParams, fps: float, *, reference_fps: float = DEFAULT_FPS
) -> tuple[PipelineParams, dict[str, list[int]]]:
    """``params`` with its duration defaults (:data:`DURATION_FIELDS`) scaled to ``fps``.

    Parameters
    ----------
    params : PipelineParams
    fps : float
        The recording's frame rate.
    reference_fps : float
        The frame rate the defaults are given for (the paper's 100 frames/s).

    Returns
    -------
    params : PipelineParams
        A copy; unchanged where ``params.stack.scale_frame_defaults`` is false, ``fps``
        equals ``reference_fps`` or every such field was set to another value than its
        default. Applying it again changes nothing more.
    scaled : dict
        ``{"section.key": [default, value]}`` for every field it changed.

    Notes
    -----
    A field is scaled to ``round(default * fps / reference_fps)``, at least its minimum
    in :data:`DURATION_FIELDS`. ``modes.velocity_window_frames`` becomes the odd number
    nearest ``default * (fps / reference_fps) ** (2 / 3)`` (the same slope noise; the
    window is centred) and ``runs.turn_guard_frames``, which covers the frames that
    window smears a turn over, ``(window - 1) // 2``.
    A value given equal to the default counts as the default; set
    ``stack.scale_frame_defaults = false`` to take every count as frames.
    """
    if not params.stack.scale_frame_defaults or not fps > 0 or fps == reference_fps:
        return params, {}
    ratio = fps / reference_fps
    defaults = PipelineParams()
    changes: dict[str, dict[str, Any]] = {}
    scaled: dict[str, list[int]] = {}
    window = params.modes.velocity_window_frames
    for section, lows in DURATION_FIELDS.items():
        have, base = getattr(params, section), getattr(defaults, section)
        for name, low in lows.items():
            value, default = getattr(have, name), getattr(base, name)
            if value != default:
                continue
            if name == "velocity_window_frames":
                # the same velocity noise, not the same duration: the slope's noise goes
                # as fps / n**1.5, so n goes as fps**(2/3) (5 -> 3 at 50 fps, 7 at 200)
                new = max(low, _odd(default * ratio ** (2.0 / 3.0)))
                window = new
            elif name == "turn_guard_frames":
                continue  # from the window, below
            else:
                new = max(low, _round(default * ratio))
            if new != value:
                changes.setdefault(section, {})[name] = new
                scaled[f"{section}.{name}"] = [value, new]
    guard = params.runs.turn_guard_frames
    if guard == defaults.runs.turn_guard_frames:
        new = max(DURATION_FIELDS["runs"]["turn_guard_frames"], (window - 1) // 2)
        if new != guard:
            changes.setdefault("runs", {})["turn_guard_frames"] = new
            scaled["runs.turn_guard_frames"] = [guard, new]
    if not changes:
        return params, {}
    return (
        dataclasses.replace(
            params,
            **{s: getattr(params, s).replace(**kw) for s, kw in changes.items()},
        ),
        scaled,
    )


def describe_scaled(scaled: dict[str, list[int]], fps: float) -> str:
    """One progress line for what :func:`for_frame_rate` scaled."""
    shown = [k for k in ("modes.velocity_window_frames", "link.gap_close_frames") if k in scaled]
    more = len(scaled) - len(shown)
    return (
        f"frame-counted durations scaled to {fps:g} frames/s: "
        + ", ".join(f"{k} {scaled[k][0]} -> {scaled[k][1]}" for k in shown)
        + (f" and {more} more" if more else "")
        + " (summary.json frame_rate_scaled)"
    )
