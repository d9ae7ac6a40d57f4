"""Body-bundle pairing on table-level synthetic tracks with known partners."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.baseline import greedy_pair
from bacttrack.pair import PAIRED_COLUMNS, pair_tracks
from bacttrack.params import PairParams

FPS = 100.0
PARAMS = PairParams()


def cell_tracks(start, velocity, p_vec, n_frames, *, rng, first_frame=0, noise=(0.05, 0.1)):
    """Body and bundle positions of a straight swimmer; P = body - bundle = ``p_vec``."""
    frame = np.arange(first_frame, first_frame + n_frames)
    t = (frame - first_frame) / FPS
    body = np.asarray(start, float) + np.outer(t, velocity)
    bundle = body - np.asarray(p_vec, float)
    body = body + rng.normal(0, noise[0], body.shape)
    bundle = bundle + rng.normal(0, noise[1], bundle.shape)
    return frame, body, bundle


def tables(cells):
    """Red and green track tables from ``[(red_id, green_id, frame, body, bundle)]``."""
    red, green = [], []
    for rid, gid, frame, body, bundle in cells:
        red.append(
            pd.DataFrame({"track_id": rid, "frame": frame, "x_um": body[:, 0], "y_um": body[:, 1]})
        )
        green.append(
            pd.DataFrame(
                {"track_id": gid, "frame": frame, "x_um": bundle[:, 0], "y_um": bundle[:, 1]}
            )
        )
    red = pd.concat(red, ignore_index=True).sort_values(["frame", "track_id"])
    green = pd.concat(green, ignore_index=True).sort_values(["frame", "track_id"])
    return red.reset_index(drop=True), green.reset_index(drop=True)


def own_fraction(paired, truth):
    """Fraction of all body frames paired with their own bundle track."""
    want = paired["cell_id"].map(truth)
    got = paired["green_track_id"]
    return float((got.notna() & (got.astype("float") == want)).mean())


def crossing(rng, *, offset=1.0, angle=180.0):
    """Cell 0 (bundle 11) and cell 1 (bundle 10) crossing; cell 1's bundle passes cell 0."""
    n = 120
    a = np.radians(angle)
    v1 = 25.0 * np.array([np.cos(a), np.sin(a)])
    c = np.array([0.0, offset])
    cells = [
        (0, 11, *cell_tracks((-15.0, 0.0), (25.0, 0.0), (2.0, 0.0), n, rng=rng)),
        (1, 10, *cell_tracks(c - 0.6 * v1, v1, 2.0 * v1 / 25.0, n, rng=rng)),
    ]
    return cells, {0: 11, 1: 10}


def test_paired_table_schema():
    rng = np.random.default_rng(0)
    cells, _ = crossing(rng)
    red, green = tables(cells)
    red["snr"] = 5.0  # extra columns are ignored
    out = pair_tracks(red, green, params=PARAMS)
    assert list(out.columns) == PAIRED_COLUMNS
    assert out["pair_ambiguous"].dtype == bool
    assert len(out) == len(red)
    assert str(out["green_track_id"].dtype) == "Int64"
    assert out[["cell_id", "frame"]].equals(
        out[["cell_id", "frame"]].sort_values(["cell_id", "frame"])
    )


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("angle", [180.0, 150.0, 120.0])
def test_crossing_keeps_own_bundle_and_beats_greedy(seed, angle):
    rng = np.random.default_rng(seed)
    cells, truth = crossing(rng, angle=angle)
    red, green = tables(cells)
    paired = pair_tracks(red, green, params=PARAMS)
    greedy = greedy_pair(red, green, radius_um=PARAMS.search_radius_um)
    ours = own_fraction(paired, truth)
    theirs = own_fraction(greedy, truth)
    assert ours >= 0.99
    assert theirs < ours - 0.02
    # positions come from the partner's track
    row = paired.dropna(subset=["flag_x_um"]).iloc[5]
    g = green[(green.track_id == row.green_track_id) & (green.frame == row.frame)]
    assert g.x_um.iloc[0] == row.flag_x_um


def test_crossing_defeats_per_frame_nearest():
    """In the closest frames the neighbour's bundle is nearer than the cell's own."""
    rng = np.random.default_rng(1)
    cells, truth = crossing(rng, offset=0.5)
    red, green = tables(cells)
    paired = pair_tracks(red, green, params=PARAMS)
    merged = red.merge(green, on="frame", suffixes=("", "_g"))
    merged["d"] = np.hypot(merged.x_um - merged.x_um_g, merged.y_um - merged.y_um_g)
    nearest = merged.loc[merged.groupby(["track_id", "frame"])["d"].idxmin()]
    wrong = (nearest.track_id.map(truth) != nearest.track_id_g).sum()
    assert wrong >= 4  # the scene really is a trap for nearest-neighbour pairing
    assert own_fraction(paired, truth) == 1.0


def test_missing_own_bundle_is_unpaired_not_neighbour():
    rng = np.random.default_rng(2)
    cells, truth = crossing(rng)
    red, green = tables(cells)
    lost = green.track_id.eq(11) & green.frame.between(55, 66)
    paired = pair_tracks(red, green[~lost], params=PARAMS.replace(carry_gap_frames=0))
    cell0 = paired[paired.cell_id == 0].set_index("frame")
    assert cell0.loc[55:66, "green_track_id"].isna().all()
    assert cell0.loc[55:66, "flag_x_um"].isna().all()
    assert (cell0.drop(index=range(55, 67))["green_track_id"] == 11).all()
    assert (paired[paired.cell_id == 1]["green_track_id"] == 10).all()


def test_partner_out_of_radius_is_unpaired():
    rng = np.random.default_rng(3)
    frame, body, bundle = cell_tracks((0, 0), (20, 0), (2, 0), 50, rng=rng)
    bundle[20:25] += np.array([0.0, 5.0])  # bundle mislocalised far away
    red, green = tables([(0, 0, frame, body, bundle)])
    out = pair_tracks(red, green, params=PARAMS).set_index("frame")
    assert out.loc[20:24, "green_track_id"].isna().all()
    assert out.drop(index=range(20, 25))["green_track_id"].eq(0).all()


def test_broken_red_track_shares_one_green_track():
    rng = np.random.default_rng(4)
    frame, body, bundle = cell_tracks((0, 0), (20, 0), (2, 0), 200, rng=rng)
    red, green = tables([(0, 7, frame, body, bundle)])
    red.loc[red.frame >= 100, "track_id"] = 1  # linker broke the body track
    out = pair_tracks(red, green, params=PARAMS)
    assert out["green_track_id"].eq(7).all()


