"""The speed bench's bookkeeping (no timing is asserted: timing lives in benchmarks/)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile

from bacttrack import bench_speed as bs

ROOT = Path(__file__).resolve().parents[1]


def test_thread_model_reproduces_hand_computed_chunk_rounds():
    # 1 thread: detection 10 s (red, 20 chunks) + 6 s (green, 20 chunks), 4 s the rest.
    stages = {"detect_red": 10.0, "detect_green": 6.0, "link_red": 1.0}
    m = bs.thread_model(stages, {"red": 20, "green": 20}, analysis_1_s=20.0)
    assert m["serial_s"] == pytest.approx(4.0)
    # 2 cores: the channels side by side, one thread each -> the slower channel, 10 s
    assert m["predicted"]["2"]["analysis_s"] == pytest.approx(14.0)
    # 16 cores: 8 threads per channel -> ceil(20 / 8) = 3 rounds of 0.5 s (red)
    assert m["predicted"]["16"]["analysis_s"] == pytest.approx(4.0 + 3 * 0.5)
    assert m["amdahl_limit"] == pytest.approx(5.0)
    assert m["predicted"]["16"]["speedup"] < m["amdahl_limit"]


def test_chunk_counts_follow_the_blocks_of_the_default_parameters():
    # 512² frames: 4 Mpx chunks hold 16 frames; 300 frames = blocks of 200 + 100 frames
    scene = bs.SpeedScene("s", 512, 512, 300, 1, 0)
    assert bs.chunk_counts(scene) == {"red": 13 + 7, "green": 13 + 7}


def test_check_flags_each_target_by_its_direction():
    res = bs.check({"ratio_inprocess": 0.49, "long_fps": 59.0, "import_main_s": float("nan")})
    assert res["ratio_inprocess"]["pass"] is True
    assert res["long_fps"]["pass"] is False  # ">=" 60
    assert res["import_main_s"]["pass"] is False  # not measured does not pass
    assert set(res) == set(bs.SPEED_TARGETS)


def test_reference_pass_filters_every_plane(tmp_path, monkeypatch):
    stack = np.zeros((3, 2, 16, 16), np.uint16)
    path = tmp_path / "s.tif"
    tifffile.imwrite(path, stack, imagej=True, metadata={"axes": "TCYX"})
    calls = []
    import scipy.ndimage

    real = scipy.ndimage.gaussian_filter
    monkeypatch.setattr(
        scipy.ndimage,
        "gaussian_filter",
        lambda a, s, **kw: calls.append((a.shape, s)) or real(a, s, **kw),
    )
    assert bs.reference_pass_s(path) >= 0.0
    assert calls == [((16, 16), 1.0)] * 6  # 3 frames x 2 channels


def test_spawn_reports_the_childs_own_peak_rss():
    # a child that holds ~200 MB: its ru_maxrss, not this process's, is reported
    code = "import numpy as np; a = np.ones(200 * 2**20 // 8); print(a.sum())"
    res = bs.spawn([sys.executable, "-c", code])
    assert res["rc"] == 0
    assert 200 < res["peak_rss_mb"] < 2000
    with pytest.raises(RuntimeError, match="exit 3"):
        bs.spawn([sys.executable, "-c", "raise SystemExit(3)"])


def test_spawn_does_not_report_the_parents_memory_as_the_childs():
    # with vfork the child's ru_maxrss starts at the parent's high-water mark
    held = np.ones(400 * 2**20 // 8)
    code = "import time; time.sleep(0.2)"
    res = bs.spawn([sys.executable, "-c", code])
    assert held.sum() > 0
    assert res["peak_rss_mb"] < 200
    assert res["peak_tree_rss_mb"] < 200


def test_results_name_sits_beside_the_suite_file():
    assert bs.results_name("0.2.0") == "0.2.0-speed.json"
    assert bs.results_name("0.2.0", quick=True) == "0.2.0-speed-quick.json"


def _fake_result(version: str, ratio: float, fps: float, accuracy: float) -> dict:
    return {
        "version": version,
        "figures": {"ratio_inprocess": ratio, "ratio_process": 2 * ratio, "fps_inprocess": fps},
        "accuracy": {"frame_accuracy": accuracy},
    }


def test_versions_plot_draws_one_point_per_version(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import versions_plot
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    (tmp_path / "0.1.0-speed.json").write_text(json.dumps(_fake_result("0.1.0", 0.4, 200, 0.98)))
    (tmp_path / "0.1.0-speed-quick.json").write_text(json.dumps(_fake_result("x", 1, 1, 0)))
    (tmp_path / "0.1.0.json").write_text("{}")  # the suite's file: not read
    points = versions_plot.load_points(tmp_path)
    assert [p["label"] for p in points] == ["0.1.0"]
    assert points[0]["ms_per_frame"] == pytest.approx(5.0)
    assert points[0]["error"] == pytest.approx(0.02)
    # the shipped history is labelled as transcribed and carries its source
    hist = json.loads((ROOT / "benchmarks/results/0.0-history.json").read_text())
    assert "TRANSCRIBED" in hist["note"]
    assert all(e["source"] for e in hist["entries"])
    out = versions_plot.plot(points, tmp_path / "v.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not math.isnan(points[0]["error"])
