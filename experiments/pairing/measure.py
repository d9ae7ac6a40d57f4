"""Pairing and identity figures on the validation suite's conditions (issue 21).

Usage::

    python experiments/pairing/measure.py [--conditions baseline,long_bundles,...]
        [--seeds 0,1] [--size 320 --frames 150] [--baseline] [--set pair.key=value]

Scenes are the suite's conditions (:mod:`bacttrack.synth.conditions`: bundle lengths
2.5-5 µm, defocus, SNR, density, flow, crossing/touching cells ...) at an intermediate
size (default 320² px x 150 frames; the suite's full size is 512² x 200). Detections
are cached under ``--cache`` (they depend on neither linking nor pairing; green ones
before the length split of :mod:`bacttrack.detect.elongated`, which is applied here with
the parameters given); linking, pairing, velocities, modes and runs run in-process as in
:func:`bacttrack.pipeline.analyse` (drift given as the scene's own, as the suite does),
and everything is scored with the suite's :func:`bacttrack.evaluate.score_analysis`, plus
the quality self-check (:func:`bacttrack.quality.quality_check`).

``--baseline`` runs pair.py and link.py of commit ``b4f913b`` (before issue 21) with its
defaults (3 µm radius, co-occurrence 0.3) on the same detections.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pandas as pd

from bacttrack.detect import detect_channel
from bacttrack.detect.elongated import split_elongated
from bacttrack.detect.merged import merged_body_halves
from bacttrack.drift import Drift
from bacttrack.evaluate import score_analysis
from bacttrack.merge_fill import fill_merged_bodies
from bacttrack.modes import add_velocity, label_frames
from bacttrack.params import PipelineParams
from bacttrack.quality import quality_check
from bacttrack.runs import split_runs
from bacttrack.synth import draw_recording
from bacttrack.synth.conditions import CONDITIONS, condition_spec

BASELINE_COMMIT = "b4f913b"
DEFAULT_CONDITIONS = (
    "baseline,long_bundles,short_bundles,defocus,dim_snr2,dense_60,crowded_120,flow_100,"
    "crossing,touching"
)
SHOWN = [
    "condition",
    "seed",
    "paired_fraction",
    "own_bundle",
    "frame_accuracy",
    "run_accuracy",
    "identity_per_1000",
    "swaps_per_1000",
    "fragments_per_1000",
    "body_recall",
    "run_share_max_diff_pp",
    "cells_out",
    "truth_cells_visible",
    "q_paired",
    "q_p50",
    "q_frag",
    "q_amb",
    "q_warn",
]


def _load_old(name: str) -> types.ModuleType:
    """bacttrack/<name>.py of BASELINE_COMMIT as a module (relative imports made absolute)."""
    src = subprocess.run(
        ["git", "show", f"{BASELINE_COMMIT}:bacttrack/{name}.py"],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[2],
    ).stdout
    src = src.replace(
        "from .modes import require_columns", "from bacttrack._schema import require_columns"
    )
    src = src.replace("from .", "from bacttrack.")
    spec = importlib.util.spec_from_loader(f"_old_{name}", loader=None)
    mod = importlib.util.module_from_spec(spec)
    exec(compile(src, f"{BASELINE_COMMIT}:{name}.py", "exec"), mod.__dict__)  # noqa: S102
    return mod


def scene(name: str, seed: int, size: int, frames: int, cache: Path) -> dict:
    """Truth, detections and calibration of one condition (cached)."""
    path = cache / f"{name}_s{seed}_{size}_{frames}.pkl"
    if path.exists():
        return pd.read_pickle(path)
    spec = condition_spec(name, shape=(size, size), n_frames=frames)
    rec = draw_recording(scene=spec, seed=seed)
    p = PipelineParams()
    data = {
        "truth": rec.frames,
        "runs": rec.runs,
        # cached before the splits of touching bodies and of bundles in a line, which
        # analyse_tables applies with its params
        "red": detect_channel(
            rec.stack[:, 0],
            params=p.detect_red.replace(split_area_factor=None),
            pixel_size_um=rec.pixel_size_um,
        ),
        "green": detect_channel(
            rec.stack[:, 1],
            params=p.detect_green.replace(split_length_factor=None),
            pixel_size_um=rec.pixel_size_um,
        ),
        "fps": rec.fps,
        "pixel_size_um": rec.pixel_size_um,
        "shape": rec.shape,
        "drift": tuple(rec.drift_um_s),
        "n_frames": frames,
    }
    cache.mkdir(parents=True, exist_ok=True)
    pd.to_pickle(data, path)
    return data


def analyse_tables(data: dict, params: PipelineParams, *, baseline: bool = False):
    """link -> pair -> velocity -> modes -> runs (as pipeline.analyse); info of pairing."""
    if baseline:
        link_mod, pair_mod = _load_old("link"), _load_old("pair")
        pp = params.pair.replace(search_radius_um=3.0, min_cooccurrence_fraction=0.3)
    else:
        from bacttrack import link as link_mod
        from bacttrack import pair as pair_mod

        pp = params.pair
    fps = data["fps"]
    vx, vy = data["drift"]
    drift = Drift(vx_um_s=vx, vy_um_s=vy) if (vx or vy) else Drift.zero()
    dv = (vx, vy) if params.link.predictive else None
    green = split_elongated(
        data["green"],
        factor=params.detect_green.split_length_factor,
        pixel_size_um=data["pixel_size_um"],
    )
    kw = {} if baseline else {"merged_factor": params.detect_red.split_area_factor}
    tr = link_mod.link_channel(data["red"], params=params.link, fps=fps, drift_um_s=dv, **kw)
    if not baseline:
        halves = merged_body_halves(data["red"], factor=params.detect_red.split_area_factor)
        tr = fill_merged_bodies(tr, halves, min_frames=params.link.min_track_frames)
    tg = link_mod.link_channel(green, params=params.link, fps=fps, drift_um_s=dv)
    if baseline:
        paired, info = pair_mod.pair_tracks(tr, tg, params=pp), {}
    else:
        paired, info = pair_mod.pair_tracks(tr, tg, params=pp, return_info=True)
    table = add_velocity(paired, fps=fps, drift=drift, params=params.modes)
    table = label_frames(table, drift=drift, params=params.modes)
    frames, runs = split_runs(table, fps=fps, params=params.runs)
    return types.SimpleNamespace(frames=frames, runs=runs, tracks_red=tr, tracks_green=tg), info


def score(name: str, seed: int, data: dict, params: PipelineParams, baseline: bool) -> dict:
    t0 = time.perf_counter()
    result, info = analyse_tables(data, params, baseline=baseline)
    wall = time.perf_counter() - t0
    h, w = data["shape"]
    field = ((h - 1) * data["pixel_size_um"], (w - 1) * data["pixel_size_um"])
    s = score_analysis(result, data["truth"], field_um=field)
    qf, warns = quality_check(
        result.frames, field_um=field, last_frame=data["n_frames"] - 1, pairing=info
    )
    return {
        "condition": name,
        "seed": seed,
        "target_class": CONDITIONS[name].targets,
        **s,
        "cells_out": int(result.frames["cell_id"].nunique()),
        "q_paired": qf["paired_fraction"],
        "q_p50": qf["p_len_quantiles_um"].get("q50", np.nan),
        "q_p95": qf["p_len_quantiles_um"].get("q95", np.nan),
        "q_frag": qf["fragments_per_1000"],
        "q_amb": qf["ambiguous_fraction"],
        "q_interp": qf["interpolated_fraction"],
        "q_split": qf["split_fraction"],
        "q_body_interp": qf.get("body_interpolated_fraction", float("nan")),
        "q_warn": len(warns),
        "unamb_p50": info.get("p_len_quantiles_um", {}).get("q50", np.nan),
        "analysis_s": wall,
    }


def main(argv: list[str] | None = None) -> pd.DataFrame:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default=DEFAULT_CONDITIONS)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--cache", default="/tmp/bacttrack_pairing_cache")
    ap.add_argument("--baseline", action="store_true", help=f"pair/link of {BASELINE_COMMIT}")
    ap.add_argument("--set", action="append", default=[], help="section.key=JSON value")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args(argv)
    over: dict = {}
    for item in args.set:
        key, value = item.split("=", 1)
        section, name = key.split(".")
        over.setdefault(section, {})[name] = json.loads(value)
    params = PipelineParams().merged(over) if over else PipelineParams()
    rows = []
    for name in args.conditions.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            data = scene(name, seed, args.size, args.frames, Path(args.cache))
            rows.append(score(name, seed, data, params, args.baseline))
            print(f"{name} seed {seed} done", file=sys.stderr)
    df = pd.DataFrame(rows)
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(df[SHOWN].round(4).to_string(index=False))
    if args.json:
        df.to_json(args.json, orient="records", indent=1)
    return df


if __name__ == "__main__":
    main()
