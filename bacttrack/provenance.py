"""What a run's ``summary.json`` records about where its results came from.

The input files and their sha256 (hashed on a thread while the run detects:
:func:`hash_inputs`), the versions, the command line and every parameter used.
"""

from __future__ import annotations

import contextlib
import platform
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import __version__
from ._io import sha256_file
from .params import PipelineParams

__all__ = ["hash_inputs", "provenance"]


def hash_inputs(paths: Any) -> Callable[[], dict[str, str]]:
    """Start hashing ``paths`` on a thread; the returned callable waits for ``{path: sha256}``.

    hashlib releases the GIL on large blocks, so a run hashes its stack while it detects
    (the file is then read from the page cache) instead of after the analysis.
    """
    todo = [str(p) for p in paths]
    got: dict[str, str] = {}

    def work() -> None:
        for p in todo:
            with contextlib.suppress(OSError):  # provenance() hashes it again and says why
                got[p] = sha256_file(p)

    # a daemon thread: a run that fails early does not wait for the hash to exit
    thread = threading.Thread(target=work, name="bacttrack-hash", daemon=True)
    thread.start()

    def wait() -> dict[str, str]:
        thread.join()
        return got

    return wait


def provenance(
    recording: Any, params: PipelineParams, *, hashes: dict[str, str] | None = None
) -> dict[str, Any]:
    """Inputs, their hashes, versions and every parameter used.

    ``hashes``: sha256 per path (str) already computed (:func:`hash_inputs`)."""
    known = hashes or {}
    inputs = [
        {"path": str(Path(p).resolve()), "sha256": known.get(str(p)) or sha256_file(p)}
        for p in recording.paths
    ]  # each file read once
    return {
        "bacttrack_version": __version__,
        "python": platform.python_version(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "inputs": inputs,
        "input": inputs[0]["path"],
        "sha256": inputs[0]["sha256"],
        "pixel_size_um": recording.pixel_size_um,
        "pixel_size_source": recording.pixel_size_source,
        "fps": recording.fps,
        "fps_source": recording.fps_source,
        "n_frames": recording.n_frames,
        "shape_yx": list(recording.shape),
        "channels": ["red"] + (["green"] if recording.green is not None else []),
        "split_shift_px": getattr(recording, "split_shift_px", None),
        "parameters": {k: v for k, v in params.to_dict().items()},
    }
