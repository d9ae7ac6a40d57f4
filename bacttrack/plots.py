"""Figures of ``DIR/plots/``: angle histograms (line and polar), aligned fractions, mode
frequencies, run-time and speed distributions, and co-moving-frame trajectories.

Speed matters here (a run writes eight figures), so every figure is a
:class:`matplotlib.figure.Figure` on its own Agg canvas (no pyplot, no global backend
switch, no rcParams changes) with **fixed** axes positions: no constrained or tight layout
pass (it took a quarter of the figure time and forced a second draw). The canvas, its
text caches, the tick freezing (:func:`bacttrack._figures.freeze_ticks`, called once an
axes's limits are final), the garbage-collector pause and the PNG writer are in
:mod:`bacttrack._figures`; together they halve the CPU time with the same pixels. Drawing
is serialised by a module lock, so :func:`make_plots` may run in a worker thread (or process)
next to the table writers, and two plotting threads never touch matplotlib's shared font
caches at once. Mode colours come from :data:`bacttrack._schema.MODE_COLORS` (re-exported
here as :data:`MODE_COLORS`).
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from . import _figures
from ._figures import PNG_COMPRESS_LEVEL
from ._io import atomic_path
from ._schema import DEFAULT_FLOW, MODE_COLORS, PSI_MODES, ROW_MODES, SWIM_MODES, flow_normal
from ._schema import mode_rgb as mode_rgb
from .errors import ParameterError
from .stats import cluster_keys

if TYPE_CHECKING:  # matplotlib is imported on first use: importing this module stays cheap
    from matplotlib.figure import Figure

__all__ = [
    "FIGURES",
    "MODE_COLORS",
    "SUMMARY_FIGURES",
    "comoving_tracks",
    "make_plots",
    "mode_rgb",
    "plot_job",
    "save_figure",
]

#: Every figure :func:`make_plots` writes, in order.
FIGURES: tuple[str, ...] = (
    "theta_hist",
    "psi_hist",
    "angles_polar",
    "alignment",
    "modes",
    "run_times",
    "speeds",
    "trajectories",
)
#: ``which="summary"``: mode shares, aligned fractions and the θ histogram (the paper's
#: three headline results), the cheapest three to draw.
SUMMARY_FIGURES: tuple[str, ...] = ("modes", "alignment", "theta_hist")
#: Resolution of the PNGs: 6.4 × 4 in → 768 × 480 px, legible in a browser and a report.
DPI = 120

# matplotlib is not thread-safe (shared font and text-layout caches): one figure at a time.
_MPL_LOCK = threading.RLock()


# -------------------------------------------------------------------------------- save


def _new_figure(
    width_in: float, height_in: float, margins_in: tuple[float, float, float, float] | None
) -> tuple[Figure, list[float] | None]:
    """A figure on its own Agg canvas; ``margins_in`` (left, bottom, right, top) in inches
    give the position of a single axes as a figure fraction (fixed: no layout engine)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout=None)
    _figures.new_canvas(fig)
    if margins_in is None:
        return fig, None
    return fig, _rect(width_in, height_in, *margins_in)


def _rect(w: float, h: float, left: float, bottom: float, right: float, top: float) -> list:
    return [left / w, bottom / h, 1 - (left + right) / w, 1 - (bottom + top) / h]


def save_figure(
    fig: Figure,
    out_dir: str | os.PathLike,
    name: str,
    formats: Sequence[str] = ("png",),
    *,
    dpi: float = DPI,
) -> list[Path]:
    """Write ``fig`` to ``out_dir/name.<fmt>`` for each format, atomically.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        A figure with an Agg canvas (as the ``plot_*`` functions return).
    out_dir : path
        Folder (created).
    name : str
        File stem.
    formats : sequence of str
        Matplotlib formats, e.g. ``("png", "svg")``.
    dpi : float
        Resolution of raster formats.

    Returns
    -------
    list of Path
        The files written.
    """
    out_dir = Path(out_dir)
    paths = []
    for fmt in formats:
        path = out_dir / f"{name}.{fmt}"
        with _MPL_LOCK, _figures.gc_paused(), atomic_path(path) as tmp:
            if fmt == "png" and dpi == fig.dpi and hasattr(fig.canvas, "buffer_rgba"):
                _figures.write_png(fig, tmp)  # half of Pillow's encoding time
            else:
                extra = {"pil_kwargs": {"compress_level": PNG_COMPRESS_LEVEL}}
                fig.savefig(tmp, format=fmt, dpi=dpi, **(extra if fmt == "png" else {}))
        paths.append(path)
    return paths


