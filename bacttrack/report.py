"""``report.html``: one self-contained page per run folder (and one per batch).

The page opens offline in any browser: no CDN, no server, no library. Figures are embedded
as base64 ``data:`` URIs, the per-cell crops as one JPEG strip per cell with the marks
(body ring, bundle dot, the P arrow, a border in the frame's mode colour) drawn over it as
vector SVG, so the marks stay sharp and free of JPEG artefacts. A few lines of inline
JavaScript sort the runs table, filter the gallery by mode and flag any image that failed
to load (``<body data-images-loaded="n/m">``).

The gallery reads only the frames it shows, through the lazy :class:`~bacttrack.stack.
Recording` (reopened from ``summary.json``'s inputs unless given), one frame at a time.
When the recording cannot be found the report is still written, without crops, and says so.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ._io import atomic_path, output_file
from ._schema import MODE_COLORS, MODES
from .errors import InputError, ParameterError

REPORT_NAME = "report.html"
#: Crops per cell in the gallery (the middle frame of each run first, then evenly spaced).
CROPS_PER_CELL = 6
#: Side of one crop (µm): a body (~2–3 µm) and its bundle (P ≈ 1.5–3 µm) fit with margin.
CROP_UM = 8.0
#: Displayed size of one crop pixel (CSS px).
CROP_ZOOM = 2
JPEG_QUALITY = 80
#: Frames sampled for the display range (percentiles, as the overlay movie does).
CONTRAST_SAMPLE_FRAMES = 20
#: Pixels at most taken from each sampled frame (a regular grid: every 2nd pixel of a 512²
#: frame, every 6th of 1024 x 2048); more only slows the percentiles.
CONTRAST_SAMPLE_PIXELS = 65536
CONTRAST_PERCENTILES = (80.0, 99.9)

_esc = html.escape


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _read_csv(path: Path) -> pd.DataFrame:
    try:
        return pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return pd.DataFrame()
    except (OSError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read table: {exc}", path) from None


def read_run_dir(run_dir: str | os.PathLike) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    """``summary.json``, ``frames.csv`` and ``runs.csv`` of a ``bacttrack run`` folder.

    Raises
    ------
    InputError
        When ``run_dir`` is not a folder or lacks (or cannot parse) one of the three files.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError("not a folder (expected a `bacttrack run` output folder)", run_dir)
    summary = _read_json(run_dir / "summary.json")
    if not isinstance(summary, dict):
        raise InputError("not a `bacttrack run` output folder (no readable summary.json)", run_dir)
    for name in ("frames.csv", "runs.csv"):
        if not (run_dir / name).is_file():
            raise InputError(f"not a `bacttrack run` output folder (no {name})", run_dir)
    return summary, _read_csv(run_dir / "frames.csv"), _read_csv(run_dir / "runs.csv")


def _open_recording(summary: dict, stack: Any) -> tuple[Any, str | None, bool]:
    """(recording or None, a note for the page, whether we opened it and must close it)."""
    if stack is not None and hasattr(stack, "red"):
        return stack, None, False
    from .params import StackParams
    from .pipeline import open_input

    sp = StackParams.from_dict((summary.get("parameters") or {}).get("stack") or {})
    if stack is not None:  # a path given by the caller: failing to open it is an error
        return open_input(stack, params=sp), None, True
    paths = [i.get("path") for i in summary.get("inputs") or [] if isinstance(i, dict)]
    paths = [p for p in paths if p]
    if not paths:
        return None, "summary.json records no input file: gallery without crops", False
    missing = [p for p in paths if not Path(p).is_file()]
    if missing:
        return None, f"recording not found at {missing[0]}: gallery without crops", False
    try:
        if len(paths) == 2:
            rec = open_input(None, red=paths[0], green=paths[1], params=sp)
        else:
            rec = open_input(paths[0], params=sp)
    except InputError as exc:
        return None, f"cannot reopen the recording ({exc}): gallery without crops", False
    want = summary.get("n_frames"), summary.get("shape_yx")
    got = rec.n_frames, list(rec.shape)
    if want[0] is not None and (want[0] != got[0] or (want[1] and list(want[1]) != got[1])):
        rec.close()
        return (
            None,
            (
                f"the recording at {paths[0]} has {got[0]} frames of {got[1]}, not the "
                f"{want[0]} of {want[1]} analysed: gallery without crops"
            ),
            False,
        )
    return rec, None, True


