"""Named scene conditions of the validation suite (``bacttrack bench --suite``).

Each condition is a :class:`~bacttrack.synth.SceneSpec` recipe that moves one property of
the scene into the range the paper's recordings span (bundle length 2.5–5 µm, defocus up to
±0.6 µm, peak SNR down to 1.5, 10–150 cells per 512² field, flows up to 100 µm/s, 30 %
bleaching, crossing, touching and turning cells, hot pixels and uneven illumination, and
frame rates of 50 and 200 frames/s over the same 2 s), on top
of a common base: the paper's cell (2.2 × 0.9 µm body; bundle 3.0–4.0 µm long attached at the
pole, so its centre lies about 2.9 µm from the body centre) at the real recording's
brightness (peak SNR about 5 red, 4.5 green) and 20 cells per 512² field.

Cell numbers are given per 512² field of 0.1083 µm pixels and turned into a density over the
simulation box, so a small (``quick``) field holds the same crowding as the full one.

Every condition names the class of targets it must meet (:data:`TARGETS`): ``strict`` for
peak SNR >= 2 and <= 60 cells per 512², ``crowded`` for >= 100 cells per 512², and ``none``
(reported only) for scenes outside both, such as peak SNR 1.5.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..errors import ParameterError
from ..params import DEFAULT_FPS, DEFAULT_PIXEL_SIZE_UM
from .scene import SceneSpec

__all__ = ["CONDITIONS", "TARGETS", "Condition", "condition_names", "condition_spec"]

#: Targets per class: metric -> (">=" or "<=", bound). Fractions are 0–1.
TARGETS: dict[str, dict[str, tuple[str, float]]] = {
    "strict": {
        "body_recall": (">=", 0.98),
        "paired_fraction": (">=", 0.95),
        "own_bundle": (">=", 0.995),
        "frame_accuracy": (">=", 0.985),
        "run_accuracy": (">=", 0.98),
        "identity_per_1000": ("<=", 2.0),
        "run_share_max_diff_pp": ("<=", 2.0),
    },
    "crowded": {
        "paired_fraction": (">=", 0.90),
        "own_bundle": (">=", 0.98),
        "identity_per_1000": ("<=", 5.0),
        "run_share_max_diff_pp": ("<=", 3.0),
    },
    "none": {},
}

_FIELD_512_UM2 = (512 * DEFAULT_PIXEL_SIZE_UM) ** 2


@dataclass(frozen=True)
class Condition:
    """One named scene of the suite.

    Attributes
    ----------
    name : str
    description : str
    cells_per_512 : float
        Cells per 512 x 512 field of 0.1083 µm pixels (a density over the whole box).
    targets : {"strict", "crowded", "none"}
    scene : dict
        SceneSpec fields on top of the base (ranges as (low, high)).
    scale_counts : tuple of str
        Fields counted per 512² field (pairs, hot pixels), scaled with the field area.
    """

    name: str
    description: str
    cells_per_512: float = 20.0
    targets: str = "strict"
    scene: Mapping[str, Any] = field(default_factory=dict)
    scale_counts: tuple[str, ...] = ()


# switches fall between frames, as a Poisson process does: each frame's true mode is defined
_BASE: dict[str, Any] = {"bundle_length_um": (3.0, 4.0), "subframe_switching": True}

CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("baseline", "the paper's cell, 20 cells per 512², real-data brightness"),
        Condition("long_bundles", "bundles 4–5 µm long", scene={"bundle_length_um": (4.0, 5.0)}),
        Condition("short_bundles", "bundles 2.5–3 µm long", scene={"bundle_length_um": (2.5, 3.0)}),
        Condition(
            "defocus",
            "per-cell focal offset within ±0.6 µm (plus the z walk)",
            scene={"z_offset_um": (-0.6, 0.6)},
        ),
        Condition("dim_snr2", "peak SNR 2–2.5 in both channels", scene={"peak_snr": (2.0, 2.5)}),
        Condition(
            "dim_snr1.5",
            "peak SNR 1.5–2 in both channels (below the strict class)",
            targets="none",
            scene={"peak_snr": (1.5, 2.0)},
        ),
        Condition("sparse_10", "10 cells per 512²", cells_per_512=10.0),
        Condition("dense_60", "60 cells per 512²", cells_per_512=60.0),
        Condition("crowded_120", "120 cells per 512²", cells_per_512=120.0, targets="crowded"),
        Condition("crowded_150", "150 cells per 512²", cells_per_512=150.0, targets="crowded"),
        Condition("flow_100", "flow drift 100 µm/s along +y", scene={"drift_um_s": (0.0, 100.0)}),
        Condition(
            "bleach_30", "30 % of the signal bleached by the end", scene={"bleach_fraction": 0.3}
        ),
        Condition(
            "crossing",
            "8 pairs of cells per 512² whose paths cross inside the field",
            scene={"crossing_pairs": 8},
            scale_counts=("crossing_pairs",),
        ),
        Condition(
            "touching",
            "4 pairs of touching cells per 512² swimming side by side",
            scene={"touching_pairs": 4},
            scale_counts=("touching_pairs",),
        ),
        Condition(
            "turning",
            "half the cells turn steadily at 60–180 °/s",
            scene={"turning_fraction": 0.5, "turn_rate_deg_s": (60.0, 180.0)},
        ),
        Condition(
            "fps_50",
            "the baseline recorded at 50 frames/s (the same 2 s: half the frames)",
            scene={"fps": 50.0},
        ),
        Condition(
            "fps_200",
            "the baseline recorded at 200 frames/s (the same 2 s: twice the frames)",
            scene={"fps": 200.0},
        ),
        Condition(
            "px_0.065",
            "the baseline imaged at 0.065 µm/px (100x on 6.5 µm pixels), the same 55 µm field",
            scene={"pixel_size_um": 0.065},
        ),
        Condition(
            "px_0.1625",
            "the baseline imaged at 0.1625 µm/px (40x on 6.5 µm pixels), the same 55 µm field",
            scene={"pixel_size_um": 0.1625},
        ),
        Condition(
            "hot_pixels_uneven",
            "200 hot pixels per 512² channel and 50 % uneven illumination",
            scene={"hot_pixels": 200, "illumination_gradient": 0.5},
            scale_counts=("hot_pixels",),
        ),
    )
}

#: Field size and length of the full and the quick suite.
FULL_SIZE = {"shape": (512, 512), "n_frames": 200}
QUICK_SIZE = {"shape": (256, 256), "n_frames": 60}


def condition_names() -> list[str]:
    """Names of the suite's conditions, in suite order."""
    return list(CONDITIONS)


