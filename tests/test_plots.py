"""Tests of bacttrack.plots: every figure is written, valid and not blank."""

from __future__ import annotations

import concurrent.futures as cf
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

from bacttrack import _figures, plots, stats
from bacttrack.errors import ParameterError
from bacttrack.params import StatsParams

SPEED = {"push": 25.0, "pull": 17.0, "wrapped": 14.0, "passive": 0.5}


def demo_data(n_cells: int = 40, seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Runs of swimming cells: push/pull nematically aligned with +y flow, wrapped isotropic."""
    rng = np.random.default_rng(seed)
    frames, runs = [], []
    run_id = 0
    for cell in range(n_cells):
        frame = 0
        for _ in range(rng.integers(1, 4)):
            mode = rng.choice(["push", "pull", "wrapped", "passive"], p=[0.4, 0.3, 0.25, 0.05])
            n = int(rng.integers(10, 60))
            kappa = 3.0 if mode in ("push", "pull") else 0.0
            heading = rng.vonmises(0, kappa) / 2 + np.pi * rng.integers(0, 2)
            heading = heading + np.cumsum(rng.normal(0, 0.05, n))
            # θ measured from +y: direction (−sin θ, cos θ) in image coordinates
            v = SPEED[mode] * np.stack([-np.sin(heading), np.cos(heading)], 1)
            v += rng.normal(0, 2, (n, 2))
            x = np.cumsum(v[:, 0]) * 0.01 + rng.uniform(0, 20)
            y = np.cumsum(v[:, 1]) * 0.01 + rng.uniform(0, 8)
            theta = np.rad2deg(np.arctan2(-v[:, 0], v[:, 1]))
            sign = {"push": 0.0, "pull": 180.0, "passive": 0.0}.get(mode, np.nan)
            psi = stats.wrap_deg(theta + sign)
            frames.append(
                pd.DataFrame(
                    {
                        "cell_id": cell,
                        "frame": frame + np.arange(n),
                        "time_s": (frame + np.arange(n)) / 100.0,
                        "x_um": x,
                        "y_um": y,
                        "flag_x_um": x,
                        "flag_y_um": y + 1.5,
                        "p_len_um": 1.5,
                        "vx_um_s": v[:, 0],
                        "vy_um_s": v[:, 1],
                        "speed_um_s": np.hypot(*v.T),
                        "mode": mode,
                        "run_id": run_id,
                        "theta_deg": theta,
                        "psi_deg": psi,
                    }
                )
            )
            runs.append(
                {
                    "run_id": run_id,
                    "cell_id": cell,
                    "mode": mode,
                    "start_frame": frame,
                    "end_frame": frame + n - 1,
                    "n_frames": n,
                    "duration_s": n / 100.0,
                    "speed_um_s": float(np.hypot(*v.T).mean()),
                    "mode_agreement": 1.0,
                }
            )
            run_id += 1
            frame += n + 5
    f = pd.concat(frames, ignore_index=True)
    f["run_id"] = f["run_id"].astype("Int64")
    return f, pd.DataFrame(runs)


@pytest.fixture(scope="module")
def demo():
    frames, runs = demo_data()
    tables = stats.compute_stats(frames, runs, params=StatsParams(n_bootstrap=200))
    return frames, runs, tables


@pytest.mark.slow
def test_make_plots_writes_valid_colourful_pngs(demo, tmp_path):
    frames, runs, tables = demo
    paths = plots.make_plots(frames, runs, tables, tmp_path / "plots", formats=("png",))
    names = {p.name for p in paths}
    for stem in (
        "theta_hist",
        "psi_hist",
        "angles_polar",
        "alignment",
        "modes",
        "run_times",
        "speeds",
        "trajectories",
    ):
        assert f"{stem}.png" in names
    for p in paths:
        assert p.exists() and p.stat().st_size > 1000
        if p.suffix == ".png":
            img = mpimg.imread(p)
            assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
            rgb = (img[..., :3] * 255).round().astype(np.int64)
            codes = rgb[..., 0] * 65536 + rgb[..., 1] * 256 + rgb[..., 2]
            assert len(np.unique(codes)) > 2, p.name
    assert not list((tmp_path / "plots").glob(".*part"))


def test_svg_output(demo, tmp_path):
    _, _, tables = demo
    fig = plots.plot_modes(tables["modes"], "t")
    (path,) = plots.save_figure(fig, tmp_path, "m", ("svg",))
    text = path.read_text()
    assert text.lstrip().startswith("<?xml") and "<svg" in text
    assert plots.MODE_COLORS["push"].lower() in text.lower()


def test_mode_colour_is_in_histogram(demo, tmp_path):
    frames, runs, tables = demo
    fig = plots.plot_angle_hist(tables["theta_hist"], tables["alignment"], "theta", "t")
    path = plots.save_figure(fig, tmp_path, "h", ("png",))[0]
    img = (mpimg.imread(path)[..., :3] * 255).round().astype(int)
    for mode in ("push", "pull", "wrapped"):
        rgb = np.array(plots.mode_rgb(mode))
        assert (np.abs(img - rgb).sum(axis=-1) < 12).sum() > 50, mode


def test_no_cells_writes_no_figures(tmp_path):
    frames, runs = demo_data(n_cells=1)
    frames, runs = frames.iloc[:0], runs.iloc[:0]
    tables = stats.compute_stats(frames, runs, params=StatsParams(n_bootstrap=10))
    said = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        paths = plots.make_plots(frames, runs, tables, tmp_path / "p", progress=said.append)
    assert paths == [] and list((tmp_path / "p").iterdir()) == []
    assert said and "no cells" in said[0]


def test_summary_subset_and_bad_name(demo, tmp_path):
    frames, runs, tables = demo
    paths = plots.make_plots(frames, runs, tables, tmp_path, which="summary")
    assert sorted(p.stem for p in paths) == sorted(plots.SUMMARY_FIGURES)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)
    with pytest.raises(ParameterError, match="which"):
        plots.make_plots(frames, runs, tables, tmp_path, which=["modes", "nope"])


def test_fixed_layout_keeps_every_label_inside(demo):
    """No layout engine runs, so the fixed axes positions must leave room for every tick
    label, axis label, title and legend: each visible text lies within the figure."""
    frames, runs, tables = demo
    for name, build in plots._builders(frames, runs, tables, (0.0, 1.0)).items():
        fig = build()
        assert fig.get_layout_engine() is None, name
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        w, h = fig.canvas.get_width_height()
        # an axes' tight bbox holds its drawn tick labels, axis labels, title and legend
        boxes = [ax.get_tightbbox(renderer) for ax in fig.axes]
        boxes += [t.get_window_extent(renderer) for t in fig.texts if t.get_text().strip()]
        boxes += [lg.get_window_extent(renderer) for lg in fig.legends]
        for bb in boxes:
            assert bb.x0 >= -1 and bb.y0 >= -1 and bb.x1 <= w + 1 and bb.y1 <= h + 1, (
                name,
                bb,
            )


def test_threads_give_the_same_pngs_as_serial(demo, tmp_path):
    frames, runs, tables = demo
    two = ("modes", "theta_hist")
    serial = plots.make_plots(frames, runs, tables, tmp_path / "s", which=two)
    with cf.ThreadPoolExecutor(2) as ex:
        futs = [
            plots.make_plots(frames, runs, tables, tmp_path / f"t{i}", which=two, executor=ex)
            for i in range(2)
        ]
        results = [f.result() for f in futs]
    for paths in results:
        assert [p.name for p in paths] == [p.name for p in serial]
        for p, q in zip(paths, serial, strict=True):
            assert p.read_bytes() == q.read_bytes(), p.name


def test_plot_job_pickles_and_runs(demo, tmp_path):
    frames, runs, tables = demo
    job = pickle.loads(pickle.dumps(plots.plot_job(frames, runs, tables, tmp_path, which="modes")))
    assert [p.name for p in job()] == ["modes.png"]
    with pytest.raises(ParameterError):
        plots.plot_job(frames, runs, tables, tmp_path, which="nope")


@pytest.mark.slow
def test_no_pyplot_and_no_backend_switch():
    code = (
        "import sys, matplotlib\n"
        "def use(*a, **k): raise AssertionError('matplotlib.use called')\n"
        "matplotlib.use = use\n"
        "from bacttrack import plots; from tests.test_plots import demo_data;"
        "from bacttrack import stats; from bacttrack.params import StatsParams;"
        "f, r = demo_data(n_cells=4); import tempfile;"
        "t = stats.compute_stats(f, r, params=StatsParams(n_bootstrap=10));"
        "plots.make_plots(f, r, t, tempfile.mkdtemp(), which='summary');"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'"
    )
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root, timeout=120)


def test_comoving_tracks_start_at_origin_and_integrate_velocity():
    frames, runs = demo_data(n_cells=3)
    tr = plots.comoving_tracks(frames, runs)
    first = tr.groupby("run_key").head(1)
    assert np.allclose(first[["dx_um", "dy_um"]], 0)
    r0 = frames[frames["run_id"] == 0]
    t0 = tr[tr["run_key"] == 0]
    expected = np.cumsum(np.r_[0, r0["vx_um_s"].to_numpy()[1:] * 0.01])
    assert np.allclose(t0["dx_um"], expected)
    assert set(tr["mode"]) <= set(plots.MODE_COLORS)


def test_mode_colors_are_distinct_hex():
    cols = [plots.MODE_COLORS[m] for m in ("push", "pull", "wrapped", "passive", "unknown")]
    assert len(set(cols)) == 5
    assert plots.mode_rgb("push") == (0, 0x72, 0xB2)


def test_polar_legend_lists_modes_without_psi(demo):
    """Wrapped cells have θ but no ψ: the one legend must still name them (it used to list
    the ψ panel's modes only)."""
    _, _, tables = demo
    fig = plots.plot_angle_polar(tables["theta_hist"], tables["psi_hist"], "t")
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert [lab.split()[0] for lab in labels] == ["push", "pull", "wrapped", "passive", "all"]
    assert "ψ –" in labels[2]


# ------------------------------------------------------------- speed machinery (_figures)


def _stock_pixels(build, monkeypatch) -> np.ndarray:
    """The figure ``build()`` makes, drawn the plain matplotlib way: the stock Agg canvas
    and renderer, matplotlib's own tick objects."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    with monkeypatch.context() as m:
        m.setattr(_figures, "new_canvas", FigureCanvasAgg)
        m.setattr(_figures, "freeze_ticks", lambda ax: None)
        m.setattr(_figures, "freeze_polar_ticks", _stock_polar_ticks)
        m.setattr(_figures, "set_ticks", _stock_set_ticks)
        fig = build()
        assert type(fig.canvas) is FigureCanvasAgg
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba()).copy()


def _stock_set_ticks(axis, locs, labels=None):
    axis.set_ticks(locs, labels)


def _stock_polar_ticks(ax, *, labelsize=None):
    if labelsize is not None:
        ax.xaxis.set_tick_params(labelsize=labelsize)


def test_fast_figures_have_the_stock_pixels(demo, monkeypatch):
    """Cached glyphs, frozen ticks and fixed tick locators change nothing that is drawn:
    every figure's pixels equal those of plain matplotlib (its own canvas and ticks)."""
    frames, runs, tables = demo
    _figures.clear_caches()
    for name, build in plots._builders(frames, runs, tables, (0.0, 1.0)).items():
        stock = _stock_pixels(build, monkeypatch)
        for _ in range(2):  # the second time from warm caches
            fig = build()
            fig.canvas.draw()
            fast = np.asarray(fig.canvas.buffer_rgba())
            assert fast.shape == stock.shape, name
            assert np.array_equal(fast, stock), (name, np.count_nonzero(fast != stock))


@pytest.mark.skipif(
    not _figures.renderer_class().supports_fast_text,
    reason="matplotlib before 3.11: the stock text path is used",
)
def test_cached_text_path_is_taken_and_reused(demo):
    """The fast text path must really run (a silent fallback would pass the pixel test):
    a figure fills the glyph cache, and the same figure again adds nothing to it."""
    import matplotlib

    if not matplotlib.__version__.startswith(_figures.VERIFIED_MATPLOTLIB):
        pytest.skip(f"cached text path is for matplotlib {_figures.VERIFIED_MATPLOTLIB}x")
    _, _, tables = demo
    _figures.clear_caches()
    fig = plots.plot_modes(tables["modes"], "t")
    fig.canvas.draw()
    assert _figures._fast_text
    n_glyphs, n_extents = len(_figures._glyphs), len(_figures._extents)
    assert n_glyphs > 20 and n_extents > 5
    fig = plots.plot_modes(tables["modes"], "t")
    fig.canvas.draw()
    assert (len(_figures._glyphs), len(_figures._extents)) == (n_glyphs, n_extents)


def test_frozen_ticks_are_the_locator_ticks_inside_the_limits():
    """freeze_ticks draws the locator's ticks within the view limits with the formatter's
    labels, leaves the data limits alone, and skips an axis with tick_params set."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(4, 3), dpi=100)
    _figures.new_canvas(fig)
    ax = fig.add_axes([0.2, 0.2, 0.7, 0.7])
    ax.plot([0.3, 7.7], [-1.0, 42.0])
    ax.tick_params(axis="y", labelsize=6)
    lim = ax.get_xlim(), ax.get_ylim()
    _figures.freeze_ticks(ax)
    assert (ax.get_xlim(), ax.get_ylim()) == lim
    # x: 0.3 - margin .. 7.7 + margin; AutoLocator steps of 1 or 2 within it
    texts = [t.get_text() for t in ax.texts]
    assert texts and all(float(t) == int(float(t)) for t in texts)
    values = [float(t) for t in texts]
    assert values == sorted(values) and min(values) >= lim[0][0] and max(values) <= lim[0][1]
    assert type(ax.xaxis.get_major_locator()).__name__ == "NullLocator"
    assert type(ax.yaxis.get_major_locator()).__name__ != "NullLocator"  # tick_params set
    (marks,) = [a for a in ax.get_children() if isinstance(a, Line2D) and a.get_marker() == 3]
    assert np.allclose(marks.get_xdata(), values)  # 3: TICKDOWN, the x axis's tick marks


def test_set_ticks_gives_fixed_positions_and_labels():
    from matplotlib.figure import Figure

    fig = Figure()
    _figures.new_canvas(fig)
    ax = fig.add_subplot()
    ax.set_xlim(-1, 5)
    _figures.set_ticks(ax.xaxis, [0, 2, 4], ["a", "b", "c"])
    assert ax.get_xlim() == (-1, 5)
    assert list(ax.get_xticks()) == [0, 2, 4]
    fig.canvas.draw()
    assert [t.get_text() for t in ax.get_xticklabels()] == ["a", "b", "c"]


def test_png_bytes_round_trip_and_errors(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 256, (7, 5, 4), dtype=np.uint8)  # odd sizes: no stride luck
    data = _figures.png_bytes(rgba, compress_level=1, software="bacttrack test")
    path = tmp_path / "x.png"
    path.write_bytes(data)
    with Image.open(path) as im:
        assert im.size == (5, 7) and im.mode == "RGBA"
        assert im.info.get("Software") == "bacttrack test"
        assert np.array_equal(np.asarray(im), rgba)
    with pytest.raises(ValueError, match="rgba"):
        _figures.png_bytes(rgba[..., :3])


def test_saved_png_is_the_drawn_canvas_at_the_figure_size(demo, tmp_path):
    """save_figure's own PNG writer: 6.4 × 4 in at 120 dpi is 768 × 480 px, and the file
    holds exactly the canvas pixels; another dpi goes through savefig and scales."""
    _, _, tables = demo
    fig = plots.plot_angle_hist(tables["theta_hist"], tables["alignment"], "theta", "t")
    (path,) = plots.save_figure(fig, tmp_path, "h")
    img = np.asarray(Image_open(path))
    assert img.shape == (480, 768, 4)
    assert np.array_equal(img, np.asarray(fig.canvas.buffer_rgba()))
    (small,) = plots.save_figure(fig, tmp_path, "h100", dpi=100)
    assert np.asarray(Image_open(small)).shape[:2] == (400, 640)


def Image_open(path):  # noqa: N802 - PIL's name, read fully so that the file is closed
    from PIL import Image

    with Image.open(path) as im:
        return im.copy()


def test_gc_paused_nests_and_restores():
    import gc
    import threading

    assert gc.isenabled()
    with _figures.gc_paused():
        assert not gc.isenabled()
        with _figures.gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # the outer block still holds it
    assert gc.isenabled()
    # two threads overlapping: on until both are out, then back on
    inside, release = threading.Event(), threading.Event()

    def hold():
        with _figures.gc_paused():
            inside.set()
            release.wait(5)

    t = threading.Thread(target=hold)
    t.start()
    inside.wait(5)
    with _figures.gc_paused():
        pass
    assert not gc.isenabled()  # the thread's block is still open
    release.set()
    t.join(5)
    assert gc.isenabled()
    gc.disable()
    try:  # a collector the caller turned off stays off
        with _figures.gc_paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_frozen_polar_ticks_label_every_45_degrees_and_keep_labelled_radii():
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    fig = Figure()
    _figures.new_canvas(fig)
    ax = fig.add_subplot(1, 2, 1, projection="polar")
    ax.plot(np.linspace(0, 2 * np.pi, 50), np.full(50, 3.0))
    ax.yaxis.set_major_formatter(NullFormatter())
    _figures.freeze_polar_ticks(ax, labelsize=8)
    assert [t.get_text() for t in ax.texts] == [f"{d}°" for d in range(0, 360, 45)]
    assert {t.get_fontsize() for t in ax.texts} == {8}
    assert len(ax.xaxis.get_major_locator()()) == 0  # no tick objects at draw
    # a polar axes with radius labels is not frozen: they would be lost
    other = fig.add_subplot(1, 2, 2, projection="polar")
    other.plot([0, 1], [1, 2])
    _figures.freeze_polar_ticks(other)
    assert not other.texts and len(other.xaxis.get_major_locator()()) == 8


def test_make_plots_background_png_writer_gives_save_figure_bytes(demo, tmp_path):
    """make_plots encodes on a second thread; its files equal save_figure's of the same
    figures, byte for byte, and an encoding error reaches the caller."""
    frames, runs, tables = demo
    paths = plots.make_plots(frames, runs, tables, tmp_path / "m", which=["modes", "alignment"])
    assert [p.name for p in paths] == ["modes.png", "alignment.png"]
    (direct,) = plots.save_figure(
        plots.plot_modes(tables["modes"], plots._n_summary(frames, runs)), tmp_path / "d", "modes"
    )
    assert paths[0].read_bytes() == direct.read_bytes()
    with pytest.MonkeyPatch.context() as m:
        m.setattr(_figures, "png_bytes", lambda *a, **k: 1 / 0)
        with pytest.raises(ZeroDivisionError):
            plots.make_plots(frames, runs, tables, tmp_path / "e", which="modes")
    assert not list((tmp_path / "e").iterdir())  # no file, no staging leftovers


def test_text_caches_follow_the_font_rcparams():
    """The caches outlive a figure: a string measured under one sans-serif font must be
    measured again when rcParams name another (the FontProperties are the same)."""
    import matplotlib as mpl
    from matplotlib.backends.backend_agg import RendererAgg
    from matplotlib.font_manager import FontProperties

    def extents(renderer_cls):
        return renderer_cls(100, 100, 100).get_text_width_height_descent(
            "iiii mmmm", FontProperties(size=10), False
        )

    widths = []
    for font in ("DejaVu Sans", "DejaVu Sans Mono"):
        with mpl.rc_context({"font.family": "sans-serif", "font.sans-serif": [font]}):
            cached = extents(_figures.renderer_class())
            assert np.allclose(cached, extents(RendererAgg)), font
            widths.append(cached[0])
    assert widths[0] != widths[1]


@pytest.mark.slow
@pytest.mark.parametrize("case", ["no runs", "push only", "one cell"])
def test_fast_figures_have_the_stock_pixels_on_sparse_data(case, monkeypatch):
    """As test_fast_figures_have_the_stock_pixels where axes are empty or nearly so (the
    frozen ticks then come from default or single-value limits)."""
    frames, runs = demo_data(n_cells=6, seed=2)
    if case == "no runs":
        frames = frames.assign(run_id=pd.array([pd.NA] * len(frames), dtype="Int64"))
        runs = runs.iloc[:0]
    elif case == "push only":
        frames, runs = frames[frames["mode"] == "push"], runs[runs["mode"] == "push"]
    else:
        frames, runs = frames[frames["cell_id"] == 0], runs[runs["cell_id"] == 0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. bootstrap on one cell
        tables = stats.compute_stats(frames, runs, params=StatsParams(n_bootstrap=20))
        for name, build in plots._builders(frames, runs, tables, (0.0, 1.0)).items():
            stock = _stock_pixels(build, monkeypatch)
            fig = build()
            fig.canvas.draw()
            assert np.array_equal(np.asarray(fig.canvas.buffer_rgba()), stock), (case, name)


def test_text_cache_keeps_each_dpi_apart():
    """A string laid out at one dpi must not lend its pixel positions to another dpi."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def pixels(dpi, canvas):
        fig = Figure(figsize=(2, 1), dpi=dpi)
        canvas(fig)
        fig.text(0.1, 0.4, "0.2 push (n=42)", fontsize=10)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba()).copy()

    _figures.clear_caches()
    pixels(100, _figures.new_canvas)
    assert np.array_equal(pixels(120, _figures.new_canvas), pixels(120, FigureCanvasAgg))


def test_freeze_ticks_leaves_shared_and_log_axes_to_matplotlib():
    from matplotlib.figure import Figure

    fig = Figure()
    _figures.new_canvas(fig)
    left, right = fig.subplots(1, 2, sharey=True)
    left.plot([0, 1], [0, 1])
    right.semilogx([1, 10], [0, 1])
    for ax in (left, right):
        _figures.freeze_ticks(ax)
    kinds = [type(a.get_major_locator()).__name__ for a in (left.xaxis, left.yaxis, right.xaxis)]
    assert kinds == ["NullLocator", "AutoLocator", "LogLocator"]
