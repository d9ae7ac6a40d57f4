"""Crowded frames: processed whole (the full pass) instead of by overlapping tile-skip crops."""

from __future__ import annotations

import numpy as np
import pytest

from bacttrack.detect import channel, crops, detect_channel, settings
from bacttrack.params import DetectParams

N_FRAMES = 20  # one chunk: chunk-relative frame numbers are the frame numbers


@pytest.fixture(scope="module")
def crowded():
    from bacttrack.synth import draw_recording

    # 30 cells in 17 x 17 µm: the green crops of most frames (not all) cover the frame
    rec = draw_recording(shape=(160, 160), n_frames=N_FRAMES, n_cells=30, seed=2)
    return rec.stack[:, 1], rec.pixel_size_um


def _coverage(frames, params, px, monkeypatch):
    """Per frame: the area of its tile-skip crops over the frame's area."""
    seen = []
    real = crops._active_crops

    def spy(braw, model, **kw):
        c = real(braw, model, **kw)
        ny, nx = kw["shape"]
        area = (c[:, 2] - c[:, 1]) * (c[:, 4] - c[:, 3])
        seen.append(np.bincount(c[:, 0], weights=area, minlength=len(braw)) / (ny * nx))
        return c

    monkeypatch.setattr(channel, "_active_crops", spy)
    detect_channel(frames, params=params, pixel_size_um=px, threads=1)
    monkeypatch.undo()
    return np.concatenate(seen)


def test_crowded_frames_get_the_full_pass_and_the_others_the_crops(crowded, monkeypatch):
    frames, px = crowded
    params = DetectParams.green(chunk_frames=64)
    cover = _coverage(frames, params, px, monkeypatch)
    # a threshold between this scene's coverages, so that it mixes crowded and sparser
    # frames whatever the default
    threshold = float(np.median(cover))
    monkeypatch.setattr(settings, "DENSE_CROP_FRACTION", threshold)
    dense = cover >= threshold
    assert 0 < dense.sum() < N_FRAMES
    got = detect_channel(frames, params=params, pixel_size_um=px, threads=1)
    full = detect_channel(
        frames, params=DetectParams.green(chunk_frames=64, tile_skip=False), pixel_size_um=px
    )
    monkeypatch.setattr(settings, "DENSE_CROP_FRACTION", None)
    tiles = detect_channel(frames, params=params, pixel_size_um=px, threads=1)
    assert not got.equals(tiles)  # the crowded frames' full pass finds something else
    for t in range(N_FRAMES):
        ref = full if dense[t] else tiles
        a = got[got.frame == t].reset_index(drop=True)
        b = ref[ref.frame == t].reset_index(drop=True)
        assert a.equals(b), f"frame {t} (coverage {cover[t]:.2f})"


def test_crowding_threshold_none_keeps_the_crops(crowded, monkeypatch):
    frames, px = crowded
    params = DetectParams.green(chunk_frames=64)
    monkeypatch.setattr(settings, "DENSE_CROP_FRACTION", None)
    tiles = detect_channel(frames, params=params, pixel_size_um=px, threads=1)
    monkeypatch.setattr(settings, "DENSE_CROP_FRACTION", np.inf)  # nothing is that crowded
    assert detect_channel(frames, params=params, pixel_size_um=px, threads=1).equals(tiles)
