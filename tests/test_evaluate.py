"""The scoring code itself: perfect answers score 1, known mistakes are counted."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.evaluate import detection_scores, identity_switches, match_positions, mode_scores


def _truth(n_frames: int = 40) -> pd.DataFrame:
    rows = []
    for cell, (x0, y0) in enumerate([(5.0, 5.0), (20.0, 5.0)]):
        for f in range(n_frames):
            mode = "push" if f < 20 else "pull"
            run = 2 * cell + (f >= 20)
            rows.append(
                {
                    "cell_id": cell,
                    "frame": f,
                    "x_um": x0 + 0.2 * f,
                    "y_um": y0,
                    "flag_x_um": x0 + 0.2 * f - 2.5,
                    "flag_y_um": y0,
                    "mode": mode,
                    "run_id": run,
                    "visible": True,
                    "in_focus": True,
                    "isolated": True,
                }
            )
    return pd.DataFrame(rows)


def _runs_from(frames: pd.DataFrame) -> pd.DataFrame:
    g = frames.groupby("run_id")
    return pd.DataFrame(
        {
            "run_id": g.size().index,
            "cell_id": g["cell_id"].first().to_numpy(),
            "mode": g["mode"].first().to_numpy(),
            "start_frame": g["frame"].min().to_numpy(),
            "end_frame": g["frame"].max().to_numpy(),
            "n_frames": g.size().to_numpy(),
        }
    )


def test_match_positions_one_to_one_with_offsets():
    t = _truth()
    f = t.assign(x_um=t.x_um + 0.03, cell_id=t.cell_id + 10)
    m = match_positions(f, t, max_dist_um=0.5)
    assert len(m) == len(t)
    assert np.allclose(m.dist_um, 0.03)
    assert set(zip(m.found, m.truth, strict=True)) == {(10, 0), (11, 1)}
    far = t.assign(x_um=t.x_um + 2.0)
    assert len(match_positions(far, t, max_dist_um=1.0)) == 0


def test_detection_scores_count_misses_and_false():
    t = _truth()
    found = t[t.frame % 4 != 0].assign(track_id=t.cell_id)  # 25 % of frames missed
    extra = pd.DataFrame(
        {"frame": [1, 2], "x_um": [40.0, 41.0], "y_um": [40.0, 40.0], "track_id": [9, 9]}
    )
    s = detection_scores(pd.concat([found, extra]), t, xy=("x_um", "y_um"))
    assert s["recall"] == pytest.approx(0.75)
    assert s["false_rate"] == pytest.approx(2 / (len(found) + 2))
    assert s["rmse_isolated_um"] == pytest.approx(0.0, abs=1e-12)


def test_identity_switch_counted_once_per_swap():
    t = _truth()
    tracks = t.assign(track_id=t.cell_id)
    assert identity_switches(tracks, t)["switches"] == 0
    swapped = tracks.copy()
    late = swapped.frame >= 30
    swapped.loc[late & (swapped.cell_id == 0), "track_id"] = 5  # cell 0 changes track id
    assert identity_switches(swapped, t)["switches"] == 1


def test_mode_scores_perfect_and_wrong():
    t = _truth()
    frames = t.copy()
    runs = _runs_from(frames)
    s = mode_scores(frames, runs, t)
    assert s["frame_accuracy"] == 1.0 and s["run_accuracy"] == 1.0
    assert s["own_bundle"] == 1.0 and s["paired_fraction"] == 1.0
    assert s["switch_recall"] == 1.0 and s["spurious_boundaries"] == 0.0
    # swap the bundles of the two cells: own_bundle drops to 0; flip every label
    wrong = frames.copy()
    other = frames.assign(cell_id=1 - frames.cell_id)[["cell_id", "frame", "flag_x_um"]]
    wrong = wrong.drop(columns="flag_x_um").merge(other, on=["cell_id", "frame"])
    wrong["mode"] = np.where(frames["mode"] == "push", "pull", "push")
    s = mode_scores(wrong, _runs_from(wrong.assign(run_id=frames.run_id)), t)
    assert s["own_bundle"] == 0.0 and s["frame_accuracy"] == 0.0
    # no run boundary at all: the switches are missed
    one_run = frames.assign(run_id=frames.cell_id)
    s = mode_scores(one_run, _runs_from(one_run), t)
    assert s["switch_recall"] == 0.0


def test_match_positions_skips_unplaced_rows_and_frames_without_truth():
    truth = _truth(5)
    found = truth[["cell_id", "frame", "x_um", "y_um"]].copy()
    found.loc[found.index[:3], "x_um"] = np.nan  # no position: never matched
    extra = pd.DataFrame({"cell_id": [7], "frame": [99], "x_um": [1.0], "y_um": [1.0]})
    m = match_positions(pd.concat([found, extra]), truth)
    assert len(m) == len(truth) - 3 and 99 not in set(m["frame"])
    assert (m["found"] == m["truth"]).all() and np.allclose(m["dist_um"], 0.0)
    assert list(m.columns) == ["frame", "found", "truth", "dist_um", "dx_um", "dy_um"]


def _two_cells(close_frames: range, n_frames: int = 15) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Cells 1 and 2 (truth) and tracks 10 and 20 that follow them; in ``close_frames``
    the cells sit 0.3 µm apart and each track is nearer the other cell."""
    t_rows, f_rows = [], []
    for f in range(n_frames):
        close = f in close_frames
        t_rows += [(1, f, 0.0), (2, f, 0.3 if close else 5.0)]
        f_rows += [(10, f, 0.2 if close else 0.0), (20, f, 0.05 if close else 5.0)]
    truth = pd.DataFrame(t_rows, columns=["cell_id", "frame", "x_um"]).assign(
        y_um=0.0, visible=True
    )
    tracks = pd.DataFrame(f_rows, columns=["track_id", "frame", "x_um"]).assign(y_um=0.0)
    return tracks, truth


