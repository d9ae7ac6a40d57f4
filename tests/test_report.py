"""Tests of bacttrack.report: report.html of a run folder and of a batch folder."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
import warnings
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from bacttrack import report
from bacttrack.errors import InputError
from bacttrack.pipeline import run_recording
from bacttrack.synth import draw_recording, write_recording

VOID = {"meta", "img", "br", "hr", "input", "link", "source", "wbr", "col", "area"}


class Page(HTMLParser):
    """Collects images, runs-table rows, gallery entries; checks that tags nest."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.imgs: list[dict] = []
        self.runs_rows = 0
        self.cells: list[str] = []
        self.text: list[str] = []
        self._in_runs_body = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a)
        if tag == "table" and a.get("id") == "runs":
            self.stack.append("table#runs")
            return
        if tag == "tbody" and "table#runs" in self.stack:
            self._in_runs_body = True
        if tag == "tr" and self._in_runs_body:
            self.runs_rows += 1
        if tag == "div" and "cell" in (a.get("class") or "").split():
            self.cells.append(a.get("id", ""))
        if tag not in VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        if tag == "img":
            self.imgs.append(dict(attrs))

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        top = self.stack.pop() if self.stack else None
        if top == "table#runs":
            top = "table"
            self._in_runs_body = False
        if top != tag:
            self.errors.append(f"</{tag}> closes <{top}>")

    def handle_data(self, data):
        self.text.append(data)


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return page


def decode_img(src: str, base: Path) -> Image.Image:
    if src.startswith("data:"):
        head, data = src.split(",", 1)
        assert head.endswith(";base64"), head[:40]
        im = Image.open(io.BytesIO(base64.b64decode(data)))
    else:
        assert (base / src).is_file(), src
        im = Image.open(base / src)
    im.load()
    return im


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("report")
    rec = draw_recording(shape=(128, 128), n_frames=60, n_cells=5, seed=4)
    write_recording(rec, tmp / "s")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no drift data, third-party deprecations
        run_recording(tmp / "s.tif", tmp / "run")
    return tmp / "run"


@pytest.fixture(scope="module")
def written(run_dir) -> tuple[Path, Page]:
    path = report.write_report(run_dir)
    return path, parse(path)


def test_report_parses_and_images_load(run_dir, written):
    path, page = written
    assert path == run_dir / "report.html"
    assert not page.errors and not page.stack, (page.errors[:3], page.stack)
    assert page.imgs
    for img in page.imgs:
        im = decode_img(img["src"], run_dir)
        assert im.width > 0 and im.height > 0
    # every figure of plots/ is embedded
    n_png = len(list((run_dir / "plots").glob("*.png")))
    assert n_png > 0
    assert sum(i["src"].startswith("data:image/png") for i in page.imgs) == n_png


def test_runs_table_and_gallery_counts(run_dir, written):
    _, page = written
    runs = pd.read_csv(run_dir / "runs.csv")
    frames = pd.read_csv(run_dir / "frames.csv")
    assert len(runs) > 0
    assert page.runs_rows == len(runs)
    assert len(page.cells) == frames["cell_id"].nunique()
    # longest first: the first entry is the cell tracked in the most frames
    sizes = frames.groupby("cell_id").size()
    assert page.cells[0] == f"cell-{sizes.idxmax()}"


