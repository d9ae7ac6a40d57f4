"""One frozen, validated parameter object per stage, with defaults from the paper.

Every stage function takes its parameters as one of these dataclasses
(keyword-only), never as positional lists. ``from_dict`` rejects unknown keys
with a message naming the key, so typos in a ``bacttrack.toml`` fail loudly.

Units are in the names: ``*_um`` micrometres, ``*_s`` seconds, ``*_px`` pixels,
``*_frames`` frames, ``*_deg`` degrees.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Self

from .errors import InputError, ParameterError

# The paper's setup: 6.5 µm sCMOS pixels behind a 60x objective, 100 frames/s.
DEFAULT_PIXEL_SIZE_UM = 6.5 / 60.0
DEFAULT_FPS = 100.0


class _RangeError(Exception):
    """A range check failed inside ``validate``; re-raised with section, value and source."""

    def __init__(self, name: str, allowed: str) -> None:
        self.name, self.allowed = name, allowed
        super().__init__(f"{name} {allowed}")


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise _RangeError(name, msg)


def _show(value: Any) -> str:
    return (
        repr(value)
        if isinstance(value, str)
        else str(value).lower()
        if isinstance(value, bool)
        else str(value)
    )


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _coerce(kind: str, value: Any) -> tuple[bool, Any, str]:
    """Check ``value`` against a field's annotation; return (ok, value, what is allowed)."""
    optional = kind.endswith("| None")
    base = kind.removesuffix("| None").strip()
    if optional and isinstance(value, str) and value.strip().lower() in ("none", "null"):
        value = None  # TOML has no null: an optional key is emptied with the word
    if value is None:
        return optional, value, "a value (this key cannot be empty)"
    if base == "float":
        if not _is_number(value):
            return False, value, "a number"
        if not math.isfinite(value):
            return False, value, "a finite number"
        return True, float(value), ""
    if base == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            return False, value, "a whole number"
        return True, value, ""
    if base == "bool":
        return isinstance(value, bool), value, "true or false"
    if base == "str":
        return isinstance(value, str), value, "a string"
    if base.startswith("tuple[float"):
        ok = (
            isinstance(value, (list, tuple))
            and len(value) == 2
            and all(_is_number(v) and math.isfinite(v) for v in value)
        )
        return ok, tuple(float(v) for v in value) if ok else value, "two finite numbers"
    return True, value, ""


@dataclass(frozen=True)
class _Params:
    """Base: type and range validation, dict/TOML round trip with unknown keys rejected.

    Types come from the field annotations (a ``float`` key takes any finite number, an
    ``int`` key only whole numbers, ``bool`` only true/false); ranges from ``validate``.
    Every error names the section, the key, the value, where it came from and what is
    allowed.
    """

    section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        self._validated()

    def _validated(
        self, sources: Mapping[str, str] | None = None, section: str | None = None
    ) -> None:
        sources = sources or {}
        section = self.section if section is None else section
        for f in fields(self):
            value = getattr(self, f.name)
            ok, coerced, allowed = _coerce(str(f.type), value)
            if not ok:
                raise ParameterError(
                    self._message(section, f.name, value, sources, f"must be {allowed}")
                )
            if coerced is not value:
                object.__setattr__(self, f.name, coerced)
        try:
            self.validate()
        except _RangeError as exc:
            key = next(
                (k for k in re.split(r"[/ ]", exc.name) if hasattr(self, k)), exc.name.split("/")[0]
            )
            value = getattr(self, key, None)
            raise ParameterError(self._message(section, key, value, sources, exc.allowed)) from None

    @staticmethod
    def _message(
        section: str, key: str, value: Any, sources: Mapping[str, str], allowed: str
    ) -> str:
        where = sources.get(key, "")
        loc = f" (from {where})" if where else ""
        name = f"{section}.{key}" if section else key
        return f"parameter {name} = {_show(value)}{loc} {allowed}"

    def validate(self) -> None:  # overridden per stage
        pass

    @classmethod
    def from_dict(
        cls,
        data: Mapping[str, Any] | None = None,
        *,
        where: str | Mapping[str, str] = "",
        section: str | None = None,
    ) -> Self:
        """Build from ``{key: value}``; ``where`` names the source (per key, or for all).

        ``section`` is the name messages use (``detect_red`` rather than ``detect``).
        """
        data = dict(data or {})
        names = {f.name for f in fields(cls)}
        sources = where if isinstance(where, Mapping) else dict.fromkeys(data, where)
        for key in data:
            if key not in names:
                loc = f" (from {sources[key]})" if sources.get(key) else ""
                raise ParameterError(
                    f"unknown key {key!r}{loc} for section [{cls.section}]; "
                    f"allowed keys: {', '.join(sorted(names))}"
                )
        kwargs = {}
        for f in fields(cls):
            if f.name in data:
                value = data[f.name]
                if isinstance(value, list):
                    value = tuple(value)
                kwargs[f.name] = value
        obj = object.__new__(cls)
        for f in fields(cls):
            default = (
                f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            )
            object.__setattr__(obj, f.name, kwargs.get(f.name, default))
        obj._validated(sources, section)
        return obj

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> Self:
        return self.from_dict({**self.to_dict(), **changes})


