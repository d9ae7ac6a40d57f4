"""The Agg canvas, text caches and PNG writer behind :mod:`bacttrack.plots`.

Where a run's figure time went (cProfile of ``make_plots`` on a 90-cell recording,
matplotlib 3.11): text about a third (every draw lays out and rasterises each string glyph
by glyph, re-running the font's hinting at every glyph), tick objects a fifth, the cyclic
garbage collector a fifth (matplotlib builds thousands of short-lived reference cycles, and
every collection also walks the caller's tables), PNG encoding a tenth. So:

* :func:`new_canvas` gives a figure an Agg canvas whose renderer keeps each glyph's bitmap
  (keyed by font, size, dpi, angle and its 1/64-pixel phase, so that the pixels are exactly
  the stock renderer's), each string's glyph layout and each string's extent. The caches
  are per process and bounded; a run's tick labels, mode names and digits repeat within
  and across figures. On a matplotlib other than :data:`VERIFIED_MATPLOTLIB`, where it
  lacks the private text API relied on, or where that API fails, the canvas falls back to
  the stock ``draw_text``.
* :func:`freeze_ticks` turns an axes's ticks, once its limits are final, into one marker
  line and plain texts per axis at the same places (:func:`freeze_polar_ticks`: grid
  spokes, rings and angle labels of a polar axes; :func:`set_ticks` sets fixed ticks
  without making tick objects);
* :func:`gc_paused` holds the cyclic collector off while figures are built and drawn
  (reference counting still frees most objects; the cycles are collected afterwards).
* :func:`write_png` encodes the canvas's RGBA buffer itself: no filter, zlib level 1
  (half of Pillow's time at about the same size; zlib releases the GIL, so a table writer
  beside it keeps running).
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "clear_caches",
    "freeze_polar_ticks",
    "freeze_ticks",
    "gc_paused",
    "new_canvas",
    "png_bytes",
    "set_ticks",
    "write_png",
]

#: zlib level of the PNGs: 1 with no row filter is half of Pillow's time at level 3, and a
#: run's eight files are as large (519 vs 515 kB for 90 cells).
PNG_COMPRESS_LEVEL = 1
# cache bounds (entries); a glyph bitmap is ~100 bytes, a 90-cell run's eight figures use
# about 1,000 glyphs, 130 strings
_MAX_GLYPHS = 50_000
_MAX_STRINGS = 10_000
#: matplotlib minor version the cached text path was checked against, pixel for pixel
#: (``tests/test_plots.py``); other versions draw text the stock way
VERIFIED_MATPLOTLIB = "3.11."

_glyphs: dict[tuple, tuple[np.ndarray, int, int]] = {}
_layouts: dict[tuple, list[tuple]] = {}
_extents: dict[tuple, tuple[float, float, float]] = {}
_fast_text = True  # set False for good when the private text API is missing or fails


def clear_caches() -> None:
    """Forget every cached glyph, layout and extent (tests, or to free their memory)."""
    _glyphs.clear()
    _layouts.clear()
    _extents.clear()


def _put(cache: dict, key, value, limit: int):
    if len(cache) >= limit:
        cache.clear()  # crude but bounded; a run's working set refills it at once
    cache[key] = value
    return value


def _renderer_class():
    """RendererAgg with cached text, built on first use (matplotlib imports lazily)."""
    import matplotlib as mpl
    from matplotlib import ft2font
    from matplotlib.backends.backend_agg import RendererAgg, get_hinting_flag
    from matplotlib.font_manager import get_font

    supported = all(hasattr(ft2font.FT2Font, a) for a in ("_layout", "_render_glyph"))
    supported &= hasattr(ft2font, "RenderMode") and hasattr(RendererAgg, "_prepare_font")
    # private API: only on the minor version whose pixels the tests compared
    supported &= mpl.__version__.startswith(VERIFIED_MATPLOTLIB)

    class _TextCachingRenderer(RendererAgg):
        def __init__(self, width, height, dpi):
            super().__init__(width, height, dpi)
            # what else decides a string's font and shape: read once per figure
            self._rc_key = (get_hinting_flag(), *_font_rc(mpl))

        def get_text_width_height_descent(self, s, prop, ismath):
            if ismath:
                return super().get_text_width_height_descent(s, prop, ismath)
            key = (s, hash(prop), self.dpi, self._rc_key)
            hit = _extents.get(key)
            if hit is None:
                hit = _put(
                    _extents,
                    key,
                    tuple(super().get_text_width_height_descent(s, prop, ismath)),
                    _MAX_STRINGS,
                )
            return hit

        def _get_font_height_metrics(self, prop):
            # Text._get_layout asks a renderer for these (3.11) before reading the font's
            # OS/2 or hhea table itself at every layout: the same numbers, once per font
            key = ("height", hash(prop), self.dpi, self._rc_key)
            hit = _extents.get(key)
            if hit is None:
                hit = _put(_extents, key, _font_height_metrics(prop, self.dpi), _MAX_STRINGS)
            return hit

        def draw_text(self, gc, x, y, s, prop, angle, ismath=False, mtext=None):
            global _fast_text
            plain = not ismath and (
                mtext is None
                or not (
                    getattr(mtext, "get_fontfeatures", lambda: None)()
                    or getattr(mtext, "get_language", lambda: None)()
                )
            )
            if not (supported and _fast_text and plain):
                return super().draw_text(gc, x, y, s, prop, angle, ismath, mtext)
            try:
                drawn = self._draw_cached_text(gc, x, y, s, prop, angle)
            except Exception:  # a private API changed: the stock path from now on
                _fast_text = False
                drawn = False
            if not drawn:
                super().draw_text(gc, x, y, s, prop, angle, ismath, mtext)

        def _draw_cached_text(self, gc, x, y, s, prop, angle) -> bool:
            # what RendererAgg.draw_text does, with each glyph's bitmap rendered once per
            # (font, size, dpi, angle, 1/64-px phase): the pixels stay the stock ones
            flags = get_hinting_flag()
            size = prop.get_size_in_points()
            font = self._prepare_font(prop)
            font_key = (_face(font), size, self.dpi, self._rc_key)  # positions in pixels
            # glyphs by font file, not font object: matplotlib keeps one object per font
            # and thread (get_font), and a cache holding them would keep every thread's
            items = _layouts.get((s, font_key))
            if items is None:
                items = [
                    (_face(it.ft_object), it.glyph_index, it.x, it.y)
                    for it in font._layout(s, flags=flags)
                ]
                if any(face[1] for face, *_ in items):  # a face of a collection file
                    return False
                _put(_layouts, (s, font_key), items, _MAX_STRINGS)
            cos = math.cos(math.radians(angle))
            sin = math.sin(math.radians(angle))
            aa = bool(gc.get_antialiased())
            height = self.height
            for face, index, dx, dy in items:  # dy is upwards, as FreeType's y
                px = round(0x40 * (x + dx * cos - dy * sin))
                py = round(0x40 * (height - y + dx * sin + dy * cos))
                key = (face, index, angle, px % 64, py % 64, aa, font_key)
                glyph = _glyphs.get(key)
                if glyph is None:
                    ft = get_font(face[0])  # this thread's object for the file
                    glyph = _put(
                        _glyphs,
                        key,
                        _render_glyph(ft, index, size, self.dpi, cos, sin, px, py, aa, flags),
                        _MAX_GLYPHS,
                    )
                buf, left, top = glyph
                self._renderer.draw_text_image(
                    buf, left + px // 64, int(height) - (top + py // 64) + buf.shape[0], 0, gc
                )
            return True

    def _render_glyph(ft, index, size, dpi, cos, sin, px, py, aa, flags):
        ft.set_size(size, dpi)
        rot = (0x10000 * np.array([[cos, -sin], [sin, cos]])).round().astype(int)
        ft._set_transform(rot, [px % 64, py % 64])  # the integer pixels are added when drawn
        mode = ft2font.RenderMode.NORMAL if aa else ft2font.RenderMode.MONO
        bitmap = ft._render_glyph(index, flags, mode)
        buf = np.array(bitmap.buffer, dtype=np.uint8, copy=True)
        if not aa:
            buf *= 0xFF
        return buf, int(bitmap.left), int(bitmap.top)

    _TextCachingRenderer.supports_fast_text = supported
    return _TextCachingRenderer


def _font_height_metrics(prop, dpi: float) -> tuple:
    """(ascent, descent, line gap) in pixels from the font's OS/2 or hhea table, as
    matplotlib.text.Text._get_layout computes them; (None, None, None) without either."""
    from matplotlib.font_manager import fontManager, get_font

    font = get_font(fontManager._find_fonts_by_props(prop))
    for table_name, gap_key, ascent_key, descent_key in (
        ("OS/2", "sTypoLineGap", "sTypoAscender", "sTypoDescender"),
        ("hhea", "lineGap", "ascent", "descent"),
    ):
        table = font.get_sfnt_table(table_name)
        if table is None:
            continue
        scale = 1 / font.get_sfnt_table("head")["unitsPerEm"] * prop.get_size_in_points() * dpi / 72
        return table[ascent_key] * scale, -table[descent_key] * scale, table[gap_key] * scale
    return None, None, None


def _font_rc(mpl) -> tuple:
    # settings that change a FontProperties' font file (as font_manager.findfont reads
    # them), glyph shapes or advances
    rc = mpl.rcParams
    families = ("serif", "sans-serif", "cursive", "fantasy", "monospace")
    return (
        *(tuple(rc[f"font.{f}"]) for f in families),
        rc["text.hinting_factor"],
        rc["text.kerning_factor"],
        rc["text.antialiased"],
    )


def _face(font) -> tuple:
    return font.fname, getattr(font, "face_index", 0)


_renderer_lock = threading.Lock()
_renderer_cls = None


def renderer_class():
    """The text-caching RendererAgg subclass (created once)."""
    global _renderer_cls
    with _renderer_lock:
        if _renderer_cls is None:
            _renderer_cls = _renderer_class()
    return _renderer_cls


def _canvas_class():
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    class Canvas(FigureCanvasAgg):
        """FigureCanvasAgg drawing with the text-caching renderer."""

        def get_renderer(self):
            w, h = self.figure.bbox.size
            key = w, h, self.figure.dpi
            if self._lastKey != key or not isinstance(self.renderer, renderer_class()):
                self.renderer = renderer_class()(w, h, self.figure.dpi)
                self._lastKey = key
            return self.renderer

    return Canvas


_canvas_cls = None


def new_canvas(figure: Figure):
    """Attach the text-caching Agg canvas to ``figure`` and return it."""
    global _canvas_cls
    if _canvas_cls is None:
        _canvas_cls = _canvas_class()
    return _canvas_cls(figure)


# ------------------------------------------------------------------------------ gc pause

_gc_lock = threading.Lock()
_gc_depth = 0
_gc_was_enabled = False


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Hold the cyclic garbage collector off inside the block (nestable, thread-safe: the
    collector comes back when the last block ends, and only if it was on at the first)."""
    global _gc_depth, _gc_was_enabled
    with _gc_lock:
        if _gc_depth == 0:
            _gc_was_enabled = gc.isenabled()
            gc.disable()
        _gc_depth += 1
    try:
        yield
    finally:
        with _gc_lock:
            _gc_depth -= 1
            if _gc_depth == 0 and _gc_was_enabled:
                gc.enable()


