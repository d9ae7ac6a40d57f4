"""Tests of bacttrack.link."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bacttrack.detect import detect_channel
from bacttrack.link import TRACK_COLUMNS, link_channel
from bacttrack.params import DetectParams, LinkParams

FPS = 100.0
MAX_SWITCHES_PER_1000 = 1.0
MAX_FRAGMENTS_PER_1000 = 5.0
REAL = Path(__file__).resolve().parents[2] / "shared" / "real_data" / "Substack_01_wrap.tif"


def _dets(n_cells=5, n_frames=30, v=(0.0, 0.0), spacing=5.0, jitter=0.02, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for c in range(n_cells):
        for f in range(n_frames):
            x = c * spacing + v[0] * f / FPS + rng.normal(0, jitter)
            y = 10 + v[1] * f / FPS + rng.normal(0, jitter)
            rows.append((f, x, y, x / 0.1, y / 0.1, 100.0, 50, c))
    df = pd.DataFrame(
        rows, columns=["frame", "x_um", "y_um", "x_px", "y_px", "intensity", "area_px", "truth"]
    )
    return df.sample(frac=1, random_state=0).reset_index(drop=True)


def test_columns_order_and_ids():
    trk = link_channel(_dets(), params=LinkParams(), fps=FPS)
    assert list(trk.columns[:8]) == TRACK_COLUMNS
    assert trk.track_id.nunique() == 5 and set(trk.track_id) == set(range(5))
    assert (trk.groupby("track_id").truth.nunique() == 1).all()
    first = trk.groupby("track_id").frame.min()
    assert first.is_monotonic_increasing


def test_empty_input():
    cols = ["frame", "x_um", "y_um", "x_px", "y_px", "intensity", "area_px", "snr"]
    trk = link_channel(pd.DataFrame(columns=cols), params=LinkParams(), fps=FPS)
    assert len(trk) == 0 and list(trk.columns[:8]) == TRACK_COLUMNS and "snr" in trk


def test_short_tracks_dropped():
    d = _dets(n_frames=4)
    assert len(link_channel(d, params=LinkParams(min_track_frames=5), fps=FPS)) == 0
    assert link_channel(d, params=LinkParams(min_track_frames=4), fps=FPS).track_id.nunique() == 5


def test_predictive_linking_with_drift():
    # cells 1.5 µm apart drifting 300 µm/s (3 µm/frame): hopeless in the lab frame
    d = _dets(n_cells=4, spacing=1.5, v=(300.0, 0.0))
    params = LinkParams(max_speed_um_s=50.0)
    trk = link_channel(d, params=params, fps=FPS, drift_um_s=(300.0, 0.0))
    assert trk.track_id.nunique() == 4
    assert (trk.groupby("track_id").truth.nunique() == 1).all()
    np.testing.assert_allclose(np.sort(trk.x_um), np.sort(d.x_um))  # positions restored
    lab = link_channel(d, params=params, fps=FPS, drift_um_s=None)
    # lab frame: 3 µm steps and 1.5 µm spacing against a 0.5 µm search radius (50 µm/s at
    # 100 fps): no detection has any partner in reach, so no track reaches min_track_frames
    assert len(lab) == 0


def test_dense_scene_uses_adaptive_search():
    # a dense lattice with a huge search range overflows trackpy's subnet limit
    d = _dets(n_cells=40, spacing=0.5, n_frames=10, jitter=0.1)
    trk = link_channel(d, params=LinkParams(max_speed_um_s=250.0), fps=FPS)
    assert len(trk) > 0


# ----------------------------------------------------------------- synthetic ground truth

synth = pytest.importorskip("bacttrack.synth")


@pytest.mark.slow
def test_synth_identity_switches():
    """<= 1 swap (a track continuing on another cell) per 1000 cell-frames, 20 cells in
    512 x 512; fragmentation (a cell's track broken and resumed under a new id) is
    printed and bounded separately, as it loses an identity without giving a wrong one.

    Scored as the validation suite scores identity (``persistent=True``: a match holds
    while it stays within 1 µm): matching afresh in every frame counts the matcher's own
    flips between overlapping cells (three cells meet here at frames 245-253) as swaps."""
    from bacttrack.evaluate import identity_switches

    rec = synth.draw_recording(n_cells=20, shape=(512, 512), n_frames=300, seed=5)
    det = detect_channel(
        rec.stack[:, 0], params=DetectParams.red(), pixel_size_um=rec.pixel_size_um
    )
    trk = link_channel(det, params=LinkParams(), fps=rec.fps, drift_um_s=None)
    s = identity_switches(trk, rec.frames, persistent=True)
    print(
        f"\nsynth identity: {s['swaps']} swaps, {s['fragments']} fragmentations in "
        f"{s['cell_frames']} cell-frames ({s['swaps_per_1000']:.2f} and "
        f"{s['fragments_per_1000']:.2f} per 1000)"
    )
    assert s["swaps_per_1000"] <= MAX_SWITCHES_PER_1000
    assert s["fragments_per_1000"] <= MAX_FRAGMENTS_PER_1000


@pytest.mark.realdata
def test_real_recording_one_track_per_channel():
    if not REAL.exists():
        pytest.skip(f"real data absent: {REAL}")
    import tifffile

    stack = tifffile.imread(REAL)  # TCYX
    for ch, params in ((0, DetectParams.red()), (1, DetectParams.green())):
        det = detect_channel(stack[:, ch], params=params, pixel_size_um=0.1083)
        trk = link_channel(det, params=LinkParams(), fps=FPS, drift_um_s=None)
        lengths = trk.groupby("track_id").size().sort_values(ascending=False)
        print(f"\nreal channel {ch}: track lengths {lengths.tolist()}")
        assert lengths.iloc[0] >= 25
        assert (lengths.iloc[1:] < 10).all()


@pytest.mark.slow
def test_linking_in_threads_is_deterministic():
    """The pipeline links the two channels in parallel threads; trackpy keeps module-level
    state, so without serialisation the tracks differed from run to run."""
    from concurrent.futures import ThreadPoolExecutor

    rec = synth.draw_recording(n_cells=8, shape=(160, 160), n_frames=120, seed=2)
    dets = [
        detect_channel(rec.stack[:, c], params=p, pixel_size_um=rec.pixel_size_um)
        for c, p in ((0, DetectParams.red()), (1, DetectParams.green()))
    ]
    serial = [link_channel(d, params=LinkParams(), fps=rec.fps) for d in dets]
    for _ in range(6):
        with ThreadPoolExecutor(2) as pool:
            futures = [pool.submit(link_channel, d, params=LinkParams(), fps=rec.fps) for d in dets]
            for f, ref in zip(futures, serial, strict=True):
                pd.testing.assert_frame_equal(f.result(), ref)


# ----------------------------------------------------------------- gap closing, crossings


def _path(start, velocity, frames, *, truth, rng, jitter=0.03, intensity=5000.0, area=400):
    """Detections of one straight swimmer (body axis along its velocity) in ``frames``."""
    frames = np.asarray(frames)
    t = frames / FPS
    x = start[0] + velocity[0] * t + rng.normal(0, jitter, len(frames))
    y = start[1] + velocity[1] * t + rng.normal(0, jitter, len(frames))
    return pd.DataFrame(
        {
            "frame": frames,
            "x_um": x,
            "y_um": y,
            "x_px": x / 0.1083,
            "y_px": y / 0.1083,
            "intensity": intensity * rng.uniform(0.9, 1.1, len(frames)),
            "area_px": area,
            "orientation_deg": np.degrees(np.arctan2(velocity[1], velocity[0])),
            "truth": truth,
        }
    )


def _pure(trk):
    """Every track carries one truth cell."""
    return bool((trk.groupby("track_id").truth.nunique() == 1).all())


@pytest.mark.parametrize("gap", [2, 3, 5])
def test_gap_up_to_five_frames_is_joined(gap):
    """A body missed for 2-5 frames (out of focus, a dropout) stays one track; the
    frame-to-frame linker alone (memory 1 frame) breaks it."""
    rng = np.random.default_rng(gap)
    frames = [f for f in range(100) if not 40 <= f < 40 + gap]
    d = pd.concat(
        [
            _path((0.0, 0.0), (25.0, 5.0), frames, truth=0, rng=rng),
            _path((0.0, 6.0), (-20.0, 10.0), range(100), truth=1, rng=rng),
        ]
    )
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    assert trk.track_id.nunique() == 2 and _pure(trk)
    plain = link_channel(d, params=LinkParams(gap_close_frames=0), fps=FPS)
    assert plain.track_id.nunique() == 3


def test_gap_longer_than_limit_is_not_joined():
    rng = np.random.default_rng(11)
    frames = [f for f in range(100) if not 40 <= f < 47]  # 7 frames missing
    d = _path((0.0, 0.0), (25.0, 0.0), frames, truth=0, rng=rng)
    # the gap closing's own limit (the long-gap step, which would join a lone cell, off)
    lap = LinkParams(long_gap_s=0.0)
    assert link_channel(d, params=lap, fps=FPS).track_id.nunique() == 2
    wide = LinkParams(gap_close_frames=8, long_gap_s=0.0)
    assert link_channel(d, params=wide, fps=FPS).track_id.nunique() == 1


def test_gap_joins_the_predicted_track_not_the_nearest_end():
    """Cell 0 vanishes for 4 frames next to cell 1's track end; it is joined to its own
    continuation (on its extrapolated path), and cell 1's end stays an end."""
    rng = np.random.default_rng(12)
    d = pd.concat(
        [
            _path(
                (0.0, 0.0),
                (30.0, 0.0),
                [f for f in range(80) if not 40 <= f < 44],
                truth=0,
                rng=rng,
            ),
            # cell 1 ends at frame 39 at 0.9 µm from where cell 0 reappears
            _path((12.9, 0.9), (0.0, 0.0), range(0, 40), truth=1, rng=rng),
        ]
    )
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    assert trk.track_id.nunique() == 2 and _pure(trk)


@pytest.mark.parametrize("angle_deg", [30.0, 60.0, 120.0])
def test_crossing_cells_keep_identity(angle_deg):
    """Two cells cross in an X: frame-to-frame nearest linking swaps them (the swap costs
    cos²(θ/2) of the straight links); the cut at the closest approach and the LAP with
    motion and orientation give each its own continuation."""
    rng = np.random.default_rng(int(angle_deg))
    a = np.radians(angle_deg / 2.0)
    speed = 25.0
    frames = np.arange(120)
    t0 = 60 / FPS  # they meet at frame 60, at the origin
    v0 = speed * np.array([np.cos(a), np.sin(a)])
    v1 = speed * np.array([np.cos(a), -np.sin(a)])
    d = pd.concat(
        [
            _path(-v0 * t0 + [0.0, 0.05], v0, frames, truth=0, rng=rng, jitter=0.02),
            _path(-v1 * t0 - [0.0, 0.05], v1, frames, truth=1, rng=rng, jitter=0.02),
        ]
    )
    plain = link_channel(d, params=LinkParams(gap_close_frames=0), fps=FPS)
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    if angle_deg < 90:  # the trap is real at acute angles
        assert not _pure(plain)
    assert trk.track_id.nunique() == 2 and _pure(trk)


def test_merged_blob_does_not_swap_identity():
    """Two cells touch for 3 frames and are detected as one blob of twice the intensity;
    afterwards each track continues with its own cell (motion decides, not luck)."""
    rng = np.random.default_rng(13)
    f = np.arange(100)
    a = _path((-12.5, 0.0), (25.0, 0.0), f, truth=0, rng=rng, intensity=5000.0)
    b = _path((12.5, 0.6), (-25.0, 0.0), f, truth=1, rng=rng, intensity=8000.0)
    touch = (f >= 49) & (f <= 51)
    blob = a[touch].copy()
    blob["x_um"] = 0.5 * (a.x_um[touch].to_numpy() + b.x_um[touch].to_numpy())
    blob["y_um"] = 0.5 * (a.y_um[touch].to_numpy() + b.y_um[touch].to_numpy())
    blob["intensity"] = 13000.0
    blob["truth"] = -1
    d = pd.concat([a[~touch], b[~touch], blob])
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    cells = trk[trk.truth >= 0]
    assert cells.groupby("track_id").truth.nunique().max() == 1
    # each cell is one track on both sides of the blob
    assert cells.groupby("truth").track_id.nunique().max() == 1


# ------------------------------------------------------- defocus gaps, merged blobs


def test_cell_lost_out_of_focus_is_joined_over_a_long_gap():
    """A cell swimming at 20 µm/s fades out of focus (0.3 x the brightness), is missed for
    12 frames and comes back dim: one track. Bright cells elsewhere set the median."""
    rng = np.random.default_rng(21)
    lost = range(40, 52)
    frames = [f for f in range(100) if f not in lost]
    d = _path((0.0, 0.0), (20.0, 0.0), frames, truth=0, rng=rng, intensity=1500.0)
    others = [_path((5.0 * k, 20.0), (0.0, 15.0), range(100), truth=k, rng=rng) for k in (1, 2, 3)]
    d = pd.concat([d, *others])
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    assert trk.track_id.nunique() == 4 and _pure(trk)
    # the step that does it: without the dim gap the cell is two tracks
    short = link_channel(d, params=LinkParams(dim_gap_frames=0), fps=FPS)
    assert short[short.truth == 0].track_id.nunique() == 2


def test_bright_cell_gap_is_not_joined_as_a_defocus_gap():
    """The long gap is for dim (defocused) ends only: a bright cell missed for 12 frames
    (it left, or another cell came in) is not joined."""
    rng = np.random.default_rng(22)
    frames = [f for f in range(100) if not 40 <= f < 52]
    d = _path((0.0, 0.0), (20.0, 0.0), frames, truth=0, rng=rng)
    trk = link_channel(d, params=LinkParams(long_gap_s=0.0), fps=FPS)
    assert trk.track_id.nunique() == 2


# ------------------------------------------------------------------------ long gaps


def _field_corners(rng, frames=range(150)):
    """Two still cells that set the field's extent (0-50 µm) far from the action."""
    return [
        _path((1.0, 1.0), (0.0, 0.0), frames, truth=90, rng=rng),
        _path((49.0, 49.0), (0.0, 0.0), frames, truth=91, rng=rng),
    ]


def test_a_lone_cell_lost_for_longer_than_gap_closing_keeps_its_track():
    """A cell swimming at 25 µm/s is missed for 40 frames (0.4 s out of focus) and comes
    back 10 µm on, the only new track within its reach: one track. Without the long-gap
    step (``long_gap_s=0``) it is two."""
    rng = np.random.default_rng(31)
    frames = [f for f in range(150) if not 50 <= f < 90]
    d = pd.concat(
        [
            _path((10.0, 20.0), (25.0, 0.0), frames, truth=0, rng=rng),
            _path((10.0, 35.0), (-20.0, 0.0), range(150), truth=1, rng=rng),
            *_field_corners(rng),
        ]
    )
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    assert trk[trk.truth == 0].track_id.nunique() == 1 and _pure(trk)
    off = link_channel(d, params=LinkParams(long_gap_s=0.0), fps=FPS)
    assert off[off.truth == 0].track_id.nunique() == 2
    # and a gap longer than long_gap_s stays open
    short = link_channel(d, params=LinkParams(long_gap_s=0.3), fps=FPS)
    assert short[short.truth == 0].track_id.nunique() == 2


def test_two_cells_lost_together_are_left_broken_not_guessed():
    """Two cells side by side 1.5 µm apart are both lost for 30 frames and come back: each
    end has two starts within reach, equally likely, so nothing is joined; no track ever
    carries both cells."""
    rng = np.random.default_rng(32)
    frames = [f for f in range(150) if not 50 <= f < 80]
    d = pd.concat(
        [
            _path((10.0, 20.0), (25.0, 0.0), frames, truth=0, rng=rng),
            _path((10.0, 21.5), (25.0, 0.0), frames, truth=1, rng=rng),
            *_field_corners(rng),
        ]
    )
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    assert _pure(trk)
    assert trk[trk.truth.isin([0, 1])].track_id.nunique() == 4


def test_a_cell_lost_at_the_border_is_not_joined_to_a_newcomer():
    """A track ending by the field's edge is a cell that may have left: a track starting
    within reach 30 frames later is not joined to it (nor is one starting by the edge)."""
    rng = np.random.default_rng(33)
    d = pd.concat(
        [
            # (positions at frame f: start + velocity x f / FPS) ends at x = 48.5 by frame 49
            _path((36.25, 20.0), (25.0, 0.0), range(0, 50), truth=0, rng=rng),
            # starts at (46, 24) at frame 80, 4.7 µm from that end, heading inwards
            _path((66.0, 24.0), (-25.0, 0.0), range(80, 150), truth=1, rng=rng),
            *_field_corners(rng),
        ]
    )
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    assert _pure(trk) and trk[trk.truth.isin([0, 1])].track_id.nunique() == 2


def _touching_pair(rng, *, blob_below_um=1.5, intensities=(4000.0, 8000.0), speed=25.0):
    """Two cells crossing at 38° meet near frame 50 and, while their centres are closer
    than ``blob_below_um``, are detected as one blob at their midpoint (summed intensity
    and area): one track carries it, the other cell's track ends and resumes after."""
    half = np.radians(19.0)
    f = np.arange(100)
    t0 = 50 / FPS
    v0 = speed * np.array([np.cos(half), np.sin(half)])
    v1 = speed * np.array([np.cos(half), -np.sin(half)])
    a = _path(-v0 * t0, v0, f, truth=0, rng=rng, intensity=intensities[0], jitter=0.02)
    b = _path(-v1 * t0, v1, f, truth=1, rng=rng, intensity=intensities[1], jitter=0.02)
    sep = np.hypot(a.x_um.to_numpy() - b.x_um.to_numpy(), a.y_um.to_numpy() - b.y_um.to_numpy())
    touch = sep < blob_below_um
    blob = a[touch].copy()
    for col in ("x_um", "y_um", "x_px", "y_px"):
        blob[col] = 0.5 * (a[col][touch].to_numpy() + b[col][touch].to_numpy())
    blob["intensity"] = a.intensity[touch].to_numpy() + b.intensity[touch].to_numpy()
    blob["area_px"] = 2 * a.area_px[touch].to_numpy()
    blob["orientation_deg"] = 0.0
    blob["truth"] = -1
    return pd.concat([a[~touch], b[~touch], blob]), int(touch.sum())


def test_cells_merged_into_one_blob_keep_their_tracks():
    """Two cells seen as one blob for ~12 frames (longer than any gap closing): each cell
    is one track on both sides of the blob, and no track changes cell."""
    rng = np.random.default_rng(23)
    d, n_blob = _touching_pair(rng)
    assert n_blob > LinkParams().gap_close_frames + 1  # the trap is real
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    cells = trk[trk.truth >= 0]
    assert cells.groupby("track_id").truth.nunique().max() == 1
    assert cells.groupby("truth").track_id.nunique().max() == 1
    plain = link_channel(d, params=LinkParams(merge_bridge_frames=0), fps=FPS)
    assert plain[plain.truth >= 0].groupby("truth").track_id.nunique().max() == 2


@pytest.mark.parametrize("seed", [24, 25, 26])
def test_merge_bridge_leaves_each_cell_on_its_own_side(seed):
    """The same crossing with the brighter cell on the other track: the cell leaving the
    blob on the carrier's track is told apart by motion and brightness, whichever track
    the frame-to-frame linker gave the blob."""
    rng = np.random.default_rng(seed)
    d, _ = _touching_pair(rng, intensities=(8000.0, 4000.0))
    trk = link_channel(d, params=LinkParams(), fps=FPS)
    cells = trk[trk.truth >= 0]
    assert cells.groupby("track_id").truth.nunique().max() == 1
    assert cells.groupby("truth").track_id.nunique().max() == 1


def _passing_pair(rng, *, apart=(50, 53), sep_y_um=1.2, speed=18.0, blob_below_um=2.2):
    """Two cells swimming past each other in opposite directions, 1.2 µm apart across,
    seen as one blob (midpoint, summed intensity, twice the area) while their centres are
    closer than ``blob_below_um``, except in the frames ``apart``, where the detector
    sees them apart for a frame in the middle of the merge (as a dim pair often is)."""
    f = np.arange(100)
    x0 = speed * 51.5 / FPS
    a = _path((-x0, 0.0), (speed, 0.0), f, truth=0, rng=rng, intensity=4000.0, jitter=0.02)
    b = _path((x0, sep_y_um), (-speed, 0.0), f, truth=1, rng=rng, intensity=4000.0, jitter=0.02)
    b["orientation_deg"] = 0.0  # a body's axis, whichever way it swims
    sep = np.hypot(a.x_um.to_numpy() - b.x_um.to_numpy(), a.y_um.to_numpy() - b.y_um.to_numpy())
    touch = (sep < blob_below_um) & ~np.isin(f, apart)
    blob = a[touch].copy()
    for col in ("x_um", "y_um", "x_px", "y_px"):
        blob[col] = 0.5 * (a[col][touch].to_numpy() + b[col][touch].to_numpy())
    blob["intensity"] = a.intensity[touch].to_numpy() + b.intensity[touch].to_numpy()
    blob["area_px"] = 2 * a.area_px[touch].to_numpy()
    blob["truth"] = -1
    others = [_path((10.0 * k, 20.0), (0.0, 15.0), f, truth=10 + k, rng=rng) for k in range(4)]
    return pd.concat([a[~touch], b[~touch], blob, *others])


def test_gap_closing_fits_no_line_through_a_blob_of_two_cells():
    """Two cells pass as one blob, seen apart for one frame in the middle of it. With
    ``merged_factor`` the blob rows (twice the area and intensity) are left out of the
    lines that gap closing and the merge bridge extrapolate, and each cell keeps one
    track in all 8 scenes. Lines through the blob's midpoint point neither cell's way:
    without it, cells change track or are broken in some of them."""
    bad_without = 0
    for seed in range(8):
        d = _passing_pair(np.random.default_rng(seed))
        trk = link_channel(d, params=LinkParams(), fps=FPS, merged_factor=1.4)
        cells = trk[trk.truth.isin([0, 1])]
        assert cells.groupby("track_id").truth.nunique().max() == 1, seed
        assert cells.groupby("truth").track_id.nunique().max() == 1, seed
        plain = link_channel(d, params=LinkParams(), fps=FPS)
        cells = plain[plain.truth.isin([0, 1])]
        bad_without += int(
            cells.groupby("track_id").truth.nunique().max() > 1
            or cells.groupby("truth").track_id.nunique().max() > 1
        )
    assert bad_without >= 3  # the trap is real


def test_unrelated_start_beside_a_track_is_not_bridged():
    """A cell's track ends beside a passing track and 20 frames later a cell 4 x brighter,
    swimming the other way, starts beside it: not the same cell, not joined."""
    rng = np.random.default_rng(27)
    m = _path((0.0, 0.0), (20.0, 0.0), range(100), truth=0, rng=rng)
    a = _path((-0.4, 1.2), (20.0, 0.0), range(0, 40), truth=1, rng=rng)
    b = _path((24.4, -1.2), (-20.0, 0.0), range(60, 100), truth=2, rng=rng, intensity=20000.0)
    trk = link_channel(pd.concat([m, a, b]), params=LinkParams(), fps=FPS)
    assert _pure(trk) and trk.track_id.nunique() == 3


def _reversal_in_blob(rng, fps=50.0):
    """The linked tracks of two cells that meet in a blob at frame 50 while one reverses.

    Cell 0 swims on at (20, 17) µm/s; cell 1 swims at (-25, 25) µm/s and, as they meet,
    reverses to (27, -24). The frame-to-frame linker carried the blob on cell 0's track
    and then continued it on cell 1's reversed exit, the nearer one; cell 1's own track
    ended at the blob, and cell 0's exit starts a new one. Columns as bridge_merges
    takes them, with ``truth``."""
    f = np.arange(100)
    t = (f - 50) / fps
    v0, v1, v1r = np.array([20.0, 17.0]), np.array([-25.0, 25.0]), np.array([27.0, -24.0])
    c0 = t[:, None] * v0 + rng.normal(0, 0.02, (100, 2))
    c1 = np.where(t[:, None] < 0, t[:, None] * v1, t[:, None] * v1r) + (0.0, 0.3)
    c1 = c1 + rng.normal(0, 0.02, (100, 2))
    blob = np.hypot(*(c0 - c1).T) < 1.5
    assert 2 <= blob.sum() <= 6
    first, last = np.flatnonzero(blob)[[0, -1]]
    rows = []
    for i in f:
        if blob[i]:  # one detection at the midpoint, on the carrier (cell 0's track)
            rows.append((1, i, *(0.5 * (c0[i] + c1[i])), 2000.0, 800, -1))
            continue
        after = i > last
        rows.append((3 if after else 1, i, *c0[i], 1000.0, 400, 0))  # cell 0
        rows.append((1 if after else 2, i, *c1[i], 1000.0, 400, 1))  # cell 1
    cols = ["particle", "frame", "_x", "_y", "intensity", "area_px", "truth"]
    return pd.DataFrame(rows, columns=cols), first


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_merge_bridge_allows_a_cell_to_reverse_inside_the_blob(seed, monkeypatch):
    """A P. putida run lasts 0.25-0.62 s, so a cell may well reverse while it touches
    another (at 50 frames/s here). Read with straight-on motion only, cell 1's reversed
    exit looks like cell 0's and the bridge gives each cell the other's exit or none. With
    the chance of one reversal inside the merge, each cell keeps its own track."""
    import bacttrack.gaps as gaps

    kw = dict(max_frames=LinkParams().merge_bridge_frames, radius_um=2.0, fps=50.0)
    linked, _ = _reversal_in_blob(np.random.default_rng(seed))
    out = gaps.bridge_merges(linked, **kw)
    cells = out[out.truth >= 0]
    assert cells.groupby("particle").truth.nunique().max() == 1
    assert cells.groupby("truth").particle.nunique().max() == 1
    monkeypatch.setattr(gaps, "MERGE_RUN_TIME_S", 1e9)  # no reversals: the old reading
    old = gaps.bridge_merges(linked, **kw)
    cells = old[old.truth >= 0]
    assert (
        cells.groupby("particle").truth.nunique().max() > 1
        or cells.groupby("truth").particle.nunique().max() > 1
    )


def _crossing_at_50fps(rng):
    """Two cells crossing at about 85 degrees at 50 frames/s (0.5-0.7 µm per frame), one
    blob for frames 39-41 whose centre lies 0.5-0.9 µm from either cell, cell 1 reversing
    as they part. Modelled on a crossing in a scene of the independent generator
    (experiments/independent, fps50 seed 1, cells 7 and 9)."""
    fps = 50.0
    f = np.arange(20, 62)
    t = (f - 35) / fps
    ax, ay = 21.64 + 20.3 * t, 25.19 + 17.5 * t
    bx, by = 25.74 - 25.7 * t, 23.21 + 24.4 * t
    tr = (41.5 - 35) / fps  # half a frame before frame 42 cell 1 turns back
    back = f >= 42
    bx[back] = 25.74 - 25.7 * tr + 26.9 * (t[back] - tr)
    by[back] = 23.21 + 24.4 * tr - 23.3 * (t[back] - tr)
    touch = (f >= 39) & (f <= 41)
    parts = []
    for truth, x, y, inten, deg in ((0, ax, ay, 4000.0, 40.0), (1, bx, by, 5200.0, -43.0)):
        parts.append(
            pd.DataFrame(
                {
                    "frame": f[~touch],
                    "x_um": x[~touch] + rng.normal(0, 0.03, (~touch).sum()),
                    "y_um": y[~touch] + rng.normal(0, 0.03, (~touch).sum()),
                    "intensity": inten * rng.uniform(0.9, 1.1, (~touch).sum()),
                    "area_px": 400,
                    "orientation_deg": deg,
                    "truth": truth,
                }
            )
        )
    parts.append(
        pd.DataFrame(
            {
                "frame": f[touch],
                "x_um": [23.51, 23.36, 23.25],
                "y_um": [25.68, 26.16, 26.60],
                "intensity": 1.8 * 4600.0,
                "area_px": 680,
                "orientation_deg": [-69.0, 70.0, 37.0],
                "truth": -1,
            }
        )
    )
    for k in range(5):  # cells elsewhere, with no common motion between them
        parts.append(_path((8.0 * k, 5.0), (0.0, 7.5 * (k - 2)), f, truth=10 + k, rng=rng))
    d = pd.concat(parts, ignore_index=True)
    # detections beside the blob as in the scene: the ended track lies 1.3 µm from it
    for truth, frame, x, y in ((0, 38, 22.83, 26.13), (1, 38, 24.30, 24.62), (0, 42, 24.49, 27.60)):
        d.loc[(d.truth == truth) & (d.frame == frame), ["x_um", "y_um"]] = (x, y)
    d["x_px"], d["y_px"] = d["x_um"] / 0.1083, d["y_um"] / 0.1083
    return d, fps


def _frame_to_frame_as_in_the_scene(df, search_range, memory):
    """The frame-to-frame links the scene got: the first cell's track runs into the blob
    (its centre 0.8 µm from that cell, 1.3 µm from the other) and on into the cell that
    reversed; the other cell's track ends before the blob; the first cell leaves it on a
    new track."""
    f, truth = df["frame"].to_numpy(), df["truth"].to_numpy()
    part = np.where(truth >= 10, truth, 0)
    part[(truth == 1) & (f <= 38)] = 1
    part[(truth == 0) & (f >= 42)] = 2
    return df.assign(particle=part)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_crossing_at_50_fps_is_cut_where_a_track_ends_beside_the_blob(seed, monkeypatch):
    """At 50 frames/s a cell swims twice as far between frames as at 100, so the track
    that ends where two crossing cells become one blob lies 1.2-1.3 µm from the blob in
    the next frame. The cut radius grows by that step (``merge_cut_um``): the carrier is
    cut there and gap closing gives the first cell its own exit; the cell that reversed
    keeps the blob's track (its first stretch is left a fragment: one identity error).
    With the 100 frames/s radius the carrier runs on into the cell that reversed, and gap
    closing joins the ended track to the first cell's exit: two swaps."""
    import bacttrack.link as link

    assert link.merge_cut_um(1.2, 50.0) == pytest.approx(1.5)
    assert link.merge_cut_um(1.2, 100.0) == link.merge_cut_um(1.2, 200.0) == 1.2
    d, fps = _crossing_at_50fps(np.random.default_rng(seed))
    monkeypatch.setattr(link, "_link", _frame_to_frame_as_in_the_scene)
    params = LinkParams()
    trk = link_channel(d, params=params, fps=fps, drift_um_s=None, merged_factor=1.4)
    cells = trk[trk.truth >= 0]
    assert cells.groupby("track_id").truth.nunique().max() == 1
    assert cells[cells.truth == 0].track_id.nunique() == 1
    monkeypatch.setattr(link, "SWIM_SPEED_UM_S", 0.0)  # the 100 frames/s radius
    old = link_channel(d, params=params, fps=fps, drift_um_s=None, merged_factor=1.4)
    cells = old[old.truth >= 0]
    assert cells.groupby("track_id").truth.nunique().max() > 1