@dataclass(frozen=True)
class StackParams(_Params):
    """How to open a recording and split its channels."""

    section: ClassVar[str] = "stack"
    pixel_size_um: float | None = None  # None: from metadata, else the paper's 0.1083
    fps: float | None = None  # None: from metadata, else 100
    layout: str = "channels"  # "channels" (hyperstack/OME/two files) or "side-by-side"
    red_channel: int = 0
    green_channel: int = 1
    # side-by-side only: which half is red, and the (dy, dx) shift of green onto red in
    # pixels; None measures it by phase correlation of the time-averaged halves.
    red_half: str = "left"
    split_shift_px: tuple[float, float] | None = None
    # cores one recording uses (detection runs in frame chunks on a thread pool);
    # None: all cores. Outputs are identical for any value.
    threads: int | None = None
    # fraction of the green signal that shows in the red channel (the bundle dye's tail
    # through the red filter), taken out before bodies are detected; None: measured per
    # recording and taken out when clearly present (bacttrack.detect.unmix); 0: off
    green_bleed_through: float | None = None
    # frame-counted durations (gap closing, the carry, the velocity and turn windows ...)
    # left at their defaults, which are the paper's 100 frames/s, are scaled to the
    # recording's frame rate (bacttrack.frame_rate); false takes every count as frames
    scale_frame_defaults: bool = True

    def validate(self) -> None:
        if self.green_bleed_through is not None:
            _check(
                0 <= self.green_bleed_through <= 0.5,
                "green_bleed_through",
                "must be in [0, 0.5] (a fraction of the green signal; 0 turns it off)",
            )
        if self.threads is not None:
            _check(self.threads >= 1, "threads", "must be >= 1 (or left out for all cores)")
        if self.pixel_size_um is not None:
            _check(self.pixel_size_um > 0, "pixel_size_um", "must be > 0 (µm per pixel)")
        if self.fps is not None:
            _check(self.fps > 0, "fps", "must be > 0 (frames per second)")
        _check(
            self.layout in ("channels", "side-by-side"),
            "layout",
            "must be 'channels' or 'side-by-side'",
        )
        _check(self.red_half in ("left", "right"), "red_half", "must be 'left' or 'right'")
        _check(
            self.red_channel >= 0 and self.green_channel >= 0,
            "red_channel/green_channel",
            "must be >= 0",
        )
        if self.split_shift_px is not None:
            _check(len(self.split_shift_px) == 2, "split_shift_px", "must be (dy, dx)")