def test_broken_green_track_gives_red_two_partners():
    rng = np.random.default_rng(5)
    frame, body, bundle = cell_tracks((0, 0), (20, 0), (2, 0), 200, rng=rng)
    red, green = tables([(0, 7, frame, body, bundle)])
    green.loc[green.frame >= 90, "track_id"] = 8
    green = green[green.frame != 89]  # and lost one frame
    out = pair_tracks(red, green, params=PARAMS).set_index("frame")
    assert out.loc[:88, "green_track_id"].eq(7).all()
    assert pd.isna(out.loc[89, "green_track_id"])
    assert out.loc[90:, "green_track_id"].eq(8).all()


def test_min_cooccurrence_frames():
    rng = np.random.default_rng(6)
    frame, body, bundle = cell_tracks((0, 0), (20, 0), (2, 0), 30, rng=rng)
    red, green = tables([(0, 0, frame, body, bundle)])
    short = green[green.frame < 4]
    assert pair_tracks(red, short, params=PARAMS)["green_track_id"].notna().sum() == 4
    strict = PARAMS.replace(min_cooccurrence_frames=5)
    assert pair_tracks(red, short, params=strict)["green_track_id"].isna().all()


def test_no_green_tracks():
    rng = np.random.default_rng(7)
    frame, body, bundle = cell_tracks((0, 0), (20, 0), (2, 0), 30, rng=rng)
    red, green = tables([(0, 0, frame, body, bundle)])
    out = pair_tracks(red, green.iloc[:0], params=PARAMS)
    assert len(out) == 30 and out["green_track_id"].isna().all()
    assert out["flag_x_um"].isna().all()


def crowd(n_cells=20, n_frames=300, seed=8):
    rng = np.random.default_rng(seed)
    cells, truth = [], {}
    for c in range(n_cells):
        a = rng.uniform(0, 2 * np.pi)
        u = np.array([np.cos(a), np.sin(a)])
        sign = rng.choice([-1.0, 1.0])  # push or pull
        start = rng.uniform(0, 60, 2)
        cells.append((c, 100 + c, *cell_tracks(start, 25 * u, sign * 2.2 * u, n_frames, rng=rng)))
        truth[c] = 100 + c
    return tables(cells), truth


def test_crowd_accuracy():
    # its wall time is measured by benchmarks/unit_speed.py (no timing asserts in tests)
    (red, green), truth = crowd()
    out = pair_tracks(red, green, params=PARAMS)
    assert own_fraction(out, truth) >= 0.99


def interleaved_neighbours(rng):
    """A pusher and a puller side by side, each one's bundle nearer the other's body."""
    cells = [
        (0, 10, *cell_tracks((0.0, 0.0), (20.0, 0.0), (2.4, 0.0), 100, rng=rng)),
        (1, 11, *cell_tracks((-1.2, 1.3), (20.0, 0.0), (-2.4, 0.0), 100, rng=rng)),
    ]
    return (*tables(cells), {0: 10, 1: 11})


def test_body_axis_resolves_interleaved_neighbours():
    """A pusher and a puller side by side, each one's bundle nearer the other's body."""
    rng = np.random.default_rng(9)
    red, green, truth = interleaved_neighbours(rng)
    plain = pair_tracks(red, green, params=PARAMS)
    assert own_fraction(plain, truth) < 0.5  # the trap without body orientation
    red["orientation_deg"] = rng.normal(0.0, 5.0, len(red))  # rods along x
    assert own_fraction(pair_tracks(red, green, params=PARAMS), truth) >= 0.99
    off = PARAMS.replace(axis_weight=0.0)
    assert own_fraction(pair_tracks(red, green, params=off), truth) < 0.5


def test_bundle_axis_resolves_interleaved_neighbours_without_a_body_axis():
    """The same trap with round bodies (no usable body axis, e.g. two touching cells):
    each bundle's own long axis, coaxial with its body, points back at its cell."""
    rng = np.random.default_rng(9)
    red, green, truth = interleaved_neighbours(rng)
    assert own_fraction(pair_tracks(red, green, params=PARAMS), truth) < 0.5
    green = green.assign(
        orientation_deg=rng.normal(0.0, 5.0, len(green)), major_um=3.5, minor_um=1.0
    )
    assert own_fraction(pair_tracks(red, green, params=PARAMS), truth) >= 0.99
    off = PARAMS.replace(bundle_axis_weight=0.0)
    assert own_fraction(pair_tracks(red, green, params=off), truth) < 0.5
    # a round bundle blob's orientation means nothing: the trap again
    round_ = green.assign(major_um=1.0, minor_um=0.98)
    assert own_fraction(pair_tracks(red, round_, params=PARAMS), truth) < 0.5


def swimmer_with_body_gap(gap: tuple[int, int], *, seed: int = 4):
    """A pusher (bundle 2.9 µm behind, detected throughout) whose body is missed in the
    frames ``gap[0]..gap[1] - 1``; its true body positions."""
    rng = np.random.default_rng(seed)
    cells = [(0, 70, *cell_tracks((0.0, 0.0), (20.0, 0.0), (2.9, 0.0), 60, rng=rng))]
    red, green = tables(cells)
    true_x = pd.Series(red["x_um"].to_numpy(), index=red["frame"].to_numpy())
    red = red[(red.frame < gap[0]) | (red.frame >= gap[1])].reset_index(drop=True)
    return red, green, true_x


def test_body_gap_rows_are_interpolated_and_bridged_by_the_carry_only():
    red, green, true_x = swimmer_with_body_gap((30, 36))
    out = pair_tracks(red, green, params=PARAMS)
    assert list(out.columns) == PAIRED_COLUMNS
    assert out.frame.tolist() == list(range(60))  # a row for every frame of the track
    gap = out[out.frame.between(30, 35)]
    assert gap.body_interpolated.all() and not out.body_interpolated.drop(gap.index).any()
    # on the straight line between the gap's ends (noise 0.05 µm)
    assert np.abs(gap.x_um.to_numpy() - true_x.loc[30:35].to_numpy()).max() < 0.2
    # not paired with the detection beside the hidden body, but P carried over
    assert gap.green_track_id.isna().all()
    assert gap.flag_interpolated.all() and gap.flag_x_um.notna().all()
    # a longer gap, or the option off, gets no rows
    long_red, green, _ = swimmer_with_body_gap((30, 30 + PARAMS.body_gap_frames + 1))
    assert len(pair_tracks(long_red, green, params=PARAMS)) == len(long_red)
    off = PARAMS.replace(body_gap_frames=0)
    assert len(pair_tracks(red, green, params=off)) == len(red)
    with pytest.raises(ValueError, match="body_gap_frames"):
        PairParams(body_gap_frames=-1)


