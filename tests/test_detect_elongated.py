"""Two bundles end to end are split in two; single bundles are left whole."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.detect import detect_channel, settings
from bacttrack.detect.channel import DETECTION_COLUMNS
from bacttrack.detect.elongated import HALF_OFFSET_SIGMA, split_elongated
from bacttrack.params import DetectParams

PX = 0.1083  # µm per pixel, the setup's


def table(n: int, *, major_um: float = 3.5, frame: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(n)
    x, y = rng.uniform(5, 50, n), rng.uniform(5, 50, n)
    return pd.DataFrame(
        {
            "frame": np.full(n, frame),
            "x_um": x,
            "y_um": y,
            "x_px": x / PX,
            "y_px": y / PX,
            "intensity": np.full(n, 1000.0),
            "area_px": np.full(n, 700),
            "major_um": rng.normal(major_um, 0.3, n),
            "minor_um": np.full(n, 1.2),
            "orientation_deg": rng.uniform(-90, 90, n),
            "snr": np.full(n, 20.0),
        }
    )[DETECTION_COLUMNS]


def test_only_objects_far_longer_than_the_median_are_split():
    det = table(80)
    long = table(1, major_um=7.0, frame=3).assign(orientation_deg=30.0, x_um=20.0, y_um=10.0)
    long["x_px"], long["y_px"] = long.x_um / PX, long.y_um / PX
    det = pd.concat([det, long], ignore_index=True)
    out = split_elongated(det, factor=1.6, pixel_size_um=PX)
    assert len(out) == len(det) + 1
    assert out["frame"].is_monotonic_increasing
    halves = out[out.frame == 3]
    off = HALF_OFFSET_SIGMA * long.major_um.iloc[0] / 4
    dx, dy = off * np.cos(np.radians(30)), off * np.sin(np.radians(30))
    assert sorted(halves.x_um.round(6)) == sorted(np.round([20 - dx, 20 + dx], 6))
    assert sorted(halves.y_um.round(6)) == sorted(np.round([10 - dy, 10 + dy], 6))
    np.testing.assert_allclose(halves.x_px, halves.x_um / PX)
    assert halves.intensity.sum() == pytest.approx(long.intensity.iloc[0])
    np.testing.assert_allclose(halves.major_um, long.major_um.iloc[0] / 2)
    # every other row is untouched
    pd.testing.assert_frame_equal(
        out[out.frame == 0].reset_index(drop=True), det[det.frame == 0].reset_index(drop=True)
    )


def test_a_large_round_blob_is_not_two_bundles():
    # as long as a pair of bundles but nearly as wide (a defocused blob): left whole
    det = table(80)
    blob = table(1, major_um=7.0, frame=3).assign(
        minor_um=7.0 / settings.SPLIT_LENGTH_MIN_ASPECT + 0.1
    )
    det = pd.concat([det, blob], ignore_index=True)
    out = split_elongated(det, factor=1.6, pixel_size_um=PX)
    assert len(out) == len(det) and (out.frame == 3).sum() == 1


def test_round_objects_do_not_lower_the_reference():
    """Wrapped bundles are round and short; with them in the median, single attached
    bundles of 4.5-5 µm were taken for two. The reference is the median streak."""
    rng = np.random.default_rng(9)
    rounds = table(120, major_um=2.3).assign(minor_um=1.8)  # wrapped-like, not streaks
    singles = table(100).assign(major_um=rng.uniform(2.8, 5.0, 100))  # one bundle each
    pair = table(3, major_um=8.0, frame=1)  # two bundles end to end
    det = pd.concat([rounds, singles, pair], ignore_index=True).sort_values(
        "frame", kind="stable", ignore_index=True
    )
    all_median = float(np.median(det.major_um))
    assert (singles.major_um > 1.6 * all_median).sum() > 10  # what the old reference split
    out = split_elongated(det, factor=1.6, pixel_size_um=PX)
    assert len(out) == len(det) + 3  # the three pairs only
    assert (out.frame == 1).sum() == 6


def test_nothing_split_without_a_factor_or_enough_objects():
    det = pd.concat([table(80), table(1, major_um=9.0, frame=1)], ignore_index=True)
    assert split_elongated(det, factor=None, pixel_size_um=PX) is det
    few = det.iloc[settings.SPLIT_LENGTH_MIN_OBJECTS - 2 :].reset_index(drop=True)
    assert len(few) < settings.SPLIT_LENGTH_MIN_OBJECTS
    assert split_elongated(few, factor=1.45, pixel_size_um=PX) is few


def test_factor_must_exceed_one():
    with pytest.raises(ValueError, match="split_length_factor"):
        DetectParams.green(split_length_factor=0.9)


def streak(img: np.ndarray, x_um: float, y_um: float, angle_deg: float, length_um: float):
    """A bundle-like streak: a blurred segment of ``length_um`` (width ~1.2 µm)."""
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]] * PX
    t = np.radians(angle_deg)
    u = (xx - x_um) * np.cos(t) + (yy - y_um) * np.sin(t)
    v = -(xx - x_um) * np.sin(t) + (yy - y_um) * np.cos(t)
    along = np.clip(np.abs(u) - length_um / 2, 0, None)
    img += 60.0 * np.exp(-(along**2 + v**2) / (2 * 0.3**2))


def test_two_bundles_end_to_end_are_found_apart():
    """On images: 8 single bundles per frame, and one pair of bundles 3.5 µm long lying
    end to end (their centres 3.7 µm apart). Without the split the pair is one object
    centred between them, ~1.8 µm from each; with it each bundle has a detection within
    0.7 µm, and the single bundles are found as before."""
    rng = np.random.default_rng(3)
    n_frames, shape, step_um = 6, (400, 400), 4.0  # the scene moves: no static background
    stack = np.empty((n_frames, *shape), np.float64)
    grid = [(x, y) for x in (6.0, 15.0, 24.0, 33.0) for y in (4.0, 12.0)]
    singles = [(x, y, rng.uniform(0, 180)) for x, y in grid]
    length = rng.uniform(0.85, 1.15, len(singles)) * 3.5
    for f in range(n_frames):
        img = np.zeros(shape)
        for (x, y, a), n in zip(singles, length, strict=True):
            streak(img, x, y + step_um * f, a, n)
        for x in (18.0, 21.7):
            streak(img, x, 19.0 + step_um * f, 0.0, 3.5)
        stack[f] = 200 + img + rng.normal(0, 20, shape)
    stack = np.clip(stack, 0, 65535).astype(np.uint16)

    def hits(det, x, y):
        return np.hypot(det.x_um - x, det.y_um - y).min()

    whole = detect_channel(
        stack, params=DetectParams.green(split_length_factor=None), pixel_size_um=PX
    )
    split = detect_channel(stack, params=DetectParams.green(), pixel_size_um=PX)
    for f in range(n_frames):
        w, s = whole[whole.frame == f], split[split.frame == f]
        pair = [(18.0, 19.0 + step_um * f), (21.7, 19.0 + step_um * f)]
        one = [(x, y + step_um * f) for x, y, _ in singles]
        assert min(hits(w, x, y) for x, y in pair) > 1.2  # merged: centred between
        assert max(hits(s, x, y) for x, y in pair) < 0.7
        # the singles are found exactly as without the split
        np.testing.assert_allclose([hits(s, x, y) for x, y in one], [hits(w, x, y) for x, y in one])
        assert len(s) == len(w) + 1  # the pair, and only the pair, became two