@dataclass(frozen=True)
class DetectParams(_Params):
    """Detection of one channel. Use :meth:`red` / :meth:`green` for channel defaults."""

    section: ClassVar[str] = "detect"
    # expected object size (rod body 2.2 x 0.9 µm; bundle blurred by rotation)
    object_length_um: float = 2.2
    object_width_um: float = 0.9
    # static background: temporal percentile over blocks of frames (follows bleaching)
    background_percentile: float = 50.0
    background_block_frames: int = 200
    background_sample_frames: int = 60  # frames sampled per block for the percentile
    hot_pixel_sigma: float = 8.0  # pixels this far above the temporal median in every frame
    # threshold on the matched-filtered image, in units of its robust noise sigma
    threshold_sigma: float = 4.0
    # hysteresis: regions grow from the seeds above threshold_sigma down to this level
    low_threshold_sigma: float = 2.0
    # region area limits in µm², so that they hold at any pixel size (12 and 2000 px at
    # the default 6.5 / 60 µm/px); min_area_px / max_area_px, when set, replace them in pixels
    min_area_um2: float = 0.1407
    max_area_um2: float = 23.48
    min_area_px: int | None = None
    max_area_px: int | None = None
    # objects centred closer than this to the border are dropped (cut objects have
    # biased centres); None: half of object_length_um
    edge_margin_um: float | None = None
    chunk_frames: int = 64  # frames processed at once (bounds memory)
    tile_skip: bool = True  # skip tiles with no signal in a cheap first pass
    # a streak longer than this x the recording's median streak (major axis >= 2 x minor)
    # is two objects end to end, split in halves (detect.elongated); None: never (red)
    split_length_factor: float | None = None
    # a blob with more than this x the area and the intensity of the recording's median
    # single object, whose moments fit two of them, is two touching bodies, split
    # (detect.merged); None: never (green)
    split_area_factor: float | None = None

    def validate(self) -> None:
        _check(
            self.object_length_um > 0 and self.object_width_um > 0,
            "object_length_um/object_width_um",
            "must be > 0",
        )
        _check(
            0 <= self.background_percentile <= 100,
            "background_percentile",
            "must be within [0, 100]",
        )
        _check(self.background_block_frames >= 1, "background_block_frames", "must be >= 1")
        _check(self.background_sample_frames >= 1, "background_sample_frames", "must be >= 1")
        _check(self.threshold_sigma > 0, "threshold_sigma", "must be > 0")
        _check(
            self.low_threshold_sigma > 0,
            "low_threshold_sigma",
            "must be > 0 (capped at threshold_sigma)",
        )
        _check(
            0 < self.min_area_um2 <= self.max_area_um2,
            "min_area_um2",
            "must be > 0 and <= max_area_um2",
        )
        for name in ("min_area_px", "max_area_px"):
            v = getattr(self, name)
            _check(v is None or v > 0, name, "must be > 0 pixels, or null to use the µm² limit")
        if self.min_area_px is not None and self.max_area_px is not None:
            _check(self.min_area_px <= self.max_area_px, "min_area_px", "must be <= max_area_px")
        _check(self.chunk_frames >= 1, "chunk_frames", "must be >= 1")
        if self.split_length_factor is not None:
            _check(
                self.split_length_factor > 1,
                "split_length_factor",
                "must be > 1 (a multiple of the median object length) or null",
            )
        if self.split_area_factor is not None:
            _check(
                self.split_area_factor > 1,
                "split_area_factor",
                "must be > 1 (a multiple of the median object's area and intensity) or null",
            )

    def area_limits_px(self, pixel_size_um: float) -> tuple[float, float]:
        """(min, max) region area in pixels at ``pixel_size_um``: the µm² limits, or the
        pixel counts where those are set."""
        px2 = pixel_size_um**2
        lo = self.min_area_px if self.min_area_px is not None else self.min_area_um2 / px2
        hi = self.max_area_px if self.max_area_px is not None else self.max_area_um2 / px2
        return float(lo), float(hi)

    @classmethod
    def red(cls, **changes: Any) -> DetectParams:
        # two touching bodies read as one blob of ~1.6 x the area and ~2 x the intensity
        # of a single one; under 1 % of single bodies reach 1.4 x both (docs/validation.md)
        return cls.from_dict(
            {
                "object_length_um": 2.2,
                "object_width_um": 0.9,
                "split_area_factor": 1.4,
                **changes,
            }
        )

    @classmethod
    def green(cls, **changes: Any) -> DetectParams:
        # the rotating helix (radius 0.35 µm, 3.5 µm long) blurs to a ~1.2 µm wide smear
        # a bundle cut by the border still marks its cell's side: keep it closer to the edge
        # a streak longer than 1.45 x the recording's median streak is two bundles end to
        # end (cells in file, common in flow); single bundles of 2.5-5 µm stay below it in
        # all but ~4 % of frames (docs/validation.md)
        return cls.from_dict(
            {
                "object_length_um": 3.0,
                "object_width_um": 1.2,
                "edge_margin_um": 0.6,
                "split_length_factor": 1.45,
                **changes,
            }
        )


