"""The validation suite: its conditions span the paper's range, its scorer is right on
perfect and on spoiled answers, and the pipeline meets floors on small conditions.

The floors (QUICK_FLOORS) are what the pipeline met on the quick scenes when the suite was
written (bacttrack before the pairing rework), less a margin: they catch a regression, they
are not the suite's targets (those are in bacttrack.synth.conditions.TARGETS and are
reported by ``bacttrack bench --suite``).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from bacttrack import evaluate
from bacttrack.synth import draw_recording
from bacttrack.synth.conditions import CONDITIONS, TARGETS, condition_spec


def test_conditions_span_the_paper_range():
    specs = {n: condition_spec(n) for n in CONDITIONS}
    lengths = [s.bundle_length_um for s in specs.values()]
    assert min(lo for lo, _ in lengths) <= 2.5 and max(hi for _, hi in lengths) >= 5.0
    assert any(s.z_offset_um and s.z_offset_um[1] >= 0.6 for s in specs.values())
    assert min(s.peak_snr[0] for s in specs.values() if s.peak_snr) <= 1.5
    cells = [c.cells_per_512 for c in CONDITIONS.values()]
    assert min(cells) <= 10 and max(cells) >= 150
    assert max(abs(s.drift_um_s[1]) for s in specs.values()) >= 100
    assert max(s.bleach_fraction for s in specs.values()) >= 0.3
    assert any(s.crossing_pairs for s in specs.values())
    assert any(s.touching_pairs for s in specs.values())
    assert any(s.turning_fraction for s in specs.values())
    assert any(s.hot_pixels >= 100 and s.illumination_gradient >= 0.4 for s in specs.values())
    # frame rates around the paper's 100 frames/s, every scene 2 s long
    assert {s.fps for s in specs.values()} >= {50.0, 100.0, 200.0}
    assert {round(s.n_frames / s.fps, 6) for s in specs.values()} == {2.0}
    assert condition_spec("fps_200", quick=True).n_frames == 120


def test_pixel_size_conditions_keep_the_field_in_micrometres():
    """40x to 100x objectives on 6.5 µm pixels: the same 55 µm field and crowding, drawn
    with more or fewer pixels, so nothing tuned in pixels passes unseen."""
    base = condition_spec("baseline")
    field = base.shape[0] * base.pixel_size_um
    sizes = {condition_spec(n).pixel_size_um for n in CONDITIONS}
    assert min(sizes) <= 0.065 and max(sizes) >= 0.16
    for name in ("px_0.065", "px_0.1625"):
        for quick in (False, True):
            spec, ref = condition_spec(name, quick=quick), condition_spec("baseline", quick=quick)
            assert spec.shape[0] % 8 == 0
            assert spec.shape[0] * spec.pixel_size_um == pytest.approx(
                ref.shape[0] * ref.pixel_size_um, abs=1.0
            )
            assert spec.density == ref.density
    assert condition_spec("px_0.065").shape[0] * 0.065 == pytest.approx(field, abs=1.0)


def test_runs_are_scored_from_a_tenth_of_a_second():
    assert [evaluate.scored_run_frames(f) for f in (50.0, 100.0, 200.0)] == [5, 10, 20]
    assert evaluate.scored_run_frames(10.0) == 2  # a run needs two frames to be one


def test_target_classes_follow_the_issue():
    """strict: peak SNR >= 2 and <= 60 cells per 512²; crowded: >= 100 cells per 512²."""
    for name, cond in CONDITIONS.items():
        spec = condition_spec(name)
        snr_ok = spec.peak_snr is None or spec.peak_snr[0] >= 2.0
        if cond.cells_per_512 >= 100:
            assert cond.targets == "crowded", name
        elif snr_ok and cond.cells_per_512 <= 60:
            assert cond.targets == "strict", name
        else:
            assert cond.targets == "none", name
    assert TARGETS["strict"]["paired_fraction"] == (">=", 0.95)
    assert TARGETS["crowded"]["identity_per_1000"] == ("<=", 5.0)


def test_cell_density_is_per_512_field():
    """A quick field holds the same crowding as the full one."""
    counts = {}
    for quick in (False, True):
        spec = condition_spec("dense_60", quick=quick)
        rec = draw_recording(scene=spec, seed=1, render=False)
        vis = rec.frames[rec.frames["visible"]]
        area_512 = (spec.shape[0] * spec.shape[1]) / 512**2
        counts[quick] = vis.groupby("frame").size().mean() / area_512
    # 60 per 512² less the inset strip that `visible` leaves out; Poisson spread
    assert counts[False] == pytest.approx(60 * 0.93, rel=0.2)
    assert counts[True] == pytest.approx(60 * 0.87, rel=0.35)


class _Result:
    def __init__(self, frames: pd.DataFrame, runs: pd.DataFrame) -> None:
        self.frames, self.runs = frames, runs


def _perfect(rec) -> _Result:
    """What a flawless pipeline would report: the truth's visible cell-frames and runs."""
    f = rec.frames[rec.frames["visible"]].copy()
    f = f[["cell_id", "frame", "x_um", "y_um", "flag_x_um", "flag_y_um", "mode", "run_id"]]
    g = f.groupby("run_id")
    runs = pd.DataFrame(
        {
            "run_id": g.size().index,
            "cell_id": g["cell_id"].first().to_numpy(),
            "mode": g["mode"].first().to_numpy(),
            "start_frame": g["frame"].min().to_numpy(),
            "end_frame": g["frame"].max().to_numpy(),
            "n_frames": g.size().to_numpy(),
        }
    )
    return _Result(f.reset_index(drop=True), runs)


