"""Blobs of two touching bodies (``bacttrack.detect.merged``) and their bodies put back
into the tracks after linking (``bacttrack.merge_fill``), against known geometry: blobs
whose second moments are those of two bodies at a known separation, tracks whose hidden
cell is known, and a drawn scene of touching cells against its truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.detect.merged import merged_body_halves
from bacttrack.merge_fill import fill_merged_bodies

# a single body: 2.2 x 0.9 µm, second-moment axes 4 sqrt(eigenvalue)
MAJOR_UM, MINOR_UM = 2.2, 0.9
AREA_PX, INTENSITY = 400, 10_000.0
# where a half may lie from the body it stands for: the moments are exact here, so only
# the rounding of the inputs is left
POS_TOL_UM = 0.02


def _blob(x, y, cx, cy, axis_deg, frame):
    """A detection row with the moments of two single bodies at (x, y) +- (cx, cy)."""
    th = np.radians(axis_deg)
    l1, l2 = (MAJOR_UM / 4) ** 2, (MINOR_UM / 4) ** 2
    s = np.array(
        [
            [l1 * np.cos(th) ** 2 + l2 * np.sin(th) ** 2, (l1 - l2) * np.cos(th) * np.sin(th)],
            [(l1 - l2) * np.cos(th) * np.sin(th), l1 * np.sin(th) ** 2 + l2 * np.cos(th) ** 2],
        ]
    ) + np.outer([cx, cy], [cx, cy])
    w, v = np.linalg.eigh(s)
    ang = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
    return dict(
        _single(x, y, (ang + 90) % 180 - 90, frame),
        intensity=2 * INTENSITY,
        area_px=int(1.6 * AREA_PX),
        major_um=4 * np.sqrt(w[1]),
        minor_um=4 * np.sqrt(w[0]),
        snr=10.0,
    )


def _single(x, y, axis_deg, frame):
    return dict(
        frame=frame,
        x_um=x,
        y_um=y,
        x_px=x / 0.1,
        y_px=y / 0.1,
        intensity=INTENSITY,
        area_px=AREA_PX,
        major_um=MAJOR_UM,
        minor_um=MINOR_UM,
        orientation_deg=axis_deg,
        snr=5.0,
    )


def _field(blobs, n_frames=60):
    """Single bodies far from everything in every frame, plus the given blob rows."""
    rows = [_single(80.0 + 5 * k, 80.0, 0.0, f) for f in range(n_frames) for k in range(3)]
    return pd.DataFrame(rows + blobs).sort_values("frame", kind="stable").reset_index(drop=True)


def _halves_at(h, row):
    c = np.array([h.loc[row, "dx_um"], h.loc[row, "dy_um"]])
    centre = np.array([h.loc[row, "x_um"], h.loc[row, "y_um"]])
    return centre + c, centre - c


def test_side_by_side_bodies_are_found_where_they_lie():
    # two bodies along x, 1.0 µm apart across their axis; the pair swims along x so the
    # round blob's bodies are oriented by its motion
    blobs = [_blob(10.0 + 0.3 * f, 20.0, 0.0, 0.5, 0.0, f) for f in range(60)]
    h = merged_body_halves(_field(blobs), factor=1.4)
    assert len(h) == 60
    for i in range(len(h)):
        a, b = _halves_at(h, i)
        truth = np.array([[h.loc[i, "x_um"], 20.5], [h.loc[i, "x_um"], 19.5]])
        got = np.sort(np.array([a, b]), axis=0)
        assert np.abs(got - np.sort(truth, axis=0)).max() < POS_TOL_UM
    assert not h["end_to_end"].any()
    # each body keeps the single body's shape
    assert np.allclose(h["minor_um"], MINOR_UM, atol=0.02)
    assert np.allclose(h["major_um"], MAJOR_UM, atol=0.02)


def test_bodies_end_to_end_are_marked_so():
    blobs = [_blob(10.0, 20.0, 1.2, 0.0, 0.0, f) for f in range(60)]
    h = merged_body_halves(_field(blobs), factor=1.4)
    assert len(h) == 60 and h["end_to_end"].all()
    a, b = _halves_at(h, 0)
    assert {round(a[0], 2), round(b[0], 2)} == {8.8, 11.2}


@pytest.mark.parametrize("angle_deg", [50.0, -50.0])
def test_an_oblique_blob_takes_the_mirror_the_frame_before_shows(angle_deg):
    # bodies along 0°, their separation at +-50° from their axis (its mirror image fits
    # the blob's moments as well); the frame before shows the two bodies apart. Both
    # signs are tried, so that keeping either mirror image always cannot pass.
    c = 0.6 * np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    before = [_single(10.0 + c[0] * 1.3, 20.0 + c[1] * 1.3, 0.0, 0)]
    before += [_single(10.0 - c[0] * 1.3, 20.0 - c[1] * 1.3, 0.0, 0)]
    blobs = [_blob(10.0, 20.0, c[0], c[1], 0.0, f) for f in range(1, 60)]
    h = merged_body_halves(_field(before + blobs), factor=1.4)
    assert len(h) == 59
    a, b = _halves_at(h, 0)
    want = {(round(10 + c[0], 2), round(20 + c[1], 2)), (round(10 - c[0], 2), round(20 - c[1], 2))}
    assert {(round(a[0], 2), round(a[1], 2)), (round(b[0], 2), round(b[1], 2))} == want


def test_single_bodies_and_off_switch_give_nothing():
    det = _field([])
    assert merged_body_halves(det, factor=1.4).empty
    blobs = [_blob(10.0, 20.0, 0.0, 0.5, 0.0, f) for f in range(60)]
    assert merged_body_halves(_field(blobs), factor=None).empty
    # a blob of a single body's intensity (a defocused cell, larger but no brighter)
    big_dim = [dict(_blob(10.0, 20.0, 0.0, 0.5, 0.0, f), intensity=INTENSITY) for f in range(60)]
    assert merged_body_halves(_field(big_dim), factor=1.4).empty


# ----------------------------------------------------------------------------- fill


def _track(tid, frames, xy):
    x, y = xy
    return pd.DataFrame(
        {
            "track_id": tid,
            "frame": frames,
            "x_um": x(np.asarray(frames)),
            "y_um": np.broadcast_to(y, len(frames)).astype(float),
            "x_px": x(np.asarray(frames)) / 0.1,
            "y_px": np.broadcast_to(y, len(frames)).astype(float) / 0.1,
            "intensity": INTENSITY,
            "area_px": AREA_PX,
            "major_um": MAJOR_UM,
            "minor_um": MINOR_UM,
            "orientation_deg": 0.0,
        }
    )


def _halves_for(tracks, tid, frames, dx, dy, end_to_end=False):
    t = tracks[(tracks.track_id == tid) & tracks.frame.isin(frames)]
    return pd.DataFrame(
        {
            "row": np.arange(len(t)),
            "frame": t["frame"].to_numpy(),
            "x_um": t["x_um"].to_numpy(),
            "y_um": t["y_um"].to_numpy(),
            "dx_um": dx,
            "dy_um": dy,
            "end_to_end": end_to_end,
            "major_um": MAJOR_UM,
            "minor_um": MINOR_UM,
            "orientation_deg": 0.0,
        }
    )


def _two_cells_merging():
    """Cells at y = 20.5 and 19.5 moving along x; cell 1 hidden in cell 0's blob (centred
    at y = 20) in frames 10-20, its track bridged across them."""
    speed = 0.3
    a = pd.concat(
        [
            _track(0, list(range(10)), (lambda f: 10 + speed * f, 20.5)),
            _track(0, list(range(10, 21)), (lambda f: 10 + speed * f, 20.0)).assign(
                intensity=2 * INTENSITY, area_px=2 * AREA_PX
            ),
            _track(0, list(range(21, 40)), (lambda f: 10 + speed * f, 20.5)),
        ]
    )
    b = pd.concat(
        [
            _track(1, list(range(10)), (lambda f: 10 + speed * f, 19.5)),
            _track(1, list(range(21, 40)), (lambda f: 10 + speed * f, 19.5)),
        ]
    )
    tracks = pd.concat([a, b], ignore_index=True).sort_values(["track_id", "frame"])
    return tracks.reset_index(drop=True)


def test_the_bridged_cell_gets_its_body_back():
    tracks = _two_cells_merging()
    halves = _halves_for(tracks, 0, range(10, 21), 0.0, 0.5)
    before = tracks.copy()
    out = fill_merged_bodies(tracks, halves)
    pd.testing.assert_frame_equal(tracks, before)  # the input is not changed
    assert out.groupby("track_id").size().to_dict() == {0: 40, 1: 40}
    inside = out[out.frame.between(10, 20)]
    assert np.allclose(inside[inside.track_id == 0].y_um, 20.5)
    assert np.allclose(inside[inside.track_id == 1].y_um, 19.5)
    assert np.allclose(inside.intensity, INTENSITY)  # half of the blob's 2 x INTENSITY each
    assert np.allclose(inside.x_px, inside.x_um / 0.1)


def test_a_gap_whose_ends_disagree_is_not_filled():
    # cell 1 enters the blob on one side and leaves it on the other (the pair turned
    # about itself inside): walked from either end the bodies read differently, and no
    # frame of the blob can be given to cell 1 with confidence
    tracks = _two_cells_merging()
    after = (tracks.track_id == 1) & (tracks.frame > 20)
    tracks.loc[after, "y_um"] = 20.5
    tracks.loc[after, "y_px"] = 205.0
    a_after = (tracks.track_id == 0) & (tracks.frame > 20)
    tracks.loc[a_after, "y_um"] = 19.5
    tracks.loc[a_after, "y_px"] = 195.0
    halves = _halves_for(tracks, 0, range(10, 21), 0.0, 0.5)
    out = fill_merged_bodies(tracks, halves)
    pd.testing.assert_frame_equal(out, tracks)


def test_a_cell_never_seen_alone_becomes_a_track():
    # two cells side by side the whole time: one blob track, no second track at all
    tracks = _track(0, list(range(30)), (lambda f: 10 + 0.3 * f, 20.0))
    halves = _halves_for(tracks, 0, range(30), 0.0, 0.5)
    out = fill_merged_bodies(tracks, halves, min_frames=10)
    assert out.track_id.nunique() == 2
    for _, g in out.groupby("track_id"):
        assert len(g) == 30
        # each cell stays on its own side: no hand-over between the two
        assert g.y_um.round(6).nunique() == 1
    # too short a run is no evidence of a second cell
    short = fill_merged_bodies(tracks.iloc[:8], halves.iloc[:8], min_frames=10)
    pd.testing.assert_frame_equal(short, tracks.iloc[:8])
    # bodies end to end may be one long cell: left whole
    ete = _halves_for(tracks, 0, range(30), 1.1, 0.0, end_to_end=True)
    pd.testing.assert_frame_equal(fill_merged_bodies(tracks, ete), tracks)


def test_a_run_beside_a_track_that_ends_is_left_to_the_bridging():
    # cell 1's track ends beside the blob and no track starts again: not a cell never
    # seen alone, and not bridged either, so nothing is handed out
    a = _track(0, list(range(40)), (lambda f: 10 + 0.3 * f, 20.0))
    b = _track(1, list(range(10)), (lambda f: 10 + 0.3 * f, 19.5))
    tracks = pd.concat([a, b], ignore_index=True)
    halves = _halves_for(tracks, 0, range(10, 40), 0.0, 0.5)
    out = fill_merged_bodies(tracks, halves)
    pd.testing.assert_frame_equal(out, tracks)


@pytest.mark.slow
def test_touching_cells_are_found_and_keep_their_identity(tmp_path):
    """On a drawn scene of cells swimming side by side, touching: more bodies found, no
    more identity changes (tolerances from the suite's seed noise, docs/validation.md)."""
    from bacttrack.evaluate import score_analysis
    from bacttrack.params import PipelineParams
    from bacttrack.pipeline import analyse, open_input
    from bacttrack.synth import draw_recording, write_recording
    from bacttrack.synth.conditions import condition_spec

    # three touching pairs in 256² (the suite's 4 per 512² would leave one)
    spec = condition_spec("touching", shape=(256, 256), n_frames=120, touching_pairs=3)
    rec = draw_recording(scene=spec, seed=4)
    write_recording(rec, tmp_path / "touching")
    field = ((256 - 1) * rec.pixel_size_um,) * 2
    scores = {}
    for factor in (None, 1.4):
        params = PipelineParams().merged({"detect_red": {"split_area_factor": factor}})
        res = analyse(open_input(tmp_path / "touching.tif"), params=params, with_stats=False)
        scores[factor] = score_analysis(res, rec.frames, field_um=field)
    before, after = scores[None], scores[1.4]
    print(
        {
            k: (round(before[k], 4), round(after[k], 4))
            for k in ("body_recall", "identity_per_1000", "own_bundle")
        }
    )
    assert after["body_recall"] >= before["body_recall"] + 0.03
    assert after["identity_per_1000"] <= before["identity_per_1000"] + 2.0
    assert after["own_bundle"] >= before["own_bundle"] - 0.01


def test_split_area_factor_is_checked_and_on_for_bodies_only():
    from bacttrack.params import DetectParams

    with pytest.raises(ValueError, match="split_area_factor"):
        DetectParams.red(split_area_factor=0.9)
    assert DetectParams.red().split_area_factor == 1.4
    assert DetectParams.green().split_area_factor is None
    assert DetectParams.red(split_area_factor=None).split_area_factor is None