# ----------------------------------------------------------------------------------- png


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def png_bytes(
    rgba: np.ndarray, *, compress_level: int = PNG_COMPRESS_LEVEL, software: str = ""
) -> bytes:
    """A PNG (8-bit RGBA, no row filter) of an image.

    Parameters
    ----------
    rgba : (H, W, 4) uint8 ndarray
        The pixels, top row first.
    compress_level : int
        zlib level, 0–9.
    software : str
        Text of a ``Software`` chunk (omitted when empty).

    Returns
    -------
    bytes
    """
    h, w, c = rgba.shape
    if c != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"rgba: expected an (H, W, 4) uint8 array, got {rgba.shape} {rgba.dtype}")
    rows = np.zeros((h, 1 + 4 * w), np.uint8)  # filter byte 0 (none) before each row
    rows[:, 1:] = rgba.reshape(h, 4 * w)
    head = struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)
    parts = [b"\x89PNG\r\n\x1a\n", _chunk(b"IHDR", head)]
    if software:
        parts.append(_chunk(b"tEXt", b"Software\0" + software.encode("latin-1", "replace")))
    parts += [_chunk(b"IDAT", zlib.compress(rows.data, compress_level)), _chunk(b"IEND", b"")]
    return b"".join(parts)


def write_png(
    fig: Figure, path: str | os.PathLike, *, compress_level: int = PNG_COMPRESS_LEVEL
) -> None:
    """Draw ``fig`` on its Agg canvas and write it to ``path`` as a PNG (its own dpi)."""
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    with open(path, "wb") as fh:
        fh.write(png_bytes(rgba, compress_level=compress_level, software=software()))