@pytest.fixture(scope="module")
def scene():
    return draw_recording(scene=condition_spec("dense_60", quick=True), seed=3, render=False)


def test_scorer_gives_full_marks_to_the_truth(scene):
    s = evaluate.score_analysis(_perfect(scene), scene.frames)
    assert s["body_recall"] == 1.0 and s["paired_fraction"] == 1.0
    assert s["own_bundle"] == 1.0 and s["frame_accuracy"] == 1.0 and s["run_accuracy"] == 1.0
    assert s["identity_per_1000"] == 0.0
    assert s["bundle_error_median_um"] == 0.0 and s["bundle_within_0_5um"] == 1.0
    assert s["p_len_error_median_um"] == pytest.approx(0.0, abs=1e-9)
    assert s["run_share_max_diff_pp"] == pytest.approx(0.0, abs=1e-9)
    assert s["n_runs_truth"] >= 10
    checks = evaluate.check_targets(s, "strict")
    assert all(c["pass"] for c in checks.values())


def test_scorer_counts_spoiled_answers(scene):
    res = _perfect(scene)
    f, runs = res.frames.copy(), res.runs.copy()
    # push <-> pull on every frame and run: frame and run labels all wrong for those
    swap = {"push": "pull", "pull": "push"}
    f["mode"] = f["mode"].map(lambda m: swap.get(m, m))
    runs["mode"] = runs["mode"].map(lambda m: swap.get(m, m))
    s = evaluate.score_analysis(_Result(f, runs), scene.frames)
    wrapped = (res.frames["mode"] == "wrapped").mean()
    assert s["frame_accuracy"] == pytest.approx(wrapped, abs=0.05)
    assert s["run_accuracy"] < 0.6
    # drop the bundle of every other frame: paired fraction about one half
    f2 = res.frames.copy()
    f2.loc[f2.index % 2 == 1, ["flag_x_um", "flag_y_um"]] = np.nan
    assert evaluate.score_analysis(_Result(f2, res.runs), scene.frames)[
        "paired_fraction"
    ] == pytest.approx(0.5, abs=0.05)
    # every bundle 0.8 µm off along x: labels untouched, the position figures see it
    f4 = res.frames.copy()
    f4["flag_x_um"] += 0.8
    s4 = evaluate.score_analysis(_Result(f4, res.runs), scene.frames)
    assert s4["bundle_error_median_um"] == pytest.approx(0.8, abs=1e-6)
    assert s4["bundle_within_0_5um"] == 0.0 and s4["p_len_error_median_um"] > 0.1
    # every cell's track split in two: one fragment per cell seen on both sides
    f3 = res.frames.copy()
    late = f3["frame"] >= 30
    f3.loc[late, "cell_id"] += 100000
    s3 = evaluate.score_analysis(_Result(f3, res.runs), scene.frames)
    # (seen on both sides of frame 30 without leaving the field: frames 29 and 30 in view)
    seen = res.frames.groupby("cell_id")["frame"]
    both = seen.agg(lambda x: bool({29, 30} <= set(x)))
    assert s3["fragments_per_1000"] * s3["matched_cell_frames"] / 1000 == pytest.approx(both.sum())
    checks = evaluate.check_targets(s3, "strict")
    assert not checks["identity_per_1000"]["pass"]


