"""Every command through click's CliRunner: help, exit codes, outputs, atomicity."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from bacttrack import __version__
from bacttrack.cli import main

COMMANDS = [
    "run",
    "drift",
    "detect",
    "track",
    "split",
    "stats",
    "batch",
    "synth",
    "simulate",
    "bench",
    "overlay",
    "export",
]


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A tiny swimming scene and a matching non-motile calibration, written by `synth`."""
    d = tmp_path_factory.mktemp("cli")
    r = CliRunner()
    res = r.invoke(
        main,
        [
            "synth",
            "--out",
            str(d / "swim"),
            "--cells",
            "4",
            "--frames",
            "60",
            "--size",
            "160x160",
            "--drift",
            "0,15",
            "--seed",
            "3",
            "-q",
        ],
    )
    assert res.exit_code == 0, res.output
    res = r.invoke(
        main,
        [
            "synth",
            "--out",
            str(d / "calib"),
            "--passive",
            "--cells",
            "6",
            "--frames",
            "40",
            "--size",
            "160x160",
            "--drift",
            "0,15",
            "--seed",
            "4",
            "-q",
        ],
    )
    assert res.exit_code == 0, res.output
    return d


def test_version(runner):
    res = runner.invoke(main, ["--version"])
    assert res.exit_code == 0 and __version__ in res.output


@pytest.mark.parametrize("cmd", COMMANDS)
def test_every_command_has_help(runner, cmd):
    res = runner.invoke(main, [cmd, "--help"])
    assert res.exit_code == 0, res.output
    assert "Usage:" in res.output