@dataclass(frozen=True)
class LinkParams(_Params):
    """Crocker–Grier linking (trackpy) of one channel."""

    section: ClassVar[str] = "link"
    # largest speed relative to the prediction (the lab frame when no drift is given:
    # swimming + drift); search range = max_speed / fps. 150 µm/s: the real recording's
    # swimmer drifts at ~70 µm/s, and a one-frame gap (memory) then needs 1.4 µm.
    max_speed_um_s: float = 150.0
    # largest speed relative to the flow when linking in the co-moving frame (the drift
    # given, or measured by a wide first pass): swimming (<= ~40 µm/s) plus noise, and
    # enough for a one-frame gap; a narrower range than max_speed prevents swaps
    max_swim_speed_um_s: float = 110.0
    # frames a track may miss; longer memory let tracks resume on a jittery dim cell's
    # detections and split the real recording's swimmer into two alternating tracks
    memory_frames: int = 1
    min_track_frames: int = 5
    predictive: bool = True  # link in the co-moving frame when a drift velocity is given
    # gap closing after trackpy (a LAP over track ends and starts, cost from the predicted
    # position and the appearance): frames a gap may span; 0 disables
    gap_close_frames: int = 5
    gap_fit_frames: int = 6  # end/start velocity fitted over this many frames
    gap_base_um: float = 0.6  # localisation + a missed frame's jitter
    # speed change tolerated over a gap (a reversal at 25 µm/s changes v by 50 µm/s)
    gap_speed_um_s: float = 40.0
    # crossings: two tracks closer than this are given their continuations again from
    # lines fitted before and after the encounter and their appearance; a track running
    # through another's end or start (touching cells, one blob) is cut there for the gap
    # closing to decide; 0 disables both
    crossing_distance_um: float = 1.2
    # merges: a track ending within merge_radius_um of another (two cells seen as one
    # blob) is joined to the track starting beside that one up to this many frames later
    # (where they part); 0 disables
    merge_bridge_frames: int = 40
    merge_radius_um: float = 2.5
    # a track ending and one starting dimmer than dim_intensity_fraction x the median
    # detection (a cell out of focus) may be joined over gaps up to this long
    dim_gap_frames: int = 15
    dim_intensity_fraction: float = 0.6
    # a track end and a later start up to this long after (s) are joined when the join is
    # clearly the likeliest reading of both within the cell's swimming reach (a cell out
    # of focus for longer than the gap closing reaches; gaps.close_long_gaps); 0 disables
    long_gap_s: float = 1.0

    def validate(self) -> None:
        _check(self.max_speed_um_s > 0, "max_speed_um_s", "must be > 0")
        _check(self.max_swim_speed_um_s > 0, "max_swim_speed_um_s", "must be > 0")
        _check(self.memory_frames >= 0, "memory_frames", "must be >= 0")
        _check(self.min_track_frames >= 1, "min_track_frames", "must be >= 1")
        _check(self.gap_close_frames >= 0, "gap_close_frames", "must be >= 0 (0 disables)")
        _check(self.gap_fit_frames >= 2, "gap_fit_frames", "must be >= 2")
        _check(self.gap_base_um > 0, "gap_base_um", "must be > 0 (µm)")
        _check(self.gap_speed_um_s >= 0, "gap_speed_um_s", "must be >= 0 (µm/s)")
        _check(self.crossing_distance_um >= 0, "crossing_distance_um", "must be >= 0 (0 disables)")
        _check(self.merge_bridge_frames >= 0, "merge_bridge_frames", "must be >= 0 (0 disables)")
        _check(self.merge_radius_um > 0, "merge_radius_um", "must be > 0 (µm)")
        _check(self.dim_gap_frames >= 0, "dim_gap_frames", "must be >= 0")
        _check(0 <= self.dim_intensity_fraction <= 1, "dim_intensity_fraction", "must be in [0, 1]")
        _check(self.long_gap_s >= 0, "long_gap_s", "must be >= 0 (s; 0 disables)")


