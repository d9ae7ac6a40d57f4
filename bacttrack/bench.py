"""``bacttrack bench``: speed, memory and accuracy of the pipeline on synthetic scenes.

Each scene runs in a fresh Python process so that its peak RSS and its import time are
its own. Within that process the bare memory-mapped pass over the same file (the
hardware floor: every byte of the stack touched once) is timed right before the
pipeline, so the ratio between the two is measured on the same machine state.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import click

T_START = time.perf_counter()


@dataclass(frozen=True)
class Scene:
    """One benchmark scene (sizes are per channel)."""

    name: str
    height: int
    width: int
    n_frames: int
    n_cells: int
    drift_um_s: tuple[float, float] = (0.0, 0.0)
    seed: int = 1


SCENES = {
    "tiny": Scene("tiny", 128, 128, 60, 4),
    "256": Scene("256", 256, 256, 300, 5),
    "512": Scene("512", 512, 512, 300, 20),
    "1024x2048": Scene("1024x2048", 1024, 2048, 100, 80),
    "4gb": Scene("4gb", 1024, 2048, 1000, 40),
}
DEFAULT_SCENES = ("256", "512", "1024x2048")


def bare_pass_s(path: str | os.PathLike) -> float:
    """Seconds to touch every pixel of a TIFF once through a memory map."""
    import numpy as np
    import tifffile

    t0 = time.perf_counter()
    mm = tifffile.memmap(path, mode="r")
    total = 0
    step = max(1, (1 << 26) // max(mm[0].nbytes, 1))  # ~64 MB per block
    for a in range(0, mm.shape[0], step):
        total += int(np.asarray(mm[a : a + step]).sum(dtype=np.uint64))
    del mm
    return time.perf_counter() - t0


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def run_scene(
    scene: Scene,
    workdir: Path,
    *,
    accuracy: bool = True,
    overrides: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Generate ``scene`` (if needed), time the bare pass and the pipeline, score it."""
    t_imp = time.perf_counter()
    import pandas as pd

    # the stages' heavy dependencies, so that their import is not timed as analysis
    import scipy.optimize  # noqa: F401
    import skimage.registration  # noqa: F401
    import skimage.segmentation  # noqa: F401
    import trackpy  # noqa: F401

    from . import angles, detect, drift, link, modes, pair, runs, stack, stats  # noqa: F401
    from .evaluate import detection_scores, mode_scores
    from .params import PipelineParams
    from .pipeline import analyse, open_input
    from .synth import draw_recording, write_recording

    import_s = time.perf_counter() - t_imp
    prefix = workdir / f"scene_{scene.name}"
    tif = prefix.with_suffix(".tif")
    t0 = time.perf_counter()
    if not tif.exists():
        rec = draw_recording(
            n_cells=scene.n_cells,
            shape=(scene.height, scene.width),
            n_frames=scene.n_frames,
            drift_um_s=scene.drift_um_s,
            seed=scene.seed,
            render=False,
        )
        write_recording(rec, prefix)
    synth_s = time.perf_counter() - t0
    bare = bare_pass_s(tif)
    params = PipelineParams()
    if overrides:
        params = params.merged(overrides)
    rss_before = _peak_rss_mb()
    t0 = time.perf_counter()
    recording = open_input(tif, params=params.stack)
    result = analyse(recording, params=params, with_stats=True)
    total = time.perf_counter() - t0
    out: dict[str, Any] = {
        "scene": asdict(scene),
        "stack_mb": tif.stat().st_size / 2**20,
        "synth_s": synth_s,
        "import_s": import_s,
        "bare_pass_s": bare,
        "pipeline_s": total,
        "fps": scene.n_frames / total,
        "ratio_to_bare": total / bare if bare > 0 else float("nan"),
        "stages_s": result.timings,
        "peak_rss_mb": _peak_rss_mb(),
        "peak_rss_before_mb": rss_before,
        "skipped": result.skipped,
    }
    if accuracy:
        truth = pd.read_csv(f"{prefix}_truth_frames.csv")
        truth_runs = pd.read_csv(f"{prefix}_truth_runs.csv")
        red = detection_scores(result.tracks_red, truth, xy=("x_um", "y_um"))
        field = (scene.height * recording.pixel_size_um, scene.width * recording.pixel_size_um)
        green = detection_scores(
            result.tracks_green,
            truth,
            xy=("flag_x_um", "flag_y_um"),
            field_um=field,
            inset_um=1.5,
            isolation_um=4.0,
        )
        modes = mode_scores(result.frames, result.runs, truth, truth_runs)
        out["accuracy"] = {
            "body_rmse_um": red["rmse_isolated_um"],
            "body_p95_um": red["p95_error_um"],
            "body_recall": red["recall"],
            "body_false": red["false_rate"],
            "bundle_rmse_um": green["rmse_isolated_um"],
            "bundle_recall": green["recall"],
            "bundle_false": green["false_rate"],
            **{
                k: modes[k]
                for k in (
                    "paired_fraction",
                    "frame_accuracy",
                    "run_accuracy",
                    "own_bundle",
                    "switch_recall",
                    "spurious_boundaries",
                )
            },
        }
    return out


