"""Co-motion evidence of the pairing (bacttrack.pair_motion) on table-level tracks."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.pair import pair_tracks
from bacttrack.pair_motion import FLOOR_LL, co_motion_ll, swim_step_um
from bacttrack.params import PairParams

FPS = 100.0


def track(track_id, start, velocity, n, *, rng, noise=0.05, first=0):
    frame = np.arange(first, first + n)
    xy = np.asarray(start, float) + np.outer((frame - first) / FPS, velocity)
    xy = xy + rng.normal(0.0, noise, xy.shape)
    return pd.DataFrame({"track_id": track_id, "frame": frame, "x_um": xy[:, 0], "y_um": xy[:, 1]})


def test_own_bundle_gains_a_neighbours_loses_and_a_lone_frame_gets_nothing():
    rng = np.random.default_rng(3)
    # the cell, then a far-off group of swimmers heading every way: how they move against
    # each other sets the neighbour model
    far = [
        track(i, (50.0 + 2.0 * i, 50.0), (25.0 * np.cos(i), 25.0 * np.sin(i)), 60, rng=rng)
        for i in range(1, 8)
    ]
    red = pd.concat([track(0, (0.0, 0.0), (25.0, 0.0), 60, rng=rng), *far], ignore_index=True)
    own = track(10, (-2.9, 0.0), (25.0, 0.0), 60, rng=rng, noise=0.1)
    # a neighbour's bundle passing the body at 2.9 µm, swimming across it
    other = track(11, (0.75, 2.9 + 0.75), (25.0, -25.0), 60, rng=rng, noise=0.1)
    green = pd.concat([own, other], ignore_index=True)
    f = 30
    ri = np.array([f, f])
    gj = np.array([f, 60 + f])
    d = np.hypot(*(green[["x_um", "y_um"]].to_numpy()[gj] - red[["x_um", "y_um"]].to_numpy()[ri]).T)
    step = swim_step_um(red, 5)
    ll = co_motion_ll(red, green, ri, gj, d, lag=5, neighbour_um=step)
    assert ll[0] > 1.0  # P steady: the cell's own
    assert FLOOR_LL <= ll[1] < -0.5  # P swept by 1.25 µm in 5 frames
    assert ll[0] - ll[1] > 2.0
    # frame 0 has no earlier rows and the bundle track no later ones here: no evidence
    short = green[green.frame < 3]
    ll0 = co_motion_ll(
        red, short, np.array([0]), np.array([0]), np.array([2.9]), lag=5, neighbour_um=step
    )
    assert ll0[0] == 0.0
    # slow cells: the neighbour model is as narrow as the own one allows, little evidence
    still = track(0, (0.0, 0.0), (0.0, 0.0), 60, rng=rng, noise=0.0)
    assert swim_step_um(still, 5) == 0.0
    # a flow carries every cell alike: only the swimming moves neighbours apart
    swim = [
        track(i, (0.0, 5.0 * i), (20.0 * np.cos(i), 20.0 * np.sin(i)), 60, rng=rng, noise=0.0)
        for i in range(9)
    ]
    swim = pd.concat(swim, ignore_index=True)
    drift = swim.assign(x_um=swim["x_um"] + 100.0 * swim["frame"] / FPS)
    assert 0.5 < swim_step_um(swim, 5) < 1.5  # 20 µm/s x 50 ms = 1 µm each
    assert swim_step_um(drift, 5) == pytest.approx(swim_step_um(swim, 5))


def test_a_round_body_keeps_its_bundle_against_one_circling_at_the_same_distance():
    """A defocused (round) body gives no axis, and a neighbour's bundle (its body not
    detected) circles it at the same 2.9 µm as its own bundle: no frame's geometry can
    choose. The co-motion of its own bundle does: every frame paired with its own. Without
    the term most frames are coin flips, left unpaired as ambiguous or given the other."""
    rng = np.random.default_rng(8)
    n = 80
    red = track(0, (0.0, 0.0), (25.0, 0.0), n, rng=rng)
    red["orientation_deg"] = 0.0
    red["major_um"] = red["minor_um"] = 1.2  # round: its axis means nothing
    own = track(10, (-2.9, 0.0), (25.0, 0.0), n, rng=rng, noise=0.1)
    # 1 µm along the circle per 5 frames, always at |P| = 2.9 µm
    ang = np.pi / 2 + (1.0 / 2.9 / 0.05) * np.arange(n) / FPS
    other = red[["frame"]].assign(
        track_id=11,
        x_um=red["x_um"].to_numpy() + 2.9 * np.cos(ang) + rng.normal(0, 0.1, n),
        y_um=red["y_um"].to_numpy() + 2.9 * np.sin(ang) + rng.normal(0, 0.1, n),
    )
    green = pd.concat([own, other], ignore_index=True)
    base = PairParams(carry_gap_frames=0, fill_gap_frames=0)
    got = pair_tracks(red, green, params=base)["green_track_id"]
    assert (got.fillna(-1) == 10).mean() >= 0.95
    without = pair_tracks(red, green, params=base.replace(motion_weight=0.0))["green_track_id"]
    assert (without.fillna(-1) == 10).mean() < 0.8