@dataclass(frozen=True)
class PairParams(_Params):
    """Body ↔ bundle pairing (see :mod:`bacttrack.pair`)."""

    section: ClassVar[str] = "pair"
    # candidates: every bundle within body length + the longest plausible bundle
    # (2.2 + 5.0 µm); the assignment, the |P| prior and the track decide between them
    search_radius_um: float = 7.2
    body_length_um: float = 2.2  # the paper's rod
    max_bundle_length_um: float = 5.0  # real recordings: 2.5-5 µm
    prior_wrapped_share: float = 0.3  # weight of the wrapped bump in the physics |P| prior
    # the measured |P| histogram of unambiguous pairs weighs as many pairs as it holds,
    # the physics prior as this many
    prior_pseudo_pairs: int = 100
    # angle error of the body axis (orientation_deg) feeding the across-axis spread
    axis_sigma_deg: float = 12.0
    # weight (0..1) of the body-axis model against a uniform angle around the body (a
    # mixture of the two densities), reached by bodies at least axis_full_aspect x as long
    # as wide; rounder bodies give their axis less weight, a round one none
    axis_weight: float = 1.0
    axis_full_aspect: float = 1.6
    # the bundle's own long axis (green orientation_deg): a push/pull helix is coaxial with
    # its body, so its axis points back along P. Angle spread, weight (0 disables; below 1
    # so that a misleading axis, of a merged blob or a partly detected bundle, costs at
    # most log 0.2) and the aspect from which a detection's axis is fully trusted (a helix
    # 3.5 µm x ~1 µm blurred)
    bundle_axis_sigma_deg: float = 15.0
    bundle_axis_weight: float = 0.8
    bundle_axis_full_aspect: float = 3.0
    min_log_ratio: float = 0.0  # a pair needs a log-likelihood ratio above this
    # co-motion: a cell's own bundle moves with its body, so P changes little over
    # motion_lag_frames along both tracks, while a neighbour's bundle beside the body moves
    # with the neighbour (bacttrack.pair_motion); weight of that log ratio, 0 disables
    motion_weight: float = 1.0
    motion_lag_frames: int = 5
    # each cell's own |P| (its bundle length is its own): weight of the normal density of
    # its first-pass attached pairs' |P| mixed into the recording's prior (0 disables),
    # and the pairs a body track needs for it
    cell_p_weight: float = 0.5
    cell_p_min_pairs: int = 5
    track_window_frames: int = 10  # ± frames of the track-consistency term
    track_weight: float = 1.0  # 0 disables the smoothing over the cell's track
    track_passes: int = 2
    # pair_ambiguous: an alternative within this many log-likelihood units
    ambiguity_margin: float = 2.0
    min_cooccurrence_frames: int = 3  # frames a body track must share with a bundle track
    min_cooccurrence_fraction: float = 0.0  # unused since the per-frame pairing; kept for TOML
    # leave a frame unpaired when another body is within this factor of the bundle's
    # distance to its own body (crowded cells); 0 disables
    ambiguity_ratio: float = 0.0
    # leave a frame unpaired when its bundle is this much brighter than the bundle track's
    # median: two touching bundles detected as one blob; 0 disables
    merged_intensity_ratio: float = 1.6
    # ... or this much brighter than the running median of the bundles paired with the
    # same body (a merge that is a bundle track of its own); 0 disables. 1.6 trades about
    # 1-1.5 points of paired frames for +0.4-0.7 points of own bundle (docs/validation.md)
    cell_merged_intensity_ratio: float = 0.0
    # split a bundle detection this much brighter than its track's running median (101
    # frames) into the two halves of its ellipse, one per merged bundle, before the
    # assignment (flag_split); 0 disables
    split_merged_ratio: float = 1.6
    # ... and, after a first pass, split in the same way a paired detection this much
    # brighter than the running median (51 frames) of the bundles paired with the same
    # cell, then pair again: a merge that is a track of its own (its median is the
    # blob's); 0 disables
    cell_split_ratio: float = 1.4
    # interpolate a paired bundle over detector dropouts up to this long; 0 disables
    fill_gap_frames: int = 2
    # carry the bundle over longer unpaired stretches in the body's frame (P turned with
    # the body axis) when P on both sides agrees within carry_agree_um; 0 disables. 30
    # (0.3 s, about a mean run): bundles merged with a neighbour's often stay merged for
    # longer than 15 frames, and the agreement test keeps out a mode change in between
    carry_gap_frames: int = 30
    carry_agree_um: float = 1.0
    # a body track's gaps of at most this many frames (bridged by gap closing: the cell was
    # hidden under a neighbour, out of focus or missed) get rows with the body position
    # interpolated (body_interpolated): never paired with a detection there (the bundles
    # beside a hidden body are as likely a neighbour's), open to the carry; 0 disables
    body_gap_frames: int = 10
    # leave unpaired a body whose area exceeds this x the recording's median body area
    # (two touching or overlapping cells seen as one blob); 0 disables
    merged_body_ratio: float = 0.0
    # leave pair_ambiguous frames without a detection: the fill and the carry may bridge
    # them from the cell's own P (suite: own bundle +0.4 points, frame labels +0.15, paired
    # -0.7); false pairs them with the best-scoring detection
    unpair_ambiguous: bool = True

    def validate(self) -> None:
        _check(self.search_radius_um > 0, "search_radius_um", "must be > 0")
        _check(self.fill_gap_frames >= 0, "fill_gap_frames", "must be >= 0 (0 disables)")
        _check(self.carry_gap_frames >= 0, "carry_gap_frames", "must be >= 0 (0 disables)")
        _check(self.carry_agree_um > 0, "carry_agree_um", "must be > 0 (µm)")
        _check(self.body_gap_frames >= 0, "body_gap_frames", "must be >= 0 (0 disables)")
        _check(self.merged_body_ratio >= 0, "merged_body_ratio", "must be >= 0 (0 disables)")
        _check(
            self.split_merged_ratio == 0 or self.split_merged_ratio > 1,
            "split_merged_ratio",
            "must be > 1 (a blob brighter than one bundle), or 0 to disable",
        )
        _check(
            self.cell_split_ratio == 0 or self.cell_split_ratio > 1,
            "cell_split_ratio",
            "must be > 1 (a blob brighter than the cell's bundle), or 0 to disable",
        )
        _check(
            self.cell_merged_intensity_ratio >= 0,
            "cell_merged_intensity_ratio",
            "must be >= 0 (0 disables)",
        )
        _check(
            self.body_length_um > 0 and self.max_bundle_length_um > 0,
            "body_length_um/max_bundle_length_um",
            "must be > 0 (µm)",
        )
        _check(0 <= self.prior_wrapped_share < 1, "prior_wrapped_share", "must be in [0, 1)")
        _check(self.prior_pseudo_pairs >= 1, "prior_pseudo_pairs", "must be >= 1")
        _check(self.axis_sigma_deg > 0, "axis_sigma_deg", "must be > 0 (degrees)")
        _check(0 <= self.axis_weight <= 1, "axis_weight", "must be within [0, 1]")
        _check(
            self.axis_full_aspect >= 1,
            "axis_full_aspect",
            "must be >= 1 (major / minor axis; 1 trusts every body's axis fully)",
        )
        _check(self.bundle_axis_sigma_deg > 0, "bundle_axis_sigma_deg", "must be > 0 (degrees)")
        _check(
            0 <= self.bundle_axis_weight <= 1,
            "bundle_axis_weight",
            "must be within [0, 1] (0 disables the bundle-axis cue)",
        )
        _check(
            self.bundle_axis_full_aspect > 1,
            "bundle_axis_full_aspect",
            "must be > 1 (major / minor axis of a bundle detection)",
        )
        _check(
            0 <= self.cell_p_weight < 1,
            "cell_p_weight",
            "must be in [0, 1) (0 disables the cell's own |P|; below 1 keeps the prior)",
        )
        _check(self.cell_p_min_pairs >= 1, "cell_p_min_pairs", "must be >= 1")
        _check(self.track_window_frames >= 1, "track_window_frames", "must be >= 1")
        _check(self.track_weight >= 0, "track_weight", "must be >= 0 (0 disables)")
        _check(self.track_passes >= 1, "track_passes", "must be >= 1")
        _check(self.motion_weight >= 0, "motion_weight", "must be >= 0 (0 disables)")
        _check(self.motion_lag_frames >= 1, "motion_lag_frames", "must be >= 1")
        _check(self.ambiguity_margin >= 0, "ambiguity_margin", "must be >= 0")
        _check(self.min_cooccurrence_frames >= 1, "min_cooccurrence_frames", "must be >= 1")
        _check(
            0 <= self.min_cooccurrence_fraction <= 1,
            "min_cooccurrence_fraction",
            "must be within [0, 1]",
        )
        _check(self.ambiguity_ratio >= 0, "ambiguity_ratio", "must be >= 0 (0 disables)")
        _check(
            self.merged_intensity_ratio >= 0, "merged_intensity_ratio", "must be >= 0 (0 disables)"
        )