def test_gallery_cap_keeps_longest(run_dir, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    page = parse(report.write_report(d, max_cells=2))
    sizes = pd.read_csv(d / "frames.csv").groupby("cell_id").size()
    assert len(page.cells) == 2
    got = [int(c.removeprefix("cell-")) for c in page.cells]
    assert sorted(sizes[got], reverse=True) == sorted(sizes, reverse=True)[:2]
    assert "the 2 longest of" in "".join(page.text)


def test_crops_are_centred_on_the_body(run_dir, written):
    """In each crop the centre (the body per frames.csv) is far redder than the crop on
    average: the crops sit where the cells are, independently of how they were cut."""
    _, page = written
    strips = [i for i in page.imgs if i["src"].startswith("data:image/jpeg")]
    assert len(strips) == len(page.cells)
    n_crops = 0
    for img in strips:
        rgb = np.asarray(decode_img(img["src"], run_dir).convert("RGB"), dtype=float)
        size = rgb.shape[0]
        starts = range(0, rgb.shape[1], size + 2)  # the strip's 2 px gaps
        for c0 in starts:
            crop = rgb[:, c0 : c0 + size, 0]
            mid = size // 2
            centre = crop[mid - 1 : mid + 2, mid - 1 : mid + 2].mean()
            assert centre > crop.mean() + 40, (img["alt"], c0)
            n_crops += 1
    assert n_crops >= len(strips)


def test_quality_warnings_and_missing_recording(run_dir, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    summary = json.loads((d / "summary.json").read_text())
    summary["quality"] = {"warnings": ["bundle pairing below 50 % of frames"], "x": 1}
    summary["inputs"] = [{"path": str(tmp_path / "gone.tif")}]
    (d / "summary.json").write_text(json.dumps(summary))
    page = parse(report.write_report(d))
    text = "".join(page.text)
    assert "bundle pairing below 50 % of frames" in text
    assert "recording not found" in text and "gone.tif" in text
    assert not any(i["src"].startswith("data:image/jpeg") for i in page.imgs)
    assert len(page.cells) == pd.read_csv(d / "frames.csv")["cell_id"].nunique()


def test_report_names_the_durations_scaled_to_the_frame_rate(run_dir, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    summary = json.loads((d / "summary.json").read_text())
    summary["frame_rate_scaled"] = {"modes.velocity_window_frames": [5, 3]}
    (d / "summary.json").write_text(json.dumps(summary))
    text = "".join(parse(report.write_report(d)).text)
    assert "velocity_window_frames 5 → 3" in text
    summary["frame_rate_scaled"] = {}
    (d / "summary.json").write_text(json.dumps(summary))
    text = "".join(parse(report.write_report(d)).text)
    assert "velocity_window_frames 5 → 3" not in text and "durations scaled to it" in text


def test_report_without_quality_or_cells(run_dir, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    frames = pd.read_csv(d / "frames.csv")
    frames.iloc[:0].to_csv(d / "frames.csv", index=False)
    summary = json.loads((d / "summary.json").read_text())
    summary.pop("quality", None)  # a folder from before the self-check existed
    (d / "summary.json").write_text(json.dumps(summary))
    page = parse(report.write_report(d))
    text = "".join(page.text)
    assert "No quality checks recorded" in text
    assert "No cells were tracked" in text and not page.cells


def test_not_a_run_folder(tmp_path):
    with pytest.raises(InputError, match=re.escape(str(tmp_path))):
        report.write_report(tmp_path)
    with pytest.raises(InputError, match="not a folder"):
        report.write_report(tmp_path / "nope")
    assert not (tmp_path / "report.html").exists()


def test_pick_frames_covers_each_run():
    frames = np.arange(10, 70)
    runs = [(10, 19), (20, 49), (50, 69)]
    got = report.pick_frames(frames, runs, 6)
    assert len(got) == 6 and len(set(got)) == 6 and np.all(np.diff(got) > 0)
    for a, b in runs:
        assert ((got >= a) & (got <= b)).any()
    assert list(report.pick_frames(np.array([3, 4]), [], 6)) == [3, 4]


def test_batch_report(run_dir, tmp_path):
    out = tmp_path / "batch"
    (out / "summary" / "plots").mkdir(parents=True)
    shutil.copytree(run_dir, out / "c1" / "s")
    report.write_report(out / "c1" / "s")
    shutil.copy(run_dir / "plots" / "modes.png", out / "summary" / "plots" / "modes_by_c.png")
    (out / "batch.json").write_text(
        json.dumps(
            {
                "bacttrack_version": "x",
                "counts": {"done": 1, "skipped": 0, "failed": 1},
                "wall_time_s": 3.5,
                "conditions": [{"name": "c1", "n_recordings": 2, "drift": {"vx_um_s": 1.5}}],
            }
        )
    )
    pd.DataFrame([{"path": "c1/bad.tif", "stage": "open", "reason": "broken tiff"}]).to_csv(
        out / "failures.csv", index=False
    )
    modes = pd.read_csv(run_dir / "stats" / "modes.csv")
    modes.insert(0, "condition", "c1")
    modes.to_csv(out / "summary" / "modes.csv", index=False)
    pd.DataFrame(
        [{"condition": "c1", "recording": "c1/s", "folder": str(out / "c1" / "s")}]
    ).to_csv(out / "summary" / "recordings.csv", index=False)
    path = report.write_batch_report(out)
    assert path == out / "report.html"
    page = parse(path)
    assert not page.errors and not page.stack
    text = "".join(page.text)
    assert "broken tiff" in text and "c1/s" in text
    assert len(page.imgs) == 1
    assert decode_img(page.imgs[0]["src"], out).width > 0
    assert 'href="c1/s/report.html"' in path.read_text()
    with pytest.raises(InputError, match="not a `bacttrack batch` output folder"):
        report.write_batch_report(tmp_path / "c_missing")


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.skipif(_chromium() is None, reason="no chromium binary")
def test_report_renders_in_headless_chromium(written, tmp_path):
    path, page = written
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    url = path.resolve().as_uri()
    shot = tmp_path / "shot.png"
    subprocess.run(
        [_chromium(), *flags, f"--screenshot={shot}", "--window-size=1200,2000", url],
        check=True,
        capture_output=True,
        timeout=120,
    )
    img = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert img.shape == (2000, 1200)
    assert img.std() > 20  # a blank (or error) page is near-uniform
    dom = subprocess.run(
        [_chromium(), *flags, "--virtual-time-budget=5000", "--dump-dom", url],
        check=True,
        capture_output=True,
        text=True,
        timeout=120,
    ).stdout
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert m, "the page's load check did not run"
    assert int(m.group(1)) == int(m.group(2)) == len(page.imgs)


def test_stack_given_as_recording_or_path(run_dir, tmp_path):
    from bacttrack.pipeline import open_input

    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    tif = run_dir.parent / "s.tif"
    summary = json.loads((d / "summary.json").read_text())
    summary["inputs"] = [{"path": str(tmp_path / "moved.tif")}]  # the recording moved
    (d / "summary.json").write_text(json.dumps(summary))
    with open_input(tif) as rec:
        page = parse(report.write_report(d, stack=rec))
        assert rec.red[0].shape == (128, 128)  # the caller's recording is left open
    n_strips = sum(i["src"].startswith("data:image/jpeg") for i in page.imgs)
    assert n_strips == len(page.cells) > 0
    page = parse(report.write_report(d, stack=tif))
    assert sum(i["src"].startswith("data:image/jpeg") for i in page.imgs) == n_strips
    with pytest.raises(InputError):
        report.write_report(d, stack=tmp_path / "moved.tif")
