"""Green light in the red channel (``bacttrack.detect.unmix``): its estimate against the
bleed-through a synthetic scene was drawn with, and the ghost bodies its removal takes
away."""

from __future__ import annotations

import numpy as np
import pytest

from bacttrack.detect import detect_channel
from bacttrack.detect.unmix import UnmixedChannel, bleed_correction, estimate_bleed_through
from bacttrack.errors import ParameterError
from bacttrack.params import DetectParams, PipelineParams, StackParams
from bacttrack.synth import draw_recording
from bacttrack.synth.conditions import condition_spec

# the estimate is a lower envelope with the bundle pixels' noise in it: it reads 0.08-0.096
# for 0.1 and -0.01-0.006 for none on the suite's conditions (512² x 200, docs/validation.md)
ESTIMATE_TOL = 0.03
NONE_TOL = 0.02
# ghost bodies: red detections more than 1 µm from every true body
GHOST_DIST_UM = 1.0


def _stack(bleed: float, **over):
    # 150 frames: in recordings of < 1 s slow cells linger in the sampled frames' background
    # and the estimate reads low (60 frames: 0.066-0.078 for 0.1)
    spec = condition_spec("baseline", shape=(256, 256), n_frames=150, bleed_through=bleed, **over)
    rec = draw_recording(scene=spec, seed=3)
    return rec, rec.stack[:, 0], rec.stack[:, 1]


@pytest.fixture(scope="module")
def bled():
    return _stack(0.1)


def test_estimate_finds_the_drawn_fraction(bled):
    _, red, green = bled
    est = estimate_bleed_through(red, green, pixel_size_um=0.1083)
    assert abs(est["fraction"] - 0.1) <= ESTIMATE_TOL, est
    assert est["residual_ratio"] <= 1.25 and est["kept_share"] >= 0.55, est
    stack, info = bleed_correction(red, green, fraction=None, pixel_size_um=0.1083)
    assert isinstance(stack, UnmixedChannel) and info["applied"] == pytest.approx(est["fraction"])


def test_no_bleed_is_left_alone():
    _, red, green = _stack(0.0)
    stack, info = bleed_correction(red, green, fraction=None, pixel_size_um=0.1083)
    assert abs(info["estimate"]) <= NONE_TOL, info
    assert info["applied"] == 0 and stack is red


def test_bundles_on_bodies_are_not_taken_for_bleed():
    # wrapped cells only: every bundle lies on its body, whose red the lower envelope finds
    _, red, green = _stack(0.0, mode_mix={"wrapped": 1.0}, switching=False)
    stack, info = bleed_correction(red, green, fraction=None, pixel_size_um=0.1083)
    assert info["applied"] == 0 and stack is red, info


def test_removal_takes_the_ghosts_away(bled):
    rec, red, green = bled
    truth = rec.frames[rec.frames.visible.astype(bool)]
    p = DetectParams.red()

    def ghosts(stack) -> int:
        det = detect_channel(stack, params=p, pixel_size_um=rec.pixel_size_um, threads=1)
        n = 0
        for t, d in det.groupby("frame"):
            tt = truth[truth.frame == t]
            dist = np.hypot(
                d.x_um.to_numpy()[:, None] - tt.x_um.to_numpy()[None],
                d.y_um.to_numpy()[:, None] - tt.y_um.to_numpy()[None],
            )
            n += int((dist.min(axis=1) > GHOST_DIST_UM).sum()) if dist.size else len(d)
        return n

    _, clean_red, _ = _stack(0.0)
    raw, fixed = ghosts(red), ghosts(UnmixedChannel(red, green, 0.1, 200.0))
    none = ghosts(clean_red)
    print(f"ghost detections: bled {raw}, unmixed {fixed}, drawn without bleed {none}")
    assert raw >= none + 50  # the scene does make ghosts ...
    assert fixed <= none + 0.1 * (raw - none)  # ... and unmixing removes >= 90 % of them


def test_a_run_measures_and_removes_it(bled, tmp_path):
    from bacttrack.pipeline import analyse, open_input
    from bacttrack.synth import write_recording

    rec, _, _ = bled
    write_recording(rec, tmp_path / "bled")
    path = tmp_path / "bled.tif"
    cells = {}
    for fraction in (None, 0.0):
        params = PipelineParams().merged({"stack": {"green_bleed_through": fraction}})
        result = analyse(open_input(path), params=params, with_stats=False)
        cells[fraction] = result.frames.groupby("cell_id").size().ge(10).sum()
        info = result.quality["green_in_red"]
        if fraction is None:
            assert info["source"] == "measured"
            assert abs(info["applied"] - 0.1) <= ESTIMATE_TOL, info
        else:
            assert info == {"source": "off", "applied": 0.0}
    vis = rec.frames[rec.frames.visible.astype(bool)]
    n_true = int(vis.groupby("cell_id").size().ge(10).sum())
    print(f"cells of >= 10 frames: measured {cells[None]}, off {cells[0.0]}, true {n_true}")
    assert cells[None] <= n_true + 2 < cells[0.0]


def test_unmixed_channel_reads_like_a_stack():
    rng = np.random.default_rng(0)
    red = rng.integers(100, 200, (5, 8, 9)).astype(np.uint16)
    green = rng.integers(150, 400, (5, 8, 9)).astype(np.uint16)
    u = UnmixedChannel(red, green, 0.25, 200.0)
    want = red.astype(np.float32) - 0.25 * green.astype(np.float32) + 50.0
    assert len(u) == 5 and u.shape == (5, 8, 9) and u.dtype == np.float32
    np.testing.assert_allclose(u[1:4], want[1:4], rtol=1e-6)
    np.testing.assert_allclose(u[2], want[2], rtol=1e-6)
    np.testing.assert_allclose(u[[0, 3]], want[[0, 3]], rtol=1e-6)
    red32 = red.astype(np.float32)
    before = red32.copy()
    np.testing.assert_allclose(UnmixedChannel(red32, green, 0.25, 200.0)[1:4], want[1:4], rtol=1e-6)
    np.testing.assert_array_equal(red32, before)  # a float32 input is read, never changed
    with pytest.raises(ValueError, match="shape"):
        UnmixedChannel(red, green[:, :4], 0.1, 0.0)


def test_empty_recording_gives_no_estimate():
    empty = np.zeros((0, 16, 16), np.uint16)
    stack, info = bleed_correction(empty, empty, fraction=None, pixel_size_um=0.1083)
    assert stack is empty and info["applied"] == 0 and np.isnan(info["estimate"])


def test_given_and_off(bled):
    _, red, green = bled
    stack, info = bleed_correction(red, green, fraction=0.0, pixel_size_um=0.1083)
    assert stack is red and info == {"source": "off", "applied": 0.0}
    stack, info = bleed_correction(red, green, fraction=0.07, pixel_size_um=0.1083)
    assert info == {"source": "given", "applied": 0.07} and stack.fraction == 0.07


@pytest.mark.parametrize("bad", [-0.1, 0.6])
def test_fraction_is_checked(bad):
    with pytest.raises(ParameterError, match="green_bleed_through"):
        StackParams(green_bleed_through=bad)
    with pytest.raises(ParameterError, match="green_bleed_through"):
        PipelineParams().merged({"stack": {"green_bleed_through": bad}})
