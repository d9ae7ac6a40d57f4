"""The validation suite: every named condition scored against its targets.

Usage: python benchmarks/suite.py [--quick] [--condition NAME ...] [--seed N ...] [--out PATH]
       [--keep DIR]

The same as ``bacttrack bench --suite``, writing ``benchmarks/results/<version>.json``
(``<version>-quick.json`` with ``--quick``; ``<version>-seeds.json`` for the means over
several ``--seed``) and ``.txt`` with the table beside it, so that results of successive
versions sit side by side. Both are written together or not at all, and an existing file
is replaced only when bacttrack wrote it (the folder's registry): move a committed result
away to measure the same version again. Conditions, sizes and targets are in
``bacttrack.synth.conditions``; the figures are defined in ``bacttrack.evaluate``
(``score_analysis``). The full suite (512² x 200 frames per condition) takes about
1 min per condition on one free core.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bacttrack import __version__
from bacttrack._io import json_text, output_files
from bacttrack.bench import format_suite_table, run_suite
from bacttrack.synth.conditions import CONDITIONS

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small scenes (256² x 60 frames)")
    ap.add_argument("--condition", action="append", choices=list(CONDITIONS), default=None)
    ap.add_argument("--seed", type=int, action="append", help="repeat for the mean over seeds")
    ap.add_argument("--out", type=Path, default=None, help="JSON path (default: results/)")
    ap.add_argument("--keep", type=Path, default=None, help="keep frames/runs/truth CSVs here")
    args = ap.parse_args(argv)
    seeds = args.seed or [0]
    res = run_suite(
        args.condition,
        quick=args.quick,
        seeds=seeds,
        progress=lambda m: print(m, file=sys.stderr, flush=True),
        keep=args.keep,
    )
    table = format_suite_table(res["conditions"])
    if len(seeds) > 1:
        table = f"means over seeds {', '.join(map(str, seeds))}\n" + table
    print(table)
    tail = ("-quick" if args.quick else "") + ("-seeds" if len(seeds) > 1 else "")
    out = args.out or RESULTS / f"{__version__}{tail}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    # both or neither, and never over a file bacttrack did not write
    with output_files([out, out.with_suffix(".txt")]) as (tmp_json, tmp_txt):
        tmp_json.write_text(json_text(res))
        tmp_txt.write_text(table + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
