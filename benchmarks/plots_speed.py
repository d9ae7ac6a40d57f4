"""Time of the figures of one run folder (``make_plots``) against the analysis time.

Usage::

    bacttrack synth --out /tmp/F/s --cells 40 --frames 300 --size 512x512 --seed 3
    bacttrack run /tmp/F/s.tif --out /tmp/F/run -q
    python benchmarks/plots_speed.py [/tmp/F/run] [--repeat 3] [--ref OLD_PLOTS.py]
        [--cold 3] [--phases] [--profile]

The tables are read back from the run folder (``frames.csv``, ``runs.csv``, ``stats/*.csv``,
the flow direction from ``summary.json``); each variant writes its figures into a temporary
folder, ``--repeat`` rounds (variants interleaved) after one warm-up, and the best (minimum)
wall and CPU times are kept because the machine is shared. The analysis is timed now, by
re-running it without figures on the recording ``summary.json`` names (``--analysis-repeat 0``: use
``summary.json``'s ``total - plots`` instead); "share" is figure time / (analysis time +
figure time), in wall and in CPU time (CPU time suffers less from other users' load).
Matplotlib is imported before timing (its import time is printed separately). ``--ref``
times another copy of ``plots.py`` (e.g. the previous version) as a baseline row.

The rows above are warm: the same process has drawn the figures before (as in a batch, or
a second run), so per-process caches (fonts, glyphs) are filled. ``--cold N`` also times
the *first* ``make_plots`` call in N fresh processes (best of N), as in ``bacttrack run``.
``--phases`` splits each figure into build (artists), draw (rasterise) and encode (PNG),
best of ``--repeat``; ``--profile`` runs one ``make_plots`` under cProfile and prints the
time spent inside text drawing, text measuring, tick-object creation, axes creation and
PNG encoding (profiled seconds, which overlap and run slower than unprofiled ones; only
the calling thread is profiled, so PNGs encoded on ``make_plots``'s writer thread show 0).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd


def load_run(run_dir: Path):
    frames = pd.read_csv(run_dir / "frames.csv")
    runs = pd.read_csv(run_dir / "runs.csv")
    tables = {p.stem: pd.read_csv(p) for p in sorted((run_dir / "stats").glob("*.csv"))}
    summary = json.loads((run_dir / "summary.json").read_text())
    flow = tuple((summary.get("drift") or {}).get("flow_direction") or (0.0, 1.0))
    return frames, runs, tables, flow, summary


def load_module(path: Path, name: str):
    # a name inside the package so that the copy's relative imports resolve
    spec = importlib.util.spec_from_file_location(f"bacttrack.{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def best_times(variants, repeat: int) -> list[tuple[float, float, int]]:
    """Best wall and best CPU time (this process) of each variant over ``repeat`` rounds,
    and the files it wrote. Rounds interleave the variants, so that a change of the
    machine's load during the benchmark affects all of them alike."""
    wall = [[] for _ in variants]
    cpu = [[] for _ in variants]
    n = [0] * len(variants)
    for _ in range(repeat):
        for k, (_, fn) in enumerate(variants):
            with tempfile.TemporaryDirectory() as tmp:
                t0, c0 = time.perf_counter(), time.process_time()
                paths = fn(Path(tmp) / "plots")
                wall[k].append(time.perf_counter() - t0)
                cpu[k].append(time.process_time() - c0)
                n[k] = len(paths)
    return [(min(w), min(c), m) for w, c, m in zip(wall, cpu, n, strict=True)]


def cold_times(run_dir: Path, module: Path | None, n: int) -> tuple[float, float]:
    """Best wall and CPU time of the first ``make_plots`` call (all figures) in ``n``
    fresh processes; ``module``: a plots.py copy, or None for ``bacttrack.plots``."""
    code = (
        "import sys, tempfile, time; from pathlib import Path\n"
        f"sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})\n"
        "from plots_speed import load_run, load_module\n"
        f"frames, runs, tables, flow, _ = load_run(Path({str(run_dir)!r}))\n"
        + (
            f"plots = load_module(Path({str(module)!r}), '_plots_cold')\n"
            if module
            else "from bacttrack import plots\n"
        )
        + "import matplotlib.figure, matplotlib.backends.backend_agg\n"
        "with tempfile.TemporaryDirectory() as d:\n"
        "    t, c = time.perf_counter(), time.process_time()\n"
        "    plots.make_plots(frames, runs, tables, Path(d), flow_dir=flow)\n"
        "    print(time.perf_counter() - t, time.process_time() - c)\n"
    )
    wall, cpu = [], []
    for _ in range(n):
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout.split()
        wall.append(float(out[0]))
        cpu.append(float(out[1]))
    return min(wall), min(cpu)