def software() -> str:
    """The PNGs' ``Software`` text."""
    import matplotlib as mpl

    return f"bacttrack (matplotlib {mpl.__version__})"


# --------------------------------------------------------------------------------- ticks


def set_ticks(axis, locs, labels=None) -> None:
    """``Axes.set_xticks(locs, labels)`` without making the tick objects now (it makes one
    per location at once; :func:`freeze_ticks` then needs none) and without widening the
    view limits."""
    from matplotlib.ticker import FixedFormatter, FixedLocator

    axis.set_major_locator(FixedLocator(np.asarray(locs, dtype=float)))
    if labels is not None:
        axis.set_major_formatter(FixedFormatter([str(lab) for lab in labels]))


def freeze_ticks(ax) -> None:
    """Replace the major ticks of a rectangular axes by one marker line and plain texts per
    axis, at the positions and with the labels its locator and formatter give now.

    A matplotlib tick is five artists (two marks, a grid line, two labels) made at every
    draw; a figure's ~25 cost a fifth of its time. Call this when the limits are final.
    The marks, labels and axis-label position are those the stock axis would draw (same
    transforms, sizes and colours from rcParams; the axis label placed from the labels'
    extents as :class:`matplotlib.axis.Axis` does). An axis is left as it is where the
    stock one draws more than that or places its label with others: minor ticks, ticks on
    the top or right, an offset or scale text, tick parameters set on it, a shared axis, a
    non-linear scale.
    """
    import matplotlib as mpl

    if ax.get_aspect() != "auto":
        ax.apply_aspect()  # e.g. equal aspect on data limits: the limits change here
    renderer = ax.figure.canvas.get_renderer()
    for axis in (ax.xaxis, ax.yaxis):
        _freeze_axis(ax, axis, renderer, mpl.rcParams)