# ------------------------------------------------------------------------------ helpers


# numpy masks, not DataFrame filters: ~40 small look-ups per run cost ~1 ms each in pandas
def _mask(table: pd.DataFrame, **eq) -> np.ndarray:
    sel = np.ones(len(table), dtype=bool)
    for k, v in eq.items():
        if k not in table.columns:
            return np.zeros(len(table), dtype=bool)
        sel &= table[k].to_numpy() == v
    return sel


def _rows(table: pd.DataFrame | None, **eq) -> pd.DataFrame:
    if table is None or len(table) == 0:
        return pd.DataFrame()
    return table.iloc[np.flatnonzero(_mask(table, **eq))]


def _cols(table: pd.DataFrame | None, cols: Sequence[str], **eq) -> dict[str, np.ndarray]:
    """The ``cols`` of the rows matching ``eq`` as arrays (empty where none match)."""
    if table is None or len(table) == 0 or not all(c in table.columns for c in cols):
        return {c: np.empty(0) for c in cols}
    sel = _mask(table, **eq)
    return {c: table[c].to_numpy()[sel] for c in cols}


def _first(table: pd.DataFrame | None, col: str, **eq) -> float:
    if table is None or len(table) == 0 or col not in table.columns:
        return float("nan")
    hit = np.flatnonzero(_mask(table, **eq))
    return float(table[col].to_numpy()[hit[0]]) if len(hit) else float("nan")


def _mode_label(mode: str, n: float, unit: str) -> str:
    return f"{mode} (n={int(n) if np.isfinite(n) else 0} {unit})"


def _n_cells(frames: pd.DataFrame) -> int:
    if len(frames) == 0 or "cell_id" not in frames.columns:
        return 0
    return len(frames.drop_duplicates(cluster_keys(frames)))


def _n_summary(frames: pd.DataFrame, runs: pd.DataFrame) -> str:
    return f"{_n_cells(frames)} cells, {len(runs)} runs, {len(frames)} frames"


def _angle_axis(ax, symbol: str) -> None:
    ax.set_xlim(-180, 180)
    _figures.set_ticks(ax.xaxis, np.arange(-180, 181, 45))
    ax.set_xlabel(f"{symbol} (deg) from flow direction")
    for lo, hi in ((-180, -135), (-45, 45), (135, 180)):
        ax.axvspan(lo, hi, color="0.93", zorder=0, lw=0)


# ---------------------------------------------------------------------------- figures


_HIST_COLUMNS = ("count", "bin_left_deg", "bin_right_deg", "density")


