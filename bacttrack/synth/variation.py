"""Opt-in scene variations of :class:`~bacttrack.synth.SceneSpec` (off by default).

Each function takes the simulated arrays and a generator of its own (derived from the
scene's seed, so switching one variation on does not reshuffle the draws of the others or
of the legacy scene) and returns modified copies. Arrays are (T, N): frames x cell slots.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .scene import BODY_LENGTH_UM, PASSIVE, PULL, WRAPPED

# one independent stream per variation: default_rng([seed, _STREAM[name]])
_STREAM = {"cells": 101, "turning": 102, "touching": 103, "crossing": 104, "switch_time": 105}


def variation_rng(seed: int, name: str) -> np.random.Generator:
    """The generator of one variation, independent of the scene's main stream."""
    return np.random.default_rng([int(seed), _STREAM[name]])


def cell_properties(p: dict[str, Any], n: int, rng: np.random.Generator) -> dict[str, Any]:
    """Per-cell bundle length/offset, focal offset and per-channel peak SNR (or None)."""
    out: dict[str, Any] = {"bundle_length_um": None, "bundle_offset_um": None}
    rng_len = p.get("bundle_length_um")
    if rng_len is not None:
        length = rng.uniform(float(rng_len[0]), float(rng_len[1]), n)
        out["bundle_length_um"] = length
        # attached at the flagellated pole: centre at body half-length + bundle half-length
        out["bundle_offset_um"] = BODY_LENGTH_UM / 2.0 + length / 2.0
    zr = p.get("z_offset_um")
    out["z_offset_um"] = None if zr is None else rng.uniform(float(zr[0]), float(zr[1]), n)
    sr = p.get("peak_snr")
    out["peak_snr"] = (
        None if sr is None else rng.uniform(float(sr[0]), float(sr[1]), (2, n))
    )  # (channel, cell)
    return out


def add_turning(
    alpha: np.ndarray,
    swimming: np.ndarray,
    *,
    fraction: float,
    rate_deg_s: tuple[float, float],
    fps: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Steady turning of a fraction of the swimming cells (circular paths).

    Returns the new angles (T, N) and the angular speed (N,) in deg/s (0 for the others).
    """
    n = alpha.shape[1]
    pick = (rng.random(n) < fraction) & swimming
    rate = rng.uniform(float(rate_deg_s[0]), float(rate_deg_s[1]), n)
    rate *= rng.choice([-1.0, 1.0], n)
    rate = np.where(pick, rate, 0.0)
    t_s = np.arange(alpha.shape[0])[:, None] / fps
    return alpha + np.radians(rate)[None, :] * t_s, rate


def subframe_switch_steps(
    vx: np.ndarray, vy: np.ndarray, mode: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Step velocities (T, N) whose mode switches fall between frames.

    Row ``t`` of the result moves a cell from frame ``t`` to ``t + 1``. Where the mode
    changes between those frames, the switch happens a uniform fraction ``u`` of the
    interval after frame ``t``: the step is ``u * v[t] + (1 - u) * v[t + 1]``.
    """
    sx, sy = vx.copy(), vy.copy()
    t, k = np.nonzero(mode[1:] != mode[:-1])
    u = rng.random(t.size)
    sx[t, k] = u * vx[t, k] + (1.0 - u) * vx[t + 1, k]
    sy[t, k] = u * vy[t, k] + (1.0 - u) * vy[t + 1, k]
    return sx, sy


def _swim_direction(alpha: np.ndarray, mode: np.ndarray) -> np.ndarray:
    return alpha + np.where((mode == PULL) | (mode == WRAPPED), np.pi, 0.0)


def make_touching(
    sim: dict[str, np.ndarray],
    free: list[int],
    *,
    n_pairs: int,
    gap_um: float,
    rng: np.random.Generator,
) -> list[tuple[int, int]]:
    """Turn slot pairs into touching side-by-side swimmers (in place on ``sim``).

    The second cell of a pair copies the first one's axis, modes, speeds and focus, and
    rides ``gap_um`` to its side (perpendicular to the axis) for the whole recording.
    ``free`` lists the slots still available; used ones are removed from it.
    """
    pairs = []
    for _ in range(n_pairs):
        if len(free) < 2:
            break
        i, j = (free.pop(int(rng.integers(len(free)))) for _ in range(2))
        side = rng.choice([-1.0, 1.0])
        a = sim["alpha"][:, i]
        for key in ("alpha", "mode", "speed", "sim_run", "z"):
            sim[key][:, j] = sim[key][:, i]
        sim["x"][:, j] = sim["x"][:, i] - side * gap_um * np.sin(a)
        sim["y"][:, j] = sim["y"][:, i] + side * gap_um * np.cos(a)
        pairs.append((i, j))
    return pairs


def make_crossings(
    sim: dict[str, np.ndarray],
    free: list[int],
    *,
    n_pairs: int,
    box: np.ndarray,
    field_um: tuple[float, float],
    inset_um: float,
    rng: np.random.Generator,
) -> list[tuple[int, int, int]]:
    """Shift slot j's whole path so that it crosses slot i's inside the field.

    At a random frame of the middle half of the recording where cell i is inside the field,
    j's centre comes within 0.3 µm of i's. Returns ``(i, j, frame)`` triples.
    """
    t_n = sim["x"].shape[0]
    w_um, h_um = field_um
    out = []
    frames = np.arange(t_n // 4, max(3 * t_n // 4, t_n // 4 + 1))
    for _ in range(n_pairs):
        cand = [k for k in free if sim["mode"][0, k] != PASSIVE]
        if len(cand) < 2:
            break
        x = sim["x"][frames][:, cand]
        y = sim["y"][frames][:, cand]
        x = x - np.floor((x - box[0]) / box[2]) * box[2]  # the box-wrapped positions
        y = y - np.floor((y - box[1]) / box[3]) * box[3]
        inside = (x > inset_um) & (x < w_um - inset_um) & (y > inset_um) & (y < h_um - inset_um)
        usable = np.flatnonzero(inside.any(axis=0))
        if not usable.size:
            break
        col = int(usable[rng.integers(usable.size)])
        i, ok = cand[col], inside[:, col]
        tc = int(rng.choice(frames[ok]))
        free.remove(i)
        cand.remove(i)
        j = cand[int(rng.integers(len(cand)))]
        free.remove(j)
        r, ang = 0.3 * math.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        sim["x"][:, j] += sim["x"][tc, i] - sim["x"][tc, j] + r * math.cos(ang)
        sim["y"][:, j] += sim["y"][tc, i] - sim["y"][tc, j] + r * math.sin(ang)
        out.append((i, j, tc))
    return out
