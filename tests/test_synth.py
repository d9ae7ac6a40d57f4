"""Tests of the synthetic-recording generator (bacttrack.synth)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

from bacttrack import synth

DESIGN_FRAME_COLUMNS = [
    "cell_id",
    "frame",
    "x_um",
    "y_um",
    "flag_x_um",
    "flag_y_um",
    "mode",
    "run_id",
    "visible",
    "in_focus",
    "isolated",
    "vx_um_s",
    "vy_um_s",
    "orientation_deg",
]
DESIGN_RUN_COLUMNS = ["run_id", "cell_id", "mode", "start_frame", "end_frame"]
ALLOWED = {("push", "pull"), ("pull", "wrapped"), ("pull", "push"), ("wrapped", "push")}


@pytest.fixture(scope="module")
def long_truth() -> synth.SynthRecording:
    """30 s of 100 cells, truth only, in a box so large that re-entry is rare."""
    return synth.draw_recording(
        n_cells=100, shape=(256, 256), n_frames=3000, seed=11, render=False, margin_um=500.0
    )


@pytest.fixture(scope="module")
def clean_push() -> synth.SynthRecording:
    """Noise-free, uniform push cells: for peak and centroid checks."""
    return synth.draw_recording(
        n_cells=8,
        shape=(256, 256),
        n_frames=6,
        seed=4,
        noise=False,
        mode_mix={"push": 1.0},
        switching=False,
        focus_dimming=False,
        brightness_spread=0.0,
        illumination_gradient=0.0,
        hot_pixels=0,
    )


def _small(**kw):
    base = dict(n_cells=4, shape=(96, 96), n_frames=8, seed=7)
    return synth.draw_recording(**{**base, **kw})


def test_columns_and_shapes():
    rec = _small()
    assert rec.stack.shape == (8, 2, 96, 96) and rec.stack.dtype == np.uint16
    assert set(DESIGN_FRAME_COLUMNS) <= set(rec.frames.columns)
    assert set(DESIGN_RUN_COLUMNS + ["speed_um_s"]) <= set(rec.runs.columns)
    assert "z_um" in rec.frames.columns
    assert rec.pixel_size_um == pytest.approx(0.1083, abs=1e-4) and rec.fps == 100.0
    assert rec.frames.groupby("cell_id").size().min() >= 1
    assert set(rec.frames["run_id"]) == set(rec.runs["run_id"])
    json.dumps(rec.params)  # serialisable


def test_determinism_and_seed_forms():
    a, b = _small(), _small()
    assert np.array_equal(a.stack, b.stack)
    pd.testing.assert_frame_equal(a.frames, b.frames)
    assert not np.array_equal(a.stack, _small(seed=8).stack)
    g = synth.draw_recording(n_cells=3, shape=(64, 64), n_frames=3, seed=np.random.default_rng(1))
    again = synth.draw_recording(n_cells=3, shape=(64, 64), n_frames=3, seed=g.params["seed"])
    assert np.array_equal(g.stack, again.stack)


def test_chunked_render_matches_full():
    rec = _small(render=False)
    assert rec.stack is None
    full = synth.render_frames(rec)
    parts = np.concatenate([blk for _, blk in synth.iter_frames(rec, chunk_frames=3)])
    assert np.array_equal(full, parts)
    assert np.array_equal(full, _small().stack)


def test_pointing_vector_and_modes(long_truth):
    f = long_truth.frames
    assert set(f["mode"]) == {"push", "pull", "wrapped"}
    p_dot_v = f["px_um"] * f["vx_um_s"] + f["py_um"] * f["vy_um_s"]
    push, pull, wrap = (f["mode"] == m for m in ("push", "pull", "wrapped"))
    assert (f.loc[push | pull, "p_len_um"] > 2.0).all()
    assert (f.loc[wrap, "p_len_um"] < 1.1).all()
    assert f.loc[wrap, "p_len_um"].between(0.3, 0.6).all()
    assert (p_dot_v[push] > 0).all() and (p_dot_v[pull] < 0).all()
    assert np.allclose(np.hypot(f["vx_um_s"], f["vy_um_s"]), f["speed_um_s"])


def test_transitions_and_direction(long_truth):
    f = long_truth.frames.sort_values(["cell_id", "frame"])
    runs = long_truth.runs.sort_values(["cell_id", "start_frame"])
    nxt = runs.groupby("cell_id")["mode"].shift(-1)
    pairs = set(zip(runs["mode"][nxt.notna()], nxt[nxt.notna()], strict=True))
    assert pairs <= ALLOWED and len(pairs) == 4
    # across a boundary: push<->pull reverses the velocity, pull->wrapped keeps it
    prev = f.groupby("cell_id").shift(1)
    change = prev["mode"].notna() & (prev["mode"] != f["mode"])
    cosv = (f["vx_um_s"] * prev["vx_um_s"] + f["vy_um_s"] * prev["vy_um_s"]) / (
        f["speed_um_s"] * prev["speed_um_s"]
    )
    kind = prev["mode"] + ">" + f["mode"]
    assert (cosv[change & kind.isin(["push>pull", "pull>push", "wrapped>push"])] < -0.9).all()
    assert (cosv[change & (kind == "pull>wrapped")] > 0.9).all()
    # body axis is continuous (no flip at reversals)
    dax = np.radians(f["orientation_deg"] - prev["orientation_deg"])
    assert (np.cos(dax[prev["mode"].notna()]) > 0.9).all()


def test_run_times_and_speeds(long_truth):
    runs = long_truth.runs
    done = runs[~runs["censored"]]
    # exponential means; tolerance 10 % (about 5 standard errors with ~2000 runs per mode)
    for mode, mean_s in synth.RUN_TIME_S.items():
        got = done.loc[done["mode"] == mode, "duration_s"]
        assert len(got) > 500
        assert got.mean() == pytest.approx(mean_s, rel=0.10), mode
        speed = runs.loc[runs["mode"] == mode, "speed_um_s"]
        assert speed.mean() == pytest.approx(synth.SPEED_UM_S[mode], rel=0.05), mode
        assert speed.std() / speed.mean() == pytest.approx(0.15, abs=0.04)
    # positions advance by v / fps (no drift, swimmers have no Brownian motion by default)
    f = long_truth.frames
    g = f.groupby("cell_id")
    dx = g["x_um"].shift(-1) - f["x_um"]
    ok = dx.notna()
    assert np.allclose(dx[ok], f.loc[ok, "vx_um_s"] / long_truth.fps, atol=1e-9)


def test_background_and_noise():
    rec = synth.draw_recording(n_cells=5, shape=(256, 256), n_frames=6, seed=2, hot_pixels=3)
    clean = synth.render_frames(rec, noise=False).astype(float)
    noisy = rec.stack.astype(float)
    ps = rec.pixel_size_um
    yy, xx = np.mgrid[0:256, 0:256] * ps
    for c, (bg, sig) in enumerate([(117.0, 10.0), (200.0, 22.0)]):
        for t in range(rec.n_frames):
            f = rec.frames[rec.frames["frame"] == t]
            free = np.ones((256, 256), bool)
            for _, row in f.iterrows():
                for x, y in ((row.x_um, row.y_um), (row.flag_x_um, row.flag_y_um)):
                    free &= np.hypot(xx - x, yy - y) > 4.0
            img = noisy[t, c][free]
            assert np.median(img) == pytest.approx(bg, rel=0.03)
            resid = (noisy[t, c] - clean[t, c])[free]
            mad = 1.4826 * np.median(np.abs(resid - np.median(resid)))
            assert mad == pytest.approx(sig, rel=0.05)
        # hot pixels: fixed and very bright in every frame
        hot = clean[:, c] > bg + 800
        assert hot.any(axis=(1, 2)).all() and (hot == hot[0]).all()


def _window_peak(img, x_um, y_um, ps, radius_um):
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]] * ps
    m = np.hypot(xx - x_um, yy - y_um) < radius_um
    return img[m].max(), m


def test_peaks_and_centroid(clean_push):
    rec = clean_push
    ps = rec.pixel_size_um
    f = rec.frames
    yy, xx = np.mgrid[0:256, 0:256] * ps
    sel = f[f["visible"] & f["isolated"] & (f["x_um"].between(4, 23)) & (f["y_um"].between(4, 23))]
    assert len(sel) >= 5
    for _, row in sel.iterrows():
        same = f[(f["frame"] == row.frame) & (f["cell_id"] != row.cell_id)]
        if (np.hypot(same["x_um"] - row.x_um, same["y_um"] - row.y_um) < 9.0).any():
            continue  # another cell's bundle could reach into the windows
        red = rec.stack[row.frame, 0].astype(float) - 117.0
        peak, m = _window_peak(red, row.x_um, row.y_um, ps, 2.0)
        assert peak == pytest.approx(50.0, abs=3.0)
        w = red * m
        assert (w * xx).sum() / w.sum() == pytest.approx(row.x_um, abs=0.05)
        assert (w * yy).sum() / w.sum() == pytest.approx(row.y_um, abs=0.05)
        green = rec.stack[row.frame, 1].astype(float) - 200.0
        gpeak, gm = _window_peak(green, row.flag_x_um, row.flag_y_um, ps, 3.0)
        assert gpeak == pytest.approx(100.0, abs=8.0)
        gw = green * gm
        assert (gw * xx).sum() / gw.sum() == pytest.approx(row.flag_x_um, abs=0.05)
        assert (gw * yy).sum() / gw.sum() == pytest.approx(row.flag_y_um, abs=0.05)


def test_out_of_focus_dimming():
    rec = synth.draw_recording(
        n_cells=30,
        shape=(300, 300),
        n_frames=4,
        seed=9,
        noise=False,
        mode_mix={"push": 1.0},
        switching=False,
        brightness_spread=0.0,
        illumination_gradient=0.0,
        hot_pixels=0,
        z_sigma_um=0.6,
    )
    ps = rec.pixel_size_um
    f = rec.frames
    f = f[f["visible"] & f["isolated"] & (f["frame"] == 0)]
    peaks = np.array(
        [
            _window_peak(rec.stack[0, 0].astype(float) - 117, r.x_um, r.y_um, ps, 2.0)[0]
            for _, r in f.iterrows()
        ]
    )
    inf = f["in_focus"].to_numpy()
    far = (f["z_um"].abs() > 0.8).to_numpy()
    assert inf.any() and far.any()
    assert np.all(np.abs(peaks[inf] - 50) <= 3)
    assert peaks[far].max() < 30


def test_passive_drift():
    drift = (12.0, -5.0)
    rec = synth.draw_recording(
        n_cells=40,
        shape=(256, 256),
        n_frames=200,
        seed=3,
        passive=True,
        drift_um_s=drift,
        render=False,
    )
    f = rec.frames
    assert (f["mode"] == "passive").all() and (f["vx_um_s"] == 0).all()
    g = f.groupby("cell_id")
    span = (g["frame"].max() - g["frame"].min()) / rec.fps
    keep = span > 0.5
    vx = ((g["x_um"].last() - g["x_um"].first()) / span)[keep]
    vy = ((g["y_um"].last() - g["y_um"].first()) / span)[keep]
    w = span[keep]
    assert np.average(vx, weights=w) == pytest.approx(drift[0], abs=0.4)
    assert np.average(vy, weights=w) == pytest.approx(drift[1], abs=0.4)
    assert rec.params["flow_angle_deg"] == pytest.approx(np.degrees(np.arctan2(-5, 12)))


@pytest.mark.parametrize(
    ("alignment", "drift"), [(0.7, (0.0, 0.0)), (0.7, (8.0, 0.0)), (0.0, (0.0, 0.0))]
)
def test_alignment(alignment, drift):
    rec = synth.draw_recording(
        n_cells=1000,
        shape=(256, 256),
        n_frames=120,
        seed=5,
        alignment=alignment,
        drift_um_s=drift,
        render=False,
    )
    f = rec.frames
    flow = np.arctan2(drift[1], drift[0]) if any(drift) else np.pi / 2
    theta = np.arctan2(f["vy_um_s"], f["vx_um_s"]) - flow
    c2 = np.cos(2 * theta)
    assert c2.mean() == pytest.approx(alignment, abs=0.1)
    early, late = c2[f["frame"] < 60].mean(), c2[f["frame"] >= 60].mean()
    assert abs(early - late) < 0.1  # stationary
    assert rec.params["alignment"] == alignment


def test_write_and_read_tiff(tmp_path):
    rec = _small(n_frames=5)
    paths = synth.write_recording(rec, tmp_path / "scene", chunk_frames=2)
    with tifffile.TiffFile(paths["tif"]) as tif:
        assert tif.is_imagej
        series = tif.series[0]
        assert series.axes == "TCYX" and series.shape == (5, 2, 96, 96)
        data = series.asarray()
        meta = tif.imagej_metadata
        xres = tif.pages[0].tags["XResolution"].value
    assert np.array_equal(data, rec.stack)
    assert meta["finterval"] == pytest.approx(0.01)
    assert meta["unit"] == "micron"
    assert xres[0] / xres[1] == pytest.approx(1 / rec.pixel_size_um, rel=1e-5)
    frames, runs, info = synth.read_truth(tmp_path / "scene")
    assert len(frames) == len(rec.frames) and len(runs) == len(rec.runs)
    assert info["params"]["seed"] == 7
    assert not list(tmp_path.glob(".*part"))
    # the same scene from its parameters, streamed truth-only: identical pixels
    again = synth.write_recording(info["params"], tmp_path / "again", chunk_frames=3)
    assert np.array_equal(tifffile.imread(again["tif"]), rec.stack)


def test_single_channel_and_side_by_side(tmp_path):
    one = _small(single_channel=True, n_frames=3)
    assert one.stack.shape == (3, 96, 96)
    p = synth.write_recording(one, tmp_path / "one")
    with tifffile.TiffFile(p["tif"]) as tif:
        assert tif.series[0].axes == "TYX" and tif.series[0].shape == (3, 96, 96)

    rec = _small(n_frames=3, noise=False, hot_pixels=0, illumination_gradient=0.0)
    shift = (0.4, -0.6)
    p = synth.write_recording(rec, tmp_path / "sbs", layout="side-by-side", split_shift_px=shift)
    sbs = tifffile.imread(p["tif"])
    assert sbs.shape == (3, 96, 192)
    info = json.loads(p["json"].read_text())
    assert info["split_shift_px"] == list(shift) and info["layout"] == "side-by-side"
    assert np.array_equal(sbs[:, :, :96], rec.stack[:, 0])
    # the green half's content is the green channel displaced by (dy, dx)
    unshifted = synth.render_frames(rec, layout="side-by-side", split_shift_px=(0.0, 0.0))
    assert np.array_equal(unshifted[:, :, 96:], rec.stack[:, 1])
    yy, xx = np.mgrid[0:96, 0:96]
    for t in range(3):
        a = sbs[t, :, 96:].astype(float) - 200
        b = rec.stack[t, 1].astype(float) - 200
        f = rec.frames[(rec.frames.frame == t)]
        inner = (f["flag_x_um"].between(4, 6.3) & f["flag_y_um"].between(4, 6.3)).all()
        if inner:  # nothing clipped at the image edges
            assert (a * yy).sum() / a.sum() - (b * yy).sum() / b.sum() == pytest.approx(
                shift[0], abs=0.05
            )
            assert (a * xx).sum() / a.sum() - (b * xx).sum() / b.sum() == pytest.approx(
                shift[1], abs=0.05
            )


def test_shift_of_one_bundle():
    """Side-by-side shift measured on one centred bundle (nothing clipped)."""
    rec = synth.draw_recording(
        n_cells=1,
        shape=(128, 128),
        n_frames=1,
        seed=0,
        noise=False,
        hot_pixels=0,
        illumination_gradient=0.0,
        render=False,
        mode_mix={"push": 1.0},
        switching=False,
        margin_um=1.0,
    )
    sc = rec._scene
    sc.x_um[:] = sc.y_um[:] = 64 * rec.pixel_size_um  # move the cell to the centre
    shift = (0.4, -0.6)
    img = synth.render_frames(rec, layout="side-by-side", split_shift_px=shift)[0]
    ref = synth.render_frames(rec, layout="side-by-side", split_shift_px=(0, 0))[0]
    yy, xx = np.mgrid[0:128, 0:128]
    a, b = img[:, 128:].astype(float) - 200, ref[:, 128:].astype(float) - 200
    assert (a * yy).sum() / a.sum() - (b * yy).sum() / b.sum() == pytest.approx(0.4, abs=0.03)
    assert (a * xx).sum() / a.sum() - (b * xx).sum() / b.sum() == pytest.approx(-0.6, abs=0.03)


def test_density_and_visibility():
    rec = synth.draw_recording(density=6.5, shape=(256, 256), n_frames=50, seed=1, render=False)
    box = rec.params["box_um"]
    assert rec.params["n_slots"] == round(6.5 * box[2] * box[3] / 1000)
    f = rec.frames
    ps = rec.pixel_size_um
    lim = 255 * ps - 1.0
    vis = f["x_um"].between(1.0, lim) & f["y_um"].between(1.0, lim)
    assert (vis == f["visible"]).all()
    assert (~f["visible"]).any() and f["visible"].any()
    # a cell never jumps: re-entry gives a new cell_id
    step = f.groupby("cell_id")[["x_um", "y_um"]].diff().abs().max()
    assert step.max() < 1.0


def test_bad_parameters():
    with pytest.raises(ValueError, match="alignment"):
        synth.draw_recording(alignment=1.0, render=False, n_frames=2)
    with pytest.raises(ValueError, match="mode_mix"):
        synth.draw_recording(mode_mix={"tumble": 1.0}, render=False, n_frames=2)


def test_passive_without_bundle_single_channel_and_empty():
    rec = synth.draw_recording(
        n_cells=3,
        shape=(64, 64),
        n_frames=3,
        seed=1,
        passive=True,
        passive_bundle=False,
        noise=False,
        hot_pixels=0,
        illumination_gradient=0.0,
    )
    assert rec.frames["flag_x_um"].isna().all()
    assert (rec.stack[:, 1] == 200).all() and rec.stack[:, 0].max() > 150
    one = synth.draw_recording(n_cells=3, shape=(64, 64), n_frames=2, seed=1, single_channel=True)
    assert one.frames["flag_x_um"].isna().all()
    empty = synth.draw_recording(n_cells=0, shape=(64, 64), n_frames=2, seed=1)
    assert empty.frames.empty and empty.runs.empty and empty.stack.shape == (2, 2, 64, 64)
    assert list(empty.frames.columns) == synth.FRAME_COLUMNS


# ------------------------------------------------------------------ the package and SceneSpec

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"


@pytest.mark.skipif(not (SAMPLE / "swimmers.tif").exists(), reason="no sample data")
def test_sample_data_regenerates_byte_identical(tmp_path):
    """sample_data/swimmers.* were written by the single-module synth before the split."""
    from click.testing import CliRunner

    from bacttrack.cli import main

    prefix = tmp_path / "s1"
    args = ["synth", "--out", str(prefix), "--cells", "8", "--frames", "150"]
    args += ["--size", "128x128", "--drift", "0,20", "--seed", "1", "--compress", "-q"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    for suffix in (".tif", "_truth_frames.csv", "_truth_runs.csv", "_truth.json"):
        got = prefix.with_name("s1" + suffix).read_bytes()
        assert got == (SAMPLE / ("swimmers" + suffix)).read_bytes(), suffix


def test_scene_spec_and_keywords_draw_the_same():
    kw = dict(n_cells=5, shape=(64, 80), n_frames=6, drift_um_s=(3.0, -2.0), hot_pixels=2)
    a = synth.draw_recording(**kw, seed=5)
    b = synth.draw_recording(scene=synth.SceneSpec(**kw), seed=5)
    assert np.array_equal(a.stack, b.stack)
    pd.testing.assert_frame_equal(a.frames, b.frames)
    assert a.params == b.params
    # keywords on top of a scene replace its fields
    c = synth.draw_recording(scene=synth.SceneSpec(**{**kw, "n_cells": 1}), n_cells=5, seed=5)
    assert np.array_equal(a.stack, c.stack)
    assert a.spec == synth.SceneSpec(**kw)
    # the legacy keys only: opt-in variations enter params when set
    assert "bleach_fraction" not in a.params
    d = synth.draw_recording(**kw, bleach_fraction=0.2, seed=5, render=False)
    assert d.params["bleach_fraction"] == 0.2 and d.spec.bleach_fraction == 0.2


def test_unknown_scene_key_is_named():
    from bacttrack.errors import ParameterError

    with pytest.raises(ParameterError, match="'n_cell'"):
        synth.draw_recording(n_cell=3)
    with pytest.raises(ParameterError, match="bundle_length_um"):
        synth.SceneSpec(bundle_length_um=(4.0, 3.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        synth.SceneSpec().n_cells = 3  # type: ignore[misc]


def _clean(**kw):
    base = dict(
        shape=(256, 256),
        n_frames=4,
        noise=False,
        hot_pixels=0,
        illumination_gradient=0.0,
        brightness_spread=0.0,
        focus_dimming=False,
        switching=False,
    )
    return synth.draw_recording(**{**base, **kw})


def test_bundle_length_range_attached_at_the_pole():
    lo, hi = 2.5, 5.0
    rec = synth.draw_recording(
        n_cells=60, shape=(128, 128), n_frames=3, seed=2, render=False, bundle_length_um=(lo, hi)
    )
    length = np.array(rec.params["slot_bundle_length_um"])
    assert length.min() >= lo and length.max() <= hi and np.ptp(length) > 0.6 * (hi - lo)
    # centre at body half-length + bundle half-length: 2.35-3.6 µm; the paper's 3.5 µm -> 2.85
    offset = np.array(rec.params["slot_bundle_offset_um"])
    assert np.allclose(offset, synth.BODY_LENGTH_UM / 2 + length / 2, atol=2e-4)  # 4 decimals
    f = rec.frames[rec.frames["mode"].isin(["push", "pull"])]
    # |P| = axial offset plus a lateral wobble below the helix radius
    assert f["p_len_um"].min() > 1.1 + lo / 2 - 0.01
    assert f["p_len_um"].max() < np.hypot(1.1 + hi / 2, synth.BUNDLE_RADIUS_UM)
    # the rendered bundle's centroid is the truth's (one long bundle alone, no background)
    one = _clean(
        n_cells=1,
        shape=(400, 400),
        seed=5,
        mode_mix={"pull": 1.0},
        background=(100.0, 100.0),  # rounding to counts stays unbiased around 100
        bundle_length_um=(4.8, 5.0),
    )
    g = one.stack[:, 1].astype(float) - 100.0
    assert np.ptp(g.sum((1, 2))) < 0.01 * g.sum((1, 2)).max()  # all of it inside the field
    yy, xx = np.mgrid[: g.shape[1], : g.shape[2]] * one.pixel_size_um
    t = one.frames.sort_values("frame")
    assert np.allclose((g * xx).sum((1, 2)) / g.sum((1, 2)), t["flag_x_um"], atol=0.02)
    assert np.allclose((g * yy).sum((1, 2)) / g.sum((1, 2)), t["flag_y_um"], atol=0.02)
    assert t["p_len_um"].iloc[0] > 3.4  # 1.1 + 4.8 / 2


def test_peak_snr_range_per_cell():
    lo, hi = 1.5, 2.0
    rec = _clean(n_cells=6, seed=3, peak_snr=(lo, hi), n_frames=1, mode_mix={"wrapped": 1.0})
    snr = np.array(rec.params["slot_peak_snr"])
    assert snr.shape == (2, 6) and snr.min() >= lo and snr.max() <= hi
    red = rec.stack[0, 0].astype(float) - 117.0
    f = rec.frames[rec.frames["visible"] & rec.frames["isolated"]]
    assert len(f)
    for _, row in f.iterrows():
        r, c = int(round(row["y_px"])), int(round(row["x_px"]))
        peak = red[max(r - 8, 0) : r + 9, max(c - 8, 0) : c + 9].max() / 10.0  # noise sigma 10
        assert lo * 0.9 - 0.1 <= peak <= hi * 1.1 + 0.1  # rounding to counts: ±0.05 sigma


def test_bleaching_dims_to_the_fraction():
    kw = dict(n_cells=5, seed=4, n_frames=11, passive=True, passive_diffusion_um2_s=0.0)
    rec = _clean(**kw, bleach_fraction=0.3, background=(0.0, 0.0))
    total = rec.stack.astype(float).sum(axis=(2, 3))  # (T, C)
    assert np.allclose(total[-1] / total[0], 0.7, atol=0.01)
    assert np.allclose(total[5] / total[0], 0.7**0.5, atol=0.01)
    # bleaching changes pixels only: the truth is the unbleached scene's
    plain = _clean(**kw, background=(0.0, 0.0))
    pd.testing.assert_frame_equal(rec.frames, plain.frames)


def test_defocus_offsets_and_stream_independence():
    kw = dict(n_cells=20, shape=(128, 128), n_frames=5, seed=8, render=False)
    rec = synth.draw_recording(**kw, z_offset_um=(-0.6, 0.6), z_sigma_um=0.0)
    plain = synth.draw_recording(**kw, z_sigma_um=0.0)
    off = np.array(rec.params["slot_z_offset_um"])
    assert off.min() >= -0.6 and off.max() <= 0.6 and np.ptp(off) > 0.6
    f = rec.frames
    # z is one of the offsets in every frame (params keep 4 decimals)
    assert (np.abs(f["z_um"].to_numpy()[:, None] - off[None, :]).min(axis=1) < 1e-4).all()
    assert (f["in_focus"] == (f["z_um"].abs() < 0.35)).all()
    # the offsets come from their own stream: positions and modes are unchanged
    for col in ("x_um", "y_um", "mode", "run_id"):
        assert (f[col] == plain.frames[col]).all(), col


def test_crossing_and_touching_pairs():
    kw = dict(n_cells=30, shape=(256, 256), n_frames=60, seed=9, render=False)
    rec = synth.draw_recording(**kw, crossing_pairs=3, touching_pairs=2, touching_gap_um=1.0)
    f = rec.frames[rec.frames["visible"]]
    assert len(rec.params["crossing_slots"]) == 3
    for _, _, tc in rec.params["crossing_slots"]:
        xy = f.loc[f["frame"] == tc, ["x_um", "y_um"]].to_numpy()
        d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        assert (d[np.triu_indices(len(xy), 1)] <= 0.3 + 1e-9).any(), tc
    # touching pairs: two cells exactly 1 µm apart in every frame, in the same mode
    all_f = rec.frames
    pivot = all_f.pivot_table(index="frame", columns="cell_id", values=["x_um", "y_um"])
    first = all_f[all_f["frame"] == 0].set_index("cell_id")
    xy = first[["x_um", "y_um"]].to_numpy()
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    i, j = np.nonzero(np.triu(np.isclose(d, 1.0, atol=1e-9), 1))
    assert len(i) >= 2
    for a, b in zip(first.index[i], first.index[j], strict=True):
        dist = np.hypot(pivot["x_um"][a] - pivot["x_um"][b], pivot["y_um"][a] - pivot["y_um"][b])
        assert np.allclose(dist.dropna(), 1.0, atol=1e-9)
        ma = all_f[all_f["cell_id"] == a].set_index("frame")["mode"]
        mb = all_f[all_f["cell_id"] == b].set_index("frame")["mode"]
        assert (ma == mb.reindex(ma.index)).all()


def test_turning_cells_turn_at_their_rate():
    rec = synth.draw_recording(
        n_cells=12,
        shape=(128, 128),
        n_frames=30,
        seed=10,
        render=False,
        rotational_diffusion_rad2_s=0.0,
        turning_fraction=1.0,
        turn_rate_deg_s=(60.0, 180.0),
    )
    f = rec.frames.sort_values(["cell_id", "frame"])
    step = f.groupby("cell_id")["orientation_deg"].diff().dropna()
    step = (step + 180.0) % 360.0 - 180.0  # deg per frame
    rate = step * rec.fps
    assert rate.abs().between(60.0 - 1e-6, 180.0 + 1e-6).all()
    # a steady turn: one rate per cell
    assert (rate.groupby(f.loc[rate.index, "cell_id"]).std().dropna() < 1e-6).all()
    assert (rate > 0).any() and (rate < 0).any()


def test_variation_scene_rebuilds_from_its_params(tmp_path):
    kw = dict(n_cells=6, shape=(64, 64), n_frames=4, seed=12, bundle_length_um=(2.5, 5.0))
    rec = synth.draw_recording(**kw, peak_snr=(2.0, 3.0), turning_fraction=0.5, crossing_pairs=1)
    paths = synth.write_recording(rec, tmp_path / "a")
    info = json.loads(paths["json"].read_text())
    again = synth.write_recording(info["params"], tmp_path / "b")
    assert np.array_equal(tifffile.imread(again["tif"]), rec.stack)
    assert paths["frames"].read_bytes() == again["frames"].read_bytes()


def test_subframe_switching_mixes_only_the_step_that_holds_the_switch():
    kw = dict(
        n_cells=30,
        shape=(256, 256),
        n_frames=150,
        seed=13,
        render=False,
        rotational_diffusion_rad2_s=0.0,
        z_sigma_um=0.0,
    )
    legacy = synth.draw_recording(**kw).frames
    rec = synth.draw_recording(**kw, subframe_switching=True)
    f = rec.frames.sort_values(["cell_id", "frame"]).reset_index(drop=True)

    # the modes are the legacy scene's (cell ids may differ: a cell leaves the box at
    # another frame when its path moves), only the switching steps move
    def counts(t):
        return t.groupby("frame")["mode"].value_counts().sort_index()

    assert counts(f).equals(counts(legacy))
    nxt = f.groupby("cell_id").shift(-1)
    has = nxt["frame"].notna()
    step = np.stack([nxt["x_um"] - f["x_um"], nxt["y_um"] - f["y_um"]], axis=1)[has] * rec.fps
    v0 = f.loc[has, ["vx_um_s", "vy_um_s"]].to_numpy()
    v1 = nxt.loc[has, ["vx_um_s", "vy_um_s"]].to_numpy()
    switch = (f.loc[has, "mode"] != nxt.loc[has, "mode"]).to_numpy()
    assert switch.sum() >= 20
    # every other step moves at the frame's own velocity ...
    assert np.abs(step[~switch] - v0[~switch]).max() < 1e-6
    # ... and a switching step at u * v_before + (1 - u) * v_after, u uniform in (0, 1)
    dv = v0[switch] - v1[switch]
    u = ((step[switch] - v1[switch]) * dv).sum(axis=1) / (dv * dv).sum(axis=1)
    rebuilt = u[:, None] * v0[switch] + (1 - u[:, None]) * v1[switch]
    assert np.abs(rebuilt - step[switch]).max() < 1e-6
    assert 0.0 < u.min() and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.15 and u.std() > 0.2
