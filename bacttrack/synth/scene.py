"""Scene description of a synthetic recording: :class:`SceneSpec` and the recording object.

:class:`SceneSpec` is a frozen description of everything :func:`~bacttrack.synth.draw_recording`
simulates; a seed turns it into one recording. Its first fields are the keywords of the
original ``draw_recording`` with the same defaults (so a default spec and a seed give the very
same recording as before); the fields after ``visible_inset_um`` are opt-in variations that
draw per-cell properties from ranges (bundle length, focal offset, peak SNR), bleach the dyes,
and add crossing, touching and turning cells. They are off by default and enter
``params`` only when set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from .._schema import SWIM_MODES
from ..errors import ParameterError
from ..params import DEFAULT_FPS, DEFAULT_PIXEL_SIZE_UM

#: The truth's swim modes, in code order (``PUSH`` .. ``PASSIVE`` index this tuple).
MODES = SWIM_MODES

PUSH, PULL, WRAPPED, PASSIVE = 0, 1, 2, 3
RUN_TIME_S = {"push": 0.30, "pull": 0.39, "wrapped": 0.56}  # mean run durations
SPEED_UM_S = {"push": 25.8, "pull": 16.6, "wrapped": 17.2}  # mean swimming speeds

# geometry (µm)
BODY_LENGTH_UM = 2.2
BODY_WIDTH_UM = 0.9
PSF_SIGMA_UM = 0.12
BUNDLE_RADIUS_UM = 0.35
BUNDLE_PITCH_UM = 2.0
BUNDLE_LENGTH_UM = 3.5
# body centre -> bundle centre along the axis (push/pull/passive) of the legacy fixed geometry;
# the paper's 3.5 µm bundle attached at the pole of a 2.2 µm body would put it at
# 1.1 + 1.75 = 2.85 µm: SceneSpec.bundle_length_um draws per-cell lengths attached at the pole
BUNDLE_OFFSET_UM = 2.5
BUNDLE_THICKNESS_UM = 0.06  # extra Gaussian width of the filament bundle
WRAP_RADIUS_UM = 0.55
WRAP_PITCH_UM = 1.0
WRAP_LENGTH_UM = 2.0
WRAP_OFFSET_UM = 0.45  # body centre -> wrapped bundle centre, towards the flagellated pole
DEPTH_OF_FIELD_UM = 0.7

_BODY_SPACING_UM = 0.07
_HELIX_SPACING_UM = 0.05
_N_BLUR_PHASES = 6


# --------------------------------------------------------------------------------------
# the recording object


@dataclass
class _Scene:
    """Per-slot state arrays, shape (T, N) unless noted; what :func:`render_frames` needs."""

    x_um: np.ndarray  # wrapped body centre
    y_um: np.ndarray
    alpha: np.ndarray  # body axis angle (rad)
    z_um: np.ndarray
    mode: np.ndarray  # int8 codes, see MODES
    phase0: np.ndarray  # (N,) bundle phase at t = 0 (rad)
    red_gain: np.ndarray  # (N,) cell-to-cell brightness factors
    green_gain: np.ndarray  # (N,)
    has_bundle: np.ndarray  # (N,) bool
    illumination: np.ndarray  # (C, Y, X) float32 relative illumination (median 1)
    background_field: np.ndarray  # (C, Y, X) float32 background x illumination
    hot_yx: np.ndarray  # (C, n, 2) int positions
    hot_value: np.ndarray  # (C, n) counts added
    noise_seed: int
    red_total: float  # integrated counts of an in-focus body (before gains)
    green_total: float  # integrated counts of a bundle
    # opt-in variations (None: the legacy fixed geometry / no bleaching)
    bundle_length_um: np.ndarray | None = None  # (N,) attached bundle length
    bundle_offset_um: np.ndarray | None = None  # (N,) body centre -> bundle centre
    bleach: np.ndarray | None = None  # (T,) signal factor per frame


@dataclass
class SynthRecording:
    """A synthetic recording and its ground truth.

    Attributes
    ----------
    stack : ndarray or None
        (T, 2, Y, X) uint16, channel 0 red (body), 1 green (bundle); (T, Y, X) with
        ``single_channel=True``; None when drawn with ``render=False`` (use
        :func:`render_frames` / :func:`write_recording`).
    frames : DataFrame
        Truth per cell and frame (columns in :data:`FRAME_COLUMNS`).
    runs : DataFrame
        Truth per run (columns in :data:`RUN_COLUMNS`).
    pixel_size_um, fps : float
    drift_um_s : tuple of float
        (vx, vy) flow drift added to every cell's lab-frame motion.
    params : dict
        Every scene parameter (JSON-serialisable), the integer seed and derived values.
    """

    stack: np.ndarray | None
    frames: pd.DataFrame
    runs: pd.DataFrame
    pixel_size_um: float
    fps: float
    drift_um_s: tuple[float, float]
    params: dict[str, Any]
    _scene: _Scene | None = field(default=None, repr=False)

    @property
    def spec(self) -> SceneSpec:
        """The :class:`SceneSpec` this recording was drawn from."""
        return SceneSpec.from_params(self.params)

    @property
    def n_frames(self) -> int:
        return int(self.params["n_frames"])

    @property
    def shape(self) -> tuple[int, int]:
        """(Y, X) of one channel."""
        return tuple(self.params["shape"])  # type: ignore[return-value]


TRUTH_FRAME_COLUMNS = [
    "cell_id",
    "frame",
    "time_s",
    "x_um",
    "y_um",
    "x_px",
    "y_px",
    "flag_x_um",
    "flag_y_um",
    "px_um",
    "py_um",
    "p_len_um",
    "mode",
    "run_id",
    "visible",
    "in_focus",
    "isolated",
    "vx_um_s",
    "vy_um_s",
    "speed_um_s",
    "orientation_deg",
    "z_um",
]
TRUTH_RUN_COLUMNS = [
    "run_id",
    "cell_id",
    "mode",
    "start_frame",
    "end_frame",
    "n_frames",
    "duration_s",
    "speed_um_s",
    "censored",
]


#: Old names of the truth columns (other modules and tests import them).
FRAME_COLUMNS = TRUTH_FRAME_COLUMNS
RUN_COLUMNS = TRUTH_RUN_COLUMNS

Range = tuple[float, float]


@dataclass(frozen=True)
class SceneSpec:
    """Everything a synthetic recording is drawn from (all lengths in µm, times in s).

    Legacy fields (the keywords of ``draw_recording``, same defaults)
    ------------------------------------------------------------------
    n_cells : int
        Cells simulated; they start inside the field of view (ignored with ``density``).
    shape : (int, int)
        (Y, X) pixels of one channel.
    n_frames, fps, pixel_size_um
        Length and calibration of the recording.
    drift_um_s : (float, float)
        Uniform flow drift (vx, vy) in µm/s added to every cell's motion.
    passive : bool
        All cells non-motile (mode ``passive``): Brownian motion
        (``passive_diffusion_um2_s``) plus drift; bundle drawn but not rotating when
        ``passive_bundle``.
    alignment : float in [0, 1)
        Target ``<cos 2θ>`` of the swimming direction relative to the flow direction
        (unit vector of ``drift_um_s``, +y without drift), kept by a nematic restoring
        torque (``params["alignment_kappa"]``). 0: isotropic.
    mode_mix : dict, optional
        Fractions of cells *starting* in each mode; default: the switching chain's
        stationary time fractions. ``switching=False`` keeps every cell in its first mode.
    density : float, optional
        Cells per 1000 µm² of the simulation box; overrides ``n_cells`` and places cells
        uniformly over the whole box.
    snr_scale : float
        Multiplies both signal amplitudes (``red_peak``, ``green_peak``: peak counts above
        background of an in-focus body / bundle before the cell-to-cell spread).
    focus_dimming : bool
        Cells wander in z (OU walk, std ``z_sigma_um``, time ``z_tau_s``); beyond half the
        0.7 µm depth of field they dim and blur. False: z = 0 for all cells.
    hot_pixels : int
        Hot pixels per channel (fixed positions, +1000..4000 counts in every frame).
    illumination_gradient : float
        Peak-to-peak relative amplitude of the smooth illumination field.
    single_channel : bool
        Render the red channel only.
    noise : bool
        Gaussian read noise (``noise_sigma``); False renders noise-free images.
    switching, p_pull_to_wrapped, speed_spread, rotational_diffusion_rad2_s,
    passive_diffusion_um2_s, swimmer_diffusion_um2_s, passive_bundle, bundle_rotation_hz,
    background, noise_sigma, red_peak, green_peak, brightness_spread, shot_noise,
    bleed_through, z_sigma_um, z_tau_s, margin_um, isolation_radius_um, visible_inset_um
        Switching chain, motion, optics and truth conventions (see the package docs).

    Opt-in variations (off by default)
    ----------------------------------
    bundle_length_um : (float, float), optional
        Per-cell axial length of the attached bundle, uniform in the range; the bundle is
        attached at the pole, so its centre lies ``BODY_LENGTH_UM / 2 + length / 2`` from the
        body centre (the paper's 3.5 µm bundle: 2.85 µm). None: the legacy fixed 3.5 µm
        bundle centred 2.5 µm from the body centre.
    z_offset_um : (float, float), optional
        Per-cell constant focal offset added to the z walk, uniform in the range (defocus).
    peak_snr : (float, float), optional
        Per-cell, per-channel peak SNR of an in-focus cell (peak counts above background /
        ``noise_sigma``), uniform in the range; replaces ``red_peak``, ``green_peak``,
        ``snr_scale`` and ``brightness_spread``.
    bleach_fraction : float
        Fraction of the signal lost by the last frame (exponential decay, both dyes).
    crossing_pairs : int
        Pairs of swimming cells whose paths are made to cross (centres within 0.3 µm)
        at a random frame of the middle half of the recording, inside the field.
    touching_pairs : int
        Pairs of cells that swim side by side, touching (centres ``touching_gap_um``
        apart, perpendicular to the common axis), with the same modes and speeds.
    touching_gap_um : float
        Centre-to-centre distance of a touching pair.
    turning_fraction : float in [0, 1]
        Fraction of swimming cells that turn steadily (circular paths).
    turn_rate_deg_s : (float, float)
        Range of the turning cells' angular speed (sign random).
    subframe_switching : bool
        A mode switch happens at a uniformly random time between two frames, not on a
        frame: the step that holds it mixes the two velocities in proportion, and each
        frame's truth mode is the mode at that frame's time. False (the legacy scene):
        the switch falls on the frame that starts the new run, so that frame's mode is a
        convention (its position was reached at the old velocity).
    """

    n_cells: int = 20
    shape: tuple[int, int] = (512, 512)
    n_frames: int = 300
    fps: float = DEFAULT_FPS
    pixel_size_um: float = DEFAULT_PIXEL_SIZE_UM
    drift_um_s: tuple[float, float] = (0.0, 0.0)
    passive: bool = False
    alignment: float = 0.0
    mode_mix: Mapping[str, float] | None = None
    density: float | None = None
    snr_scale: float = 1.0
    focus_dimming: bool = True
    hot_pixels: int = 5
    illumination_gradient: float = 0.15
    single_channel: bool = False
    noise: bool = True
    switching: bool = True
    p_pull_to_wrapped: float = 0.5
    speed_spread: float = 0.15
    rotational_diffusion_rad2_s: float = 0.2
    passive_diffusion_um2_s: float = 0.3
    swimmer_diffusion_um2_s: float = 0.0
    passive_bundle: bool = True
    bundle_rotation_hz: float = 50.0
    background: tuple[float, float] = (117.0, 200.0)
    noise_sigma: tuple[float, float] = (10.0, 22.0)
    red_peak: float = 50.0
    green_peak: float = 100.0
    brightness_spread: float = 0.2
    shot_noise: bool = False
    bleed_through: float = 0.0
    z_sigma_um: float = 0.3
    z_tau_s: float = 1.0
    margin_um: float = 8.0
    isolation_radius_um: float = 4.0
    visible_inset_um: float = 1.0
    # ---- opt-in variations (keep LEGACY_FIELDS above in sync)
    bundle_length_um: Range | None = None
    z_offset_um: Range | None = None
    peak_snr: Range | None = None
    bleach_fraction: float = 0.0
    crossing_pairs: int = 0
    touching_pairs: int = 0
    touching_gap_um: float = 1.0
    turning_fraction: float = 0.0
    turn_rate_deg_s: Range = (60.0, 180.0)
    subframe_switching: bool = False

    def __post_init__(self) -> None:
        for name in ("bundle_length_um", "z_offset_um", "peak_snr", "turn_rate_deg_s"):
            v = getattr(self, name)
            if v is None:
                continue
            if len(v) != 2 or not float(v[0]) <= float(v[1]):
                raise ParameterError(f"{name} must be a (low, high) range with low <= high")
        if self.bundle_length_um is not None and float(self.bundle_length_um[0]) <= 0:
            raise ParameterError("bundle_length_um must be > 0")
        if self.peak_snr is not None and float(self.peak_snr[0]) <= 0:
            raise ParameterError("peak_snr must be > 0")
        if not 0.0 <= self.bleach_fraction < 1.0:
            raise ParameterError("bleach_fraction must be in [0, 1)")
        if not 0.0 <= self.turning_fraction <= 1.0:
            raise ParameterError("turning_fraction must be in [0, 1]")
        if self.crossing_pairs < 0 or self.touching_pairs < 0:
            raise ParameterError("crossing_pairs and touching_pairs must be >= 0")

    @classmethod
    def from_kwargs(cls, base: SceneSpec | None = None, **kwargs: Any) -> SceneSpec:
        """A spec from keywords (on top of ``base``); an unknown key names itself."""
        names = {f.name for f in dataclasses.fields(cls)}
        for key in kwargs:
            if key not in names:
                raise ParameterError(
                    f"unknown scene parameter {key!r}; see bacttrack.synth.SceneSpec for the "
                    "allowed names"
                )
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)

    def to_params(self) -> dict[str, Any]:
        """JSON-ready parameters: every legacy field, then the variations that are set."""
        p: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in LEGACY_FIELDS or v != f.default:
                p[f.name] = v
        p["shape"] = [int(self.shape[0]), int(self.shape[1])]
        p["drift_um_s"] = [float(self.drift_um_s[0]), float(self.drift_um_s[1])]
        p["mode_mix"] = (
            None if self.mode_mix is None else {k: float(v) for k, v in self.mode_mix.items()}
        )
        p["background"], p["noise_sigma"] = list(self.background), list(self.noise_sigma)
        for name in ("bundle_length_um", "z_offset_um", "peak_snr", "turn_rate_deg_s"):
            if name in p and p[name] is not None:
                p[name] = [float(p[name][0]), float(p[name][1])]
        return p

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> SceneSpec:
        """The spec behind a recording's ``params`` (derived entries are dropped)."""
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in params.items() if k in names}
        for k in ("shape", "drift_um_s", "background", "noise_sigma", *_RANGE_FIELDS):
            if k in kw and kw[k] is not None:
                kw[k] = tuple(kw[k])
        return cls(**kw)


_RANGE_FIELDS = ("bundle_length_um", "z_offset_um", "peak_snr", "turn_rate_deg_s")
#: Fields of the original ``draw_recording`` keywords: always recorded in ``params``.
_NAMES = [f.name for f in dataclasses.fields(SceneSpec)]
LEGACY_FIELDS = frozenset(_NAMES[: _NAMES.index("visible_inset_um") + 1])