# what an axis's tick keywords are before any tick_params() call (rcParams defaults)
_STOCK_TICK_KW = {
    "gridOn": False,
    "tick1On": True,
    "tick2On": False,
    "label1On": True,
    "label2On": False,
}


def _freeze_axis(ax, axis, renderer, rc) -> None:
    from matplotlib import markers, transforms
    from matplotlib.lines import Line2D
    from matplotlib.ticker import NullLocator

    x = axis.axis_name == "x"
    name = "xtick" if x else "ytick"
    far_side = ("top", "labeltop") if x else ("right", "labelright")
    if (
        not axis.get_visible()
        or any(rc[f"{name}.{k}"] for k in far_side)
        or rc[f"{name}.minor.visible"]
        or rc[f"{name}.direction"] != "out"
        or len(axis.get_minor_locator()())
        or getattr(axis, "_major_tick_kw", _STOCK_TICK_KW) != _STOCK_TICK_KW  # tick_params()
        or len((ax.get_shared_x_axes() if x else ax.get_shared_y_axes()).get_siblings(ax)) > 1
        or axis.get_scale() != "linear"
    ):
        return
    lo, hi = sorted(axis.get_view_interval())
    locs = np.asarray(axis.get_major_locator()(), dtype=float)
    formatter = axis.get_major_formatter()
    labels = formatter.format_ticks(locs)
    if formatter.get_offset():
        return
    tol = 1e-10 * max(abs(lo), abs(hi), hi - lo)  # as the axis's "interval contains close"
    keep = (locs >= lo - tol) & (locs <= hi + tol)
    locs = locs[keep]
    labels = [lab for lab, k in zip(labels, keep, strict=True) if k]
    size, pad = rc[f"{name}.major.size"], rc[f"{name}.major.pad"]
    color = rc[f"{name}.color"]
    labelcolor = rc[f"{name}.labelcolor"]
    labelcolor = color if labelcolor == "inherit" else labelcolor
    zorder = axis.get_zorder()
    axis.set_major_locator(NullLocator())
    axis.set_minor_locator(NullLocator())
    if not len(locs):
        return
    if x:
        mark_tf = ax.get_xaxis_transform(which="tick1")
        text_tf, va, ha = ax.get_xaxis_text1_transform(size + pad)
        xy, marker = (locs, np.zeros_like(locs)), markers.TICKDOWN
    else:
        mark_tf = ax.get_yaxis_transform(which="tick1")
        text_tf, va, ha = ax.get_yaxis_text1_transform(size + pad)
        xy, marker = (np.zeros_like(locs), locs), markers.TICKLEFT
    marks = Line2D(
        *xy,
        linestyle="none",
        marker=marker,
        markersize=size,
        markeredgewidth=rc[f"{name}.major.width"],
        color=color,
        markeredgecolor=color,
        transform=mark_tf,
        clip_on=False,
        zorder=zorder,
    )
    ax.add_artist(marks)  # not add_line: the marks must not change the data limits
    texts = []
    for loc, label in zip(locs, labels, strict=True):
        t = ax.text(
            *((loc, 0) if x else (0, loc)),
            label,
            transform=text_tf,
            va=va,
            ha=ha,
            fontsize=rc[f"{name}.labelsize"],
            color=labelcolor,
            clip_on=False,
            zorder=zorder,
        )
        texts.append(t)
    # the axis label clear of the tick labels by labelpad, as Axis._update_label_position
    dpi = ax.figure.dpi
    spine = ax.spines["bottom" if x else "left"].get_window_extent(renderer)
    box = transforms.Bbox.union([t.get_window_extent(renderer) for t in texts] + [spine])
    frame = ax.get_window_extent(renderer)
    off_pt = ((frame.y0 - box.y0) if x else (frame.x0 - box.x0)) * 72 / dpi + axis.labelpad
    shift = transforms.ScaledTranslation(
        0 if x else -off_pt / 72, -off_pt / 72 if x else 0, ax.figure.dpi_scale_trans
    )
    axis.set_label_coords(*((0.5, 0) if x else (0, 0.5)), transform=ax.transAxes + shift)