def test_bundle_axis_parameters_are_validated():
    for bad in ({"bundle_axis_sigma_deg": 0.0}, {"bundle_axis_weight": 1.5}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            PairParams(**bad)
    with pytest.raises(ValueError, match="bundle_axis_full_aspect"):
        PairParams(bundle_axis_full_aspect=1.0)


# ----------------------------------------------------------------- no guessed distance


def with_axis(red, cells, rng, sigma_deg=5.0):
    """Red tracks with ``orientation_deg`` along each cell's P (the body axis) plus noise."""
    ang = {}
    for rid, _gid, frame, body, bundle in cells:
        p = body - bundle
        ang[rid] = pd.Series(np.degrees(np.arctan2(p[:, 1], p[:, 0])), index=frame)
    red = red.copy()
    red["orientation_deg"] = [
        ang[r].loc[f] + rng.normal(0.0, sigma_deg)
        for r, f in zip(red.track_id, red.frame, strict=True)
    ]
    return red


@pytest.mark.parametrize("p_len_um", [2.35, 2.9, 3.6, 4.5])
def test_long_bundles_pair_whatever_their_distance(p_len_um):
    """Bundles 2.5-5 µm long put the centre 2.35-3.6 µm from the body (more when the
    detector sees only the far part): all pair, where a 3 µm radius paired none beyond it."""
    rng = np.random.default_rng(20)
    cells = []
    for c in range(6):
        a = rng.uniform(0, 2 * np.pi)
        u = np.array([np.cos(a), np.sin(a)])
        start = np.array([12.0 * c, 0.0])
        cells.append((c, 50 + c, *cell_tracks(start, 20 * u, p_len_um * u, 80, rng=rng)))
    red, green = tables(cells)
    red = with_axis(red, cells, rng)
    out = pair_tracks(red, green, params=PARAMS)
    assert own_fraction(out, {c: 50 + c for c in range(6)}) >= 0.99


def test_prior_measured_on_unambiguous_pairs():
    """The |P| distribution of the recording comes back, centred on the true |P|."""
    rng = np.random.default_rng(21)
    cells = [
        (c, 30 + c, *cell_tracks((15.0 * c, 0.0), (0.0, 20.0), (0.0, 3.3), 100, rng=rng))
        for c in range(4)
    ]
    red, green = tables(cells)
    red = with_axis(red, cells, rng)
    out, info = pair_tracks(red, green, params=PARAMS, return_info=True)
    assert info["n_unambiguous_pairs"] == 400
    q = info["p_len_quantiles_um"]
    # noise 0.05 + 0.1 µm per axis and a 0.3 µm smoothing kernel
    assert abs(q["q50"] - 3.3) < 0.1
    assert q["q05"] > 2.6 and q["q95"] < 4.0
    assert info["paired_fraction"] == 1.0
    assert not out["pair_ambiguous"].any()
    # the bodies lie 15 µm apart, beyond the search radius: no neighbours to measure
    assert info["neighbour_step_um"] == 0.0
    _, off = pair_tracks(red, green, params=PARAMS.replace(motion_weight=0.0), return_info=True)
    assert np.isnan(off["neighbour_step_um"])


def test_prior_decides_between_two_bundles_on_the_axis():
    """A recording whose cells carry their bundle ~3.3 µm away: a second bundle on the
    same axis at 1.8 µm (a neighbour's, whose body is not detected) is not taken."""
    rng = np.random.default_rng(22)
    cells = [
        (c, 30 + c, *cell_tracks((15.0 * c, 0.0), (0.0, 20.0), (0.0, 3.3), 100, rng=rng))
        for c in range(6)
    ]
    red, green = tables(cells)
    red = with_axis(red, cells, rng)
    body0 = red[red.track_id == 0].sort_values("frame")
    stray = body0.iloc[40:60][["frame", "x_um", "y_um"]].assign(track_id=99)
    stray["y_um"] -= 1.8
    out = pair_tracks(red, pd.concat([green, stray], ignore_index=True), params=PARAMS)
    cell0 = out[out.cell_id == 0]
    assert (cell0["green_track_id"] == 30).all()


def test_broken_bundle_track_fragments_keep_their_cell():
    """The detector breaks one bundle track into 6 pieces (with gaps); every piece stays
    with the cell, none goes to the neighbour 4 µm away."""
    rng = np.random.default_rng(23)
    cells = [
        (0, 7, *cell_tracks((0.0, 0.0), (20.0, 0.0), (-3.0, 0.0), 240, rng=rng)),
        (1, 8, *cell_tracks((0.0, 4.0), (20.0, 0.0), (-3.0, 0.0), 240, rng=rng)),
    ]
    red, green = tables(cells)
    red = with_axis(red, cells, rng)
    g7 = green.track_id == 7
    green.loc[g7, "track_id"] = 100 + green.loc[g7, "frame"] // 40  # pieces 100..105
    green = green[~(g7 & (green.frame % 40 == 0))]  # a lost frame at every break
    out = pair_tracks(red, green, params=PARAMS).set_index("frame")
    c0 = out[out.cell_id == 0]
    got = c0["green_track_id"].dropna()
    assert len(got) == 240 - 6
    assert (got.astype(int) == got.index // 40 + 100).all()
    assert (out[out.cell_id == 1]["green_track_id"] == 8).all()


def test_wrapped_and_attached_cells_in_one_recording():
    """Wrapped cells (|P| ~0.45 µm) and push cells (|P| ~3 µm) side by side all pair."""
    rng = np.random.default_rng(24)
    cells = []
    for c in range(8):
        p = 0.45 if c % 2 else 3.0
        cells.append((c, 60 + c, *cell_tracks((10.0 * c, 0.0), (0.0, 20.0), (0.0, p), 60, rng=rng)))
    red, green = tables(cells)
    red = with_axis(red, cells, rng, sigma_deg=10.0)
    out = pair_tracks(red, green, params=PARAMS)
    assert own_fraction(out, {c: 60 + c for c in range(8)}) >= 0.99


def test_bundle_dropout_is_interpolated_not_a_reassigned_frame():
    """Missed for 2 frames -> interpolated (flag_interpolated); missed for 4 -> unpaired."""
    rng = np.random.default_rng(25)
    frame, body, bundle = cell_tracks((0.0, 0.0), (20.0, 0.0), (-3.0, 0.0), 80, rng=rng)
    red, green = tables([(0, 5, frame, body, bundle)])
    red = with_axis(red, [(0, 5, frame, body, bundle)], rng)
    gone = green.frame.isin([20, 21]) | green.frame.between(50, 53)
    out = pair_tracks(red, green[~gone], params=PARAMS.replace(carry_gap_frames=0))
    out = out.set_index("frame")
    filled = out.loc[[20, 21]]
    assert filled["flag_interpolated"].all() and (filled["green_track_id"] == 5).all()
    # the interpolated bundle lies on the true one (noise 0.1 µm per axis)
    err = np.hypot(filled.flag_x_um - bundle[20:22, 0], filled.flag_y_um - bundle[20:22, 1])
    assert (err < 0.3).all()
    assert out.loc[50:53, "flag_x_um"].isna().all()
    assert not out.drop(index=[20, 21])["flag_interpolated"].any()
    off = PARAMS.replace(fill_gap_frames=0, carry_gap_frames=0)
    off = pair_tracks(red, green[~gone], params=off)
    assert off.set_index("frame").loc[[20, 21], "flag_x_um"].isna().all()


def four_swimmers(*, seed: int, n_frames: int):
    """Red and green tracks of four parallel pushers 12 µm apart (bodies 0-3, bundles 40-43)."""
    rng = np.random.default_rng(seed)
    cells = [
        (c, 40 + c, *cell_tracks((12.0 * c, 0.0), (0.0, 20.0), (0.0, 3.0), n_frames, rng=rng))
        for c in range(4)
    ]
    return tables(cells)


def test_merged_body_left_unpaired_when_asked():
    """A body blob twice the median area (two touching cells) is unpaired with
    merged_body_ratio, paired without."""
    red, green = four_swimmers(seed=26, n_frames=60)
    red["area_px"] = 400
    merged = (red.track_id == 0) & red.frame.between(10, 19)
    red.loc[merged, "area_px"] = 800
    strict = pair_tracks(red, green, params=PARAMS.replace(merged_body_ratio=1.5))
    s0 = strict[strict.cell_id == 0].set_index("frame")
    assert s0.loc[10:19, "flag_x_um"].isna().all()
    assert s0.drop(index=range(10, 20))["flag_x_um"].notna().all()
    plain = pair_tracks(red, green, params=PARAMS)
    assert plain["flag_x_um"].notna().all()


def test_merge_that_is_a_track_of_its_own_left_to_the_carry_when_asked():
    """Cell 0's bundle is seen for 15 frames as a new, twice as bright track (a blob with a
    neighbour's bundle). Its own track's median cannot flag it; the cell's running median
    can (cell_merged_intensity_ratio), and the carry then bridges the stretch."""
    red, green = four_swimmers(seed=27, n_frames=80)
    green["intensity"] = 1000.0
    blob = (green.track_id == 40) & green.frame.between(30, 44)
    green.loc[blob, "track_id"] = 99
    green.loc[blob, "intensity"] = 2100.0
    green.loc[(green.track_id == 40) & (green.frame >= 45), "track_id"] = 98
    plain = pair_tracks(red, green, params=PARAMS).set_index(["cell_id", "frame"]).loc[0]
    assert (plain.loc[30:44, "green_track_id"] == 99).all()
    strict = pair_tracks(red, green, params=PARAMS.replace(cell_merged_intensity_ratio=1.6))
    s0 = strict.set_index(["cell_id", "frame"]).loc[0]
    assert s0.loc[30:44, "green_track_id"].isna().all() and s0.loc[30:44, "flag_interpolated"].all()
    assert (s0.loc[45:, "green_track_id"] == 98).all() and (
        s0.loc[:29, "green_track_id"] == 40
    ).all()
    others = strict[strict.cell_id != 0]
    assert others["green_track_id"].notna().all()  # steady bundles are never flagged
    with pytest.raises(ValueError, match="cell_merged_intensity_ratio"):
        PairParams(cell_merged_intensity_ratio=-1)


def test_a_coin_flip_between_two_cells_is_bridged_with_each_cells_own_p():
    """Two touching swimmers side by side (1.2 µm apart) whose bundles merge for 10 frames
    into one detection halfway between them: either body could own it. It goes to
    neither (flagged pair_ambiguous), and the carry puts each cell's bundle back where its
    own P says; paired by score, one cell takes the merged detection."""
    rng = np.random.default_rng(41)
    cells = [
        (c, 10 + c, *cell_tracks((0.0, 1.2 * c), (25.0, 0.0), (2.9, 0.0), 90, rng=rng))
        for c in range(2)
    ]
    red, green = tables(cells)
    red = with_axis(red, cells, rng)
    merged = green.frame.between(40, 49)
    mid = green[merged].groupby("frame")[["x_um", "y_um"]].mean().reset_index()
    green = pd.concat([green[~merged], mid.assign(track_id=99)], ignore_index=True)
    out = pair_tracks(red, green, params=PARAMS)
    during = out[out.frame.between(40, 49)]
    assert during["green_track_id"].isna().all() and during["flag_interpolated"].all()
    assert during["pair_ambiguous"].sum() == 10  # the chosen one of each frame
    t = during.frame / FPS  # the noiseless bundle: body - P
    err = np.hypot(during.flag_x_um - (25.0 * t - 2.9), during.flag_y_um - 1.2 * during.cell_id)
    assert np.median(err) < 0.4  # the merged detection lies 0.6 µm from either bundle
    assert out["green_track_id"].notna().sum() == 2 * 80  # every other frame its own
    by_score = pair_tracks(red, green, params=PARAMS.replace(unpair_ambiguous=False))
    took = by_score[by_score.frame.between(40, 49)]
    assert (took["green_track_id"] == 99).sum() == 10


def test_ambiguity_ratio_leaves_a_bundle_beside_another_body_unpaired():
    """``ambiguity_ratio`` (off by default): a swimmer's bundle that passes 0.8 µm from a
    bundle-less neighbour's body (under 0.4 x its own |P| of 2.9 µm) is left unpaired in
    those frames and not carried; everywhere else, and with the test off, it pairs."""
    rng = np.random.default_rng(5)
    frame, body, bundle = cell_tracks((0.0, 0.0), (25.0, 0.0), (2.9, 0.0), 90, rng=rng)
    red, green = tables([(0, 10, frame, body, bundle)])
    # the neighbour sits 0.8 µm beside the bundle for frames 40-49, far from it otherwise
    near = (frame >= 40) & (frame <= 49)
    other = bundle + np.where(near[:, None], [0.0, 0.8], [0.0, 12.0])
    red = pd.concat(
        [
            red,
            pd.DataFrame({"track_id": 1, "frame": frame, "x_um": other[:, 0], "y_um": other[:, 1]}),
        ],
        ignore_index=True,
    ).sort_values(["frame", "track_id"], ignore_index=True)
    off = pair_tracks(red, green, params=PARAMS)
    on = pair_tracks(red, green, params=PARAMS.replace(ambiguity_ratio=0.4))
    c_off, c_on = off[off.cell_id == 0], on[on.cell_id == 0]
    assert c_off["flag_x_um"].notna().all()
    during = c_on.frame.between(40, 49)
    assert c_on.loc[during, "flag_x_um"].isna().all()  # held: neither paired nor carried
    assert c_on.loc[~during, "green_track_id"].notna().all()
    assert on.loc[on.cell_id == 1, "green_track_id"].isna().all()


# --------------------------------------------------------------------------- carry


def turning_cell(n_frames=120, *, rate_deg_s=300.0, p_len_um=2.9, seed=31):
    """A push swimmer turning at ``rate_deg_s``: body, bundle (P fixed in the body frame)."""
    rng = np.random.default_rng(seed)
    frame = np.arange(n_frames)
    ang = np.radians(rate_deg_s * frame / FPS)
    u = np.column_stack([np.cos(ang), np.sin(ang)])
    body = np.cumsum(20.0 / FPS * u, axis=0) + rng.normal(0, 0.03, (n_frames, 2))
    bundle = body - p_len_um * u + rng.normal(0, 0.05, (n_frames, 2))
    red, green = tables([(0, 5, frame, body, bundle)])
    red["orientation_deg"] = (
        np.degrees(ang) + rng.normal(0, 2.0, n_frames) + 180.0 * (frame % 2)
    )  # an axis angle: mod 180 degrees, so flip every other frame
    return red, green, bundle


def test_unpaired_stretch_is_carried_with_the_turning_body():
    """A 12-frame loss while the cell turns 36 degrees: the bundle follows the body axis."""
    red, green, bundle = turning_cell()
    gone = green.frame.between(50, 61)
    out = pair_tracks(red, green[~gone], params=PARAMS).set_index("frame")
    gap = out.loc[50:61]
    assert gap["flag_interpolated"].all() and gap["green_track_id"].isna().all()
    err = np.hypot(gap.flag_x_um - bundle[50:62, 0], gap.flag_y_um - bundle[50:62, 1])
    # turned P: the noise of the anchors' and the row's axis (2 degrees = 0.1 µm at
    # 2.9 µm) and positions (0.03-0.05 µm), about 0.2 µm; P unturned would disagree by
    # 1.9 µm across the gap (> carry_agree_um)
    assert np.median(err) < 0.25 and err.max() < 0.45
    flat = pair_tracks(red, green[~gone], params=PARAMS.replace(carry_gap_frames=0))
    assert flat.set_index("frame").loc[50:61, "flag_x_um"].isna().all()


def test_carry_turns_p_from_the_paired_ends_not_the_gaps_merged_axis():
    """Inside an encounter the body blob's axis is the pair's: here 70 degrees off for
    the 12 lost frames. The carry turns P from the angles at the two ends (36 degrees
    at a steady rate), so the bundle stays where it is; turned by the blob's axis it
    would sit 2 x 2.9 x sin(35 degrees) = 3.3 µm away."""
    red, green, bundle = turning_cell()
    gone = green.frame.between(50, 61)
    blob = red.frame.between(50, 61)
    red.loc[blob, "orientation_deg"] += 70.0
    gap = pair_tracks(red, green[~gone], params=PARAMS).set_index("frame").loc[50:61]
    assert gap["flag_interpolated"].all()
    err = np.hypot(gap.flag_x_um - bundle[50:62, 0], gap.flag_y_um - bundle[50:62, 1])
    assert np.median(err) < 0.25 and err.max() < 0.45


def test_carry_does_not_bridge_a_bundle_that_changed_pole():
    """A straight swimmer's bundle is behind its body up to frame 49 and in front of it
    from frame 62 (P reversed, the body axis unchanged): whatever lies between, the
    cell did not carry one bundle across, so the 12 frames stay unpaired."""
    from bacttrack.pair_bridge import carry_bundle

    frame = np.arange(40, 71)
    x = 0.2 * frame
    p_x = np.where(frame >= 62, 2.9, -2.9)
    gap = (frame >= 50) & (frame <= 61)
    table = pd.DataFrame(
        {
            "cell_id": 0,
            "frame": frame,
            "x_um": x,
            "y_um": 0.0,
            "flag_x_um": np.where(gap, np.nan, x + p_x),
            "flag_y_um": np.where(gap, np.nan, 0.0),
            "flag_interpolated": False,
        }
    )
    out = carry_bundle(table, np.zeros(len(table)), max_gap_frames=30, agree_um=1.0)
    assert out.loc[gap, "flag_x_um"].isna().all()
    assert out.loc[~gap, "flag_x_um"].notna().all()
    # the same table with P kept: bridged (the test can fail)
    kept = table.assign(flag_x_um=np.where(gap, np.nan, x - 2.9))
    out = carry_bundle(kept, np.zeros(len(kept)), max_gap_frames=30, agree_um=1.0)
    assert out.loc[gap, "flag_interpolated"].all()


def test_carry_stops_at_long_gaps_track_ends_and_changed_p():
    red, green, bundle = turning_cell()
    # one frame longer a gap than carry_gap_frames, and the first and last 10 frames:
    # nothing made up
    last = 40 + PARAMS.carry_gap_frames  # frames 40..last: carry_gap_frames + 1 frames
    assert last < 100
    gone = green.frame.between(40, last) | (green.frame < 10) | (green.frame >= 110)
    out = pair_tracks(red, green[~gone], params=PARAMS).set_index("frame")
    assert out.loc[40:last, "flag_x_um"].isna().all()
    assert out.loc[:9, "flag_x_um"].isna().all() and out.loc[110:, "flag_x_um"].isna().all()
    # a bundle that wraps onto the body inside the gap: P before and after disagree
    red, green, _ = turning_cell()
    late = green.frame >= 70
    body = red.set_index("frame").loc[green.frame[late], ["x_um", "y_um"]].to_numpy()
    green.loc[late, ["x_um", "y_um"]] = body + 0.45  # wrapped from frame 70 on
    gone = green.frame.between(55, 69)
    out = pair_tracks(red, green[~gone], params=PARAMS).set_index("frame")
    assert out.loc[55:69, "flag_x_um"].isna().all()
    assert out.loc[50:54, "flag_x_um"].notna().all() and out.loc[70:, "flag_x_um"].notna().all()


def test_carry_parameters_are_validated():
    with pytest.raises(ValueError, match="carry_gap_frames"):
        PairParams(carry_gap_frames=-1)
    with pytest.raises(ValueError, match="carry_agree_um"):
        PairParams(carry_agree_um=0.0)


# --------------------------------------------------------------------------- merged blobs


def test_split_merged_bundles_halves_keep_their_side():
    """A track twice as bright for 20 frames is split there into two halves 0.83 x major / 4
    either side along the major axis; each half keeps its side although the orientation
    flips between +89 and -89 degrees (the same axis)."""
    from bacttrack.pair import split_merged_bundles

    n = 100
    green = pd.DataFrame(
        {
            "track_id": 7,
            "frame": np.arange(n),
            "x_um": 10.0,
            "y_um": np.linspace(0.0, 5.0, n),
            "intensity": 1000.0,
            "major_um": 2.4,
            "orientation_deg": 0.0,
        }
    )
    blob = green.frame.between(40, 59)
    green.loc[blob, "intensity"] = 2000.0
    green.loc[blob, "major_um"] = 4.0
    green.loc[blob, "orientation_deg"] = np.where(green.frame[blob] % 2, 89.0, -89.0)
    out, first = split_merged_bundles(green, ratio=1.6)
    assert first == 8
    assert len(out) == n + 20
    whole = out[out.track_id == 7]
    assert set(whole.frame) == set(range(40)) | set(range(60, n))
    halves = out[out.track_id >= first]
    assert set(halves.track_id) == {first + 14, first + 15}  # first + 2 x parent + side
    off = 0.83 * 4.0 / 4.0
    for _, h in halves.groupby("track_id"):
        y_rel = h["y_um"].to_numpy() - green.loc[blob, "y_um"].to_numpy()
        assert np.allclose(np.abs(y_rel), off * np.sin(np.radians(89.0)))
        assert len(np.unique(np.sign(y_rel))) == 1  # always the same side
        assert np.allclose(h["intensity"], 1000.0)
    assert split_merged_bundles(green, ratio=0.0) == (green, -1)
    faint = green.assign(intensity=np.where(blob, 5.0, 0.0))  # median 0: nothing is "twice"
    assert split_merged_bundles(faint, ratio=1.6)[1] == -1
    assert split_merged_bundles(green.drop(columns="major_um"), ratio=1.6)[1] == -1
    with pytest.raises(ValueError, match="split_merged_ratio"):
        PairParams(split_merged_ratio=0.8)


def test_the_merged_bundle_of_two_touching_bodies_is_split_as_they_lie():
    """Two cells side by side the whole time: their bundles are one track of twice the
    recording's median intensity, never brighter than its own median. It is split across,
    as the bodies lie (0.5 µm either side), not along its axis."""
    from bacttrack.pair import split_merged_bundles

    n = 40
    frames = np.arange(n)

    def tracks(tid, x, y, intensity, major=2.4):
        return pd.DataFrame(
            {
                "track_id": tid,
                "frame": frames,
                "x_um": x,
                "y_um": y,
                "intensity": intensity,
                "major_um": major,
                "orientation_deg": 90.0,
            }
        )

    singles = [tracks(k, 40.0 + 6 * k, 20.0, 1000.0) for k in range(4)]
    merged = tracks(9, 10.0, 23.0, 2000.0, major=2.6)
    green = pd.concat([*singles, merged], ignore_index=True)
    bodies = pd.concat(
        [
            pd.DataFrame({"track_id": 0, "frame": frames, "x_um": 9.5, "y_um": 20.0}),
            pd.DataFrame({"track_id": 1, "frame": frames, "x_um": 10.5, "y_um": 20.0}),
        ],
        ignore_index=True,
    )
    # without the bodies nothing is split: the track is as bright as its own median
    assert split_merged_bundles(green, ratio=1.6)[1] == -1
    out, first = split_merged_bundles(green, ratio=1.6, bodies=bodies)
    halves = out[out.track_id >= first]
    assert len(halves) == 2 * n and (out.track_id == 9).sum() == 0
    for _, h in halves.groupby("track_id"):
        assert h.x_um.round(6).nunique() == 1  # one side all along
        assert np.isclose(abs(h.x_um.iloc[0] - 10.0), 0.5)
        assert np.allclose(h.y_um, 23.0)
        assert np.allclose(h.intensity, 1000.0)
    # bodies 3 µm apart do not touch: nothing
    apart = bodies.assign(x_um=np.where(bodies.track_id == 0, 8.5, 11.5))
    assert split_merged_bundles(green, ratio=1.6, bodies=apart)[1] == -1


def wrapped_beside_pull(*, seed: int):
    """A wrapped cell 0 (bundle 50, 0.45 µm off its centre) swimming beside cell 1 (bundle
    51, 2.9 µm behind), the two bundles 2.05 µm apart. In frames 30-69 they are one blob
    carried by track 50: midway, twice as bright, its major axis along the line joining
    them and as long as puts its halves on them."""
    rng = np.random.default_rng(seed)
    cells = [
        (
            0,
            50,
            *cell_tracks((0.0, 0.0), (0.0, 20.0), (0.0, 0.45), 100, rng=rng, noise=(0.03, 0.05)),
        ),
        (
            1,
            51,
            *cell_tracks((4.9, -0.9), (0.0, 20.0), (2.9, 0.0), 100, rng=rng, noise=(0.03, 0.05)),
        ),
    ]
    red, green = tables(cells)
    red = with_axis(red, cells, rng)
    green["intensity"], green["major_um"], green["orientation_deg"] = 1000.0, 2.4, 0.0
    b0, b1 = (green.track_id == t for t in (50, 51))
    f = green.frame.between(30, 69)
    mid = (
        green.loc[b0 & f, ["x_um", "y_um"]].to_numpy()
        + green.loc[b1 & f, ["x_um", "y_um"]].to_numpy()
    ) / 2
    sep = np.hypot(2.0, 0.45)
    green.loc[b0 & f, ["x_um", "y_um"]] = mid
    green.loc[b0 & f, "intensity"] = 2000.0
    green.loc[b0 & f, "major_um"] = 4.0 * sep / 2.0 / 0.83
    green.loc[b0 & f, "orientation_deg"] = np.degrees(np.arctan2(-0.45, 2.0))
    green = green[~(b1 & f)].reset_index(drop=True)
    truth = {c: (rid, frame, bundle) for c, (rid, _g, frame, _b, bundle) in enumerate(cells)}
    return red, green, truth


def test_merged_blob_split_gives_each_cell_its_own_half():
    red, green, truth = wrapped_beside_pull(seed=41)
    out = pair_tracks(red, green, params=PARAMS)
    assert list(out.columns) == PAIRED_COLUMNS
    for c, (_rid, _frame, bundle) in truth.items():
        rows = out[(out.cell_id == c) & out.frame.between(30, 69)].set_index("frame")
        assert rows["flag_split"].all()
        assert (rows["green_track_id"] == 50).all()  # the track the blob belongs to
        err = np.hypot(rows["flag_x_um"] - bundle[30:70, 0], rows["flag_y_um"] - bundle[30:70, 1])
        assert err.max() < 0.3
    p0 = out[(out.cell_id == 0) & out.frame.between(30, 69)]
    p_len = np.hypot(p0.x_um - p0.flag_x_um, p0.y_um - p0.flag_y_um)
    assert (p_len < 1.1).all()  # still wrapped by the paper's threshold
    assert not out.loc[~out.frame.between(30, 69), "flag_split"].any()
    # without the split cell 0 has the blob's centre (|P| up to 1.2 µm) or nothing
    plain = pair_tracks(
        red, green, params=PARAMS.replace(split_merged_ratio=0.0, cell_split_ratio=0.0)
    )
    q0 = plain[(plain.cell_id == 0) & plain.frame.between(30, 69)]
    bundle0 = truth[0][2][30:70]
    q_err = np.hypot(q0.flag_x_um - bundle0[:, 0], q0.flag_y_um - bundle0[:, 1])
    assert (q_err.isna() | (q_err > 0.3)).mean() > 0.8 and not plain["flag_split"].any()


# --------------------------------------------------------------------------- body axis


def lone_swimmer(*, axis_error_deg: float, major_um: float, minor_um: float, seed: int = 3):
    """One push cell (bundle 2.9 µm behind) whose measured body axis is off by
    ``axis_error_deg``, detected with the given shape."""
    rng = np.random.default_rng(seed)
    cells = [(0, 70, *cell_tracks((0.0, 0.0), (20.0, 0.0), (2.9, 0.0), 60, rng=rng))]
    red, green = tables(cells)
    red = with_axis(red, cells, rng, sigma_deg=3.0)
    red["orientation_deg"] += axis_error_deg
    red["major_um"], red["minor_um"] = major_um, minor_um
    return red, green


def test_a_round_body_does_not_veto_its_bundle_by_its_axis():
    """A round blob's orientation says nothing (two touching bodies, a tilted cell): its
    bundle pairs whatever the blob's axis; a rod's axis still counts."""
    red, green = lone_swimmer(axis_error_deg=80.0, major_um=1.0, minor_um=0.95)
    assert pair_tracks(red, green, params=PARAMS)["green_track_id"].notna().mean() > 0.95
    trusting = PARAMS.replace(axis_full_aspect=1.0)  # every axis trusted: vetoed
    assert pair_tracks(red, green, params=trusting)["green_track_id"].notna().mean() < 0.05
    rod, green = lone_swimmer(axis_error_deg=80.0, major_um=2.2, minor_um=0.9)
    # a second rod 2.9 µm from the bundle too, its axis pointing at it: it takes the bundle
    other = rod.assign(
        track_id=1,
        x_um=green["x_um"].to_numpy(),
        y_um=green["y_um"].to_numpy() + 2.9,
        orientation_deg=90.0,
    )
    two = pd.concat([rod, other]).sort_values(["frame", "track_id"], ignore_index=True)
    out = pair_tracks(two, green, params=PARAMS)
    gid = out["green_track_id"].fillna(-1)
    assert (gid[out.cell_id == 1] == 70).mean() > 0.95
    assert (gid[out.cell_id == 0] == -1).mean() > 0.95
    with pytest.raises(ValueError, match="axis_full_aspect"):
        PairParams(axis_full_aspect=0.5)


def test_cell_p_term_favours_the_cells_own_p_length():
    """A cell whose chosen pairs sit at |P| = 2.4 µm: candidates near 2.4 gain, one at
    4.4 (another cell's long bundle) loses, wrapped distances and cells with too few
    pairs are left to the recording's prior."""
    from bacttrack.pair import _Candidates, cell_p_term, default_prior

    rng = np.random.default_rng(2)
    n = 30
    d_own = 2.4 + rng.normal(0, 0.05, n)
    d = np.r_[d_own, 2.5, 4.4, 0.5, 4.4, 2.4]
    ri = np.r_[np.zeros(n + 4, int), 1]  # the last candidate: a body with one pair
    chosen = np.r_[np.ones(n, bool), False, False, False, False, True]
    cand = _Candidates(
        ri=ri,
        gj=np.arange(len(d)),
        d=d,
        geo=np.zeros(len(d)),
        frame=np.arange(len(d)),
        unambiguous=np.zeros(len(d), bool),
    )
    term = cell_p_term(cand, chosen, np.array([7, 8]), default_prior(PARAMS), PARAMS)
    near, far, wrapped, far2, few = term[n : n + 5]
    assert near > 0.5 and far < -0.5 and far2 == far
    assert wrapped == 0.0 and few == 0.0
    assert np.all(
        cell_p_term(
            cand,
            chosen,
            np.array([7, 8]),
            default_prior(PARAMS),
            PARAMS.replace(cell_p_min_pairs=50),
        )
        == 0.0
    )
    with pytest.raises(ValueError, match="cell_p_weight"):
        PairParams(cell_p_weight=1.0)


def test_track_term_does_not_hold_a_bundle_tracks_earlier_fragment_against_the_next():
    """Body 0 paired with bundle track A over frames 0-19; A ends and the detector's next
    fragment B starts at frame 20, beside a neighbour's bundle track C that exists all
    along and was paired with body 1. With the track spans, B at frame 21 owes nothing to
    the body's pairs with A (they never coexisted); C, paired with another body while it
    coexisted with body 0, is still penalised. Without the spans, B would be."""
    from bacttrack.pair import _Candidates, track_term

    frames = np.arange(40)
    # red rows: body 0 in frames 0-39 (rows 0-39), body 1 in frames 0-39 (rows 40-79)
    red_ids = np.r_[np.zeros(40, int), np.ones(40, int)]
    red_frames = np.r_[frames, frames]
    # green rows: A in 0-19 (rows 0-19), B in 20-39 (rows 20-39), C in 0-39 (rows 40-79)
    green_ids = np.r_[np.full(20, 10), np.full(20, 11), np.full(40, 12)]
    green_frames = np.r_[frames[:20], frames[20:], frames]
    # chosen: body 0 with A in 0-19, body 1 with C in 0-39; then the query candidates
    ri = np.r_[np.arange(20), 40 + frames, 21, 21]
    gj = np.r_[np.arange(20), 40 + frames, 21, 61]
    chosen = np.r_[np.ones(60, bool), False, False]
    cand = _Candidates(
        ri=ri,
        gj=gj,
        d=np.full(len(ri), 2.9),
        geo=np.zeros(len(ri)),
        frame=red_frames[ri],
        unambiguous=np.zeros(len(ri), bool),
    )
    kw = dict(red_frames=red_frames, green_frames=green_frames)
    term = track_term(cand, chosen, red_ids, green_ids, 10, **kw)
    to_b, to_c = term[-2], term[-1]
    assert to_b == 0.0  # nothing held against the new fragment
    assert to_c < -2.0  # the neighbour's bundle track: paired with body 1 all along
    old = track_term(cand, chosen, red_ids, green_ids, 10)
    assert old[-2] < -1.5  # without the spans, the earlier fragment counted against B


def test_a_merge_that_is_a_track_of_its_own_is_split_by_the_cells_own_brightness():
    """Two pushers whose bundles (1.2 µm apart, side by side across cell 1's axis) are
    seen for 15 frames as one blob, a new track whose median is the blob's: the track's
    median cannot flag it. Cell 0's bundle (1000 counts) outshines cell 1's (600), so
    the blob's centre lies 0.45 µm from cell 0's bundle and 0.75 µm from cell 1's, along
    cell 1's axis: cell 1 takes it. The second pass (pair.cell_split_ratio) sees a
    detection 2.7 x as bright as the bundles cell 1 is paired with around it, splits it
    into the halves of its ellipse, and each cell pairs with the half on its side."""
    rng = np.random.default_rng(5)
    n, kw = 80, dict(rng=rng, noise=(0.02, 0.03))
    cells = [
        (0, 40, *cell_tracks((0.0, 0.0), (0.0, 20.0), (0.0, 3.0), n, **kw)),
        (1, 41, *cell_tracks((4.2, -3.0), (0.0, 20.0), (3.0, 0.0), n, **kw)),
    ]
    red, green = tables(cells)
    red = with_axis(red, cells, rng, sigma_deg=3.0)
    green["intensity"] = np.where(green.track_id == 40, 1000.0, 600.0)
    green["major_um"] = 3.5
    green["orientation_deg"] = np.where(green.track_id == 40, 90.0, 0.0)
    b0, b1 = cells[0][4], cells[1][4]  # the bundle detections (with noise)
    during = np.arange(30, 45)
    w0 = 1000.0 / 1600.0
    blob = pd.DataFrame(
        {
            "track_id": 99,
            "frame": during,
            "x_um": w0 * b0[during, 0] + (1 - w0) * b1[during, 0],
            "y_um": w0 * b0[during, 1] + (1 - w0) * b1[during, 1],
            "intensity": 1600.0,
            # halves 0.83 x major / 4 = 0.6 µm either side of the centre, along x
            "major_um": 0.6 * 4.0 / 0.83,
            "orientation_deg": 0.0,
        }
    )
    green = pd.concat([green[~green.frame.isin(during)], blob], ignore_index=True)
    t = during / FPS
    truth = {0: (0.0, 20.0 * t - 3.0), 1: (1.2, 20.0 * t - 3.0)}  # the true bundles

    def rows_and_error(out, c):
        rows = out[(out.cell_id == c) & out.frame.isin(during)]
        tx, ty = truth[c]
        return rows, np.hypot(rows.flag_x_um.to_numpy() - tx, rows.flag_y_um.to_numpy() - ty)

    plain = pair_tracks(red, green, params=PARAMS.replace(cell_split_ratio=0.0))
    rows, err = rows_and_error(plain, 1)
    assert (rows["green_track_id"] == 99).all() and rows["green_track_id"].notna().all()
    assert (err > 0.6).all()  # cell 1's P ends at the blob's centre
    out = pair_tracks(red, green, params=PARAMS)
    for c in (0, 1):
        rows, err = rows_and_error(out, c)
        assert rows["flag_split"].all() and (rows["green_track_id"] == 99).all()
        assert err.max() < 0.25  # each half lies 0.15 µm beyond its cell's bundle
    assert not out.loc[~out.frame.isin(during), "flag_split"].any()
    with pytest.raises(ValueError, match="cell_split_ratio"):
        PairParams(cell_split_ratio=0.5)


def test_per_frame_assignment_is_the_best_one_to_one_matching():
    """Against brute force: in each of 40 random frames (up to 3 bodies x 3 bundles, some
    pairs missing), the chosen pairs are one-to-one and their summed gain is the largest
    over every one-to-one subset of the candidates."""
    import itertools

    from bacttrack.pair import _solve_frames

    rng = np.random.default_rng(3)
    frame, ri, gj, gain = [], [], [], []
    next_r = next_g = 0
    for f in range(40):
        nr, ng = rng.integers(1, 4, size=2)
        for r, g in itertools.product(range(nr), range(ng)):
            if rng.random() < 0.75:
                frame.append(f), ri.append(next_r + r), gj.append(next_g + g)
                gain.append(rng.uniform(0.1, 5.0))
        next_r, next_g = next_r + nr + 2, next_g + ng + 1  # ids need not be contiguous
    frame, ri, gj, gain = map(np.asarray, (frame, ri, gj, gain))
    chosen = _solve_frames(frame, ri, gj, gain)
    for f in np.unique(frame):
        idx = np.flatnonzero(frame == f)
        mine = [k for k in chosen if frame[k] == f]
        assert len({ri[k] for k in mine}) == len(mine) == len({gj[k] for k in mine})
        best = 0.0
        for n in range(1, len(idx) + 1):
            for sub in itertools.combinations(idx, n):
                if len({ri[k] for k in sub}) == n == len({gj[k] for k in sub}):
                    best = max(best, gain[list(sub)].sum())
        assert gain[mine].sum() == pytest.approx(best)
