"""Speed of a whole ``bacttrack run`` as ratios to a reference pass, taken in one run.

The reference is one :func:`scipy.ndimage.gaussian_filter` (σ = 1 px, float32 output)
over every frame of both channels, read from the same file the same way (a memory map):
the least any analysis of the stack does. Ratios to it, measured minutes apart on the same
machine, move far less with the machine and its load than seconds do.

Every measurement runs in a fresh interpreter so that its imports and its peak RSS are its
own (the peak RSS of a child comes from ``os.wait4``; that of a ``bacttrack run`` with its
forked child and worker interpreter is sampled from /proc every 20 ms and summed, shared
pages counted twice). Measured, each ``repeat`` times
(the median is reported):

* the reference pass and a whole in-process :func:`bacttrack.pipeline.run_recording`
  (figures included) in one child, imports done first: ``ratio_inprocess``;
* ``bacttrack run`` as a process: ``ratio_process`` (its wall time to the reference);
* the stage breakdown (``summary.json``'s ``wall_time_s``) and the figures' share;
* a long stack (default 2 × 1024 × 2048 × 200) as a process: frames/s and peak RSS;
* the import time of what a run needs, raw (sequential, ``-X importtime`` breakdown), and
  its effect on the critical path: process wall time − in-process run time, and in-process
  runs started cold (only ``bacttrack.pipeline`` imported) with and without the pipeline's
  trackpy prefetch, against the warm run;
* ``bacttrack --help`` / ``--version`` start-up;
* detection time for 40 vs 150 cells in the same 512² frames;
* ``--threads 1`` vs ``2`` and a per-chunk cost model extrapolated to 16 cores.

Accuracy is scored on the same run's output with the suite's figures
(:func:`bacttrack.evaluate.score_analysis`), so a speed-up that moves accuracy shows.
This module has no click; ``bacttrack bench --speed`` and ``benchmarks/speed.py`` call
:func:`run_speed_bench`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ._spawn import _exe, spawn  # noqa: F401 (spawn: part of this module's API)

#: What a ``bacttrack run`` imports (a run after these still loads the submodules that
#: matplotlib and pandas load on first use: the results' ``late_imports``).
RUN_IMPORTS = (
    "bacttrack.cli",
    "bacttrack.pipeline",
    "bacttrack.stack",
    "bacttrack.detect",
    "bacttrack.link",
    "bacttrack.pair",
    "bacttrack.modes",
    "bacttrack.runs",
    "bacttrack.angles",
    "bacttrack.drift",
    "bacttrack.stats",
    "bacttrack.plots",
    "bacttrack.report",
    "bacttrack.quality",
    "trackpy",
    # the figures' (plots.py imports them when it draws; FIGURE_IMPORTS)
    "matplotlib.figure",
    "matplotlib.backends.backend_agg",
    "matplotlib.collections",
    "matplotlib.lines",
    "matplotlib.patches",
    "matplotlib.ticker",
    "PIL.Image",
)

#: The part of RUN_IMPORTS only the figures need: on two or more cores they are imported
#: by the run's helpers (worker interpreter, forked child), not by the run's own process.
FIGURE_IMPORTS = RUN_IMPORTS[RUN_IMPORTS.index("matplotlib.figure") :]

#: Targets of issue 19: metric -> (">=" or "<=", bound).
SPEED_TARGETS: dict[str, tuple[str, float]] = {
    "ratio_inprocess": ("<=", 0.5),
    "ratio_process": ("<=", 0.8),
    "figures_share": ("<=", 0.10),
    "peak_rss_gb": ("<=", 1.2),
    "long_peak_rss_gb": ("<=", 1.2),
    "long_fps": (">=", 60.0),
    "import_main_s": ("<=", 1.0),
    "help_s": ("<=", 0.3),
    "version_s": ("<=", 0.3),
    "thread_speedup": (">=", 1.7),
}


@dataclass(frozen=True)
class SpeedScene:
    """One synthetic scene (sizes per channel)."""

    name: str
    height: int
    width: int
    n_frames: int
    n_cells: int
    seed: int


def speed_scenes(*, quick: bool = False) -> dict[str, SpeedScene]:
    """The scenes: ``main`` (40 cells), ``crowd`` (150 cells, same frames), ``long``.

    ``quick`` shrinks them for a check of the machinery (figures meaningless).
    """
    if quick:
        return {
            "main": SpeedScene("main", 128, 128, 60, 6, 19),
            "crowd": SpeedScene("crowd", 128, 128, 60, 24, 20),
            "long": SpeedScene("long", 256, 512, 40, 10, 21),
        }
    return {
        "main": SpeedScene("main", 512, 512, 300, 40, 19),
        "crowd": SpeedScene("crowd", 512, 512, 300, 150, 20),
        "long": SpeedScene("long", 1024, 2048, 200, 80, 21),
    }


# ----------------------------------------------------------------------------- scenes


def make_scene(scene: SpeedScene, workdir: str | os.PathLike) -> Path:
    """Write ``scene`` as ``workdir/speed_<name>_<size>.tif`` with its truth (kept if there)."""
    from .synth import draw_recording, write_recording

    tag = f"{scene.height}x{scene.width}x{scene.n_frames}_c{scene.n_cells}_s{scene.seed}"
    prefix = Path(workdir) / f"speed_{scene.name}_{tag}"
    tif = prefix.with_name(prefix.name + ".tif")
    if not tif.exists():
        rec = draw_recording(
            n_cells=scene.n_cells,
            shape=(scene.height, scene.width),
            n_frames=scene.n_frames,
            seed=scene.seed,
            render=False,
        )
        write_recording(rec, prefix)
    return tif


def warm_cache(path: str | os.PathLike, *, block_bytes: int = 1 << 26) -> None:
    """Read a file once so that every timed pass finds it in the page cache."""
    with open(path, "rb") as fh:
        while fh.read(block_bytes):
            pass


def reference_pass_s(path: str | os.PathLike, *, sigma_px: float = 1.0) -> float:
    """Seconds for one Gaussian filter (σ = ``sigma_px``) of every frame of every channel.

    The stack is read through a memory map (``tifffile.memmap``), as a run reads it.
    """
    import numpy as np
    import tifffile
    from scipy.ndimage import gaussian_filter

    t0 = time.perf_counter()
    mm = tifffile.memmap(path, mode="r")
    planes = mm.reshape(-1, *mm.shape[-2:])  # (T*C, Y, X), a view
    out = np.empty(planes.shape[1:], np.float32)
    for plane in planes:
        gaussian_filter(plane, sigma_px, output=out)
    del mm, planes
    return time.perf_counter() - t0


# ----------------------------------------------------------------------------- processes


def _child_json(args: dict[str, Any]) -> dict[str, Any]:
    code = "import sys, bacttrack.bench_speed as b; b._child(sys.argv[1])"
    res = spawn([sys.executable, "-c", code, json.dumps(args)])
    out = json.loads(res["stdout"].strip().splitlines()[-1])
    out["child_peak_rss_mb"] = res["peak_rss_mb"]
    return out


def _child(arg: str) -> None:
    """Entry of an in-process measurement: imports, reference pass, run; one JSON line."""
    a = json.loads(arg)
    t0 = time.perf_counter()
    import importlib

    # cold (preimport False): only the pipeline module, as `bacttrack run` has it when
    # the run starts; the rest is imported by the run itself (trackpy prefetched)
    for name in RUN_IMPORTS if a.get("preimport", True) else ("bacttrack.pipeline",):
        importlib.import_module(name)
    import_s = time.perf_counter() - t0
    from . import pipeline
    from .params import PipelineParams
    from .pipeline import run_recording

    if not a.get("prefetch", True):
        pipeline.prefetch_imports = lambda *_a, **_k: None  # type: ignore[assignment]

    before = set(sys.modules)
    c0 = time.process_time()  # CPU time of every thread: less sensitive to the load
    ref = reference_pass_s(a["tif"]) if a.get("reference", True) else float("nan")
    ref_cpu = time.process_time() - c0
    params = PipelineParams()
    if a.get("threads") is not None:
        params = params.merged({"stack": {"threads": int(a["threads"])}})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no drift data": expected, the scene has none
        t0, c0 = time.perf_counter(), time.process_time()
        summary = run_recording(
            a["tif"],
            a["out"],
            params=params,
            plots=a.get("plots", "all"),
            fork_channels=a.get("fork", True),  # as `bacttrack run` does
        )
        run_s, run_cpu = time.perf_counter() - t0, time.process_time() - c0
    late = sorted({m.split(".")[0] for m in set(sys.modules) - before} - {"bacttrack"})
    print(
        json.dumps(
            {
                "import_s": import_s,
                "reference_s": ref,
                "reference_cpu_s": ref_cpu,
                "run_s": run_s,
                "run_cpu_s": run_cpu,
                "wall_time_s": summary["wall_time_s"],
                "late_imports": late,
            }
        )
    )


def process_run(tif: Path, out: Path, *, threads: int | None = None) -> dict[str, Any]:
    """``bacttrack run TIF --out OUT -q`` as a process: wall, peak RSS, stage times."""
    cmd = [*_exe(), "run", str(tif), "--out", str(out), "-q"]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    res = spawn(cmd)
    summary = json.loads((out / "summary.json").read_text())
    return {
        "wall_s": res["wall_s"],
        "cpu_s": res["cpu_s"],
        "peak_rss_mb": res["peak_rss_mb"],
        "peak_tree_rss_mb": res["peak_tree_rss_mb"],
        "wall_time_s": summary["wall_time_s"],
    }


def startup_s(args: tuple[str, ...], *, repeat: int = 3) -> list[float]:
    """Wall times of ``bacttrack ARGS`` in fresh interpreters."""
    return [spawn([*_exe(), *args])["wall_s"] for _ in range(repeat)]


def import_times(modules: tuple[str, ...] = RUN_IMPORTS, *, top: int = 8) -> dict[str, Any]:
    """Raw import time of ``modules`` in a fresh interpreter, and its largest parts.

    ``import_main_s``: the same without :data:`FIGURE_IMPORTS`, what the run's own process
    imports where helpers draw the figures;
    ``import_s``: wall time of the imports (timed inside the interpreter, its own start-up
    excluded); ``trackpy_s``: trackpy alone (what the pipeline prefetches on a thread);
    ``largest``: top-level packages by cumulative import time (``-X importtime``).
    """
    stmt = "import " + ", ".join(modules)
    code = f"import time; t = time.perf_counter(); {stmt}; print(time.perf_counter() - t)"
    res = spawn([sys.executable, "-X", "importtime", "-c", code])
    total = float(res["stdout"].strip().splitlines()[-1])
    cumulative: dict[str, float] = {}
    for line in res["stderr"].splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+(\d+) \|\s+([\w.]+)$", line)
        if m and "." not in m.group(2) and m.group(2) != "bacttrack":
            # a package's first import, at whatever depth: its cumulative time
            name = m.group(2)
            cumulative[name] = max(cumulative.get(name, 0.0), int(m.group(1)) / 1e6)
    # -X importtime slows imports; the plain figure is timed without it
    plain = spawn([sys.executable, "-c", code])
    own = [m for m in modules if m not in FIGURE_IMPORTS]
    stmt_main = "import " + ", ".join(own)
    code_main = f"import time; t = time.perf_counter(); {stmt_main}; print(time.perf_counter() - t)"
    main_s = float(spawn([sys.executable, "-c", code_main])["stdout"].strip().splitlines()[-1])
    # as the pipeline imports it: scipy.stats deferred (bacttrack._imports)
    tp_code = (
        "import time; t = time.perf_counter(); from bacttrack._imports import import_trackpy; "
        "import_trackpy(); print(time.perf_counter() - t)"
    )
    trackpy_s = float(spawn([sys.executable, "-c", tp_code])["stdout"].strip().splitlines()[-1])
    python_s = spawn([sys.executable, "-c", "pass"])["wall_s"]
    largest = sorted(cumulative.items(), key=lambda kv: -kv[1])[:top]
    return {
        "import_s": float(plain["stdout"].strip().splitlines()[-1]),
        "import_main_s": main_s,
        "import_s_with_importtime": total,
        "trackpy_s": trackpy_s,
        "python_start_s": python_s,
        "largest_s": dict(largest),
    }


# ----------------------------------------------------------------------------- models


def chunk_counts(scene: SpeedScene) -> dict[str, int]:
    """Detection chunks per channel for ``scene`` under the default parameters."""
    from .detect.channel import _chunk_plan
    from .params import PipelineParams

    p = PipelineParams()
    shape = (scene.height, scene.width)
    return {
        ch: sum(len(c) for _, _, c in _chunk_plan(scene.n_frames, dp, shape))
        for ch, dp in (("red", p.detect_red), ("green", p.detect_green))
    }


def thread_model(
    stages_1: dict[str, float],
    chunks: dict[str, int],
    *,
    analysis_1_s: float,
    cores: tuple[int, ...] = (2, 4, 8, 16),
) -> dict[str, Any]:
    """Predicted analysis time on ``cores`` from the stage times on one thread.

    ``analysis_1_s`` is the measured run time on one thread without its figures
    (``total - plots``); ``stages_1`` its stages. The pipeline gives each channel
    ``cores // 2`` threads and detects the two channels side by side; a channel's
    detection is its chunks, each an independent task (``detect_<ch>`` / n_chunks seconds
    on one thread). Everything else (open, linking,
    pairing, modes, runs, angles, stats, writing) is taken as serial. So
    ``T(n) = serial + max over channels of ceil(chunks / (n // 2)) * chunk cost``.
    Memory bandwidth and the GIL-held parts of a chunk are not modelled: the figure is an
    upper bound on the speed-up.
    """
    detect = {ch: stages_1.get(f"detect_{ch}", 0.0) for ch in chunks}
    t1 = analysis_1_s
    serial = t1 - sum(detect.values())
    per_chunk = {ch: detect[ch] / max(chunks[ch], 1) for ch in chunks}
    pred = {}
    for n in cores:
        per_ch = max(1, n // 2)
        par = max(math.ceil(chunks[ch] / per_ch) * per_chunk[ch] for ch in chunks)
        pred[str(n)] = {"analysis_s": serial + par, "speedup": t1 / (serial + par)}
    return {
        "serial_s": serial,
        "chunk_s": per_chunk,
        "chunks": chunks,
        "analysis_1_s": t1,
        "predicted": pred,
        "amdahl_limit": t1 / serial if serial > 0 else float("inf"),
    }


# ----------------------------------------------------------------------------- scoring


def score_run(out_dir: Path, tif: Path) -> dict[str, Any]:
    """The suite's accuracy figures for a run folder against its scene's truth."""
    from types import SimpleNamespace

    import pandas as pd

    from .evaluate import score_analysis

    prefix = str(tif)[: -len(".tif")]
    truth = pd.read_csv(f"{prefix}_truth_frames.csv")
    result = SimpleNamespace(
        frames=pd.read_csv(out_dir / "frames.csv"), runs=pd.read_csv(out_dir / "runs.csv")
    )
    keys = (
        "body_recall",
        "body_rmse_um",
        "paired_fraction",
        "own_bundle",
        "frame_accuracy",
        "run_accuracy",
        "identity_per_1000",
        "run_share_max_diff_pp",
    )
    scores = score_analysis(result, truth)
    return {k: scores.get(k) for k in keys}


def _median(values: list[float]) -> float:
    vals = [v for v in values if v == v]
    return statistics.median(vals) if vals else float("nan")


def check(figures: dict[str, float]) -> dict[str, dict[str, Any]]:
    """Each target of :data:`SPEED_TARGETS` with its figure and whether it passes."""
    out = {}
    for key, (op, bound) in SPEED_TARGETS.items():
        v = figures.get(key, float("nan"))
        ok = bool(v == v and (v >= bound if op == ">=" else v <= bound))
        out[key] = {"op": op, "bound": bound, "value": v, "pass": ok}
    return out


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ----------------------------------------------------------------------------- the bench


def _tree_mb(run: dict[str, Any]) -> float:
    """Peak RSS (MB) of a run with its children; results of older versions had only its own."""
    return float(run.get("peak_tree_rss_mb", run["peak_rss_mb"]))


def _stages(wall_time_s: dict[str, float]) -> dict[str, float]:
    return {k: float(v) for k, v in wall_time_s.items()}


def _analysis_s(wall_time_s: dict[str, float]) -> float:
    """A run's time without its figures and without writing: what ``--threads`` speeds."""
    return float(wall_time_s["total"]) - float(wall_time_s.get("plots", 0.0))


def run_speed_bench(
    workdir: str | os.PathLike | None = None,
    *,
    quick: bool = False,
    repeat: int = 3,
    long_scene: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every speed figure of issue 19 in one run; the results JSON's content.

    Parameters
    ----------
    workdir : path, optional
        Where the scenes are kept between calls (default: a temporary folder, removed).
    quick : bool
        Small scenes: checks the machinery, the figures mean nothing.
    repeat : int
        Repeats of every timed measurement; medians are reported, every value is kept.
    long_scene : bool
        Also run the long stack (2 × 1024 × 2048 × 200 unless ``quick``).
    progress : callable, optional
        Called with a line of text before each step.

    Returns
    -------
    dict
        ``version``, ``machine`` (cores, load average before and after), ``scenes``,
        ``figures`` (the medians the targets are checked on), ``targets``, ``stages_s``,
        ``imports``, ``threads`` (with the 16-core model), ``cells``, ``accuracy`` and
        ``raw`` (every repeat).
    """
    from . import __version__

    say = progress or (lambda _m: None)
    if repeat < 1:
        from .errors import ParameterError

        raise ParameterError(f"repeat must be >= 1, got {repeat}")
    scenes = speed_scenes(quick=quick)
    with tempfile.TemporaryDirectory(prefix="bacttrack-speed-") as tmp:
        wd = Path(workdir) if workdir is not None else Path(tmp)
        wd.mkdir(parents=True, exist_ok=True)
        started = time.time()
        load_before = load_average()
        tifs = {}
        for key in ("main", "crowd", "long") if long_scene else ("main", "crowd"):
            say(f"scene {key} {asdict(scenes[key])} ...")
            tifs[key] = make_scene(scenes[key], wd)
        outs = wd / "runs"
        outs.mkdir(exist_ok=True)
        raw: dict[str, list[Any]] = {k: [] for k in ("inprocess", "process", "long")}
        raw.update({"threads_1": [], "threads_2": [], "crowd": []})
        raw.update({"cold_prefetch_True": [], "cold_prefetch_False": []})
        for r in range(repeat):
            say(f"repeat {r + 1}/{repeat}: reference pass + in-process run, then process run")
            warm_cache(tifs["main"])
            raw["inprocess"].append(
                _child_json({"tif": str(tifs["main"]), "out": str(outs / "inprocess")})
            )
            raw["process"].append(process_run(tifs["main"], outs / "process"))
            for n in (1, 2):
                raw[f"threads_{n}"].append(
                    _child_json(
                        {
                            "tif": str(tifs["main"]),
                            "out": str(outs / f"threads_{n}"),
                            "threads": n,
                            "plots": "none",
                            "reference": False,
                        }
                    )
                )
            warm_cache(tifs["crowd"])
            raw["crowd"].append(
                _child_json(
                    {
                        "tif": str(tifs["crowd"]),
                        "out": str(outs / "crowd"),
                        "threads": 2,  # as threads_2, which gives the 40-cell figure
                        "plots": "none",
                        "reference": False,
                    }
                )
            )
            for prefetch in (True, False):
                raw[f"cold_prefetch_{prefetch}"].append(
                    _child_json(
                        {
                            "tif": str(tifs["main"]),
                            "out": str(outs / f"cold_{prefetch}"),
                            "preimport": False,
                            "prefetch": prefetch,
                            "reference": False,
                        }
                    )
                )
            if long_scene:
                say(f"repeat {r + 1}/{repeat}: long stack as a process")
                warm_cache(tifs["long"])
                raw["long"].append(process_run(tifs["long"], outs / "long"))
        say("start-up and imports ...")
        help_s = startup_s(("--help",), repeat=repeat)
        version_s = startup_s(("--version",), repeat=repeat)
        imports = [import_times() for _ in range(repeat)]
        say("scoring ...")
        accuracy = score_run(outs / "inprocess", tifs["main"])
        accuracy_crowd = score_run(outs / "crowd", tifs["crowd"])
        load_after = load_average()
    res = _summarise(
        raw,
        scenes=scenes,
        help_s=help_s,
        version_s=version_s,
        imports=imports,
        long_scene=long_scene,
    )
    res.update(
        {
            "version": __version__,
            "quick": quick,
            "repeat": repeat,
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
            "bench_wall_s": time.time() - started,
            "machine": {
                "cpu_count": os.cpu_count(),
                "platform": platform.platform(),
                "python": platform.python_version(),
                "load_average_before": load_before,
                "load_average_after": load_after,
            },
            "scenes": {k: asdict(v) for k, v in scenes.items() if k in tifs},
            "accuracy": accuracy,
            "accuracy_crowd": accuracy_crowd,
        }
    )
    res["targets"] = check(res["figures"])
    return res


def _summarise(
    raw: dict[str, list[Any]],
    *,
    scenes: dict[str, SpeedScene],
    help_s: list[float],
    version_s: list[float],
    imports: list[dict[str, Any]],
    long_scene: bool,
) -> dict[str, Any]:
    """Medians (and the ratios, taken per repeat) from the raw measurements."""
    inp, proc = raw["inprocess"], raw["process"]
    ref = [x["reference_s"] for x in inp]
    main = scenes["main"]
    fig: dict[str, float] = {
        "reference_s": _median(ref),
        "run_inprocess_s": _median([x["run_s"] for x in inp]),
        "run_process_s": _median([x["wall_s"] for x in proc]),
        "run_process_cpu_s": _median([x["cpu_s"] for x in proc]),
        # CPU seconds (all threads) over the reference's: what the load inflates least
        "cpu_ratio_inprocess": _median([x["run_cpu_s"] / x["reference_cpu_s"] for x in inp]),
        "cpu_ratio_process": _median(
            [p["cpu_s"] / x["reference_cpu_s"] for p, x in zip(proc, inp, strict=True)]
        ),
        "ratio_inprocess": _median([x["run_s"] / x["reference_s"] for x in inp]),
        # the process run follows its reference by a few seconds; pair them per repeat
        "ratio_process": _median(
            [p["wall_s"] / x["reference_s"] for p, x in zip(proc, inp, strict=True)]
        ),
        # the run's wait for its figures (drawn beside the tables and the report, by a
        # worker process on >= 2 cores): their cost on the critical path
        "figures_share": _median(
            [x["wall_time_s"].get("plots", 0.0) / x["wall_time_s"]["total"] for x in inp]
        ),
        # the drawing itself, wherever it ran, against the whole run
        "figures_drawing_share": _median(
            [x["wall_time_s"].get("plots_drawing", 0.0) / x["wall_time_s"]["total"] for x in inp]
        ),
        # report.html (figures and cell crops embedded): its own stage, its own share
        "report_share": _median(
            [x["wall_time_s"].get("report", 0.0) / x["wall_time_s"]["total"] for x in inp]
        ),
        # the run with its forked child and worker interpreter (shared pages twice)
        "peak_rss_gb": _median([_tree_mb(x) for x in proc]) * 2**20 / 1e9,
        "peak_rss_gb_main": _median([x["peak_rss_mb"] for x in proc]) * 2**20 / 1e9,
        "fps_inprocess": main.n_frames / _median([x["run_s"] for x in inp]),
        "import_s": _median([i["import_s"] for i in imports]),
        "import_main_s": _median([i.get("import_main_s", i["import_s"]) for i in imports]),
        "help_s": _median(help_s),
        "version_s": _median(version_s),
    }
    # critical path: what a fresh `bacttrack run` pays over the same run with warm imports
    fig["process_overhead_s"] = _median(
        [p["wall_s"] - x["run_s"] for p, x in zip(proc, inp, strict=True)]
    )
    if long_scene and raw["long"]:
        lg, ls = raw["long"], scenes["long"]
        fig["long_fps"] = ls.n_frames / _median([x["wall_s"] for x in lg])
        fig["long_fps_inprocess"] = ls.n_frames / _median([x["wall_time_s"]["total"] for x in lg])
        fig["long_peak_rss_gb"] = _median([_tree_mb(x) for x in lg]) * 2**20 / 1e9
        fig["long_peak_rss_gb_main"] = _median([x["peak_rss_mb"] for x in lg]) * 2**20 / 1e9
    t1 = [_analysis_s(x["wall_time_s"]) for x in raw["threads_1"]]
    t2 = [_analysis_s(x["wall_time_s"]) for x in raw["threads_2"]]
    fig["thread_speedup"] = _median([a / b for a, b in zip(t1, t2, strict=True)])
    det = {
        key: _median(
            [x["wall_time_s"]["detect_red"] + x["wall_time_s"]["detect_green"] for x in raw[src]]
        )
        for key, src in (("40", "threads_2"), ("150", "crowd"))
    }
    stages_1 = {
        k: _median([x["wall_time_s"][k] for x in raw["threads_1"]])
        for k in raw["threads_1"][0]["wall_time_s"]
    }
    model = thread_model(stages_1, chunk_counts(main), analysis_1_s=_median(t1))
    model["measured_2_s"] = _median(t2)
    model["measured_1_s"] = _median(t1)
    stage_keys = inp[0]["wall_time_s"].keys()
    return {
        "figures": fig,
        "stages_s": {k: _median([x["wall_time_s"][k] for x in inp]) for k in stage_keys},
        "imports": {
            "import_s": fig["import_s"],
            "import_main_s": fig["import_main_s"],
            "trackpy_s": _median([i["trackpy_s"] for i in imports]),
            "python_start_s": _median([i["python_start_s"] for i in imports]),
            "process_overhead_s": fig["process_overhead_s"],
            # in-process runs started with only bacttrack.pipeline imported, with and
            # without the trackpy prefetch, against the warm run (everything imported)
            "cold_run_prefetch_s": _median([x["run_s"] for x in raw["cold_prefetch_True"]]),
            "cold_run_no_prefetch_s": _median([x["run_s"] for x in raw["cold_prefetch_False"]]),
            "warm_run_s": fig["run_inprocess_s"],
            "largest_s": imports[-1]["largest_s"],
            "late_imports": sorted({m for x in inp for m in x["late_imports"]}),
        },
        "cells": {
            "detect_s": det,
            "cells": [scenes["main"].n_cells, scenes["crowd"].n_cells],
            "ratio_150_to_40": det["150"] / det["40"],
        },
        "threads": {
            "analysis_s": {"1": _median(t1), "2": _median(t2)},
            "speedup": fig["thread_speedup"],
            "model": model,
        },
        "raw": raw,
    }


def format_speed(res: dict[str, Any]) -> str:
    """The figures as lines of text, each with its target (``*`` = misses it)."""
    f, tg = res["figures"], res["targets"]
    m = res["scenes"]["main"]

    def mark(key: str) -> str:
        t = tg.get(key)
        return "" if t is None else f"  (target {t['op']} {t['bound']}{'' if t['pass'] else ' *'})"

    lines = [
        f"bacttrack {res['version']} speed bench, median of {res['repeat']}; "
        f"{res['machine']['cpu_count']} cores, load average before "
        f"{res['machine']['load_average_before']}, after {res['machine']['load_average_after']}",
        f"scene 2 x {m['height']} x {m['width']} x {m['n_frames']} frames, {m['n_cells']} cells",
        f"  reference (gaussian_filter σ=1, every frame, both channels): {f['reference_s']:.2f} s",
        f"  run in-process (figures included): {f['run_inprocess_s']:.2f} s = "
        f"{f['ratio_inprocess']:.2f} x reference{mark('ratio_inprocess')}",
        f"  run as a process (bacttrack run): {f['run_process_s']:.2f} s = "
        f"{f['ratio_process']:.2f} x reference{mark('ratio_process')}; "
        f"CPU time {f['run_process_cpu_s']:.2f} s",
        f"  CPU time (all threads) / reference's: in-process {f['cpu_ratio_inprocess']:.2f} x, "
        f"process {f['cpu_ratio_process']:.2f} x",
        f"  figures' share of the run (time waited for them): {100 * f['figures_share']:.1f} %"
        f"{mark('figures_share')}; drawing them took {100 * f['figures_drawing_share']:.1f} %"
        f" of the run's wall time, overlapped (report.html {100 * f['report_share']:.1f} %)",
        f"  peak RSS (process with its children): {f['peak_rss_gb']:.2f} GB{mark('peak_rss_gb')}",
        "  stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in res["stages_s"].items()),
    ]
    if "long_fps" in f:
        ls = res["scenes"]["long"]
        lines.append(
            f"long stack 2 x {ls['height']} x {ls['width']} x {ls['n_frames']}: "
            f"{f['long_fps']:.0f} frames/s as a process{mark('long_fps')} "
            f"({f['long_fps_inprocess']:.0f} in-process), peak RSS "
            f"{f['long_peak_rss_gb']:.2f} GB{mark('long_peak_rss_gb')}"
        )
    im = res["imports"]
    lines += [
        f"imports of a run's own process (raw, sequential): "
        f"{im.get('import_main_s', im['import_s']):.2f} s{mark('import_main_s')}, with the "
        f"figures' (imported by its helpers on >= 2 cores) {im['import_s']:.2f} s; "
        f"trackpy alone {im['trackpy_s']:.2f} s; python start {im['python_start_s']:.2f} s",
        f"  critical path: process wall - in-process run {im['process_overhead_s']:.2f} s; "
        f"run started cold {im['cold_run_prefetch_s']:.2f} s with the trackpy prefetch, "
        f"{im['cold_run_no_prefetch_s']:.2f} s without, warm {im['warm_run_s']:.2f} s",
        "  largest imports (s): " + ", ".join(f"{k} {v:.2f}" for k, v in im["largest_s"].items()),
        f"start-up: --help {f['help_s']:.2f} s{mark('help_s')}, --version "
        f"{f['version_s']:.2f} s{mark('version_s')}",
    ]
    c = res["cells"]
    lines.append(
        f"detection (both channels, s): {c['cells'][0]} cells {c['detect_s']['40']:.2f}, "
        f"{c['cells'][1]} cells {c['detect_s']['150']:.2f} (x {c['ratio_150_to_40']:.2f})"
    )
    th = res["threads"]
    pred = th["model"]["predicted"]
    lines.append(
        f"analysis 1 thread {th['analysis_s']['1']:.2f} s, 2 threads "
        f"{th['analysis_s']['2']:.2f} s: x {th['speedup']:.2f}{mark('thread_speedup')}; "
        "chunk model: "
        + ", ".join(
            f"{n} cores {p['analysis_s']:.2f} s (x {p['speedup']:.2f})" for n, p in pred.items()
        )
        + f" (serial part {th['model']['serial_s']:.2f} s, limit x "
        f"{th['model']['amdahl_limit']:.2f})"
    )
    a = res["accuracy"]
    lines.append(
        "accuracy (suite figures, same run): "
        + ", ".join(f"{k} {v:.4g}" for k, v in a.items() if isinstance(v, (int, float)))
    )
    return "\n".join(lines)


def save_results(res: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``res`` as JSON at ``path`` atomically; an existing file is replaced only when
    bacttrack wrote it (:func:`bacttrack._io.output_file`)."""
    from ._io import json_text, output_file

    path = Path(path)
    with output_file(path) as tmp:
        tmp.write_text(json_text(_finite(res)))
    return path


def _finite(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float as None (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def results_name(version: str, *, quick: bool = False) -> str:
    """``<version>-speed.json`` (``-speed-quick``): beside the suite's ``<version>.json``."""
    return f"{version}-speed{'-quick' if quick else ''}.json"