def test_missing_file_exit_2_one_line(runner, tmp_path):
    res = runner.invoke(main, ["run", str(tmp_path / "nope.tif"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "nope.tif" in lines[0]
    assert "Traceback" not in res.output
    assert not (tmp_path / "o").exists()


def test_unknown_parameter_key_exit_2(runner, scene, tmp_path):
    res = runner.invoke(
        main,
        ["run", str(scene / "swim.tif"), "--set", "modes.wrap=1", "--out", str(tmp_path / "o")],
    )
    assert res.exit_code == 2 and "wrap" in res.output
    cfg = tmp_path / "bacttrack.toml"
    cfg.write_text("[detect_red]\nthreshhold_sigma = 3\n")
    res = runner.invoke(
        main, ["run", str(scene / "swim.tif"), "--config", str(cfg), "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 2 and "threshhold_sigma" in res.output
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_drift_then_run_then_stats_overlay_export(runner, scene, tmp_path):
    drift = tmp_path / "drift.json"
    res = runner.invoke(main, ["drift", str(scene / "calib.tif"), "--out", str(drift), "-q"])
    assert res.exit_code == 0, res.output
    d = json.loads(drift.read_text())
    for key in ("vx_um_s", "vy_um_s", "sx_um_s", "sy_um_s", "n_tracks", "n_steps", "sha256"):
        assert key in d
    assert abs(d["vy_um_s"] - 15.0) < 1.5 and abs(d["vx_um_s"]) < 1.5

    out = tmp_path / "run"
    res = runner.invoke(
        main, ["run", str(scene / "swim.tif"), "--drift", str(drift), "--out", str(out), "-q"]
    )
    assert res.exit_code == 0, res.output
    for name in (
        "frames.csv",
        "runs.csv",
        "tracks_red.csv",
        "tracks_green.csv",
        "summary.json",
        "stats/modes.csv",
        "stats/alignment.csv",
        "stats/theta_hist.csv",
        "stats/psi_hist.csv",
        "stats/run_times.csv",
        "stats/speeds.csv",
    ):
        assert (out / name).exists(), name
    frames = pd.read_csv(out / "frames.csv")
    assert list(frames.columns[:15]) == [
        "cell_id",
        "frame",
        "time_s",
        "x_um",
        "y_um",
        "flag_x_um",
        "flag_y_um",
        "p_len_um",
        "vx_um_s",
        "vy_um_s",
        "speed_um_s",
        "mode",
        "run_id",
        "theta_deg",
        "psi_deg",
    ]
    assert set(frames["mode"]) <= {"push", "pull", "wrapped", "passive", "unknown"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["drift"]["used"] and summary["pixel_size_source"] == "metadata"
    assert "total" in summary["wall_time_s"]
    assert list(out.glob("plots/*.png"))

    res = runner.invoke(
        main, ["stats", str(out), str(out), "--out", str(tmp_path / "pooled"), "--no-plots", "-q"]
    )
    assert res.exit_code == 0, res.output
    pooled = pd.read_csv(tmp_path / "pooled" / "modes.csv")
    single = pd.read_csv(out / "stats" / "modes.csv")
    assert (pooled.set_index("mode")["n_frames"] == 2 * single.set_index("mode")["n_frames"]).all()

    res = runner.invoke(main, ["overlay", str(out), "--out", str(tmp_path / "m.gif"), "-q"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "m.gif").stat().st_size > 0
    res = runner.invoke(main, ["export", str(out), "--out", str(tmp_path / "t.xml"), "-q"])
    assert res.exit_code == 0, res.output
    assert "<TrackMate" in (tmp_path / "t.xml").read_text()


def test_run_without_drift_says_so_and_rerun_replaces_only_its_own(runner, scene, tmp_path):
    out = tmp_path / "run"
    args = ["run", str(scene / "swim.tif"), "--out", str(out), "--no-plots", "-q"]
    res = runner.invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "warning: no drift data" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["drift"]["used"] is False and "nothing subtracted" in summary["drift"]["note"]
    (out / "frames.csv").write_text("")  # a file bacttrack wrote, since changed: still its own
    res = runner.invoke(main, args)
    assert res.exit_code == 0, res.output
    assert len(pd.read_csv(out / "frames.csv"))  # replaced as a whole
    (out / "stale.txt").write_text("old")  # the user's file: the folder is no longer ours
    res = runner.invoke(main, args)
    assert res.exit_code == 2
    assert "did not write" in res.output
    assert (out / "stale.txt").read_text() == "old"
    assert not list(tmp_path.glob(".*part*"))


def test_detect_track_split(runner, scene, tmp_path):
    res = runner.invoke(
        main, ["detect", str(scene / "swim.tif"), "--out", str(tmp_path / "d"), "-q"]
    )
    assert res.exit_code == 0, res.output
    det = pd.read_csv(tmp_path / "d" / "detections_red.csv")
    for c in ("frame", "x_um", "y_um", "x_px", "y_px", "intensity", "area_px"):
        assert c in det
    res = runner.invoke(
        main, ["track", str(scene / "swim.tif"), "--out", str(tmp_path / "t"), "-q"]
    )
    assert res.exit_code == 0, res.output
    trk = pd.read_csv(tmp_path / "t" / "tracks_green.csv")
    assert list(trk.columns[:8]) == [
        "track_id",
        "frame",
        "x_um",
        "y_um",
        "x_px",
        "y_px",
        "intensity",
        "area_px",
    ]
    summary = json.loads((tmp_path / "t" / "summary.json").read_text())
    # the scene has no bleed-through: measured, nothing taken out
    assert summary["green_in_red"]["source"] == "measured"
    assert summary["green_in_red"]["applied"] == 0
    res = runner.invoke(
        main, ["split", str(scene / "swim.tif"), "--out", str(tmp_path / "s"), "-q"]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "s" / "red.tif").exists() and (tmp_path / "s" / "green.tif").exists()


def test_separate_channel_files(runner, scene, tmp_path):
    res = runner.invoke(
        main, ["split", str(scene / "swim.tif"), "--out", str(tmp_path / "s"), "-q"]
    )
    assert res.exit_code == 0
    res = runner.invoke(
        main,
        [
            "run",
            "--red",
            str(tmp_path / "s" / "red.tif"),
            "--green",
            str(tmp_path / "s" / "green.tif"),
            "--out",
            str(tmp_path / "r"),
            "--no-plots",
            "-q",
        ],
    )
    assert res.exit_code == 0, res.output
    a = pd.read_csv(tmp_path / "r" / "frames.csv")
    assert len(a) > 0


def test_inputs_are_not_modified(runner, scene, tmp_path):
    before = {p: p.stat().st_mtime_ns for p in Path(scene).iterdir()}
    runner.invoke(
        main, ["run", str(scene / "swim.tif"), "--out", str(tmp_path / "o"), "--no-plots", "-q"]
    )
    assert {p: p.stat().st_mtime_ns for p in Path(scene).iterdir()} == before


@pytest.mark.slow
def test_bench_tiny_scene_reports_figures(runner, tmp_path):
    out = tmp_path / "bench.json"
    res = runner.invoke(main, ["bench", "--scenes", "tiny", "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    scene = data["scenes"][0]
    for key in ("fps", "bare_pass_s", "ratio_to_bare", "peak_rss_mb", "stages_s", "import_s"):
        assert key in scene
    assert scene["bare_pass_s"] > 0 and scene["pipeline_s"] > scene["bare_pass_s"]
    assert 0.5 < scene["accuracy"]["body_recall"] <= 1.0
    assert "fps" in res.output and "tiny" in res.output


def test_bench_unknown_scene_exit_2(runner):
    res = runner.invoke(main, ["bench", "--scenes", "huge"])
    assert res.exit_code == 2 and "huge" in res.output


def test_console_script_exits_fast_without_losing_output(tmp_path):
    import subprocess
    import sys as _sys

    from bacttrack import __version__

    cmd = [_sys.executable, "-m", "bacttrack.cli"]
    # entry() leaves by os._exit: the output and the exit status must still come through
    res = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "Usage:" in res.stdout and "run" in res.stdout
    res = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and __version__ in res.stdout
    missing = tmp_path / "missing.tif"
    res = subprocess.run(
        [*cmd, "run", str(missing), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert res.stderr.strip().splitlines()[-1].endswith("no such file")
    assert not (tmp_path / "out").exists()