def _child(scene_name: str, workdir: str, accuracy: bool, overrides: str) -> None:
    """Entry of the per-scene subprocess: print one JSON line."""
    scene = SCENES[scene_name]
    res = run_scene(
        scene,
        Path(workdir),
        accuracy=accuracy,
        overrides=json.loads(overrides) if overrides else None,
    )
    res["process_start_to_import_s"] = T_START
    print(json.dumps(res, default=float))


def run_in_subprocess(
    scene: str, workdir: Path, *, accuracy: bool = True, overrides: dict | None = None
) -> dict[str, Any]:
    cmd = [
        sys.executable,
        "-c",
        "import sys, time; t=time.perf_counter(); import bacttrack.bench as b; "
        "b._child(*sys.argv[1:3], sys.argv[3] == '1', sys.argv[4]); ",
        scene,
        str(workdir),
        "1" if accuracy else "0",
        json.dumps(overrides or {}),
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"scene {scene} failed: {proc.stderr.strip().splitlines()[-1:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["process_wall_s"] = time.perf_counter() - t0
    return res


def startup_s() -> float:
    """Seconds for `bacttrack --version` in a fresh interpreter (start-up + CLI import)."""
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "bacttrack.cli", "--version"], capture_output=True, check=True
    )
    return time.perf_counter() - t0


def format_table(results: list[dict[str, Any]]) -> str:
    head = (
        f"{'scene':>10} {'frames':>6} {'cells':>5} {'MB':>7} {'bare s':>7} {'run s':>7} "
        f"{'fps':>7} {'x bare':>7} {'RSS MB':>7} {'rmse':>6} {'recall':>6} "
        f"{'mode':>6} {'run':>6}"
    )
    lines = [head, "-" * len(head)]
    nan = float("nan")
    for r in results:
        s, a = r["scene"], r.get("accuracy", {})
        lines.append(
            f"{s['name']:>10} {s['n_frames']:>6} {s['n_cells']:>5} {r['stack_mb']:>7.0f} "
            f"{r['bare_pass_s']:>7.3f} {r['pipeline_s']:>7.2f} {r['fps']:>7.0f} "
            f"{r['ratio_to_bare']:>7.1f} {r['peak_rss_mb']:>7.0f} "
            f"{a.get('body_rmse_um', nan):>6.3f} {a.get('body_recall', nan):>6.3f} "
            f"{a.get('frame_accuracy', nan):>6.3f} "
            f"{a.get('run_accuracy', nan):>6.3f}"
        )
    lines.append("")
    for r in results:
        stages = ", ".join(f"{k} {v:.2f}" for k, v in r["stages_s"].items())
        lines.append(f"{r['scene']['name']}: stages (s): {stages}; imports {r['import_s']:.2f} s")
    return "\n".join(lines)


SUITE_COLUMNS = (  # (score key, header, format, scale)
    ("body_recall", "recall", "{:.3f}", 1.0),
    ("paired_fraction", "paired", "{:.3f}", 1.0),
    ("own_bundle", "own", "{:.4f}", 1.0),
    ("own_bundle_all", "own_all", "{:.4f}", 1.0),  # out of focus too; no target
    # own bundle of the cells away from others (no target), and the share in encounters
    ("own_bundle_apart", "own_apart", "{:.4f}", 1.0),
    ("encounter_share", "enc", "{:.2f}", 1.0),
    ("frame_accuracy", "frame", "{:.4f}", 1.0),
    ("run_accuracy", "run", "{:.3f}", 1.0),
    ("identity_per_1000", "id/1k", "{:.1f}", 1.0),
    ("run_share_max_diff_pp", "share", "{:.1f}", 1.0),
)