def freeze_polar_ticks(ax, *, labelsize: float | str | None = None) -> None:
    """:func:`freeze_ticks` for a full-circle polar axes whose ticks show no marks (polar
    axes hide them): per tick, the stock grid spoke or ring and the angle label, placed as
    :class:`matplotlib.projections.polar.ThetaTick` places it (14 pt out along the angle).
    Radius labels must be empty (a NullFormatter); otherwise the axes is left as it is.
    ``labelsize``: of the angle labels (default: rcParams ``xtick.labelsize``)."""
    import matplotlib as mpl
    from matplotlib import transforms
    from matplotlib.ticker import NullLocator

    rc = mpl.rcParams
    theta, radius = ax.xaxis, ax.yaxis
    lo, hi = ax.get_xlim()
    full = np.isclose(abs(hi - lo), 2 * np.pi)
    stock_kw = {**_STOCK_TICK_KW, "tick1On": False, "gridOn": True}
    if not full or any(
        getattr(a, "_major_tick_kw", None) != stock_kw or len(a.get_minor_locator()())
        for a in (theta, radius)
    ):
        return
    r_locs = np.asarray(radius.get_major_locator()(), dtype=float)
    if any(radius.get_major_formatter().format_ticks(r_locs)):
        return
    t_locs = np.asarray(theta.get_major_locator()(), dtype=float)
    t_labels = theta.get_major_formatter().format_ticks(t_locs)
    keep = _inside(t_locs, *sorted(theta.get_view_interval()))
    t_locs, t_labels = t_locs[keep], [lab for lab, k in zip(t_labels, keep, strict=True) if k]
    r_locs = r_locs[_inside(r_locs, *sorted(radius.get_view_interval()))]
    zorder = theta.get_zorder()
    grid = {
        "color": rc["grid.color"],
        "linestyle": rc["grid.linestyle"],
        "linewidth": rc["grid.linewidth"],
        "alpha": rc["grid.alpha"],
        "zorder": zorder,
    }
    theta.set_major_locator(NullLocator())
    radius.set_major_locator(NullLocator())
    text_tf = ax.get_xaxis_text1_transform(0)[0]
    pad_pt = rc["xtick.major.pad"] + rc["xtick.major.size"] + 7  # ThetaTick's padding
    dpi_tf = ax.figure.dpi_scale_trans
    direction, offset = ax.get_theta_direction(), ax.get_theta_offset()
    for loc, label in zip(t_locs, t_labels, strict=True):
        _grid_line(ax, [loc, loc], [0, 1], ax.get_xaxis_transform(which="grid"), grid)
        a = loc * direction + offset
        shift = transforms.ScaledTranslation(
            pad_pt * np.cos(a) / 72, pad_pt * np.sin(a) / 72, dpi_tf
        )
        ax.text(
            loc,
            0,
            label,
            transform=text_tf + shift,
            va="center",
            ha="center",
            rotation_mode="anchor",
            fontsize=rc["xtick.labelsize"] if labelsize is None else labelsize,
            color=_label_color(rc, "xtick"),
            clip_on=False,
            zorder=zorder,
        )
    for loc in r_locs:
        _grid_line(ax, [0, 1], [loc, loc], ax.get_yaxis_transform(which="grid"), grid)


def _inside(locs: np.ndarray, lo: float, hi: float) -> np.ndarray:
    tol = 1e-10 * max(abs(lo), abs(hi), hi - lo)  # as the axis's "interval contains close"
    return (locs >= lo - tol) & (locs <= hi + tol)


def _label_color(rc, name: str):
    color = rc[f"{name}.labelcolor"]
    return rc[f"{name}.color"] if color == "inherit" else color


def _grid_line(ax, x, y, transform, props) -> None:
    from matplotlib.lines import Line2D

    line = Line2D(x, y, transform=transform, marker="", **props)
    # as a tick's grid line: interpolated, so that the polar transform bends it into arcs
    line.get_path()._interpolation_steps = 180
    ax.add_artist(line)  # clipped to the axes patch, as the stock grid lines