def test_run_shares_compare_modes():
    truth = pd.DataFrame(
        {
            "run_id": np.repeat([0, 1, 2, 3], 12),
            "mode": np.repeat(["push", "push", "pull", "wrapped"], 12),
            "visible": True,
        }
    )
    found = pd.DataFrame({"mode": ["push", "pull", "pull", "wrapped", "push"], "n_frames": 12})
    found.loc[4, "n_frames"] = 5  # too short to count
    s = evaluate.run_share_scores(found, truth)
    assert s["share_truth_push_pct"] == 50.0 and s["share_found_push_pct"] == 25.0
    assert s["run_share_max_diff_pp"] == pytest.approx(25.0)


# quick scenes (256² x 60 frames, seed 0): floors met before the pairing rework, less a margin
QUICK_FLOORS = {
    "baseline": {"body_recall": 0.88, "own_bundle": 0.98, "frame_accuracy": 0.95},
    "short_bundles": {"body_recall": 0.88, "paired_fraction": 0.80, "frame_accuracy": 0.95},
    "flow_100": {"body_recall": 0.95, "paired_fraction": 0.70, "frame_accuracy": 0.95},
    "crossing": {"body_recall": 0.85, "own_bundle": 0.80, "frame_accuracy": 0.95},
    "dense_60": {"body_recall": 0.80, "own_bundle": 0.75, "frame_accuracy": 0.75},
}
QUICK_CEILINGS = {  # identity swaps + fragments per 1000 matched cell-frames
    "baseline": 15.0,
    "short_bundles": 15.0,
    "flow_100": 10.0,
    "crossing": 80.0,
    "dense_60": 60.0,
}


def test_small_dense_scene_meets_floors():
    """192² x 40 frames of dense_60 (about 8 cells in view): the pipeline end to end."""
    s = evaluate.score_condition("dense_60", quick=True, shape=(192, 192), n_frames=40)["scores"]
    assert s["pairable_cell_frames"] > 100 and s["n_runs_truth"] >= 5
    # before the pairing rework: 0.92, 0.71, 0.81, 0.85, 8.2
    assert s["body_recall"] >= 0.85
    assert s["paired_fraction"] >= 0.60
    assert s["own_bundle"] >= 0.75
    assert s["frame_accuracy"] >= 0.80
    assert s["identity_per_1000"] <= 25.0


@pytest.mark.slow
def test_quick_baseline_meets_floors():
    r = evaluate.score_condition("baseline", quick=True, seed=0)
    s = r["scores"]
    for metric, floor in QUICK_FLOORS["baseline"].items():
        assert s[metric] >= floor, (metric, s[metric])
    assert s["identity_per_1000"] <= QUICK_CEILINGS["baseline"]
    assert set(r["targets"]) == set(TARGETS["strict"])


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in QUICK_FLOORS if n != "baseline"])
def test_quick_conditions_meet_floors(name):
    s = evaluate.score_condition(name, quick=True, seed=0)["scores"]
    for metric, floor in QUICK_FLOORS[name].items():
        assert s[metric] >= floor, (metric, s[metric])
    assert s["identity_per_1000"] <= QUICK_CEILINGS[name], s["identity_per_1000"]


def test_bench_suite_usage_errors():
    from click.testing import CliRunner

    from bacttrack.bench import bench_command

    res = CliRunner().invoke(bench_command, ["--suite", "--condition", "nope"])
    assert res.exit_code != 0 and "nope" in str(res.exception or res.output)
    res = CliRunner().invoke(bench_command, ["--quick"])
    assert res.exit_code == 2 and "--suite" in res.output


