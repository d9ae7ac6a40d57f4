"""Sort the wrong-bundle frames of a kept suite run into kinds.

Usage::

    python benchmarks/suite.py --condition baseline --seed 0 --keep /tmp/keep
    python experiments/pairing/own_misses.py /tmp/keep baseline [long_bundles ...]

For every in-focus matched frame whose paired bundle lies nearer another cell's true
bundle than the cell's own (the suite's ``own_bundle`` test), it reports:

- ``close``: the two true bundles lie within 1 µm of each other. One detection may hold
  both, so the nearest-truth scoring is a coin flip;
- ``shifted``: the bundles lie farther apart, and the detection is within 1 µm of the
  cell's own bundle but nearer the other one. Usually the cell's bundle merged with a
  dimmer one at its tip;
- ``far``: the detection is more than 1 µm from the cell's own bundle. That is another
  cell's bundle, a carry across a neighbour, or the two bodies matched the wrong way
  round where they overlap (``body_sep_um`` < 1.2).

It prints the counts per condition and kind, and writes every such frame to
``own_misses.csv`` in the kept folder.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from bacttrack._io import output_files
from bacttrack.evaluate import _matched_frames

CLOSE_UM = 1.0


def misses(frames: pd.DataFrame, truth: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """Wrong-bundle frames of one scene, and the number of paired in-focus frames."""
    mf = _matched_frames(frames, truth, 1.5)
    paired = mf[mf["flag_x_um"].notna() & mf["in_focus"].astype(bool)]
    by_frame = dict(tuple(truth.groupby("frame")))
    rows = []
    for frame, g in paired.groupby("frame"):
        t = by_frame[frame].set_index("cell_id")
        _, idx = cKDTree(t[["flag_x_um", "flag_y_um"]].to_numpy(float)).query(
            g[["flag_x_um", "flag_y_um"]].to_numpy(float)
        )
        nearest = t.index.to_numpy()[idx]
        for r, other in zip(g.itertuples(index=False), nearest, strict=True):
            if other == r.truth_cell:
                continue
            own, oth = t.loc[r.truth_cell], t.loc[other]
            rows.append(
                {
                    "frame": frame,
                    "cell_id": r.cell_id,
                    "truth_cell": r.truth_cell,
                    "other_cell": other,
                    "d_own_um": np.hypot(r.flag_x_um - own.flag_x_um, r.flag_y_um - own.flag_y_um),
                    "bundle_sep_um": np.hypot(
                        own.flag_x_um - oth.flag_x_um, own.flag_y_um - oth.flag_y_um
                    ),
                    "body_sep_um": np.hypot(own.x_um - oth.x_um, own.y_um - oth.y_um),
                    "mode": r.truth_mode,
                    "other_mode": oth["mode"],
                    "carried": pd.isna(r.green_track_id),
                }
            )
    out = pd.DataFrame(rows)
    if len(out):
        out["kind"] = np.where(
            out["bundle_sep_um"] < CLOSE_UM,
            "close",
            np.where(out["d_own_um"] < CLOSE_UM, "shifted", "far"),
        )
    return out, len(paired)


def main(keep: str, names: list[str]) -> None:
    folder = Path(keep)
    parts, total = [], 0
    for name in names:
        frames = pd.read_csv(folder / f"{name}_frames.csv")
        truth = pd.read_csv(folder / f"{name}_truth_frames.csv")
        m, n = misses(frames, truth)
        total += n
        parts.append(m.assign(condition=name))
    allm = pd.concat(parts, ignore_index=True)
    print(f"{len(allm)} wrong-bundle frames of {total} paired in-focus frames")
    if len(allm):
        print(allm.groupby(["condition", "kind"]).size().unstack(fill_value=0))
        far = allm[allm["kind"] == "far"]
        if len(far):
            print(
                f"far: {np.mean(far['body_sep_um'] < 1.2):.0%} with the bodies within 1.2 µm, "
                f"{far['carried'].mean():.0%} carried"
            )
    # never over a file bacttrack did not write (the folder's registry)
    with output_files([folder / "own_misses.csv"]) as (tmp,):
        allm.to_csv(tmp, index=False)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
