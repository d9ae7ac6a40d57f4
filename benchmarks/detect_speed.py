"""Speed and accuracy of ``detect_channel`` per channel, and its cost with crowding.

Usage::

    python benchmarks/detect_speed.py [--repeat 3] [--frames 300] [--threads 1 2]
                                      [--ref DIR] [--only NAME ...] [--no-crowd]

Two parts, each timed per channel, best of ``--repeat`` runs (wall clock and process
CPU time: the machine is shared, and CPU time moves less with the other jobs on it):

* **speed scenes**: ``bacttrack.bench_speed``'s ``main`` (40 cells) and ``crowd``
  (150 cells) scenes, 2 x 512 x 512 x ``--frames``, written once under
  ``/tmp/detspeed/``. With ``--ref DIR`` (a copy of an earlier ``bacttrack/detect``
  package, e.g. ``git archive HEAD bacttrack/detect | tar -x -C /tmp/old``, then
  ``--ref /tmp/old/bacttrack/detect``), the earlier and the current code run in turns in
  one process, so their ratio is measured under the same load; the table also reports
  the crowd / main cost ratio (issue 19: it should grow with pixels, not cells) and
  whether the two give the same detections (count per frame, largest centre shift).
* **variants** on the 20-cell 'still' scene (``draw_recording(shape=(512, 512),
  n_frames=300, n_cells=20, seed=11)``, ``/tmp/detspeed/still``): each a set of
  ``bacttrack.detect.settings`` values, timed single-threaded and scored with
  ``bacttrack.evaluate.detection_scores``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import pandas as pd

from bacttrack import detect
from bacttrack.evaluate import detection_scores
from bacttrack.params import DetectParams

WORKDIR = Path("/tmp/detspeed")
SCENE = WORKDIR / "still"
CHANNELS = (("red", 0, DetectParams.red), ("green", 1, DetectParams.green))

# variants: values of bacttrack.detect.settings (the first is the default)
VARIANTS: dict[str, dict[str, object]] = {
    "default": {},
    "full resolution (BIN=1)": {"BIN": 1},
}


def load_scene() -> tuple[np.ndarray, pd.DataFrame, float]:
    import tifffile

    tif = SCENE.with_suffix(".tif")
    if not tif.exists():
        from bacttrack.synth import draw_recording, write_recording

        SCENE.parent.mkdir(parents=True, exist_ok=True)
        rec = draw_recording(shape=(512, 512), n_frames=300, n_cells=20, seed=11)
        write_recording(rec, SCENE)
    stack = tifffile.imread(tif)  # (T, C, Y, X)
    truth = pd.read_csv(f"{SCENE}_truth_frames.csv")
    px = json.loads(Path(f"{SCENE}_truth.json").read_text())["params"]["pixel_size_um"]
    return stack, truth, float(px)


def load_ref(path: Path) -> ModuleType:
    """An earlier copy of the ``bacttrack/detect`` package, imported beside the current one."""
    init = path / "__init__.py"
    if not init.exists():
        raise SystemExit(f"--ref {path}: expected a copy of the bacttrack/detect package")
    name = "bacttrack._detect_ref"
    spec = importlib.util.spec_from_file_location(
        name, init, submodule_search_locations=[str(path)]
    )
    ref = importlib.util.module_from_spec(spec)
    sys.modules[name] = ref
    spec.loader.exec_module(ref)
    return ref


def timed(mod: ModuleType, frames: np.ndarray, params, px: float, threads: int):
    c0, t0 = time.process_time(), time.perf_counter()
    det = mod.detect_channel(frames, params=params, pixel_size_um=px, threads=threads)
    return time.perf_counter() - t0, time.process_time() - c0, det


def same_detections(a: pd.DataFrame, b: pd.DataFrame) -> tuple[int, float]:
    """(largest difference in the count of a frame, largest centre shift in px; nan when
    the counts differ)."""
    ca, cb = a.groupby("frame").size(), b.groupby("frame").size()
    dcount = int(ca.sub(cb, fill_value=0).abs().max()) if len(ca) or len(cb) else 0
    if len(a) != len(b) or not (a.frame.to_numpy() == b.frame.to_numpy()).all():
        return dcount, float("nan")
    shift = np.abs(a[["x_px", "y_px"]].to_numpy() - b[["x_px", "y_px"]].to_numpy())
    return dcount, float(shift.max()) if shift.size else 0.0


def speed_scenes(n_frames: int, repeat: int, threads: list[int], ref, crowd: bool) -> None:
    import tifffile

    from bacttrack.bench_speed import make_scene
    from bacttrack.bench_speed import speed_scenes as scenes

    WORKDIR.mkdir(parents=True, exist_ok=True)
    names = ("main", "crowd") if crowd else ("main",)
    mods = {"current": detect} if ref is None else {"ref": ref, "current": detect}
    rows, best = [], {}
    for name in names:
        tif = make_scene(scenes()[name], WORKDIR)
        mm = tifffile.memmap(tif, mode="r")
        for ch_name, ch, make in CHANNELS:
            frames = np.ascontiguousarray(mm[:n_frames, ch])
            for nt in threads:
                dets = {}
                for _ in range(repeat):
                    for tag, mod in mods.items():  # in turns: the same load for both
                        wall, cpu, dets[tag] = timed(mod, frames, make(), 0.1083, nt)
                        key = (name, ch_name, nt, tag)
                        w0, c0 = best.get(key, (np.inf, np.inf))
                        best[key] = (min(w0, wall), min(c0, cpu))
                row = {"scene": name, "ch": ch_name, "threads": nt, "n_det": len(dets["current"])}
                for tag in mods:
                    row[f"{tag}_s"], row[f"{tag}_cpu_s"] = best[(name, ch_name, nt, tag)]
                if ref is not None:
                    row["speedup"] = row["ref_s"] / row["current_s"]
                    row["speedup_cpu"] = row["ref_cpu_s"] / row["current_cpu_s"]
                    row["dcount"], row["dxy_px"] = same_detections(dets["ref"], dets["current"])
                rows.append(row)
                print(
                    " ".join(
                        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                        for k, v in row.items()
                    ),
                    flush=True,
                )
    table = pd.DataFrame(rows)
    print(f"\nspeed scenes, {n_frames} frames, best of {repeat}:")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if crowd:
        print("\ncrowd / main cost (CPU time):")
        for tag in mods:
            for (ch_name, nt), g in table.groupby(["ch", "threads"]):
                t = g.set_index("scene")[f"{tag}_cpu_s"]
                print(f"  {tag:<8} {ch_name:<6} threads={nt}: {t['crowd'] / t['main']:.2f}")


def run_variants(stack, truth, px, n_frames, repeat) -> None:
    results = []
    for name, values in VARIANTS.items():
        if any(not hasattr(detect.settings, k) for k in values):
            continue
        old = {k: getattr(detect.settings, k) for k in values}
        for k, v in values.items():
            setattr(detect.settings, k, v)
        try:
            for ch_name, ch, make in CHANNELS:
                frames = np.ascontiguousarray(stack[:n_frames, ch])
                xy = ("x_um", "y_um") if ch == 0 else ("flag_x_um", "flag_y_um")
                runs = [timed(detect, frames, make(), px, 1) for _ in range(repeat)]
                t = truth[truth.frame < n_frames].dropna(subset=list(xy))
                s = detection_scores(runs[-1][2], t, xy=xy)
                ms = 1e3 * min(r[0] for r in runs) / n_frames
                results.append((name, ch_name, ms, s))
        finally:
            for k, v in old.items():
                setattr(detect.settings, k, v)
    hdr = (
        f"{'variant':<24} {'ch':<6} {'ms/frame':>8} {'rmse_um':>8} {'recall':>7} "
        f"{'false':>6} {'n_found':>7}"
    )
    print("\n" + hdr)
    print("-" * len(hdr))
    for name, ch, ms, s in results:
        print(
            f"{name:<24} {ch:<6} {ms:8.2f} {s['rmse_isolated_um']:8.4f} "
            f"{s['recall']:7.4f} {s['false_rate']:6.4f} {s['n_found']:7d}"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--ref", type=Path, default=None, help="copy of an earlier detect package")
    ap.add_argument("--only", nargs="*", default=None, help="variant names to run")
    ap.add_argument("--no-crowd", action="store_true", help="speed scenes: main only")
    ap.add_argument("--no-variants", action="store_true")
    a = ap.parse_args()
    ref = load_ref(a.ref) if a.ref is not None else None
    speed_scenes(a.frames, a.repeat, a.threads, ref, crowd=not a.no_crowd)
    if not a.no_variants:
        if a.only is not None:
            for k in [k for k in VARIANTS if k not in a.only]:
                VARIANTS.pop(k)
        stack, truth, px = load_scene()
        run_variants(stack, truth, px, a.frames, a.repeat)


if __name__ == "__main__":
    main()
