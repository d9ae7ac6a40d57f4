"""Frame-counted duration defaults follow the recording's frame rate (bacttrack.frame_rate)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from bacttrack.frame_rate import DURATION_FIELDS, for_frame_rate
from bacttrack.link import link_channel
from bacttrack.params import PipelineParams
from bacttrack.pipeline import run_recording
from bacttrack.synth import draw_recording, write_recording

DEFAULTS = PipelineParams()


def test_paper_rate_changes_nothing():
    params, scaled = for_frame_rate(DEFAULTS, 100.0)
    assert params is DEFAULTS and scaled == {}


def test_half_and_double_rate_scale_the_durations():
    """50 ms of gap closing is 5 frames at 100 fps, 10 at 200 and 2.5 -> 3 at 50. The
    centred velocity window keeps the slope noise of 5 frames at 100 fps (noise ~ fps /
    n**1.5): 5 * 2**(2/3) = 7.9 -> 7 frames at 200 fps, 5 * 0.5**(2/3) = 3.1 -> 3 at 50."""
    at200, s200 = for_frame_rate(DEFAULTS, 200.0)
    at50, s50 = for_frame_rate(DEFAULTS, 50.0)
    assert at200.link.gap_close_frames == 10 and at50.link.gap_close_frames == 3
    assert at200.pair.carry_gap_frames == 60 and at50.pair.carry_gap_frames == 15
    assert at200.modes.velocity_window_frames == 7 and at50.modes.velocity_window_frames == 3
    # the guard covers the frames the window smears a turn over: (window - 1) // 2
    assert at200.runs.turn_guard_frames == 3 and at50.runs.turn_guard_frames == 1
    assert s50["link.gap_close_frames"] == [5, 3]
    for section, fields in DURATION_FIELDS.items():
        for name, low in fields.items():
            default = getattr(getattr(DEFAULTS, section), name)
            assert getattr(getattr(at50, section), name) >= low
            assert getattr(getattr(at200, section), name) >= default


def test_sample_counts_are_kept():
    """Numbers of samples (a track's detections, the co-occurrence, the track vote) are
    not durations."""
    for fps in (25.0, 50.0, 200.0, 1000.0):
        p, _ = for_frame_rate(DEFAULTS, fps)
        assert p.link.min_track_frames == DEFAULTS.link.min_track_frames
        assert p.link.memory_frames == DEFAULTS.link.memory_frames
        assert p.pair.min_cooccurrence_frames == DEFAULTS.pair.min_cooccurrence_frames
        assert p.pair.track_window_frames == DEFAULTS.pair.track_window_frames
        assert p.runs.min_labelled_frames == DEFAULTS.runs.min_labelled_frames


def test_values_given_are_kept_and_the_switch_turns_it_off():
    mine = DEFAULTS.merged(
        {"link": {"gap_close_frames": 7}, "modes": {"velocity_window_frames": 9}}
    )
    p, scaled = for_frame_rate(mine, 50.0)
    assert p.link.gap_close_frames == 7 and p.modes.velocity_window_frames == 9
    assert "link.gap_close_frames" not in scaled
    assert p.runs.turn_guard_frames == 4  # from the window given: (9 - 1) // 2
    off = DEFAULTS.merged({"stack": {"scale_frame_defaults": False}})
    assert for_frame_rate(off, 50.0) == (off, {})


@pytest.mark.parametrize("fps", [10.0, 37.0, 50.0, 120.0, 200.0, 1000.0])
def test_scaling_is_idempotent_and_valid(fps):
    once, scaled = for_frame_rate(DEFAULTS, fps)
    twice, again = for_frame_rate(once, fps)
    assert scaled and twice == once and again == {}
    assert once.modes.velocity_window_frames % 2 == 1
    PipelineParams.from_dict({s: getattr(once, s).to_dict() for s in ("link", "pair", "runs")})


def _swimmer(fps, hidden_s):
    """Detections of one straight swimmer over 1 s at ``fps``, missed for ``hidden_s``."""
    rng = np.random.default_rng(3)
    n = int(fps)
    t = np.arange(n) / fps
    seen = ~((t >= 0.4) & (t < 0.4 + hidden_s - 1e-9))
    x = 25.0 * t + rng.normal(0, 0.03, n)
    y = 5.0 * t + rng.normal(0, 0.03, n)
    return pd.DataFrame(
        {
            "frame": np.arange(n),
            "x_um": x,
            "y_um": y,
            "x_px": x / 0.1083,
            "y_px": y / 0.1083,
            "intensity": 5000.0 * rng.uniform(0.9, 1.1, n),
            "area_px": 400,
            "orientation_deg": np.degrees(np.arctan2(5.0, 25.0)),
        }
    )[seen]


@pytest.mark.parametrize(
    ("fps", "hidden_s", "one_track"),
    [(200.0, 0.04, True), (100.0, 0.04, True), (50.0, 0.08, False), (100.0, 0.08, False)],
)
def test_a_gap_is_closed_by_its_duration_not_its_frame_count(fps, hidden_s, one_track):
    """Gap closing spans 50 ms at every rate: 40 ms hidden (8 frames at 200 fps) is
    bridged as at 100 fps, 80 ms (4 frames at 50 fps) is not, as at 100 fps; the bare
    5-frame count would do the opposite at 200 and 50 fps."""
    det = _swimmer(fps, hidden_s)
    params, _ = for_frame_rate(DEFAULTS, fps)
    # the gap closing alone: the long-gap step (in seconds already) would join a lone cell
    link = params.link.replace(long_gap_s=0.0)
    n_tracks = link_channel(det, params=link, fps=fps).track_id.nunique()
    assert (n_tracks == 1) is one_track
    if fps != 100.0:
        bare_link = DEFAULTS.link.replace(long_gap_s=0.0)
        bare = link_channel(det, params=bare_link, fps=fps).track_id.nunique()
        assert (bare == 1) is not one_track


def test_a_run_records_what_it_scaled(tmp_path):
    rec = draw_recording(shape=(128, 128), n_frames=40, n_cells=3, fps=50.0, seed=2)
    paths = write_recording(rec, tmp_path / "s50")
    out = tmp_path / "out"
    said = []
    run_recording(paths["tif"], out, plots="none", report=False, progress=said.append)
    assert any("scaled to 50 frames/s" in line for line in said)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frame_rate_scaled"]["modes.velocity_window_frames"] == [5, 3]
    assert summary["parameters"]["modes"]["velocity_window_frames"] == 3
    assert summary["parameters"]["link"]["min_track_frames"] == 5