def plot_angle_hist(hist: pd.DataFrame, alignment: pd.DataFrame, angle: str, title: str) -> Figure:
    """Density of θ or ψ per mode as step lines (shaded: the aligned sectors)."""
    symbol = "θ" if angle == "theta" else "ψ"
    fig, rect = _new_figure(6.4, 4.0, (0.8, 0.55, 0.15, 0.35))
    ax = fig.add_axes(rect)
    _angle_axis(ax, symbol)
    pool = SWIM_MODES if angle == "theta" else PSI_MODES
    for mode in (*pool, "all"):
        h = _cols(hist, _HIST_COLUMNS, mode=mode)
        if not h["count"].sum():
            continue
        edges = np.append(h["bin_left_deg"], h["bin_right_deg"][-1])
        n = _first(alignment, "n_frames", mode=mode, angle=angle)
        ax.stairs(
            h["density"],
            edges,
            color=MODE_COLORS[mode],
            lw=2.4 if mode == "all" else 1.6,
            ls="--" if mode == "all" else "-",
            label=_mode_label(mode, n, "frames"),
        )
    ax.axhline(1 / 360, color="0.5", lw=0.8, ls=":", label="isotropic")
    ax.set_ylabel("density (1/deg)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="upper center", ncols=3, frameon=False)
    ax.set_title(title, fontsize=10, y=1.0)
    _figures.freeze_ticks(ax)
    return fig


def plot_angle_polar(theta_hist: pd.DataFrame, psi_hist: pd.DataFrame, title: str) -> Figure:
    """Polar histograms of θ and ψ, one closed step line per mode; 0° (flow) up, +90° to the
    right (the image turned by 180° so that the flow points up)."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator, NullFormatter

    fig, _ = _new_figure(9.0, 4.8, None)
    fig.subplots_adjust(left=0.05, right=0.76, bottom=0.06, top=0.84, wspace=0.3)
    counts: dict[str, dict[str, int]] = {}
    for i, (angle, hist) in enumerate((("theta", theta_hist), ("psi", psi_hist))):
        ax = fig.add_subplot(1, 2, i + 1, projection="polar")
        ax.set_theta_zero_location("N")
        ax.set_theta_direction(-1)
        pool = SWIM_MODES if angle == "theta" else PSI_MODES
        for mode in (*pool, "all"):
            n = _polar_steps(ax, _cols(hist, _HIST_COLUMNS, mode=mode), mode)
            if n:
                counts.setdefault(mode, {})[angle] = n
        # few unlabelled density rings: every tick of a polar axes is costly to make
        ax.yaxis.set_major_locator(MaxNLocator(4))
        ax.yaxis.set_major_formatter(NullFormatter())
        ax.set_title(
            "θ (motion)" if angle == "theta" else "ψ (body orientation P)",
            fontsize=10,
            pad=22,  # clear of the 0° label
            y=1.0,
        )
        _figures.freeze_polar_ticks(ax, labelsize=8)
    if counts:  # one legend for both panels: a mode may have frames in θ only (wrapped)
        handles = [
            Line2D(
                [],
                [],
                color=MODE_COLORS[m],
                lw=2.2 if m == "all" else 1.5,
                ls="--" if m == "all" else "-",
            )
            for m in counts
        ]
        labels = [
            f"{m} (θ {c.get('theta', 0)}, ψ {c['psi'] if 'psi' in c else '–'})"
            for m, c in counts.items()
        ]
        fig.legend(
            handles,
            labels,
            fontsize=8,
            frameon=False,
            loc="center left",
            bbox_to_anchor=(0.81, 0.5),
            title="frames per mode",
            title_fontsize=8,
        )
    fig.suptitle(f"{title}\ndensity per mode, 0° = flow direction", fontsize=10)
    return fig


def _polar_steps(ax, h: dict[str, np.ndarray], mode: str) -> int:
    n = int(h["count"].sum())
    if not n:
        return 0
    left = np.deg2rad(h["bin_left_deg"].astype(float))
    right = np.deg2rad(h["bin_right_deg"].astype(float))
    dens = h["density"].astype(float)
    ang = np.ravel(np.column_stack([left, right]))
    rad = np.repeat(dens, 2)
    ax.plot(
        np.append(ang, ang[0]),
        np.append(rad, rad[0]),
        color=MODE_COLORS[mode],
        lw=2.2 if mode == "all" else 1.5,
        ls="--" if mode == "all" else "-",
        label=f"{mode} (n={n})",
    )
    return n


def plot_alignment(alignment: pd.DataFrame, title: str) -> Figure:
    """Aligned fraction (|angle| < 45° or > 135°) per mode with 95 % CI, θ and ψ."""
    from matplotlib.patches import Patch

    fig, rect = _new_figure(6.4, 3.8, (0.95, 0.4, 0.15, 0.55))
    ax = fig.add_axes(rect)
    x = np.arange(len(ROW_MODES))
    for k, (angle, hatch) in enumerate((("theta", ""), ("psi", "//"))):
        a = pd.DataFrame({"mode": ROW_MODES}).merge(
            _rows(alignment, angle=angle), on="mode", how="left"
        )
        frac = 100 * a["aligned_fraction"].to_numpy(dtype=float)
        err = np.abs(100 * a[["ci_low", "ci_high"]].to_numpy(dtype=float).T - frac)
        ax.bar(
            x + (k - 0.5) * 0.38,
            np.nan_to_num(frac),
            width=0.36,
            hatch=hatch,
            color=[MODE_COLORS[m] for m in ROW_MODES],
            edgecolor="white",
            yerr=np.nan_to_num(err),
            capsize=3,
            ecolor="0.2",
        )
        for xi, fi, n in zip(x, frac, a["n_cells"].fillna(0), strict=True):
            ax.text(
                xi + (k - 0.5) * 0.38,
                1,
                "n/a" if not np.isfinite(fi) else f"{int(n)}",
                ha="center",
                va="bottom",
                fontsize=7,
                color="white" if fi > 8 else "k",
            )
    ax.axhline(50, color="0.4", ls="--", lw=0.8)
    ax.text(-0.62, 51, "isotropic", fontsize=7, color="0.4", ha="left", va="bottom")
    _figures.set_ticks(ax.xaxis, x, ROW_MODES)
    ax.set_xlim(-0.65, len(ROW_MODES) - 0.35)
    ax.set_ylim(0, 118)
    _figures.set_ticks(ax.yaxis, np.arange(0, 101, 20))
    ax.set_ylabel("aligned with flow (%)\n|angle| < 45° or > 135°")
    handles = [
        Patch(facecolor="0.55", edgecolor="white", label="θ (motion)"),
        Patch(facecolor="0.55", edgecolor="white", hatch="//", label="ψ (body, P)"),
    ]
    ax.legend(handles=handles, fontsize=8, frameon=False, loc="upper center", ncols=2)
    ax.set_title(
        f"{title}\n(numbers: cells; error bars: 95 % cluster-bootstrap CI)", fontsize=10, y=1.0
    )
    _figures.freeze_ticks(ax)
    return fig


def plot_modes(modes: pd.DataFrame, title: str) -> Figure:
    """Share of runs per mode (%) with 95 % CI, annotated with the run counts."""
    fig, rect = _new_figure(5.0, 3.6, (0.7, 0.4, 0.15, 0.55))
    ax = fig.add_axes(rect)
    modes = modes if modes is not None and len(modes) else pd.DataFrame(columns=["mode"])
    m = pd.DataFrame({"mode": SWIM_MODES}).merge(modes, on="mode", how="left")
    pct = pd.to_numeric(m.get("pct_runs"), errors="coerce").to_numpy(dtype=float)
    lo = m.get("pct_runs_ci_low", m.get("pct_runs")).to_numpy(dtype=float)
    hi = m.get("pct_runs_ci_high", m.get("pct_runs")).to_numpy(dtype=float)
    err = np.nan_to_num(np.abs(np.vstack([lo, hi]) - pct))
    x = np.arange(len(SWIM_MODES))
    ax.bar(
        x,
        np.nan_to_num(pct),
        color=[MODE_COLORS[k] for k in SWIM_MODES],
        yerr=err,
        capsize=4,
        ecolor="0.2",
    )
    top = np.fmax(np.nan_to_num(pct), np.nan_to_num(hi))
    for xi, p, n in zip(x, top, m["n_runs"].fillna(0), strict=True):
        ax.text(xi, p + 1.5, f"{int(n)} runs", ha="center", va="bottom", fontsize=8)
    _figures.set_ticks(ax.xaxis, x, SWIM_MODES)
    ax.set_ylabel("share of runs (%)")
    ax.set_ylim(0, max(100.0, float(np.nanmax(np.append(hi, 0))) + 10))
    ratio = _first(modes, "cw_pull_wrap_ratio", mode="all")
    ratio_txt = f"CW pull/wrapped = {ratio:.2f}" if np.isfinite(ratio) else "CW ratio n/a"
    ax.set_title(f"{title}\n{ratio_txt}", fontsize=10, y=1.0)
    _figures.freeze_ticks(ax)
    return fig


def plot_run_distribution(
    runs: pd.DataFrame, column: str, label: str, table: pd.DataFrame | None, title: str
) -> Figure:
    """Histogram (density, step) per run label and a box plot per mode of one runs column."""
    w, h = 8.4, 3.6
    fig, _ = _new_figure(w, h, None)
    ax_h = fig.add_axes(_rect(w, h, 0.7, 0.55, 3.45, 0.45))
    ax_b = fig.add_axes(_rect(w, h, 5.75, 0.55, 0.15, 0.45))
    values = pd.to_numeric(runs.get(column, pd.Series(dtype=float)), errors="coerce")
    mode = runs.get("mode", pd.Series("", index=runs.index)).astype(object)
    finite = values[np.isfinite(values)]
    edges = np.histogram_bin_edges(finite, bins=20) if len(finite) else np.linspace(0, 1, 2)
    data, names = [], []
    for m in SWIM_MODES:
        v = values[(mode == m).to_numpy()].dropna().to_numpy()
        if len(v) == 0:
            continue
        mean = _first(table, "mean", mode=m)
        ax_h.hist(
            v,
            bins=edges,
            density=True,
            histtype="step",
            lw=1.6,
            color=MODE_COLORS[m],
            label=f"{m} (n={len(v)}, mean {mean:.3g})",
        )
        data.append(v)
        names.append(m)
    ax_h.set_xlabel(label)
    ax_h.set_ylabel("density")
    if names:
        ax_h.legend(fontsize=8, frameon=False, loc="upper right")  # "best" costs a search
        bp = ax_b.boxplot(
            data, tick_labels=names, patch_artist=True, showfliers=False, medianprops={"color": "k"}
        )
        for patch, m in zip(bp["boxes"], names, strict=True):
            patch.set_facecolor(MODE_COLORS[m])
            patch.set_alpha(0.7)
    else:
        ax_h.text(0.5, 0.5, "no runs", transform=ax_h.transAxes, ha="center")
    ax_b.set_ylabel(label)
    ax_b.set_title("box: quartiles, whiskers 1.5 IQR", fontsize=8, y=1.0)
    fig.suptitle(title, fontsize=10, y=0.985)
    _figures.freeze_ticks(ax_h)
    _figures.freeze_ticks(ax_b)
    return fig


# ------------------------------------------------------------------------ trajectories


def comoving_tracks(frames: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """Each run's path in the co-moving frame, starting at the origin.

    Positions are the cumulative sum of v_rel · Δt (drift removed), with Δt from ``time_s``;
    missing velocities contribute nothing.

    Parameters
    ----------
    frames, runs : DataFrame
        frames.csv and runs.csv tables (optionally with a ``recording`` column).

    Returns
    -------
    DataFrame
        ``run_key, mode, n_frames, time_s, dx_um, dy_um`` (run_key = position of the run).
    """
    cols = ["run_key", "mode", "n_frames", "time_s", "dx_um", "dy_um"]
    if len(frames) == 0 or "run_id" not in frames.columns:
        return pd.DataFrame(columns=cols)
    rkeys = ["recording", "run_id"] if "recording" in frames.columns else ["run_id"]
    f = frames[frames["run_id"].notna()].sort_values([*rkeys, "frame"])
    if len(f) == 0:
        return pd.DataFrame(columns=cols)
    key = f.groupby(rkeys, sort=False).ngroup().to_numpy()
    t = pd.to_numeric(f["time_s"], errors="coerce").to_numpy(dtype=float)
    dt = np.diff(t, prepend=np.nan)
    dt[np.r_[True, key[1:] != key[:-1]]] = 0.0
    out = {"run_key": key, "time_s": t}
    for c, v in (("dx_um", "vx_um_s"), ("dy_um", "vy_um_s")):
        step = np.nan_to_num(pd.to_numeric(f[v], errors="coerce").to_numpy(dtype=float) * dt)
        out[c] = pd.Series(step).groupby(key).cumsum().to_numpy()
    res = pd.DataFrame(out)
    res["mode"] = _run_modes(f, runs, rkeys)
    res["n_frames"] = res.groupby("run_key")["run_key"].transform("size")
    return res[cols]


def _run_modes(f: pd.DataFrame, runs: pd.DataFrame, rkeys: list[str]) -> np.ndarray:
    if len(runs) and all(k in runs.columns for k in rkeys) and "mode" in runs.columns:
        lookup = runs[[*rkeys, "mode"]].drop_duplicates(rkeys).rename(columns={"mode": "_rm"})
        merged = f[rkeys].merge(lookup, on=rkeys, how="left")
        return merged["_rm"].astype(object).fillna("unknown").to_numpy()
    return f["mode"].astype(object).fillna("unknown").to_numpy()


def plot_trajectories(
    frames: pd.DataFrame,
    runs: pd.DataFrame,
    title: str,
    *,
    flow_dir: Sequence[float] = DEFAULT_FLOW,
    longest: int = 25,
) -> Figure:
    """Fig. 3A: the ``longest`` runs per mode in the co-moving frame from their start
    points (white circles), image orientation (y down), coloured by mode."""
    from matplotlib.collections import LineCollection

    tracks = comoving_tracks(frames, runs)
    fig, rect = _new_figure(5.6, 5.6, (0.75, 0.55, 0.15, 0.55))
    ax = fig.add_axes(rect)
    counts = {}
    # rows of one run are contiguous (comoving_tracks sorts them): slices, not groupby frames
    key = tracks["run_key"].to_numpy()
    xy = tracks[["dx_um", "dy_um"]].to_numpy(dtype=float)
    cuts = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
    by_run = {key[i]: xy[i:j] for i, j in zip(cuts[:-1], cuts[1:], strict=True)} if len(key) else {}
    for mode in (*SWIM_MODES, "unknown"):
        first = tracks[tracks["mode"] == mode].drop_duplicates("run_key")
        keys = first.sort_values("n_frames", ascending=False, kind="stable")["run_key"]
        keys = keys.head(longest).tolist()
        counts[mode] = len(keys)
        if keys:  # one collection per mode: far fewer artists than a line per run
            segs = [by_run[k] for k in keys]
            ax.add_collection(LineCollection(segs, colors=MODE_COLORS[mode], lw=1.0, alpha=0.85))
    ax.scatter([0], [0], s=40, facecolor="white", edgecolor="k", zorder=5)
    _flow_arrow(ax, flow_dir)
    handles = [
        ax.plot([], [], color=MODE_COLORS[m], lw=2, label=f"{m} ({counts[m]})")[0]
        for m in counts
        if counts[m]
    ]
    if handles:
        ax.legend(
            handles=handles,
            fontsize=8,
            frameon=False,
            loc="upper right",
            title=f"{longest} longest runs per mode",
            title_fontsize=8,
        )
    if not sum(counts.values()):
        ax.set_xlim(-10, 10)
        ax.set_ylim(-10, 10)
        ax.text(0, 3, "no runs", ha="center", color="0.4")
    else:
        ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.invert_yaxis()
    ax.set_xlabel("x − x₀ (µm), drift removed")
    ax.set_ylabel("y − y₀ (µm), drift removed")
    ax.set_title(
        f"{title}\nshown: {sum(counts.values())} runs from the start point (white circle)",
        fontsize=10,
        y=1.0,  # a fixed title position: no tick-label bbox search at every draw
    )
    _figures.freeze_ticks(ax)
    return fig


def _flow_arrow(ax, flow_dir: Sequence[float]) -> None:
    # in axes fractions (top left, clear of the legend) so that no data range can clip it;
    # the y axis is inverted, so the image direction (fx, fy) shows as (fx, -fy)
    f, _ = flow_normal(flow_dir)
    d = np.array([f[0], -f[1]]) * 0.05
    c = np.array([0.09, 0.89])
    ax.annotate(
        "",
        xy=tuple(c + d),
        xytext=tuple(c - d),
        xycoords="axes fraction",
        textcoords="axes fraction",
        arrowprops={"arrowstyle": "->", "color": "0.3", "lw": 1.5},
    )
    ax.text(0.16, 0.89, "flow", transform=ax.transAxes, va="center", fontsize=8, color="0.3")


# -------------------------------------------------------------------------------- driver


def _builders(frames, runs, tables, flow_dir) -> dict[str, Callable[[], Figure]]:
    title = _n_summary(frames, runs)
    return {
        "theta_hist": lambda: plot_angle_hist(
            tables.get("theta_hist"),
            tables.get("alignment"),
            "theta",
            f"θ (direction of motion): {title}",
        ),
        "psi_hist": lambda: plot_angle_hist(
            tables.get("psi_hist"),
            tables.get("alignment"),
            "psi",
            f"ψ (body orientation P): {title}",
        ),
        "angles_polar": lambda: plot_angle_polar(
            tables.get("theta_hist"), tables.get("psi_hist"), title
        ),
        "alignment": lambda: plot_alignment(tables.get("alignment"), title),
        "modes": lambda: plot_modes(tables.get("modes"), title),
        "run_times": lambda: plot_run_distribution(
            runs, "duration_s", "run time (s)", tables.get("run_times"), title
        ),
        "speeds": lambda: plot_run_distribution(
            runs, "speed_um_s", "run speed (µm/s)", tables.get("speeds"), title
        ),
        "trajectories": lambda: plot_trajectories(frames, runs, title, flow_dir=flow_dir),
    }


def _selected(which: str | Sequence[str]) -> tuple[str, ...]:
    if isinstance(which, str):
        if which == "all":
            return FIGURES
        if which == "summary":
            return SUMMARY_FIGURES
        names: Sequence[str] = (which,)
    else:
        names = tuple(which)
    unknown = [n for n in names if n not in FIGURES]
    if unknown:
        raise ParameterError(
            f"which: unknown figure(s) {', '.join(map(repr, unknown))}; use 'all', 'summary' "
            f"or names from {', '.join(FIGURES)}"
        )
    return tuple(names)


def make_plots(
    frames: pd.DataFrame,
    runs: pd.DataFrame,
    tables: dict[str, pd.DataFrame],
    out_dir: str | os.PathLike,
    *,
    which: str | Sequence[str] = "all",
    flow_dir: Sequence[float] = DEFAULT_FLOW,
    formats: Sequence[str] = ("png",),
    dpi: float = DPI,
    executor: cf.Executor | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[Path] | cf.Future:
    """Write the figures of one analysis to ``out_dir``.

    Each figure is built and drawn in turn; its PNG is encoded and written on a second
    thread meanwhile (zlib releases the GIL), and the cyclic garbage collector waits until
    the last figure is done.

    Parameters
    ----------
    frames, runs : DataFrame
        frames.csv and runs.csv tables (optionally with a ``recording`` column).
    tables : dict of str to DataFrame
        Output of :func:`bacttrack.stats.compute_stats` (without ``group_cols``).
    out_dir : path
        Folder for the figures (created, also when nothing is drawn).
    which : {'all', 'summary'} or sequence of str
        ``"all"``: :data:`FIGURES`; ``"summary"``: :data:`SUMMARY_FIGURES` (``modes``,
        ``alignment``, ``theta_hist``); or figure names.
    flow_dir : (float, float)
        Flow direction (x, y) in image coordinates, drawn on the trajectory plot.
    formats : sequence of str
        Matplotlib formats to write for every figure (``"png"``, ``"svg"``, ``"pdf"``).
    dpi : float
        Resolution of the PNGs.
    executor : concurrent.futures.Executor, optional
        When given, the work is submitted to it and a :class:`~concurrent.futures.Future`
        of the list of paths is returned at once, so that the caller can write its tables
        meanwhile. A thread pool is safe (drawing is serialised by a module lock); a
        process pool needs the arguments pickled (frames, runs and tables are; ``progress``
        must then be a module-level function such as ``print``, or None). Threads share
        the GIL with the table writers, so they overlap mostly file and zlib work; a
        process overlaps everything but starts an interpreter and imports matplotlib.
    progress : callable, optional
        Receives a one-line message when nothing is drawn.

    Returns
    -------
    list of Path or Future
        Every file written (``FIGURES`` order × formats); an empty list when the recording
        has no cells (no empty figures are written).

    Raises
    ------
    ParameterError
        Unknown figure name in ``which``.
    """
    names = _selected(which)
    if executor is not None:
        return executor.submit(
            make_plots,
            frames,
            runs,
            tables,
            out_dir,
            which=names,
            flow_dir=tuple(flow_dir),
            formats=tuple(formats),
            dpi=dpi,
            progress=progress,
        )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if _n_cells(frames) == 0:
        if progress is not None:
            progress("no cells: no figures written")
        return []
    builders = _builders(frames, runs, tables or {}, flow_dir)
    done: list[Path | cf.Future] = []
    # thousands of short-lived cycles: collect them afterwards; PNGs are encoded (zlib
    # releases the GIL) and written on a second thread while the next figure is built
    with _figures.gc_paused(), cf.ThreadPoolExecutor(1, "bacttrack-png") as encoder:
        for name in names:
            with _MPL_LOCK:
                fig = builders[name]()
                for fmt in formats:
                    if fmt == "png" and dpi == fig.dpi:
                        fig.canvas.draw()
                        rgba = np.asarray(fig.canvas.buffer_rgba())  # this figure's own
                        done.append(encoder.submit(_write_png, rgba, out_dir / f"{name}.png"))
                    else:
                        done += save_figure(fig, out_dir, name, (fmt,), dpi=dpi)
        return [p.result() if isinstance(p, cf.Future) else p for p in done]


def _write_png(rgba: np.ndarray, path: Path) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(_figures.png_bytes(rgba, software=_figures.software()))
    return path


def plot_job(
    frames: pd.DataFrame,
    runs: pd.DataFrame,
    tables: dict[str, pd.DataFrame],
    out_dir: str | os.PathLike,
    **options,
) -> Callable[[], list[Path]]:
    """:func:`make_plots` with its arguments bound, to call later or in another thread or
    process (the callable pickles). ``options`` are :func:`make_plots`'s keywords except
    ``executor``."""
    if "executor" in options:
        raise ParameterError("plot_job: pass the executor to make_plots, not to plot_job")
    _selected(options.get("which", "all"))  # fail now, not in the worker
    return functools.partial(make_plots, frames, runs, tables, out_dir, **options)