def test_suite_table_marks_misses_and_keeps_nan_out_of_json():
    from bacttrack.bench import _no_nan, format_suite_table

    scores = {"truth_cells_visible": 3, "n_runs_truth": 0, "body_recall": 0.5}
    scores.update(paired_fraction=0.99, run_accuracy=float("nan"))
    r = {"condition": "x", "target_class": "strict", "scores": scores}
    r["targets"] = evaluate.check_targets(scores, "strict")
    r["pass"] = all(t["pass"] for t in r["targets"].values())
    table = format_suite_table([_no_nan(r)])
    head, row = table.splitlines()[0].split(), table.splitlines()[2].split()
    col = dict(zip(head, row, strict=True))
    assert col["recall"] == "0.500*" and col["paired"] == "0.990" and col["frame"] == "n/a*"
    assert col["own_apart"] == "n/a" and row[-1] == "NO"  # no target: never starred
    assert "0 of 1 conditions" in table
    assert _no_nan(r)["scores"]["run_accuracy"] is None


def test_seeds_are_combined_as_means_with_targets_on_the_means():
    from bacttrack.bench import combine_seeds

    def one(seed, paired, share, run_acc):
        scores = {"truth_cells_visible": 28, "n_runs_truth": 90 + seed, "body_recall": 0.99}
        scores.update(paired_fraction=paired, run_share_max_diff_pp=share, run_accuracy=run_acc)
        targets = evaluate.check_targets(scores, "strict")
        return {
            "condition": "baseline",
            "description": "d",
            "seed": seed,
            "target_class": "strict",
            "scores": scores,
            "targets": targets,
            "pass": all(t["pass"] for t in targets.values()),
        }

    # seed 0 misses the share target alone, seed 1 the paired one; their means meet both
    per = [one(0, 0.99, 3.0, float("nan")), one(1, 0.93, 0.5, 0.97)]
    out = combine_seeds(per)
    assert out["seed"] == [0, 1] and [p["seed"] for p in out["per_seed"]] == [0, 1]
    assert out["scores"]["paired_fraction"] == pytest.approx(0.96)
    assert out["scores"]["run_share_max_diff_pp"] == pytest.approx(1.75)
    assert out["scores"]["n_runs_truth"] == pytest.approx(90.5)
    assert out["scores"]["run_accuracy"] == pytest.approx(0.97)  # a NaN seed is left out
    assert (
        out["targets"]["paired_fraction"]["pass"]
        and out["targets"]["run_share_max_diff_pp"]["pass"]
    )
    assert not per[0]["targets"]["run_share_max_diff_pp"]["pass"]
    assert not per[1]["targets"]["paired_fraction"]["pass"]
    assert out["per_seed"][0]["scores"] is per[0]["scores"]


def test_bench_seed_needs_the_suite():
    from click.testing import CliRunner

    from bacttrack.bench import bench_command

    res = CliRunner().invoke(bench_command, ["--seed", "1"])
    assert res.exit_code == 2 and "--suite" in res.output


def test_run_suite_over_two_seeds(tmp_path):
    from bacttrack.bench import run_suite

    res = run_suite(["sparse_10"], quick=True, seeds=[0, 1], keep=tmp_path)
    (cond,) = res["conditions"]
    assert res["seeds"] == [0, 1] and cond["seed"] == [0, 1]
    a, b = (p["scores"]["body_recall"] for p in cond["per_seed"])
    assert cond["scores"]["body_recall"] == pytest.approx((a + b) / 2)
    assert (tmp_path / "seed0" / "sparse_10_frames.csv").exists()
    assert (tmp_path / "seed1" / "sparse_10_runs.csv").exists()


def test_bench_never_writes_over_a_file_it_did_not_write(tmp_path):
    from click.testing import CliRunner

    from bacttrack.cli import main

    theirs = tmp_path / "results.json"
    theirs.write_text("a user's own file\n")
    for args in (
        ["--suite", "--quick", "--condition", "sparse_10", "--json", str(theirs)],
        ["--scenes", "256", "--out", str(theirs)],
    ):
        res = CliRunner().invoke(main, ["bench", *args])
        assert res.exit_code == 2, res.output
        assert "not written by bacttrack" in res.output
        assert theirs.read_text() == "a user's own file\n"
    # a new name is written, and may be written again by bacttrack
    ours = tmp_path / "ours.json"
    for _ in range(2):
        res = CliRunner().invoke(
            main, ["bench", "--suite", "--quick", "--condition", "sparse_10", "--json", str(ours)]
        )
        assert res.exit_code == 0, res.output
    assert json.loads(ours.read_text())["conditions"][0]["condition"] == "sparse_10"