def phase_times(module, frames, runs, tables, flow, repeat: int) -> dict[str, list[float]]:
    """Per figure: best build, draw and PNG-encode CPU seconds (encode: the module's own
    writer where it has one, else Pillow at its zlib level, as ``savefig`` does)."""
    import contextlib
    import io

    import numpy as np
    from PIL import Image

    figures = getattr(module, "_figures", None)
    pause = figures.gc_paused if figures is not None else contextlib.nullcontext
    level = getattr(module, "PNG_COMPRESS_LEVEL", 6)

    def encode(rgba):
        if figures is not None:
            return figures.png_bytes(rgba)
        Image.fromarray(rgba).save(io.BytesIO(), format="png", compress_level=level)

    out = {}
    with pause():
        for name, build in module._builders(frames, runs, tables, flow).items():
            best = [float("inf")] * 3
            for _ in range(repeat + 1):
                c0 = time.process_time()
                fig = build()
                c1 = time.process_time()
                fig.canvas.draw()
                c2 = time.process_time()
                encode(np.asarray(fig.canvas.buffer_rgba()))
                c3 = time.process_time()
                best = [min(a, b) for a, b in zip(best, (c1 - c0, c2 - c1, c3 - c2), strict=True)]
            out[name] = best
    return out


#: profile categories: (file name ending, function name) pairs whose cumulative time counts
PROFILE_PARTS = {
    "text drawing": [("backend_agg.py", "draw_text"), ("_figures.py", "draw_text")],
    "text measuring": [
        ("backend_agg.py", "get_text_width_height_descent"),
        ("_figures.py", "get_text_width_height_descent"),
    ],
    "tick objects": [("axis.py", "_get_tick")],
    "axes creation": [("_base.py", "__init__")],
    "png encoding": [("ImageFile.py", "_save"), ("_figures.py", "png_bytes")],
}