@dataclass(frozen=True)
class DriftParams(_Params):
    """Flow drift from non-motile cells."""

    section: ClassVar[str] = "drift"
    min_track_frames: int = 10
    step_frames: int = 5  # velocity from displacements over this many frames

    def validate(self) -> None:
        _check(self.min_track_frames >= 2, "min_track_frames", "must be >= 2")
        _check(self.step_frames >= 1, "step_frames", "must be >= 1")


@dataclass(frozen=True)
class ModeParams(_Params):
    """Velocity estimate and per-frame swim-mode labels."""

    section: ClassVar[str] = "modes"
    wrap_threshold_um: float = 1.1  # paper, Table S1
    velocity_window_frames: int = 5  # centred window for v_rel (localisation noise at 100 fps)
    # "edge-preserving": best of centred/backward/forward windows (sharp at reversals);
    # "centred": the plain centred least-squares window
    velocity_method: str = "edge-preserving"
    passive_spread_factor: float = 2.0  # passive if |v_rel| < factor * calibration spread
    # reversals of 1 .. this many frames (shorter than the velocity window) are found from
    # the body's backward step and end the run (modes.brief_reversals); 0 disables
    brief_reversal_frames: int = 3
    # ... where such a step is this many sigmas of the displacement noise from the
    # forward step the cell's speed predicts
    brief_reversal_sigmas: float = 5.0
    # at a reversal, the frame next to it takes the side of the turn that one
    # continuous two-line fit puts it on (modes.reversal_sides); False: the one-sided
    # window with the smaller residual
    locate_reversals: bool = True

    def validate(self) -> None:
        _check(self.wrap_threshold_um > 0, "wrap_threshold_um", "must be > 0")
        _check(self.velocity_window_frames >= 1, "velocity_window_frames", "must be >= 1")
        _check(
            self.velocity_method in ("edge-preserving", "centred"),
            "velocity_method",
            "must be 'edge-preserving' or 'centred'",
        )
        _check(self.passive_spread_factor >= 0, "passive_spread_factor", "must be >= 0")
        _check(
            self.brief_reversal_frames >= 0, "brief_reversal_frames", "must be >= 0 (0 disables)"
        )
        _check(self.brief_reversal_sigmas > 0, "brief_reversal_sigmas", "must be > 0")


