"""Score bacttrack on scenes drawn by ``draw_scene.py`` (not by ``bacttrack.synth``).

Usage::

    python experiments/independent/score.py --out /tmp/indep/scores.json \\
        --scene baseline:20:0 --scene dense:60:0 [--frames 200] [--size 512] [--keep DIR]

Each ``--scene NAME:CELLS:SEED[:VX:VY]`` is drawn (cached under ``--work``; with
``--bundle-length LO HI`` µm, ``--signal`` x the calibrated brightness, ``--pixel-size``
and ``--fps`` for all of them), analysed with the default parameters
(``bacttrack.pipeline.analyse``, the flow given as the drift, as the validation suite
does) and scored with the suite's own figures (``bacttrack.evaluate.score_analysis``).
The JSON holds every figure per scene; the table printed beside it shows the ones issue
21 sets targets for, and the self-check's warnings.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from bacttrack._cli_common import parse_set
from bacttrack._io import check_output_file, output_files
from bacttrack.errors import InputError

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

VISIBLE_INSET_UM = 1.0
FIGURES = (
    ("recall", "body_recall"),
    ("paired", "paired_fraction"),
    ("own", "own_bundle"),
    ("own_apart", "own_bundle_apart"),
    ("enc", "encounter_share"),
    ("frame", "frame_accuracy"),
    ("run", "run_accuracy"),
    ("id/1k", "identity_per_1000"),
    ("share", "run_share_max_diff_pp"),
)


def draw(
    name: str,
    cells: int,
    seed: int,
    flow,
    *,
    frames: int,
    size: int,
    work: Path,
    bundle_um: tuple[float, float] | None = None,
    signal: float = 1.0,
    pixel_size_um: float = 0.1083,
    fps: float = 100.0,
) -> Path:
    """The scene's folder (drawn once, then reused)."""
    from draw_scene import SIGNAL_E, draw_scene, write_scene

    tag = "" if bundle_um is None else f"_L{bundle_um[0]:g}-{bundle_um[1]:g}"
    tag += "" if signal == 1.0 else f"_sig{signal:g}"
    tag += "" if pixel_size_um == 0.1083 else f"_px{pixel_size_um:g}"
    tag += "" if fps == 100.0 else f"_fps{fps:g}"
    d = work / f"{name}_c{cells}_s{seed}_f{frames}_{size}{tag}"
    if not (d / "truth_frames.csv").exists():  # write_scene refuses a half-written folder
        extra = {} if bundle_um is None else {"bundle_length_um": tuple(bundle_um)}
        if signal != 1.0:
            extra["signal_e"] = tuple(signal * e for e in SIGNAL_E)
        extra.update(pixel_size_um=pixel_size_um, fps=fps)
        stack, truth = draw_scene(
            n_cells=cells, n_frames=frames, shape=(size, size), seed=seed, flow_um_s=flow, **extra
        )
        write_scene(d, stack, truth, px=pixel_size_um, fps=fps)
    return d


def in_view(truth: pd.DataFrame, field_um: tuple[float, float]) -> pd.DataFrame:
    """``truth`` with ``visible`` under the suite's convention
    (``bacttrack.synth.SceneSpec.visible_inset_um``): a body whose centre lies within
    1 µm of the border is half cut off and counts as out of view."""
    lo, (h, w) = VISIBLE_INSET_UM, field_um
    inside = truth["x_um"].between(lo, w - lo) & truth["y_um"].between(lo, h - lo)
    return truth.assign(visible=truth["visible"].astype(bool) & inside)


def score(d: Path, flow, keep: Path | None, overrides: dict | None = None) -> dict:
    from bacttrack.drift import Drift
    from bacttrack.evaluate import score_analysis, scored_run_frames
    from bacttrack.params import PipelineParams
    from bacttrack.pipeline import analyse, open_input

    truth = pd.read_csv(d / "truth_frames.csv")
    params = PipelineParams().merged(overrides) if overrides else PipelineParams()
    rec = open_input(d / "scene.tif", params=params.stack)
    ny, nx = rec.red.shape[1:]
    field = ((ny - 1) * rec.pixel_size_um, (nx - 1) * rec.pixel_size_um)
    truth = in_view(truth, field)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = analyse(
            rec,
            params=params,
            drift=Drift(vx_um_s=float(flow[0]), vy_um_s=float(flow[1])),
            with_stats=False,
        )
    run_s = time.perf_counter() - t0
    sc = score_analysis(res, truth, field_um=field, min_run_frames=scored_run_frames(rec.fps))
    sc["analyse_s"] = run_s
    sc["pixel_size_um"], sc["fps"] = rec.pixel_size_um, rec.fps
    sc["p_len_median_um"] = float(res.pairing.get("p_len_median_um", np.nan))
    # the self-check a user sees without ground truth: which figures left the suite's range
    sc["quality_warnings"] = " | ".join(res.quality.get("warnings", []))
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        names = [keep / f"{d.name}_{part}.csv" for part in ("frames", "runs", "truth")]
        # never over a file bacttrack did not write (the folder's registry)
        with output_files(names) as tmp:
            for table, path in zip((res.frames, res.runs, truth), tmp, strict=True):
                table.to_csv(path, index=False)
    return {k: v for k, v in sc.items() if not isinstance(v, (dict, list))}


def _warned(sc: dict) -> str:
    return f" warnings: {sc['quality_warnings']}" if sc.get("quality_warnings") else ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", action="append", required=True, help="NAME:CELLS:SEED[:VX:VY]")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--work", type=Path, default=Path("/tmp/indep/scenes"))
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--bundle-length", type=float, nargs=2, default=None, help="LO HI (µm)")
    ap.add_argument("--signal", type=float, default=1.0, help="x the calibrated brightness")
    ap.add_argument("--pixel-size", type=float, default=0.1083, help="µm per pixel")
    ap.add_argument("--fps", type=float, default=100.0, help="frames per second")
    ap.add_argument("--set", action="append", default=[], help="SECTION.KEY=VALUE (TOML value)")
    a = ap.parse_args(argv)
    overrides = parse_set(None, None, tuple(a.set))
    try:
        check_output_file(a.out)  # before the work, not after it
        return _run(a, overrides)
    except (InputError, FileExistsError) as exc:
        print(exc, file=sys.stderr)
        return 2


def _run(a: argparse.Namespace, overrides: dict) -> int:
    results = {}
    for spec in a.scene:
        parts = spec.split(":")
        name, cells, seed = parts[0], int(parts[1]), int(parts[2])
        flow = (float(parts[3]), float(parts[4])) if len(parts) == 5 else (0.0, 0.0)
        d = draw(
            name,
            cells,
            seed,
            flow,
            frames=a.frames,
            size=a.size,
            work=a.work,
            bundle_um=a.bundle_length,
            signal=a.signal,
            pixel_size_um=a.pixel_size,
            fps=a.fps,
        )
        results[spec] = score(d, flow, a.keep, overrides)
        row = " ".join(f"{k} {results[spec][v]:.4f}" for k, v in FIGURES)
        print(f"{spec:24s} {row}{_warned(results[spec])}", flush=True)
    print("means per scene kind")
    kinds: dict[str, list[dict]] = {}
    for spec, sc in results.items():
        kinds.setdefault(spec.split(":")[0], []).append(sc)
    for kind, scs in kinds.items():
        row = " ".join(f"{k} {np.mean([sc[v] for sc in scs]):.4f}" for k, v in FIGURES)
        print(f"{kind:10s} n={len(scs)} {row}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with output_files([a.out]) as (tmp,):  # never over a file bacttrack did not write
        tmp.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