def condition_spec(name: str, *, quick: bool = False, **overrides: Any) -> SceneSpec:
    """The :class:`SceneSpec` of condition ``name`` (full or ``quick`` size).

    ``overrides`` are SceneSpec fields applied last (e.g. ``n_frames``).
    """
    if name not in CONDITIONS:
        raise ParameterError(
            f"unknown suite condition {name!r}; choose from {', '.join(CONDITIONS)}"
        )
    cond = CONDITIONS[name]
    size = dict(QUICK_SIZE if quick else FULL_SIZE)
    # the sizes are at the paper's 100 frames/s: another rate keeps the duration
    fps = overrides.get("fps", cond.scene.get("fps", DEFAULT_FPS))
    size["n_frames"] = max(int(round(size["n_frames"] * fps / DEFAULT_FPS)), 2)
    # another pixel size keeps the field: the same µm, more or fewer pixels (multiples of 8)
    px = overrides.get("pixel_size_um", cond.scene.get("pixel_size_um", DEFAULT_PIXEL_SIZE_UM))
    if px != DEFAULT_PIXEL_SIZE_UM:
        k = DEFAULT_PIXEL_SIZE_UM / px
        size["shape"] = tuple(max(8, int(round(n * k / 8.0)) * 8) for n in size["shape"])
    size.update({k: overrides.pop(k) for k in ("shape", "n_frames") if k in overrides})
    spec = SceneSpec.from_kwargs(None, **size)
    area_ratio = (spec.shape[0] * spec.shape[1] * spec.pixel_size_um**2) / _FIELD_512_UM2
    kw: dict[str, Any] = {**_BASE, **cond.scene}
    for key in cond.scale_counts:
        kw[key] = max(int(round(kw[key] * area_ratio)), 1)
    spec = dataclasses.replace(spec, **kw)
    # density over the box (cells per 1000 µm²) that puts cells_per_512 in a 512² field
    kw_density = {"density": cond.cells_per_512 / _FIELD_512_UM2 * 1000.0}
    return SceneSpec.from_kwargs(spec, **kw_density, **overrides)