@dataclass(frozen=True)
class RunParams(_Params):
    """Splitting trajectories into runs."""

    section: ClassVar[str] = "runs"
    reversal_angle_deg: float = 120.0  # direction change of v_rel that ends a run
    turn_window_frames: int = 5  # frames each side compared for the direction change
    # frames next to a candidate turn left out of both means: the velocity window smears a
    # turn over +-(velocity_window_frames - 1) // 2 frames (2 for the default 5)
    turn_guard_frames: int = 2
    min_label_frames: int = 5  # a label change must persist this long to split a run
    max_gap_frames: int = 2  # a longer gap in the track ends the run ...
    # ... unless it is at most this long and the runs either side agree in label and
    # direction (runs.bridge_gaps); 0 turns bridging off
    max_bridge_frames: int = 20
    min_labelled_frames: int = 3  # a run with fewer labelled frames stays unknown
    min_run_frames: int = 3

    def validate(self) -> None:
        _check(0 < self.reversal_angle_deg <= 180, "reversal_angle_deg", "must be in (0, 180]")
        _check(self.turn_window_frames >= 1, "turn_window_frames", "must be >= 1")
        _check(self.turn_guard_frames >= 0, "turn_guard_frames", "must be >= 0")
        _check(self.min_label_frames >= 1, "min_label_frames", "must be >= 1")
        _check(self.max_gap_frames >= 0, "max_gap_frames", "must be >= 0")
        _check(self.max_bridge_frames >= 0, "max_bridge_frames", "must be >= 0")
        _check(self.min_labelled_frames >= 1, "min_labelled_frames", "must be >= 1")
        _check(self.min_run_frames >= 1, "min_run_frames", "must be >= 1")