def format_suite_table(results: list[dict[str, Any]]) -> str:
    """The suite as a table; a ``*`` marks a figure that misses its target.

    Columns: body recall, in-focus cell-frames paired, own bundle (of those paired; own_all:
    of every paired frame, out of focus too; own_apart: of the paired cells with no other
    cell's body or bundle within 2.5 µm of theirs; enc: the share of in-focus cell-frames
    with one), frame-label accuracy (paired frames),
    run-label accuracy (runs >= 10 frames), identity swaps + fragments per
    1000 matched cell-frames, max difference of the run shares per mode (points).
    """
    head = (
        f"{'condition':<18} {'class':<7} {'cells':>5} {'runs':>4} "
        + " ".join(f"{h:>8}" for _, h, _, _ in SUITE_COLUMNS)
        + "  pass"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        sc, tg = r["scores"], r["targets"]
        cells = []
        for key, _, fmt, scale in SUITE_COLUMNS:
            v = sc.get(key, float("nan"))
            txt = "n/a" if v is None or v != v else fmt.format(v * scale)
            if key in tg and not tg[key]["pass"]:
                txt += "*"
            cells.append(f"{txt:>8}")
        verdict = {True: "yes", False: "NO", None: "-"}[r["pass"]]
        lines.append(
            f"{r['condition']:<18} {r['target_class']:<7} {sc['truth_cells_visible']:>5.0f} "
            f"{sc['n_runs_truth']:>4.0f} " + " ".join(cells) + f"  {verdict}"
        )
    n_t = sum(r["pass"] is not None for r in results)
    n_p = sum(r["pass"] is True for r in results)
    lines.append("")
    lines.append(f"{n_p} of {n_t} conditions with targets pass (* = figure misses its target)")
    return "\n".join(lines)


def run_suite(
    names: list[str] | None = None,
    *,
    quick: bool = False,
    seed: int = 0,
    seeds: list[int] | tuple[int, ...] | None = None,
    progress: Any = None,
    workdir: str | os.PathLike | None = None,
    keep: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Score every named suite condition (all by default); the bench JSON's content.

    ``seeds`` (default: ``[seed]``) draws each condition once per seed; with more than
    one, a condition's ``scores`` are the means over its seeds, its targets are checked on
    those means, and ``per_seed`` holds each seed's own scores and verdict (one run is
    1-2 points of a run share, so a single scene is a noisy verdict). ``keep`` then gets
    one ``seed<N>/`` folder per seed.
    """
    from . import __version__
    from .evaluate import score_condition
    from .synth.conditions import TARGETS, condition_names

    names = names or condition_names()
    seeds = [int(seed)] if seeds is None else [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: give at least one seed")
    results = []
    t0 = time.perf_counter()
    for n in names:
        per = []
        for s in seeds:
            if progress is not None:
                progress(f"condition {n} ..." if len(seeds) == 1 else f"condition {n} seed {s} ...")
            k = keep if keep is None or len(seeds) == 1 else Path(keep) / f"seed{s}"
            per.append(score_condition(n, quick=quick, seed=s, workdir=workdir, keep=k))
        results.append(per[0] if len(per) == 1 else combine_seeds(per))
    return _no_nan(
        {
            "version": __version__,
            "suite": "quick" if quick else "full",
            "seed": seeds[0],
            "seeds": seeds,
            "cpu_count": os.cpu_count(),
            "wall_s": time.perf_counter() - t0,
            "targets": {k: {m: list(v) for m, v in t.items()} for k, t in TARGETS.items()},
            "conditions": results,
        }
    )


def combine_seeds(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """One condition's results over several seeds (:func:`score_condition` dicts): the
    mean of every numeric score (NaN where no seed has the figure), targets on the means."""
    import numpy as np

    from .evaluate import check_targets

    first = per_seed[0]
    keys = [k for k, v in first["scores"].items() if isinstance(v, int | float)]
    scores: dict[str, float] = {}
    for k in keys:
        vals = np.array([r["scores"].get(k, np.nan) for r in per_seed], dtype=float)
        vals = vals[np.isfinite(vals)]
        scores[k] = float(vals.mean()) if len(vals) else float("nan")
    targets = check_targets(scores, first["target_class"]) if first["targets"] else {}
    return {
        **{k: v for k, v in first.items() if k not in ("seed", "scores", "targets", "pass")},
        "seed": [r["seed"] for r in per_seed],
        "scores": scores,
        "targets": targets,
        "pass": all(t["pass"] for t in targets.values()) if targets else None,
        "per_seed": [
            {"seed": r["seed"], "scores": r["scores"], "pass": r["pass"]} for r in per_seed
        ],
    }


def _no_nan(obj: Any) -> Any:
    """NaN (a figure with nothing to score) as None, which JSON can hold."""
    if isinstance(obj, dict):
        return {k: _no_nan(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_no_nan(v) for v in obj]
    if isinstance(obj, float) and obj != obj:
        return None
    return obj


@click.command("bench")
@click.option(
    "--scenes",
    default=",".join(DEFAULT_SCENES),
    show_default=True,
    help=f"Comma-separated scene names from: {', '.join(SCENES)}.",
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False),
    default="bench.json",
    show_default=True,
    help="JSON file with every figure.",
)
@click.option(
    "--workdir",
    type=click.Path(file_okay=False),
    default=None,
    help="Where to keep the generated scenes (default: a temporary folder).",
)
@click.option("--no-accuracy", is_flag=True, help="Skip scoring against the truth.")
@click.option(
    "--suite",
    is_flag=True,
    help="Run the validation suite: named scene conditions scored against their targets.",
)
@click.option("--quick", is_flag=True, help="With --suite: small scenes (256² x 60 frames).")
@click.option(
    "--condition",
    "conditions",
    multiple=True,
    metavar="NAME",
    help="With --suite: run only this condition (repeatable).",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="With --suite: write the figures here (default: the --out file).",
)
@click.option(
    "--seed",
    "seeds",
    type=int,
    multiple=True,
    help="With --suite: scene seed (default 0); repeat it for the mean over several seeds.",
)
@click.option(
    "--speed",
    is_flag=True,
    help="Speed bench (bacttrack.bench_speed): run vs a reference pass, stages, RSS, imports, "
    "threads; with --quick on small scenes; JSON to --json or --out.",
)
def bench_command(
    scenes: str,
    out_path: str,
    workdir: str | None,
    no_accuracy: bool,
    suite: bool,
    quick: bool,
    conditions: tuple[str, ...],
    json_path: str | None,
    seeds: tuple[int, ...] = (),
    speed: bool = False,
) -> None:
    """Speed, memory and accuracy on synthetic scenes; prints a table, writes JSON.

    With --suite: accuracy on the validation suite's named conditions (bundle lengths,
    defocus, dim cells, crowding, flow, bleaching, crossing, touching and turning cells,
    hot pixels, 50 and 200 frames/s), each against its targets.
    """
    from ._io import check_output_file, json_text, output_file
    from .errors import InputError

    def write(obj: Any, path: str) -> None:  # never over a file bacttrack did not write
        with output_file(path) as tmp:
            tmp.write_text(json_text(obj))

    if suite:
        from .synth.conditions import CONDITIONS

        for n in conditions:
            if n not in CONDITIONS:
                raise InputError(
                    f"--condition: unknown condition {n!r}; choose from {', '.join(CONDITIONS)}"
                )
        check_output_file(json_path or out_path)  # refuse before the long run, not after
        res = run_suite(
            list(conditions) or None,
            quick=quick,
            seeds=list(seeds) or [0],
            progress=lambda m: click.echo(m, err=True),
            workdir=workdir,
        )
        if len(res["seeds"]) > 1:
            click.echo(f"means over seeds {', '.join(map(str, res['seeds']))}")
        click.echo(format_suite_table(res["conditions"]))
        write(res, json_path or out_path)
        return
    if speed:  # issue 19's speed figures (bacttrack/bench_speed.py)
        from .bench_speed import format_speed, run_speed_bench, save_results

        res = run_speed_bench(workdir, quick=quick, progress=lambda m: click.echo(m, err=True))
        click.echo(format_speed(res))
        save_results(res, json_path or out_path)
        return
    if quick or conditions or json_path or seeds:
        raise click.UsageError("--quick, --condition, --json and --seed need --suite")
    check_output_file(out_path)
    names = [s.strip() for s in scenes.split(",") if s.strip()]
    for n in names:
        if n not in SCENES:
            raise InputError(f"unknown scene {n!r}; choose from {', '.join(SCENES)}")
    with tempfile.TemporaryDirectory(prefix="bacttrack-bench-") as tmp:
        wd = Path(workdir) if workdir else Path(tmp)
        wd.mkdir(parents=True, exist_ok=True)
        startup = startup_s()
        results = []
        for n in names:
            click.echo(f"scene {n} ...", err=True)
            results.append(run_in_subprocess(n, wd, accuracy=not no_accuracy))
    click.echo(format_table(results))
    click.echo(f"\nCLI start-up (`bacttrack --version`, fresh interpreter): {startup:.2f} s")
    write({"startup_s": startup, "scenes": results, "cpu_count": os.cpu_count()}, out_path)