def profile_parts(fn) -> dict[str, float]:
    """Profiled seconds of one call of ``fn`` in total and inside each PROFILE_PARTS
    category (the largest of its entries, as a subclass may call its parent)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    with tempfile.TemporaryDirectory() as tmp:
        prof.enable()
        fn(Path(tmp) / "plots")
        prof.disable()
    st = pstats.Stats(prof).stats
    out = {"total": max(v[3] for v in st.values())}
    for part, keys in PROFILE_PARTS.items():
        out[part] = max(
            (
                v[3]
                for (f, _, name), v in st.items()
                for end, fn_ in keys
                if f.endswith(end) and name == fn_
            ),
            default=0.0,
        )
    return out


def import_time() -> float:
    code = (
        "import time; t=time.perf_counter(); import bacttrack.plots; print(time.perf_counter()-t)"
    )
    return float(
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout
    )


def analysis_time(summary: dict, repeat: int) -> tuple[float, float]:
    """Best wall and CPU time of the analysis without figures (``run_recording(...,
    plots=False)`` on the recording ``summary.json`` names), under today's machine load."""
    import warnings

    from bacttrack.pipeline import run_recording

    inputs = [i["path"] for i in summary.get("inputs", [])]
    wall, cpu = [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0, c0 = time.perf_counter(), time.process_time()
            if len(inputs) == 2:
                run_recording(None, Path(tmp) / "r", red=inputs[0], green=inputs[1], plots=False)
            else:
                run_recording(inputs[0], Path(tmp) / "r", plots=False)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", nargs="?", default="/tmp/F/run", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--ref", type=Path, help="another plots.py to time as a baseline")
    ap.add_argument("--cold", type=int, default=0, help="fresh processes for the cold rows")
    ap.add_argument("--phases", action="store_true", help="build/draw/encode per figure")
    ap.add_argument("--profile", action="store_true", help="cProfile breakdown")
    ap.add_argument(
        "--analysis-repeat",
        type=int,
        default=1,
        help="re-run the analysis (no figures) this often to time it now; 0: use "
        "summary.json's wall time instead",
    )
    args = ap.parse_args()
    frames, runs, tables, flow, summary = load_run(args.run_dir)
    n_cells = frames["cell_id"].nunique() if len(frames) else 0
    print(f"run folder {args.run_dir}: {n_cells} cells, {len(runs)} runs, {len(frames)} rows")
    print(f"import bacttrack.plots (fresh process): {import_time():.2f} s")
    if args.analysis_repeat > 0:
        analysis_s, analysis_cpu = analysis_time(summary, args.analysis_repeat)
        print(f"analysis without figures, now: wall {analysis_s:.2f} s, cpu {analysis_cpu:.2f} s")
    else:
        wall = summary.get("wall_time_s", {})
        analysis_s = float(wall.get("total", float("nan"))) - float(wall.get("plots", 0.0))
        analysis_cpu = float("nan")
        print(f"analysis time (summary.json total - plots): {analysis_s:.2f} s")

    from bacttrack import plots

    variants = []
    if args.ref:
        ref = load_module(args.ref, "_plots_ref")
        variants += [
            (
                "ref all, png",
                lambda d: ref.make_plots(frames, runs, tables, d, formats=("png",), flow_dir=flow),
            ),
            (
                "ref summary",
                lambda d: ref.make_plots(frames, runs, tables, d, which="summary", flow_dir=flow),
            ),
        ]
    variants += [
        ("all, png", lambda d: plots.make_plots(frames, runs, tables, d, flow_dir=flow)),
        (
            "summary, png",
            lambda d: plots.make_plots(frames, runs, tables, d, which="summary", flow_dir=flow),
        ),
    ]
    print(
        f"{'variant':<14} {'files':>5} {'wall s':>7} {'cpu s':>7} {'s/file':>7} "
        f"{'share':>6} {'cpu share':>9}"
    )
    for _, fn in variants:
        with tempfile.TemporaryDirectory() as tmp:
            fn(Path(tmp))  # warm-up: font and glyph caches, as after a run's first figure
    for (name, _), (t, c, n) in zip(variants, best_times(variants, args.repeat), strict=True):
        share = t / (analysis_s + t)
        cshare = c / (analysis_cpu + c)
        print(
            f"{name:<14} {n:>5} {t:>7.3f} {c:>7.3f} {t / max(n, 1):>7.3f} {share:>6.1%} "
            f"{cshare:>9.1%}"
        )
    cold = [("", None)] if args.cold else []
    if args.cold and args.ref:
        cold.insert(0, ("ref ", args.ref))
    for label, module in cold:
        t, c = cold_times(args.run_dir, module, args.cold)
        n = len(plots.FIGURES)
        print(
            f"{label + 'all, cold':<14} {n:>5} {t:>7.3f} {c:>7.3f} {t / n:>7.3f} "
            f"{t / (analysis_s + t):>6.1%} {c / (analysis_cpu + c):>9.1%}"
        )
    print("share = figures / (analysis + figures), wall or cpu; each time the best of its repeats")
    mods = ([("ref", ref)] if args.ref else []) + [("new", plots)]
    if args.phases:
        print("\nper figure, cpu ms (best of --repeat): build / draw / encode")
        table = {k: phase_times(m, frames, runs, tables, flow, args.repeat) for k, m in mods}
        for name in plots.FIGURES:
            cells = "   ".join(
                "{:6.1f} {:6.1f} {:5.1f}".format(*(1e3 * x for x in table[k][name]))
                for k, _ in mods
            )
            print(f"{name:<14} {cells}")
        sums = "   ".join(
            "{:6.0f} {:6.0f} {:5.0f}".format(
                *(1e3 * sum(v[i] for v in table[k].values()) for i in range(3))
            )
            for k, _ in mods
        )
        print(f"{'sum':<14} {sums}   ({', '.join(k for k, _ in mods)})")
    if args.profile:
        print("\ncProfile of one make_plots (all): profiled s inside each part")
        parts = {
            k: profile_parts(lambda d, m=m: m.make_plots(frames, runs, tables, d, flow_dir=flow))
            for k, m in mods
        }
        for part in ["total", *PROFILE_PARTS]:
            print(f"{part:<15} " + "  ".join(f"{k} {parts[k][part]:6.3f}" for k, _ in mods))


if __name__ == "__main__":
    main()