@dataclass(frozen=True)
class AngleParams(_Params):
    """ψ and θ."""

    section: ClassVar[str] = "angles"
    theta_lag_s: float = 0.05  # paper: histograms use ΔT = 0.05 s

    def validate(self) -> None:
        _check(self.theta_lag_s > 0, "theta_lag_s", "must be > 0")


@dataclass(frozen=True)
class StatsParams(_Params):
    """Tables, histograms and bootstrap confidence intervals."""

    section: ClassVar[str] = "stats"
    bin_width_deg: float = 15.0
    n_bootstrap: int = 1000
    confidence: float = 0.95
    seed: int = 0
    aligned_half_width_deg: float = 45.0

    def validate(self) -> None:
        _check(
            0 < self.bin_width_deg <= 180 and (360 / self.bin_width_deg).is_integer(),
            "bin_width_deg",
            "must divide 360",
        )
        _check(self.n_bootstrap >= 10, "n_bootstrap", "must be >= 10")
        _check(0 < self.confidence < 1, "confidence", "must be in (0, 1)")


@dataclass(frozen=True)
class PipelineParams(_Params):
    """All stages of ``bacttrack run``; sections of a ``bacttrack.toml``."""

    section: ClassVar[str] = ""
    stack: StackParams = field(default_factory=StackParams)
    detect_red: DetectParams = field(default_factory=DetectParams.red)
    detect_green: DetectParams = field(default_factory=DetectParams.green)
    link: LinkParams = field(default_factory=LinkParams)
    pair: PairParams = field(default_factory=PairParams)
    drift: DriftParams = field(default_factory=DriftParams)
    modes: ModeParams = field(default_factory=ModeParams)
    runs: RunParams = field(default_factory=RunParams)
    angles: AngleParams = field(default_factory=AngleParams)
    stats: StatsParams = field(default_factory=StatsParams)

    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any] | None = None, *, where: str | Mapping[str, str] = ""
    ) -> PipelineParams:
        """Sections over their defaults; ``where`` names the source for messages."""
        return layer_params([(where if isinstance(where, str) else "", data or {})])

    def merged(self, overrides: Mapping[str, Any], *, source: str = "") -> PipelineParams:
        """Return a copy with ``{section: {key: value}}`` overrides applied."""
        return layer_params([(source, overrides)], base=self)


def layer_params(
    layers: Sequence[tuple[str, Mapping[str, Any] | None]],
    *,
    base: PipelineParams | None = None,
) -> PipelineParams:
    """Apply configuration layers in order over the defaults, validating every value.

    This is the one place where configuration is layered: an experiment's
    ``bacttrack.toml``, a condition's, ``--config``, ``--set`` and the dedicated flags
    (``--pixel-size``, ...) are each one layer, later layers winning key by key.

    Parameters
    ----------
    layers : sequence of (str, mapping)
        ``(source, {section: {key: value}})``; ``source`` (a file name, ``--set``,
        ``--fps``, ...) is named in every error about a key it set.
    base : PipelineParams, optional
        What the layers apply to; the defaults when omitted.

    Returns
    -------
    PipelineParams

    Raises
    ------
    ParameterError
        Naming the section and key, the value, its source and what is allowed.
    """
    base = base or PipelineParams()
    names = [f.name for f in fields(PipelineParams)]
    data = {name: getattr(base, name).to_dict() for name in names}
    sources: dict[str, dict[str, str]] = {name: {} for name in names}
    for source, layer in layers:
        loc = f" (from {source})" if source else ""
        for section, values in (layer or {}).items():
            if section not in data:
                raise ParameterError(
                    f"unknown section [{section}]{loc}; allowed sections: {', '.join(names)}"
                )
            if not isinstance(values, Mapping):
                raise ParameterError(f"[{section}]{loc} must be a table of keys, got {values!r}")
            for key, value in values.items():
                if key not in data[section]:
                    raise ParameterError(
                        f"unknown key {key!r}{loc} for section [{section}]; "
                        f"allowed keys: {', '.join(sorted(data[section]))}"
                    )
                data[section][key] = value
                sources[section][key] = source
    return PipelineParams(
        **{
            name: type(getattr(base, name)).from_dict(data[name], where=sources[name], section=name)
            for name in names
        }
    )


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a ``bacttrack.toml`` into a ``{section: {key: value}}`` dict (not yet validated)."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", path) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path) from None