def test_persistent_matching_ignores_flips_while_cells_overlap():
    tracks, truth = _two_cells(range(5, 10))
    fresh = identity_switches(tracks, truth)
    held = identity_switches(tracks, truth, persistent=True)
    # matched afresh, the assignment flips in and out of the overlap: 2 swaps each way
    assert fresh["swaps"] == 4 and fresh["fragments"] == 4
    assert held["switches"] == 0 and held["cell_frames"] == 30
    # a real swap (tracks exchange cells for good after the overlap) is still counted
    swapped = tracks.copy()
    late = swapped["frame"] >= 10
    swapped.loc[late, "track_id"] = swapped.loc[late, "track_id"].map({10: 20, 20: 10})
    held = identity_switches(swapped, truth, persistent=True)
    assert held["swaps"] == 2 and held["fragments"] == 2


def test_persistent_fragments_only_while_the_cell_stays_in_view():
    tracks, truth = _two_cells(range(0))
    tracks = tracks[(tracks["track_id"] == 10) & ~tracks["frame"].between(5, 9)].copy()
    tracks.loc[tracks["frame"] >= 10, "track_id"] = 11  # new track after the gap
    truth = truth[truth["cell_id"] == 1].copy()
    assert identity_switches(tracks, truth, persistent=True)["fragments"] == 1  # in view
    truth.loc[truth["frame"].between(5, 9), "visible"] = False  # left the field meanwhile
    assert identity_switches(tracks, truth, persistent=True)["fragments"] == 0
    assert identity_switches(tracks, truth)["fragments"] == 1


def test_encounter_split_of_paired_and_own_bundle():
    """Cells 0 and 1 have bodies 2 µm apart (an encounter at 2.5 µm); cell 2's bundle lies
    1 µm from cell 3's bundle though their bodies are 5.5 µm apart (an encounter too);
    cell 4 is alone. Cell 0 carries cell 1's bundle, cell 1 is unpaired, the rest carry
    their own: apart, 1 of 1 paired and own; in encounters 3 of 4 paired, 2 of 3 own."""
    from bacttrack.evaluate import apart_from_others, encounter_scores

    truth = pd.DataFrame(
        {
            "frame": 0,
            "cell_id": [0, 1, 2, 3, 4],
            "x_um": [10.0, 12.0, 30.0, 33.0, 60.0],
            "y_um": [10.0, 10.0, 10.0, 14.7, 10.0],
            "flag_x_um": [7.0, 15.0, 32.0, 32.0, 63.0],
            "flag_y_um": [10.0, 10.0, 12.0, 13.0, 10.0],
        }
    )
    t = truth.set_index("cell_id")
    mf = pd.DataFrame(
        {
            "frame": 0,
            "truth_cell": [0, 1, 2, 3, 4],
            "tx_um": t.x_um.to_numpy(),
            "ty_um": t.y_um.to_numpy(),
            "tflag_x_um": t.flag_x_um.to_numpy(),
            "tflag_y_um": t.flag_y_um.to_numpy(),
            "flag_x_um": [15.0, np.nan, 32.0, 32.0, 63.0],
            "flag_y_um": [10.0, np.nan, 12.0, 13.0, 10.0],
        }
    )
    apart = apart_from_others(mf, truth, within_um=2.5)
    assert apart.tolist() == [False, False, False, False, True]
    s = encounter_scores(mf, truth)
    assert s["encounter_share"] == pytest.approx(0.8)
    assert s["paired_fraction_apart"] == 1.0 and s["own_bundle_apart"] == 1.0
    assert s["paired_fraction_encounter"] == pytest.approx(0.75)
    assert s["own_bundle_encounter"] == pytest.approx(2 / 3)