# =============================================================================== gallery


@dataclass
class _Cell:
    """One gallery entry (positions in pixels of the recording)."""

    cell_id: Any
    rows: dict[str, np.ndarray]  # this cell's frames.csv columns, sorted by frame
    shown: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # frames of crops
    crops: list = field(default_factory=list)  # (red, green) raw crops, one per shown frame
    origin: list = field(default_factory=list)  # (row0, col0) of each crop


def _gallery_cells(frames: pd.DataFrame, max_cells: int) -> tuple[list[_Cell], int]:
    """Cells longest first (frames tracked, then cell_id), capped; and the total count."""
    if len(frames) == 0 or "cell_id" not in frames.columns:
        return [], 0
    f = frames.sort_values(["cell_id", "frame"], kind="stable")
    # every column converted once, then sliced per cell (per-cell frames cost ~4 ms each)
    cols = {c: _num_col(f, c) for c in _GALLERY_NUMERIC}
    cols["frame"] = f["frame"].to_numpy(dtype=np.int64)
    cols["mode"] = _str_col(f, "mode")
    ids = f["cell_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if len(ids) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(ids)]
    sizes = ends - starts
    order = sorted(range(len(starts)), key=lambda i: (-int(sizes[i]), ids[starts[i]]))
    cells = [
        _Cell(ids[starts[i]], {k: v[starts[i] : ends[i]] for k, v in cols.items()})
        for i in order[:max_cells]
    ]
    return cells, len(order)


def pick_frames(cell_frames: np.ndarray, run_spans: Sequence[tuple[int, int]], k: int):
    """Up to ``k`` frames of one cell to show: the middle tracked frame of each run (longest
    runs first when there are more than ``k``), then tracked frames spread out (each the
    farthest from those chosen).

    Parameters
    ----------
    cell_frames : (N,) int ndarray
        Frames in which the cell was tracked (sorted).
    run_spans : sequence of (int, int)
        ``(start_frame, end_frame)`` of the cell's runs.
    k : int
        Number of frames wanted.

    Returns
    -------
    (M,) int ndarray
        Sorted distinct frames, ``M = min(k, N)``.
    """
    cell_frames = np.asarray(cell_frames, dtype=np.int64)
    if len(cell_frames) == 0 or k <= 0:
        return np.zeros(0, np.int64)
    want = min(k, len(cell_frames))
    chosen: list[int] = []
    for a, b in sorted(run_spans, key=lambda s: s[0] - s[1]):  # longest first
        inside = cell_frames[(cell_frames >= a) & (cell_frames <= b)]
        if len(inside) and len(chosen) < want and int(inside[len(inside) // 2]) not in chosen:
            chosen.append(int(inside[len(inside) // 2]))
    while len(chosen) < want:  # then the tracked frame farthest from those chosen
        rest = np.setdiff1d(cell_frames, chosen)
        gap = np.abs(rest[:, None] - np.array(chosen or [rest[0]])[None, :]).min(axis=1)
        chosen.append(int(rest[np.argmax(gap)]))
    return np.array(sorted(chosen), dtype=np.int64)


def read_crops(recording: Any, cells: list[_Cell], *, pixel_size_um: float, size_px: int):
    """Fill each cell's ``crops`` for its ``shown`` frames, reading each needed frame once.

    Returns the display limits ``((red_lo, red_hi), (green_lo, green_hi))``: percentiles of
    up to :data:`CONTRAST_SAMPLE_FRAMES` of the frames read (no extra reads).
    """
    from .overlay import crop

    needed: dict[int, list[tuple[_Cell, int]]] = {}
    for cell in cells:
        at = np.searchsorted(cell.rows["frame"], cell.shown)
        for t, i in zip(cell.shown, at, strict=True):
            x = float(cell.rows["x_um"][i]) / pixel_size_um
            y = float(cell.rows["y_um"][i]) / pixel_size_um
            row0 = int(round(y)) - size_px // 2 if np.isfinite(y) else 0
            col0 = int(round(x)) - size_px // 2 if np.isfinite(x) else 0
            cell.origin.append((row0, col0))
            cell.crops.append(None)
            needed.setdefault(int(t), []).append((cell, len(cell.crops) - 1))
    order = sorted(needed)
    n_sample = min(CONTRAST_SAMPLE_FRAMES, len(order))
    sample_at = set(np.linspace(0, len(order) - 1, n_sample).round().astype(int).tolist())
    samples: tuple[list, list] = ([], [])
    green_stack = recording.green
    for i, t in enumerate(order):
        red = np.asarray(recording.red[t])
        green = np.asarray(green_stack[t]) if green_stack is not None else np.zeros_like(red)
        if i in sample_at:
            k = max(2, int(np.ceil(np.sqrt(red.size / CONTRAST_SAMPLE_PIXELS))))
            samples[0].append(red[::k, ::k].astype(np.float32).ravel())
            samples[1].append(green[::k, ::k].astype(np.float32).ravel())
        for cell, j in needed[t]:
            row0, col0 = cell.origin[j]
            cell.crops[j] = (crop(red, row0, col0, size_px), crop(green, row0, col0, size_px))
    limits = []
    for s in samples:
        if not s:
            limits.append((0.0, 1.0))
            continue
        lo, hi = np.percentile(np.concatenate(s), CONTRAST_PERCENTILES)
        limits.append((float(lo), float(max(hi, lo + 1e-6))))
    return tuple(limits)


def _strip_jpeg(cell: _Cell, limits, size_px: int, gap_px: int) -> tuple[str, int]:
    """The cell's crops side by side as a JPEG data URI, and the strip's width (px)."""
    from PIL import Image

    from .overlay import composite_strip

    strip = composite_strip(cell.crops, limits, gap_px=gap_px)
    buf = io.BytesIO()
    Image.fromarray(strip).save(buf, format="JPEG", quality=JPEG_QUALITY, subsampling=1)
    return _data_uri(buf.getvalue(), "image/jpeg"), strip.shape[1]


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _num(v: Any, fmt: str = ".4g") -> str:
    f = float(v)
    if not np.isfinite(f):
        return ""
    return str(int(f)) if f.is_integer() and abs(f) < 1e15 else format(f, fmt)


_GALLERY_NUMERIC = ("x_um", "y_um", "flag_x_um", "flag_y_um", "vx_um_s", "vy_um_s", "speed_um_s")


def _num_col(rows: pd.DataFrame, name: str) -> np.ndarray:
    if name not in rows.columns:
        return np.full(len(rows), np.nan)
    return pd.to_numeric(rows[name], errors="coerce").to_numpy(dtype=float, na_value=np.nan)


def _str_col(rows: pd.DataFrame, name: str) -> np.ndarray:
    if name not in rows.columns:
        return np.full(len(rows), "unknown", dtype=object)
    return rows[name].astype(object).fillna("unknown").astype(str).to_numpy()


def _strip_svg(cell: _Cell, *, pixel_size_um: float, size_px: int, gap_px: int, width: int):
    """Marks over the strip: mode-coloured border, body ring, bundle dot, P arrow, the
    direction of motion (cyan: push has P along it, pull against it), frame and mode."""
    at = np.searchsorted(cell.rows["frame"], cell.shown)
    xy = {c: cell.rows[c][at] / pixel_size_um + 0.5 for c in ("x_um", "y_um", "flag_x_um")}
    xy["flag_y_um"] = cell.rows["flag_y_um"][at] / pixel_size_um + 0.5
    vx, vy = cell.rows["vx_um_s"][at], cell.rows["vy_um_s"][at]
    v_len = size_px * 0.22 / np.where(np.hypot(vx, vy) > 0, np.hypot(vx, vy), np.nan)
    modes = cell.rows["mode"][at]
    parts = []
    for j, t in enumerate(cell.shown):
        row0, col0 = cell.origin[j]
        off = j * (size_px + gap_px)
        mode = str(modes[j])
        color = MODE_COLORS.get(mode, MODE_COLORS["unknown"])
        bx, by = xy["x_um"][j] - col0 + off, xy["y_um"][j] - row0
        fx, fy = xy["flag_x_um"][j] - col0 + off, xy["flag_y_um"][j] - row0
        parts.append(
            f'<rect x="{off + 0.75}" y="0.75" width="{size_px - 1.5}" height="{size_px - 1.5}" '
            f'fill="none" stroke="{color}" stroke-width="1.5"/>'
        )
        if np.isfinite(fx + fy + bx + by):
            parts.append(
                f'<line x1="{fx:.2f}" y1="{fy:.2f}" x2="{bx:.2f}" y2="{by:.2f}" '
                'stroke="#fff" stroke-width="0.7" marker-end="url(#p-head)"/>'
                f'<circle cx="{fx:.2f}" cy="{fy:.2f}" r="1.6" fill="#ffe14d"/>'
            )
        if np.isfinite(bx + by):
            parts.append(
                f'<circle cx="{bx:.2f}" cy="{by:.2f}" r="4" fill="none" stroke="{color}" '
                'stroke-width="1"/>'
            )
        if np.isfinite(bx + by + v_len[j]):
            ex, ey = bx + vx[j] * v_len[j], by + vy[j] * v_len[j]
            parts.append(
                f'<line x1="{bx:.2f}" y1="{by:.2f}" x2="{ex:.2f}" y2="{ey:.2f}" stroke="#0ff" '
                'stroke-width="0.7" stroke-dasharray="1.5 1" marker-end="url(#v-head)"/>'
            )
        parts.append(f'<text x="{off + 3}" y="9" class="fl">{int(t)} {_esc(mode)}</text>')
    h = size_px
    return (
        f'<svg class="marks" viewBox="0 0 {width} {h}" width="{width * CROP_ZOOM}" '
        f'height="{h * CROP_ZOOM}" aria-hidden="true">{"".join(parts)}</svg>'
    )


def _timeline_svg(cell: _Cell, n_frames: int) -> str:
    """The cell's mode per tracked frame over the whole recording, one run of equal mode
    per rectangle; ticks at the frames shown as crops."""
    frame = cell.rows["frame"]
    mode = cell.rows["mode"]
    n = max(int(n_frames), int(frame.max()) + 1 if len(frame) else 1)
    rects = []
    if len(frame):
        brk = np.flatnonzero((np.diff(frame) != 1) | (mode[1:] != mode[:-1])) + 1
        for a, b in zip(np.r_[0, brk], np.r_[brk, len(frame)], strict=True):
            m = str(mode[a])
            rects.append(
                f'<rect x="{frame[a]}" y="0" width="{frame[b - 1] - frame[a] + 1}" height="10" '
                f'fill="{MODE_COLORS.get(m, MODE_COLORS["unknown"])}">'
                f"<title>{_esc(m)}: frames {frame[a]}–{frame[b - 1]}</title></rect>"
            )
    ticks = "".join(
        f'<line x1="{t + 0.5}" y1="10" x2="{t + 0.5}" y2="14" stroke="#000" '
        'vector-effect="non-scaling-stroke"/>'
        for t in cell.shown
    )
    return (
        f'<svg class="timeline" viewBox="0 0 {n} 14" preserveAspectRatio="none">'
        f'<rect x="0" y="0" width="{n}" height="10" fill="#eee"/>{"".join(rects)}{ticks}</svg>'
    )


def _cell_html(cell: _Cell, mine: list, strip: str, n_frames: int, fps: float) -> str:
    """One gallery entry; ``mine``: the cell's runs as (mode, start_frame, end_frame)."""
    rows = cell.rows
    cid = _esc(str(cell.cell_id))
    speed = rows["speed_um_s"]
    mean_speed = float(np.nanmean(speed)) if np.isfinite(speed).any() else None
    run_txt = ", ".join(
        f'<span class="chip" style="border-color:{MODE_COLORS.get(m, "#999")}">'
        f"{_esc(m)} {a}–{b}</span>"
        for m, a, b in sorted(mine, key=lambda r: r[1])
    )
    modes = sorted(set(rows["mode"]))
    f0, f1, n_rows = int(rows["frame"][0]), int(rows["frame"][-1]), len(rows["frame"])
    speed_txt = f"{mean_speed:.1f} µm/s" if mean_speed is not None else "n/a"
    return (
        f'<div class="cell" id="cell-{cid}" data-modes="{_esc(" ".join(modes))}">'
        f'<div class="head"><b>cell {cid}</b> · {n_rows} frames ({f0}–{f1}, '
        f"{n_rows / fps:.2f} s) · {len(mine)} run{'s' if len(mine) != 1 else ''} · "
        f"mean speed {speed_txt}</div>"
        f'<div class="runs">{run_txt or "no runs"}</div>'
        f"{strip}{_timeline_svg(cell, n_frames)}</div>"
    )


def _gallery_html(
    frames: pd.DataFrame,
    runs: pd.DataFrame,
    summary: dict,
    recording: Any,
    note: str | None,
    max_cells: int,
) -> str:
    cells, total = _gallery_cells(frames, max_cells)
    if not cells:
        return "<p>No cells were tracked in this recording.</p>"
    pix = float(recording.pixel_size_um if recording is not None else summary["pixel_size_um"])
    fps = float(summary.get("fps") or (recording.fps if recording is not None else 1.0))
    n_frames = int(summary.get("n_frames") or frames["frame"].max() + 1)
    size = int(round(CROP_UM / pix)) | 1  # odd: the body sits on the centre pixel
    gap = 2
    run_list: dict[Any, list] = {}
    if {"cell_id", "mode", "start_frame", "end_frame"} <= set(runs.columns):
        for r in runs[["cell_id", "mode", "start_frame", "end_frame"]].itertuples(index=False):
            run_list.setdefault(r[0], []).append((str(r[1]), int(r[2]), int(r[3])))
    spans = {c: [(a, b) for _, a, b in v] for c, v in run_list.items()}
    for cell in cells:
        cell.shown = pick_frames(cell.rows["frame"], spans.get(cell.cell_id, []), CROPS_PER_CELL)
    limits = None
    if recording is not None:
        limits = read_crops(recording, cells, pixel_size_um=pix, size_px=size)
    entries = []
    for cell in cells:
        if limits is not None and cell.crops:
            uri, width = _strip_jpeg(cell, limits, size, gap)
            strip = (
                f'<div class="strip" style="width:{width * CROP_ZOOM}px">'
                f'<img src="{uri}" width="{width * CROP_ZOOM}" height="{size * CROP_ZOOM}" '
                f'alt="cell {_esc(str(cell.cell_id))} at frames '
                f'{", ".join(map(str, cell.shown))}">'
                f"{_strip_svg(cell, pixel_size_um=pix, size_px=size, gap_px=gap, width=width)}"
                "</div>"
            )
        else:
            strip = ""
        entries.append(_cell_html(cell, run_list.get(cell.cell_id, []), strip, n_frames, fps))
    cap = f" (the {len(cells)} longest of {total})" if total > len(cells) else ""
    options = "".join(f'<option value="{m}">{m}</option>' for m in MODES)
    legend = "".join(
        f'<span class="chip" style="background:{MODE_COLORS[m]};color:#fff">{m}</span>'
        for m in MODES
    )
    head = (
        f"<p>{len(cells)} cells{cap}, longest first. Each crop ({CROP_UM:g} µm) is centred on "
        "the body: red = body channel, green = bundle channel; ring = body (in the frame's "
        "mode colour), yellow dot = bundle, white arrow = P (bundle → body), dashed cyan "
        "arrow = direction of motion (push: P along it; pull: P against it), border and "
        "label = the frame's mode. Below: the mode of every tracked frame over the "
        f"recording (ticks: the frames shown). {legend}</p>"
        f'<p>show cells with mode <select id="mode-filter"><option value="">any</option>'
        f"{options}</select></p>"
    )
    if note:
        head += f'<p class="warn">{_esc(note)}</p>'
    return head + f'<div id="gallery">{"".join(entries)}</div>'


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:0 auto;max-width:1180px;padding:0 12px;
color:#222}
h1{font-size:22px}h2{font-size:18px;border-bottom:1px solid #ccc;margin-top:28px}
.cards{display:flex;flex-wrap:wrap;gap:12px}.card{border:1px solid #ddd;border-radius:6px;
padding:8px 12px;min-width:250px;flex:1}.card h3{font-size:14px;margin:2px 0 6px}
.bar{display:flex;align-items:center;gap:6px;font-size:12px;white-space:nowrap}.bar .l{width:90px}
.bar .b{height:12px;background:#888;border-radius:2px}
table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ddd;padding:2px 6px;
text-align:right}th{background:#f3f3f3;cursor:pointer;position:sticky;top:0}
th[data-dir=asc]::after{content:" ▲"}th[data-dir=desc]::after{content:" ▼"}
.scroll{max-height:480px;overflow:auto;display:inline-block}
.figs{display:grid;grid-template-columns:repeat(auto-fill,minmax(520px,1fr));gap:8px}
.figs figure{margin:0}.figs img{width:100%;height:auto;border:1px solid #eee}
.warn{color:#a40;font-weight:600}
.cell{border:1px solid #ddd;border-radius:6px;padding:6px;margin:8px 0}
.cell .head{margin-bottom:2px}.runs{font-size:12px;margin-bottom:4px}
.chip{display:inline-block;border:2px solid #999;border-radius:8px;padding:0 6px;
font-size:12px;margin:1px}
.strip{position:relative}.strip img{display:block;image-rendering:pixelated;background:#000}
.strip svg.marks{position:absolute;left:0;top:0}.fl{font:7px sans-serif;fill:#fff}
svg.timeline{display:block;width:100%;height:18px;margin-top:4px}
img.broken{outline:3px solid red}
"""

_JS = """
function sortBy(th){const tb=th.closest('table').tBodies[0];
const i=[...th.parentNode.children].indexOf(th);const asc=th.dataset.dir!=='asc';
th.parentNode.querySelectorAll('th').forEach(h=>delete h.dataset.dir);
th.dataset.dir=asc?'asc':'desc';const rows=[...tb.rows];
const val=r=>r.cells[i].textContent.trim();
const num=rows.every(r=>val(r)===''||!isNaN(Number(val(r))));
rows.sort((a,b)=>{let x=val(a),y=val(b);if(num){x=x===''?Infinity:Number(x);
y=y===''?Infinity:Number(y);return asc?x-y:y-x}return asc?x.localeCompare(y):
y.localeCompare(x)});rows.forEach(r=>tb.appendChild(r))}
document.querySelectorAll('table.sortable th').forEach(th=>
th.addEventListener('click',()=>sortBy(th)));
const mf=document.getElementById('mode-filter');
if(mf)mf.addEventListener('change',()=>document.querySelectorAll('#gallery .cell')
.forEach(c=>{c.style.display=!mf.value||c.dataset.modes.split(' ').includes(mf.value)?
'':'none'}));
window.addEventListener('load',()=>{const im=[...document.images];
const bad=im.filter(i=>!(i.complete&&i.naturalWidth>0));
bad.forEach(i=>i.classList.add('broken'));
document.body.dataset.imagesLoaded=(im.length-bad.length)+'/'+im.length;
if(bad.length)document.getElementById('img-warning').textContent=
bad.length+' image(s) failed to load (outlined in red)'});
"""

_SVG_DEFS = (
    '<svg width="0" height="0" style="position:absolute"><defs><marker id="p-head" '
    'viewBox="0 0 10 10" refX="9" refY="5" markerWidth="5" markerHeight="5" '
    'orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" fill="#fff"/></marker>'
    '<marker id="v-head" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="5" '
    'markerHeight="5" orient="auto"><path d="M0,0 L10,5 L0,10 z" fill="#0ff"/></marker>'
    "</defs></svg>"
)


def _page(title: str, body: str) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>"
        f'{_SVG_DEFS}<p id="img-warning" class="warn"></p>{body}'
        f"<script>{_JS}</script></body></html>\n"
    )


def _bars(items: Iterable[tuple[str, float, str]], unit: str, fmt: str = ".3g") -> str:
    items = [(k, float(v), c) for k, v, c in items if v is not None and np.isfinite(float(v))]
    top = max((v for _, v, _ in items), default=0.0) or 1.0
    return "".join(
        f'<div class="bar"><span class="l">{_esc(k)}</span><span class="b" '
        f'style="width:{max(1.0, 180 * v / top):.0f}px;background:{c}"></span>'
        f"<span>{format(v, fmt)} {unit}</span></div>"
        for k, v, c in items
    )


def _kv(items: Iterable[tuple[str, Any]]) -> str:
    return (
        "<table>"
        + "".join(
            f'<tr><th style="text-align:left;cursor:auto">{_esc(k)}</th>'
            f'<td style="text-align:left">{_esc(_fmt(v))}</td></tr>'
            for k, v in items
        )
        + "</table>"
    )


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return format(v, ".4g")
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return "; ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    return "" if v is None else str(v)


def table_html(df: pd.DataFrame, *, table_id: str | None = None, sortable: bool = True) -> str:
    """A DataFrame as an HTML table (floats to 4 significant digits, NaN empty, mode cells
    coloured); ``sortable`` tables sort by a click on a header (the page's script)."""
    cls = ' class="sortable"' if sortable else ""
    tid = f' id="{_esc(table_id)}"' if table_id else ""
    head = "".join(f"<th>{_esc(str(c))}</th>" for c in df.columns)
    body = []
    for row in df.itertuples(index=False):
        cells = []
        for col, v in zip(df.columns, row, strict=True):
            if col == "mode" and str(v) in MODE_COLORS:
                cells.append(
                    f'<td style="color:{MODE_COLORS[str(v)]};font-weight:600">{_esc(str(v))}</td>'
                )
            elif isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                cells.append(f"<td>{_num(v, '.4g')}</td>")
            else:
                cells.append(f"<td>{'' if pd.isna(v) else _esc(str(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (
        f'<div class="scroll"><table{tid}{cls}><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def _figures_html(folder: Path, order: Sequence[str] = ()) -> str:
    pngs = sorted(folder.glob("*.png")) if folder.is_dir() else []
    rank = {n: i for i, n in enumerate(order)}
    pngs.sort(key=lambda p: (rank.get(p.stem, len(rank)), p.name))
    if not pngs:
        return "<p>No figures (none were written for this folder).</p>"
    return (
        '<div class="figs">'
        + "".join(
            f'<figure><img src="{_data_uri(p.read_bytes(), "image/png")}" alt="{_esc(p.stem)}">'
            f"<figcaption>{_esc(p.name)}</figcaption></figure>"
            for p in pngs
        )
        + "</div>"
    )


def _quality_html(summary: dict) -> str:
    quality = summary.get("quality")
    if not isinstance(quality, dict):
        return "<p>No quality checks recorded in summary.json.</p>"
    warnings = quality.get("warnings") or []
    if isinstance(warnings, str):
        warnings = [warnings]
    out = (
        "<ul>" + "".join(f'<li class="warn">{_esc(_fmt(w))}</li>' for w in warnings) + "</ul>"
        if warnings
        else "<p>No quality warnings.</p>"
    )
    rest = [(k, v) for k, v in quality.items() if k != "warnings"]
    return out + (_kv(rest) if rest else "")


def _summary_html(summary: dict) -> str:
    counts = summary.get("counts") or {}
    per_mode = counts.get("runs_per_mode") or {}
    c = _kv(
        (k, counts.get(k))
        for k in ("cells", "runs", "frames", "tracks_red", "tracks_green")
        if k in counts
    ) + _bars(
        ((m, per_mode.get(m), MODE_COLORS.get(m, "#888")) for m in MODES if m in per_mode),
        "runs",
    )
    drift = summary.get("drift") or {}
    d = _kv((k, v) for k, v in drift.items())
    wall = {k: v for k, v in (summary.get("wall_time_s") or {}).items() if k != "total"}
    total = (summary.get("wall_time_s") or {}).get("total")
    w = _bars(((k, v, "#5b8db8") for k, v in wall.items()), "s") + (
        f"<p>total {total:.2f} s</p>" if isinstance(total, (int, float)) else ""
    )
    g = summary.get
    shape = g("shape_yx") or ["?", "?"]
    calib = _kv(
        [
            ("input", g("input") or _fmt([i.get("path") for i in g("inputs") or []])),
            ("frames", g("n_frames")),
            ("shape (y, x) px", f"{shape[0]} × {shape[1]}"),
            ("channels", g("channels")),
            ("pixel size (µm)", f"{_fmt(g('pixel_size_um'))} ({g('pixel_size_source', '?')})"),
            ("frame rate (fps)", f"{_fmt(g('fps'))} ({g('fps_source', '?')})"),
            ("durations scaled to it", _scaled_text(g("frame_rate_scaled"))),
            ("skipped stages", g("skipped_stages") or "none"),
        ]
    )
    return (
        '<div class="cards">'
        f'<div class="card"><h3>Counts</h3>{c}</div>'
        f'<div class="card"><h3>Drift</h3>{d}</div>'
        f'<div class="card"><h3>Wall time</h3>{w}</div>'
        f'<div class="card"><h3>Recording</h3>{calib}</div></div>'
    )


def _scaled_text(scaled: Any) -> str:
    """``frame_rate_scaled`` of summary.json as ``key a → b`` items (``none`` at 100 fps)."""
    if not scaled:
        return "none"
    return ", ".join(f"{k.split('.')[-1]} {a} → {b}" for k, (a, b) in scaled.items())


def write_report(
    run_dir: str | os.PathLike,
    *,
    stack: Any = None,
    max_cells: int = 200,
    staged: bool = False,
    figures_ready: Callable[[], Any] | None = None,
) -> Path:
    """Write ``run_dir/report.html``: summary, quality warnings, figures, runs, cell gallery.

    Parameters
    ----------
    run_dir : path
        Output folder of ``bacttrack run`` (``summary.json``, ``frames.csv``, ``runs.csv``,
        optionally ``plots/*.png``).
    stack : Recording or path, optional
        The recording, for the gallery's crops: an opened
        :class:`~bacttrack.stack.Recording` (not closed here), or a file to open with the
        stack parameters recorded in ``summary.json``. Default: reopen the inputs that
        ``summary.json`` records; when they are gone the report has no crops and says so.
    max_cells : int
        Cells in the gallery, longest first.
    staged : bool
        ``run_dir`` is a folder still being built (``bacttrack run``'s staging): write the
        page plainly; the folder's own commit checks and marks it.
    figures_ready : callable, optional
        Called (and waited for) after the gallery is built and before ``plots/`` is read:
        ``bacttrack run`` draws its figures meanwhile, in another process.

    Returns
    -------
    Path
        The report, written atomically.

    Raises
    ------
    InputError
        ``run_dir`` is not a run folder (named), or ``stack`` (a path) cannot be opened.
    ParameterError
        ``max_cells`` < 0.
    """
    if int(max_cells) < 0:
        raise ParameterError(f"max_cells must be >= 0, got {max_cells}")
    run_dir = Path(run_dir)
    summary, frames, runs = read_run_dir(run_dir)
    from .plots import FIGURES

    recording, note, owned = (None, None, False)
    if len(frames) and max_cells > 0:
        recording, note, owned = _open_recording(summary, stack)
    try:
        gallery = _gallery_html(frames, runs, summary, recording, note, int(max_cells))
    finally:
        if owned:
            recording.close()
    if figures_ready is not None:
        figures_ready()
    name = Path(str(summary.get("input") or run_dir.name)).name
    version = summary.get("bacttrack_version", "?")
    params = json.dumps(summary.get("parameters") or {}, indent=1)
    body = (
        f"<h1>bacttrack report: {_esc(name)}</h1>"
        # no folder path: the page may be written in a staging folder renamed afterwards
        f"<p>bacttrack {_esc(str(version))} · <code>{_esc(str(summary.get('command', '')))}"
        "</code></p>"
        '<p><a href="#summary">summary</a> · <a href="#quality">quality</a> · '
        '<a href="#figures">figures</a> · <a href="#runs-sec">runs</a> · '
        '<a href="#cells">cells</a></p>'
        f'<h2 id="summary">Summary</h2>{_summary_html(summary)}'
        f'<h2 id="quality">Quality</h2>{_quality_html(summary)}'
        f'<h2 id="figures">Figures</h2>{_figures_html(run_dir / "plots", FIGURES)}'
        f'<h2 id="runs-sec">Runs ({len(runs)})</h2><p>Click a header to sort.</p>'
        f"{table_html(runs, table_id='runs')}"
        f'<h2 id="cells">Cells</h2>{gallery}'
        f"<details><summary>parameters</summary><pre>{_esc(params)}</pre></details>"
    )
    out = run_dir / REPORT_NAME
    # inside a folder being built (bacttrack run's staging) the folder's own commit covers
    # it; a rebuild (bacttrack report) claims the file: checked, locked, registered
    writer = atomic_path if staged else output_file
    with writer(out) as tmp:
        tmp.write_text(_page(f"bacttrack: {name}", body), encoding="utf-8")
    return out


def write_batch_report(batch_out_dir: str | os.PathLike) -> Path:
    """``OUT/report.html`` of a batch folder (:func:`bacttrack.report_batch.write_batch_report`)."""
    from .report_batch import write_batch_report as write

    return write(batch_out_dir)
