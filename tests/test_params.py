"""Parameter objects: defaults from the paper, validation, TOML loading."""

import pytest

from bacttrack.errors import InputError, ParameterError
from bacttrack.params import (
    DEFAULT_PIXEL_SIZE_UM,
    DetectParams,
    ModeParams,
    PipelineParams,
    load_toml,
)


def test_paper_defaults():
    p = PipelineParams()
    assert p.modes.wrap_threshold_um == 1.1
    assert p.angles.theta_lag_s == 0.05
    assert abs(DEFAULT_PIXEL_SIZE_UM - 0.1083) < 1e-4
    assert p.detect_red.object_length_um == 2.2 and p.detect_red.object_width_um == 0.9
    assert p.detect_green != p.detect_red


def test_unknown_key_names_the_key():
    with pytest.raises(ParameterError, match="wrap_treshold_um"):
        ModeParams.from_dict({"wrap_treshold_um": 1.0})
    with pytest.raises(ParameterError, match=r"\[modez\]"):
        PipelineParams.from_dict({"modez": {}})


def test_invalid_value_names_parameter():
    with pytest.raises(ParameterError, match="wrap_threshold_um"):
        ModeParams(wrap_threshold_um=-1)
    with pytest.raises(ParameterError, match="min_area_px"):
        DetectParams(min_area_px=0)
    with pytest.raises(ParameterError, match="brief_reversal_frames"):
        ModeParams(brief_reversal_frames=-1)
    with pytest.raises(ParameterError, match="brief_reversal_sigmas"):
        ModeParams(brief_reversal_sigmas=0.0)


def test_sections_merge_over_channel_defaults():
    p = PipelineParams.from_dict(
        {"detect_green": {"threshold_sigma": 3.0}, "modes": {"wrap_threshold_um": 1.0}}
    )
    assert p.detect_green.threshold_sigma == 3.0
    assert p.detect_green.object_width_um == DetectParams.green().object_width_um
    assert p.modes.wrap_threshold_um == 1.0
    q = p.merged({"modes": {"velocity_window_frames": 7}})
    assert q.modes.velocity_window_frames == 7 and q.modes.wrap_threshold_um == 1.0


def test_toml_round_trip(tmp_path):
    f = tmp_path / "bacttrack.toml"
    f.write_text("[link]\nmax_speed_um_s = 90.0\n[stack]\nsplit_shift_px = [0.5, -2]\n")
    p = PipelineParams.from_dict(load_toml(f))
    assert p.link.max_speed_um_s == 90.0
    assert p.stack.split_shift_px == (0.5, -2)
    bad = tmp_path / "bad.toml"
    bad.write_text("[link\n")
    with pytest.raises(InputError, match="bad.toml"):
        load_toml(bad)


def test_optional_keys_are_emptied_with_the_word_none():
    # TOML has no null: "none" / "null" empty an optional key, in a file or with --set
    from bacttrack.params import DetectParams, PipelineParams

    p = PipelineParams().merged({"detect_red": {"split_area_factor": "none"}})
    assert p.detect_red.split_area_factor is None
    assert DetectParams.green(split_length_factor="NULL").split_length_factor is None
    with pytest.raises(ParameterError, match="split_area_factor"):
        PipelineParams().merged({"detect_red": {"split_area_factor": "off"}})
    with pytest.raises(ParameterError, match="threshold_sigma"):
        DetectParams(threshold_sigma="none")  # not optional: no emptying it
