"""Quality self-check on frames tables with known defects."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.quality import (
    ENCOUNTER_UM,
    MAX_ENCOUNTER_FRACTION,
    MAX_FRAGMENTS_PER_1000,
    MIN_PAIRED_FRACTION,
    encounter_fraction,
    fragment_ends,
    quality_check,
)

FIELD_UM = (50.0, 50.0)


def frames_table(n_cells=10, n_frames=200, *, p_len=2.8, paired=1.0, seed=0):
    """Cells crossing the field along x at 20 µm/s; bundle at ``p_len`` behind."""
    rng = np.random.default_rng(seed)
    rows = []
    for c in range(n_cells):
        f = np.arange(n_frames)
        x = 5.0 + 0.2 * f * 0.2  # stays inside the field
        y = np.full(n_frames, 5.0 + 4.0 * c)
        has = rng.random(n_frames) < paired
        rows.append(
            pd.DataFrame(
                {
                    "cell_id": c,
                    "frame": f,
                    "x_um": x,
                    "y_um": y,
                    "flag_x_um": np.where(has, x - p_len, np.nan),
                    "flag_y_um": np.where(has, y, np.nan),
                    "p_len_um": np.where(has, p_len, np.nan),
                    "pair_ambiguous": False,
                    "flag_interpolated": False,
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def test_clean_table_gives_no_warning():
    figs, warns = quality_check(frames_table(), field_um=FIELD_UM, last_frame=199)
    assert warns == []
    assert figs["paired_fraction"] == 1.0
    assert figs["fragments"] == 0
    assert figs["p_len_quantiles_um"]["q50"] == pytest.approx(2.8)
    assert figs["ambiguous_fraction"] == 0.0


@pytest.mark.parametrize(
    ("fps", "warned"), [(25.0, True), (50.0, False), (100.0, False), (200.0, False), (400.0, True)]
)
def test_frame_rate_outside_the_validated_range_warns(fps, warned):
    """The suite validated 50, 100 and 200 frames/s; below, cells move ~1 µm per frame."""
    figs, warns = quality_check(frames_table(), field_um=FIELD_UM, last_frame=199, fps=fps)
    assert figs["fps"] == fps
    assert bool(warns) is warned
    if warned:
        assert len(warns) == 1 and f"{fps:g} frames/s" in warns[0]


def test_low_paired_fraction_warns():
    figs, warns = quality_check(frames_table(paired=0.4), field_um=FIELD_UM, last_frame=199)
    assert figs["paired_fraction"] < MIN_PAIRED_FRACTION
    assert len(warns) == 1 and "bundle" in warns[0]


def test_neighbour_distances_warn():
    """Pairs at 5 µm (a neighbour's bundle, not the cell's own) are flagged."""
    _, warns = quality_check(frames_table(p_len=5.0), field_um=FIELD_UM, last_frame=199)
    assert any("median |P|" in w for w in warns)


def test_fragments_counted_inside_field_only():
    f = frames_table(n_frames=200)
    # cell 0 broken in three pieces in mid-field: two interior ends
    c0 = f.cell_id == 0
    f.loc[c0 & (f.frame >= 70), "cell_id"] = 100
    f.loc[c0 & (f.frame >= 140), "cell_id"] = 101
    # cell 1 ends at the field's edge (leaves the field): not a fragment
    f.loc[f.cell_id == 1, "x_um"] = np.linspace(5.0, 49.5, 200)
    f = f[~((f.cell_id == 1) & (f.frame > 150))]
    f.loc[f.cell_id == 1, "x_um"] = np.linspace(10.0, 49.5, int((f.cell_id == 1).sum()))
    ends = fragment_ends(f, field_um=FIELD_UM, last_frame=199)
    assert sorted(ends.cell_id) == [0, 100]
    figs, _ = quality_check(f, field_um=FIELD_UM, last_frame=199)
    assert figs["fragments"] == 2
    assert figs["fragments_per_1000"] == pytest.approx(1000 * 2 / len(f))


def test_many_fragments_warn():
    f = frames_table(n_cells=10, n_frames=200)
    f["cell_id"] = f["cell_id"] * 1000 + f["frame"] // 20  # every track cut every 20 frames
    figs, warns = quality_check(f, field_um=FIELD_UM, last_frame=199)
    assert figs["fragments_per_1000"] > MAX_FRAGMENTS_PER_1000
    assert any("track ends" in w for w in warns)


def test_ambiguous_and_interpolated_shares():
    f = frames_table()
    f.loc[f.index[:200], "pair_ambiguous"] = True  # 10 % of the paired frames
    f.loc[f.index[:300], "flag_interpolated"] = True  # 15 %: above the suite's 11 %
    figs, warns = quality_check(f, field_um=FIELD_UM, last_frame=199)
    assert figs["ambiguous_fraction"] == pytest.approx(0.1)
    assert figs["interpolated_fraction"] == pytest.approx(0.15)
    assert len(warns) == 2 and any("interpolated" in w for w in warns)
    f.loc[f.index[:300], "flag_interpolated"] = f.index[:300] < f.index[120]  # 6 %: normal
    assert not any("interpolated" in w for w in quality_check(f, field_um=FIELD_UM)[1])


def test_split_share_among_paired_frames():
    f = frames_table()
    assert quality_check(f, field_um=FIELD_UM)[0]["split_fraction"] == 0.0  # no column
    f["flag_split"] = False
    f.loc[f.index[:100], "flag_split"] = True  # 5 % of the paired frames
    f.loc[f.index[-50:], ["flag_x_um", "p_len_um"]] = np.nan  # unpaired: not counted
    f.loc[f.index[-50:], "flag_split"] = True
    paired = int(f["flag_x_um"].notna().sum())
    figs, warns = quality_check(f, field_um=FIELD_UM)
    assert figs["split_fraction"] == pytest.approx(100 / paired)
    assert not any("split" in w for w in warns)
    f.loc[f.index[:300], "flag_split"] = True  # 15 %: within the suite's 20 % (touching)
    assert not any("split" in w for w in quality_check(f, field_um=FIELD_UM)[1])
    f.loc[f.index[:500], "flag_split"] = True  # 25 %: above it
    assert any("split" in w for w in quality_check(f, field_um=FIELD_UM)[1])


def test_pairing_info_passed_through_and_empty_table():
    info = {"n_unambiguous_pairs": 12, "p_len_quantiles_um": {"q50": 2.9}}
    figs, _ = quality_check(frames_table(), pairing=info)
    assert figs["unambiguous_pairs"] == 12
    figs, warns = quality_check(frames_table().iloc[:0])
    assert figs["cell_frames"] == 0 and len(warns) == 1


def test_body_interpolated_share_of_all_rows():
    f = frames_table()
    assert quality_check(f, field_um=FIELD_UM)[0]["body_interpolated_fraction"] == 0.0
    f["body_interpolated"] = False
    f.loc[f.index[:80], "body_interpolated"] = True
    figs, warns = quality_check(f, field_um=FIELD_UM)
    assert figs["body_interpolated_fraction"] == pytest.approx(80 / len(f))
    assert not any("body positions" in w for w in warns)
    f.loc[f.index[: int(0.1 * len(f))], "body_interpolated"] = True  # 10 %: above 8 %
    assert any("body positions" in w for w in quality_check(f, field_um=FIELD_UM)[1])


def test_encounters_counted_between_cells_and_warned_when_crowded():
    """Ten cells 4 µm apart never meet (> ENCOUNTER_UM). Cell 1 then moves to 1.5 µm
    from cell 0 for the first 40 of 200 frames: 80 of the 2000 body positions (both
    cells, 4 %) are in an encounter: inside the range. Cells 0-3 stacked 1.5 µm apart
    for all 200 frames (40 %) warn. Rows with an interpolated body (no detection) do not
    count."""
    f = frames_table()
    assert encounter_fraction(f) == 0.0
    near = f.cell_id.eq(1) & f.frame.lt(40)
    f.loc[near, "y_um"] = f.loc[near, "y_um"] - 4.0 + 1.5
    assert encounter_fraction(f) == pytest.approx(80 / len(f))
    figs, warns = quality_check(f, field_um=FIELD_UM, last_frame=199)
    assert figs["encounter_fraction"] == pytest.approx(0.04)
    assert figs["ranges"]["max_encounter_fraction"] == MAX_ENCOUNTER_FRACTION
    assert warns == []
    f["body_interpolated"] = f.cell_id.eq(0) & f.frame.lt(20)  # cell 0 hidden: 20 frames
    assert encounter_fraction(f) == pytest.approx(40 / (len(f) - 20))
    crowded = frames_table()
    crowded["y_um"] = np.where(crowded.cell_id < 4, 5.0 + 1.5 * crowded.cell_id, crowded.y_um)
    assert 1.5 < ENCOUNTER_UM
    figs, warns = quality_check(crowded, field_um=FIELD_UM, last_frame=199)
    assert figs["encounter_fraction"] == pytest.approx(0.4)
    assert len(warns) == 1 and "crowded" in warns[0] and "40.0%" in warns[0]
