"""bacttrack on a scene its own generator did not draw.

``experiments/independent/draw_scene.py`` renders swimmers photon by photon, with its own
cell model, camera and run statistics, and imports nothing from bacttrack. Its levels
were matched to the real recording (experiments/independent/README.md). This test runs
the default analysis on a small such scene and scores it with the suite's figures.

The tolerances sit below what the 512² scenes of that generator give (docs/validation.md,
"Scenes from an independent generator": paired 0.98-0.99, own bundle 0.987-0.994, frame
labels 0.99-1.0 at 20 cells per 512²) with room for a small scene's noise. On this scene
the defaults give recall 0.999, paired 0.986, own bundle 0.997, frame labels 0.999, and
a median attached |P| of 2.87 µm against 2.98 µm true. A pairing tuned to one geometry
fails it: with ``pair.search_radius_um = 3`` (the radius before 0.2.0) 0.85 of the frames
pair and the median |P| is 2.67 µm.
"""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bacttrack.drift import Drift
from bacttrack.evaluate import score_analysis, scored_run_frames
from bacttrack.params import PipelineParams
from bacttrack.pipeline import analyse, open_input

HERE = Path(__file__).resolve().parents[1] / "experiments" / "independent"

MIN_RECALL = 0.96
MIN_PAIRED = 0.93
MIN_OWN = 0.975
MIN_FRAME = 0.97
MAX_P_MEDIAN_ERROR_UM = 0.3


def _module(name: str):
    spec = importlib.util.spec_from_file_location(f"independent_{name}", HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _draw_module():
    return _module("draw_scene")


@pytest.mark.slow
def test_default_analysis_holds_on_an_independent_generators_scene(tmp_path):
    draw = _draw_module()
    stack, truth = draw.draw_scene(n_cells=10, n_frames=120, shape=(384, 384), seed=7)
    draw.write_scene(tmp_path / "scene", stack, truth)
    params = PipelineParams()
    rec = open_input(tmp_path / "scene" / "scene.tif", params=params.stack)
    assert rec.fps == pytest.approx(100.0) and rec.pixel_size_um == pytest.approx(0.1083)
    ny, nx = rec.red.shape[1:]
    field = ((ny - 1) * rec.pixel_size_um, (nx - 1) * rec.pixel_size_um)
    truth = _module("score").in_view(truth, field)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = analyse(rec, params=params, drift=Drift(vx_um_s=0.0, vy_um_s=0.0), with_stats=False)
    sc = score_analysis(res, truth, field_um=field, min_run_frames=scored_run_frames(rec.fps))
    assert sc["truth_in_focus_cell_frames"] > 500  # enough to score
    assert sc["body_recall"] >= MIN_RECALL, sc["body_recall"]
    assert sc["paired_fraction"] >= MIN_PAIRED, sc["paired_fraction"]
    assert sc["own_bundle"] >= MIN_OWN, sc["own_bundle"]
    assert sc["frame_accuracy"] >= MIN_FRAME, sc["frame_accuracy"]
    # the |P| of attached pairs: the paper's geometry, not a guessed distance
    focus = truth[truth["visible"].astype(bool) & truth["in_focus"].astype(bool)]
    true_attached = focus.loc[focus["mode"] != "wrapped", "p_len_um"].median()
    found = res.frames.loc[res.frames["mode"].isin(["push", "pull"]), "p_len_um"].median()
    assert np.isfinite(found)
    assert abs(found - true_attached) <= MAX_P_MEDIAN_ERROR_UM, (found, true_attached)


def test_the_generator_never_writes_over_a_file(tmp_path):
    draw = _draw_module()
    stack = np.zeros((2, 2, 8, 8), np.uint16)
    truth = pd.DataFrame({"cell_id": [0], "frame": [0]})
    mine = tmp_path / "truth_frames.csv"
    mine.write_text("a user's table\n")
    with pytest.raises(FileExistsError, match="truth_frames.csv"):
        draw.write_scene(tmp_path, stack, truth)
    assert mine.read_text() == "a user's table\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["truth_frames.csv"]  # no partials
    draw.write_scene(tmp_path / "new", stack, truth)
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == [
        "scene.tif",
        "truth_frames.csv",
    ]
