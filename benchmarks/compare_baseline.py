"""Side-by-side: the authors' notebook method vs bacttrack on the same scenes.

Usage: python benchmarks/compare_baseline.py [--frames 300]

Both methods start from the same detected and linked tracks. The notebook method pairs
each body with the first bundle found within the radius (per frame, no one-to-one
constraint) and labels modes from raw frame-to-frame displacements; bacttrack pairs
globally and by track co-occurrence and uses the edge-preserving windowed velocity.
Runs are split with the same ``runs.split_runs`` for both, so run-level differences come
from the labels alone. Scenes: 20 cells, 512 x 512, mixed modes, without flow and with a
60 µm/s drift (drift measured on a matching non-motile scene).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import pandas as pd

from bacttrack.baseline import frame_to_frame_modes, greedy_pair
from bacttrack.drift import Drift
from bacttrack.evaluate import mode_scores
from bacttrack.modes import add_velocity, label_frames
from bacttrack.pair import pair_tracks
from bacttrack.params import PipelineParams
from bacttrack.pipeline import drift_from_calibration, open_input, track_channels
from bacttrack.runs import split_runs
from bacttrack.synth import draw_recording, write_recording

KEYS = (
    "paired_fraction",
    "own_bundle",
    "frame_accuracy",
    "run_accuracy",
    "switch_recall_resolvable",
    "spurious_boundaries",
)


def evaluate_scene(tif: Path, rec, drift: Drift, params: PipelineParams) -> pd.DataFrame:
    recording = open_input(tif)
    pred = (drift.vx_um_s, drift.vy_um_s)
    _, trks, _, _ = track_channels(recording, params, drift_um_s=pred)
    fps = recording.fps
    rows = {}
    # notebook: greedy first match + frame-to-frame velocity
    # the authors' fixed 3 µm radius, not bacttrack's generous candidate radius
    g = greedy_pair(trks["red"], trks["green"], radius_um=3.0)
    gl = frame_to_frame_modes(
        g, fps=fps, drift=drift, wrap_threshold_um=params.modes.wrap_threshold_um
    )
    gf, gr = split_runs(gl, fps=fps, params=params.runs)
    rows["notebook (greedy, frame-to-frame)"] = mode_scores(gf, gr, rec.frames, rec.runs)
    # bacttrack
    p = pair_tracks(trks["red"], trks["green"], params=params.pair)
    t = label_frames(
        add_velocity(p, fps=fps, drift=drift, params=params.modes), drift=drift, params=params.modes
    )
    bf, br = split_runs(t, fps=fps, params=params.runs)
    rows["bacttrack"] = mode_scores(bf, br, rec.frames, rec.runs)
    # the two changes separately
    t2 = label_frames(
        add_velocity(g, fps=fps, drift=drift, params=params.modes), drift=drift, params=params.modes
    )
    f2, r2 = split_runs(t2, fps=fps, params=params.runs)
    rows["greedy pairing + bacttrack velocity"] = mode_scores(f2, r2, rec.frames, rec.runs)
    t3 = frame_to_frame_modes(
        p, fps=fps, drift=drift, wrap_threshold_um=params.modes.wrap_threshold_um
    )
    f3, r3 = split_runs(t3, fps=fps, params=params.runs)
    rows["bacttrack pairing + frame-to-frame"] = mode_scores(f3, r3, rec.frames, rec.runs)
    return pd.DataFrame(rows).T[list(KEYS)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    params = PipelineParams()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for name, drift_um_s in (("no flow", (0.0, 0.0)), ("60 µm/s drift", (0.0, 60.0))):
            rec = draw_recording(
                shape=(512, 512), n_frames=args.frames, n_cells=20, seed=11, drift_um_s=drift_um_s
            )
            write_recording(rec, d / "scene")
            if drift_um_s == (0.0, 0.0):
                drift = Drift.zero()
            else:
                write_recording(
                    draw_recording(
                        shape=(512, 512),
                        n_frames=150,
                        n_cells=15,
                        passive=True,
                        drift_um_s=drift_um_s,
                        seed=12,
                    ),
                    d / "calib",
                )
                drift, _ = drift_from_calibration(d / "calib.tif", params)
            table = evaluate_scene(d / "scene.tif", rec, drift, params)
            print(f"\n## {name}\n")
            print(
                table.to_markdown(floatfmt=".3f")
                if _has_tabulate()
                else table.to_string(float_format=lambda v: f"{v:.3f}")
            )


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True


if __name__ == "__main__":
    main()
