"""Simulating a scene: switching, orientation, focus and motion of every cell, and
:func:`draw_recording`, which turns a :class:`~bacttrack.synth.SceneSpec` and a seed into a
:class:`~bacttrack.synth.SynthRecording`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd
from scipy import optimize, special

from . import variation
from .io import _cell_segments, truth_tables
from .render import (
    _blur_offsets,
    _peak_per_count,
    _phase,
    draw_helix,
    draw_rod,
    helix_n_points,
    helix_points,
    helix_template,
    render_frames,
)
from .scene import (
    BUNDLE_LENGTH_UM,
    BUNDLE_OFFSET_UM,
    BUNDLE_PITCH_UM,
    BUNDLE_RADIUS_UM,
    DEPTH_OF_FIELD_UM,
    MODES,
    PASSIVE,
    PSF_SIGMA_UM,
    PULL,
    PUSH,
    RUN_TIME_S,
    SPEED_UM_S,
    WRAP_LENGTH_UM,
    WRAP_OFFSET_UM,
    WRAP_PITCH_UM,
    WRAP_RADIUS_UM,
    WRAPPED,
    SceneSpec,
    SynthRecording,
    _Scene,
)

__all__ = [
    "alignment_kappa",
    "draw_recording",
    "flow_angle",
    "simulate_angles",
    "simulate_modes",
    "simulate_positions",
    "simulate_z",
]


# --------------------------------------------------------------------------------------
# scene statistics


def flow_angle(drift_um_s: tuple[float, float]) -> float:
    """Angle (rad, from +x towards +y) of the flow direction; +y when the drift is zero."""
    vx, vy = float(drift_um_s[0]), float(drift_um_s[1])
    if vx == 0.0 and vy == 0.0:
        return math.pi / 2.0
    return math.atan2(vy, vx)


def alignment_kappa(alignment: float) -> float:
    """Von Mises concentration kappa of 2θ with I1(kappa)/I0(kappa) = ``alignment``."""
    if not 0.0 <= alignment < 1.0:
        raise ValueError(f"alignment must be in [0, 1), got {alignment!r}")
    if alignment == 0.0:
        return 0.0

    def f(k: float) -> float:
        return special.i1e(k) / special.i0e(k) - alignment

    return float(optimize.brentq(f, 1e-9, 1e4))


def _as_rng(seed: int | np.random.Generator | None) -> tuple[int, np.random.Generator]:
    """An integer seed (recorded in params) and the generator made from it."""
    if isinstance(seed, np.random.Generator):
        seed = int(seed.integers(0, 2**63 - 1))
    elif seed is None:
        seed = int(np.random.SeedSequence().entropy % (2**63 - 1))
    else:
        seed = int(seed)
    return seed, np.random.default_rng(seed)


def _stationary_mix(p_pull_to_wrapped: float) -> dict[str, float]:
    """Time fractions of push/pull/wrapped in the switching chain's steady state."""
    visits = {"push": 1.0, "pull": 1.0, "wrapped": p_pull_to_wrapped}
    t = {m: visits[m] * RUN_TIME_S[m] for m in visits}
    tot = sum(t.values())
    return {m: v / tot for m, v in t.items()}


def _next_mode(mode: int, p_wrap: float, rng: np.random.Generator) -> int:
    if mode == PUSH:
        return PULL
    if mode == PULL:
        return WRAPPED if rng.random() < p_wrap else PUSH
    return PUSH


def simulate_modes(
    initial: np.ndarray,
    n_frames: int,
    fps: float,
    *,
    switching: bool,
    p_pull_to_wrapped: float,
    speed_spread: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, pd.DataFrame]:
    """Run-reverse-wrap switching for every cell slot.

    Parameters
    ----------
    initial : ndarray, shape (N,)
        Initial mode codes.

    Returns
    -------
    mode : ndarray, shape (T, N), int8
    speed : ndarray, shape (T, N), float (µm/s, 0 for passive)
    sim_run : ndarray, shape (T, N), int (index into the returned table)
    sim_runs : DataFrame
        ``slot, mode, start, end`` (inclusive, clipped to the recording), ``speed``,
        ``censored`` (started before frame 0 or ends after the last frame).
    """
    n = initial.size
    mode = np.empty((n_frames, n), np.int8)
    speed = np.empty((n_frames, n))
    sim_run = np.empty((n_frames, n), np.int64)
    rows = []
    for slot in range(n):
        m, t = int(initial[slot]), 0
        while t < n_frames:
            if m == PASSIVE or not switching:
                length = n_frames
            else:
                length = max(1, int(round(rng.exponential(RUN_TIME_S[MODES[m]]) * fps)))
            end = min(t + length, n_frames)
            v = (
                0.0
                if m == PASSIVE
                else SPEED_UM_S[MODES[m]] * max(0.3, 1.0 + speed_spread * rng.standard_normal())
            )
            mode[t:end, slot], speed[t:end, slot], sim_run[t:end, slot] = m, v, len(rows)
            rows.append((slot, m, t, end - 1, v, t == 0 or t + length > n_frames))
            t += length
            m = _next_mode(m, p_pull_to_wrapped, rng) if m != PASSIVE else m
    runs = pd.DataFrame(rows, columns=["slot", "mode", "start", "end", "speed", "censored"])
    return mode, speed, sim_run, runs


def simulate_angles(
    n_slots: int,
    n_frames: int,
    fps: float,
    *,
    alignment: float,
    flow_rad: float,
    rotational_diffusion: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Body-axis angles (T, N) in rad: rotational diffusion + nematic restoring torque."""
    kappa = alignment_kappa(alignment)
    # initial angles from the stationary law: 2(alpha - flow) ~ VonMises(0, kappa)
    two = rng.vonmises(0.0, kappa, n_slots) if kappa > 0 else rng.uniform(-np.pi, np.pi, n_slots)
    alpha0 = flow_rad + two / 2.0 + np.pi * rng.integers(0, 2, n_slots)
    dt = 1.0 / fps
    k_torque = 2.0 * rotational_diffusion * kappa
    noise = rng.standard_normal((n_frames, n_slots)) * math.sqrt(2.0 * rotational_diffusion * dt)
    alpha = np.empty((n_frames, n_slots))
    alpha[0] = alpha0
    for t in range(1, n_frames):
        a = alpha[t - 1]
        alpha[t] = a - k_torque * np.sin(2.0 * (a - flow_rad)) * dt + noise[t]
    return alpha


def simulate_z(
    n_slots: int,
    n_frames: int,
    fps: float,
    *,
    sigma_um: float,
    tau_s: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Focal-plane offsets (T, N): Ornstein-Uhlenbeck walk with std ``sigma_um``."""
    z = np.empty((n_frames, n_slots))
    if sigma_um <= 0:
        z[:] = 0.0
        return z
    a = math.exp(-1.0 / (fps * tau_s))
    kick = rng.standard_normal((n_frames, n_slots)) * sigma_um * math.sqrt(1.0 - a * a)
    z[0] = rng.standard_normal(n_slots) * sigma_um
    for t in range(1, n_frames):
        z[t] = a * z[t - 1] + kick[t]
    return z


def _box(shape: tuple[int, int], pixel_size_um: float, margin_um: float) -> np.ndarray:
    """(x0, y0, Lx, Ly) of the periodic simulation box in µm."""
    ny, nx = shape
    lo = -0.5 * pixel_size_um - margin_um
    width, height = nx * pixel_size_um + 2 * margin_um, ny * pixel_size_um + 2 * margin_um
    return np.array([lo, lo, width, height])


def simulate_positions(
    x0: np.ndarray,
    y0: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    *,
    fps: float,
    drift_um_s: tuple[float, float],
    diffusion: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Unwrapped lab-frame body positions (T, N): swimming + drift + Brownian steps."""
    dt = 1.0 / fps
    step = np.sqrt(2.0 * diffusion * dt)[None, :]
    bx = rng.standard_normal(vx.shape) * step
    by = rng.standard_normal(vy.shape) * step
    sx = (vx + drift_um_s[0]) * dt + bx
    sy = (vy + drift_um_s[1]) * dt + by
    x = x0[None, :] + np.concatenate([np.zeros((1, x0.size)), np.cumsum(sx[:-1], axis=0)])
    y = y0[None, :] + np.concatenate([np.zeros((1, y0.size)), np.cumsum(sy[:-1], axis=0)])
    return x, y


def _bundle_com(
    mode: np.ndarray,
    phase: np.ndarray,
    offsets: np.ndarray,
    length_um: np.ndarray | None = None,
    offset_um: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame (u, w) centre of mass of the rendered bundle, arrays like ``mode``.

    ``phase`` is the phase at the start of each exposure; ``offsets`` the phase offsets
    sampled during a rotating bundle's exposure (passive bundles use offset 0 only).
    ``length_um`` / ``offset_um`` (N,): per-cell attached bundles (None: the legacy one).
    """
    per_cell = length_um is not None
    attached_u = -offset_um[None, :] if per_cell else -BUNDLE_OFFSET_UM
    u = np.where(mode == WRAPPED, -WRAP_OFFSET_UM, attached_u)
    w = np.zeros(mode.shape)
    geometry = {
        False: (BUNDLE_RADIUS_UM, BUNDLE_PITCH_UM, BUNDLE_LENGTH_UM),
        True: (WRAP_RADIUS_UM, WRAP_PITCH_UM, WRAP_LENGTH_UM),
    }
    for wrapped, (radius, pitch, length) in geometry.items():
        # mean over the points of cos(arg0 + phi) = C cos(phi) - S sin(phi)
        if per_cell and not wrapped:
            m = helix_n_points(float(length_um.max()))
            kw = {"length_um": length_um, "centre_um": np.zeros_like(length_um)}
            kw.update(n_points=m, radius_um=1.0, pitch_um=pitch)
            c_n = helix_points(np.zeros((length_um.size, 1)), **kw)[1].mean(axis=1)
            s_n = helix_points(np.full((length_um.size, 1), -np.pi / 2), **kw)[1].mean(axis=1)
            c = np.broadcast_to(c_n[None, :], mode.shape)
            sn = np.broadcast_to(s_n[None, :], mode.shape)
        else:
            kw = {"radius_um": 1.0, "pitch_um": pitch, "length_um": length, "centre_um": 0.0}
            c = helix_template(np.array([0.0]), **kw)[1].mean()
            sn = helix_template(np.array([-np.pi / 2]), **kw)[1].mean()
        for rotating in (True, False):
            sel = ((mode == WRAPPED) == wrapped) & ((mode != PASSIVE) == rotating)
            if not sel.any():
                continue
            ph = phase[sel][:, None] + (offsets if rotating else np.zeros(1))[None, :]
            cs = c[sel][:, None] if per_cell and not wrapped else c
            ss = sn[sel][:, None] if per_cell and not wrapped else sn
            w[sel] = radius * (cs * np.cos(ph) - ss * np.sin(ph)).mean(axis=1)
    return u, w


# --------------------------------------------------------------------------------------
# scene generator


def _initial_modes(n: int, mix: Mapping[str, float], rng: np.random.Generator) -> np.ndarray:
    names = list(mix)
    for m in names:
        if m not in MODES:
            raise ValueError(f"mode_mix: unknown mode {m!r}; allowed: {', '.join(MODES)}")
    prob = np.array([float(mix[m]) for m in names])
    if (prob < 0).any() or prob.sum() <= 0:
        raise ValueError("mode_mix: fractions must be >= 0 with a positive sum")
    codes = np.array([MODES.index(m) for m in names])
    return codes[rng.choice(len(names), size=n, p=prob / prob.sum())].astype(np.int8)


def _illumination(shape: tuple[int, int], amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth relative illumination (Y, X), median 1, peak-to-peak ``amplitude``."""
    ny, nx = shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(np.float32)
    yy = (yy - (ny - 1) / 2) / max(ny, nx)
    xx = (xx - (nx - 1) / 2) / max(ny, nx)
    ang = rng.uniform(0, 2 * np.pi)
    field_ = 0.5 * (xx * math.cos(ang) + yy * math.sin(ang)) - (xx**2 + yy**2)
    ptp = float(field_.max() - field_.min())
    if amplitude <= 0 or ptp == 0:
        return np.ones(shape, np.float32)
    field_ = (field_ - np.median(field_)) * (amplitude / ptp)
    return (1.0 + field_).astype(np.float32)


def draw_recording(
    *,
    scene: SceneSpec | None = None,
    seed: int | np.random.Generator | None = None,
    render: bool = True,
    **kwargs: Any,
) -> SynthRecording:
    """Simulate swimming cells and (optionally) render the two-channel stack.

    Parameters
    ----------
    scene : SceneSpec, optional
        The scene description (default: ``SceneSpec()``).
    seed : int, Generator or None
        Source of all randomness; the integer seed used is stored in ``params``.
    render : bool
        False: truth only (``stack`` None); render later with :func:`render_frames`.
    **kwargs
        Fields of :class:`SceneSpec` (``n_cells=…, shape=…``), applied on top of ``scene``;
        an unknown name raises :class:`~bacttrack.errors.ParameterError` naming it.

    Returns
    -------
    SynthRecording
        ``stack`` (T, 2, Y, X) uint16 (or (T, Y, X)), ``frames`` and ``runs`` truth.

    Examples
    --------
    >>> rec = draw_recording(n_cells=4, shape=(64, 64), n_frames=5, seed=1)
    >>> rec.stack.shape
    (5, 2, 64, 64)
    """
    spec = SceneSpec.from_kwargs(scene, **kwargs)
    p = spec.to_params()
    seed_int, rng = _as_rng(seed)
    p["seed"] = seed_int
    scene_state, sim = _simulate(p, rng)
    frames, runs = truth_tables(sim, p)
    rec = SynthRecording(
        stack=None,
        frames=frames,
        runs=runs,
        pixel_size_um=float(spec.pixel_size_um),
        fps=float(spec.fps),
        drift_um_s=(float(spec.drift_um_s[0]), float(spec.drift_um_s[1])),
        params=p,
        _scene=scene_state,
    )
    if render:
        rec.stack = render_frames(rec, 0, spec.n_frames)
    return rec


def _check_params(p: dict[str, Any]) -> None:
    if p["n_frames"] < 1 or p["shape"][0] < 8 or p["shape"][1] < 8:
        raise ValueError("n_frames must be >= 1 and shape at least (8, 8)")
    if p["fps"] <= 0 or p["pixel_size_um"] <= 0:
        raise ValueError("fps and pixel_size_um must be > 0")
    if not 0.0 <= p["alignment"] < 1.0:
        raise ValueError(f"alignment must be in [0, 1), got {p['alignment']!r}")
    if not 0.0 <= p["p_pull_to_wrapped"] <= 1.0:
        raise ValueError("p_pull_to_wrapped must be in [0, 1]")


def _simulate(p: dict[str, Any], rng: np.random.Generator) -> tuple[_Scene, dict[str, Any]]:
    """All random draws of a scene, in a fixed order (so a seed fixes everything)."""
    _check_params(p)
    ps, fps, t_n = p["pixel_size_um"], p["fps"], int(p["n_frames"])
    box = _box(tuple(p["shape"]), ps, p["margin_um"])
    if p["density"] is not None:
        n = int(round(p["density"] * box[2] * box[3] / 1000.0))
        x0 = box[0] + rng.uniform(0, box[2], n)
        y0 = box[1] + rng.uniform(0, box[3], n)
    else:
        n = int(p["n_cells"])
        ins = p["visible_inset_um"]
        x0 = rng.uniform(ins, max((p["shape"][1] - 1) * ps - ins, ins), n)
        y0 = rng.uniform(ins, max((p["shape"][0] - 1) * ps - ins, ins), n)
    mix = (
        {"passive": 1.0}
        if p["passive"]
        else p["mode_mix"] or _stationary_mix(p["p_pull_to_wrapped"])
    )
    mode, speed, sim_run, sim_runs = simulate_modes(
        _initial_modes(n, mix, rng),
        t_n,
        fps,
        switching=p["switching"],
        p_pull_to_wrapped=p["p_pull_to_wrapped"],
        speed_spread=p["speed_spread"],
        rng=rng,
    )
    flow_rad_ = flow_angle(p["drift_um_s"])
    alpha = simulate_angles(
        n,
        t_n,
        fps,
        alignment=p["alignment"],
        flow_rad=flow_rad_,
        rotational_diffusion=p["rotational_diffusion_rad2_s"],
        rng=rng,
    )
    z = simulate_z(
        n,
        t_n,
        fps,
        sigma_um=p["z_sigma_um"] if p["focus_dimming"] else 0.0,
        tau_s=p["z_tau_s"],
        rng=rng,
    )
    cells = variation.cell_properties(p, n, variation.variation_rng(p["seed"], "cells"))
    if cells["z_offset_um"] is not None:
        z = z + cells["z_offset_um"][None, :]
    turn_rate = None
    if p.get("turning_fraction", 0.0) > 0:
        alpha, turn_rate = variation.add_turning(
            alpha,
            mode[0] != PASSIVE,
            fraction=p["turning_fraction"],
            rate_deg_s=p.get("turn_rate_deg_s", (60.0, 180.0)),
            fps=fps,
            rng=variation.variation_rng(p["seed"], "turning"),
        )
    direction = alpha + np.where((mode == PULL) | (mode == WRAPPED), np.pi, 0.0)
    is_passive = mode[0] == PASSIVE
    diff = np.where(is_passive, p["passive_diffusion_um2_s"], p["swimmer_diffusion_um2_s"])
    step_vx, step_vy = speed * np.cos(direction), speed * np.sin(direction)
    if p.get("subframe_switching", False):
        step_vx, step_vy = variation.subframe_switch_steps(
            step_vx, step_vy, mode, variation.variation_rng(p["seed"], "switch_time")
        )
    xu, yu = simulate_positions(
        x0,
        y0,
        step_vx,
        step_vy,
        fps=fps,
        drift_um_s=tuple(p["drift_um_s"]),
        diffusion=diff,
        rng=rng,
    )
    pairs = _pair_variations(
        p, box, dict(x=xu, y=yu, alpha=alpha, mode=mode, speed=speed, sim_run=sim_run, z=z)
    )
    xw, yw, seg = _cell_segments(xu, yu, box)
    phase0 = rng.uniform(0, 2 * np.pi, n)
    spread = p["brightness_spread"]
    red_gain = np.clip(1.0 + spread * rng.standard_normal(n), 0.3, None)
    green_gain = np.clip(1.0 + spread * rng.standard_normal(n), 0.3, None)
    if cells["peak_snr"] is not None:  # per-cell peak / noise sigma, both channels
        s_ = p["snr_scale"]
        red_gain = cells["peak_snr"][0] * p["noise_sigma"][0] / (s_ * p["red_peak"])
        green_gain = cells["peak_snr"][1] * p["noise_sigma"][1] / (s_ * p["green_peak"])
    has_bundle = ~is_passive | bool(p["passive_bundle"])
    n_ch = 1 if p["single_channel"] else 2
    illum = np.stack(
        [_illumination(tuple(p["shape"]), p["illumination_gradient"], rng) for _ in range(n_ch)]
    )
    hot_yx = np.stack(
        [
            np.column_stack(
                [
                    rng.integers(0, p["shape"][0], p["hot_pixels"]),
                    rng.integers(0, p["shape"][1], p["hot_pixels"]),
                ]
            )
            for _ in range(n_ch)
        ]
    )
    hot_value = rng.uniform(1000.0, 4000.0, (n_ch, p["hot_pixels"]))
    noise_seed = int(rng.integers(0, 2**63 - 1))
    offsets = _blur_offsets(True, p["bundle_rotation_hz"], 1.0 / fps)
    com_u, com_w = _bundle_com(
        mode,
        _phase(phase0, np.arange(t_n), p, mode),
        offsets,
        cells["bundle_length_um"],
        cells["bundle_offset_um"],
    )
    s = p["snr_scale"]
    red_total = s * p["red_peak"] / _peak_per_count(draw_rod, ps)
    green_total = s * p["green_peak"] / _peak_per_count(draw_helix, ps, phases=offsets)
    bg = np.asarray(p["background"][:n_ch], np.float32)[:, None, None] * illum
    scene = _Scene(
        x_um=xw,
        y_um=yw,
        alpha=alpha,
        z_um=z,
        mode=mode,
        phase0=phase0,
        red_gain=red_gain,
        green_gain=green_gain,
        has_bundle=has_bundle,
        illumination=illum,
        background_field=bg,
        hot_yx=hot_yx,
        hot_value=hot_value,
        noise_seed=noise_seed,
        red_total=red_total,
        green_total=green_total,
        bundle_length_um=cells["bundle_length_um"],
        bundle_offset_um=cells["bundle_offset_um"],
        bleach=_bleach(p.get("bleach_fraction", 0.0), t_n),
    )
    p.update(_variation_summary(cells, turn_rate, pairs))
    p.update(
        n_slots=n,
        box_um=box.tolist(),
        flow_angle_deg=math.degrees(flow_rad_),
        alignment_kappa=alignment_kappa(p["alignment"]),
        alignment_meaning="target <cos 2(theta)> of the swimming direction relative to "
        "the flow direction (drift unit vector, +y without drift)",
        initial_mode_mix=dict(mix),
        run_time_s=dict(RUN_TIME_S),
        speed_um_s=dict(SPEED_UM_S),
        bundle_offset_um=BUNDLE_OFFSET_UM,
        wrap_offset_um=WRAP_OFFSET_UM,
        depth_of_field_um=DEPTH_OF_FIELD_UM,
        psf_sigma_um=PSF_SIGMA_UM,
    )
    sim = dict(
        x=xw,
        y=yw,
        seg=seg,
        alpha=alpha,
        z=z,
        mode=mode,
        speed=speed,
        sim_run=sim_run,
        runs=sim_runs,
        has_bundle=has_bundle,
        com_u=com_u,
        com_w=com_w,
    )
    return scene, sim


def _bleach(fraction: float, n_frames: int) -> np.ndarray | None:
    """(T,) signal factors: exponential decay to ``1 - fraction`` at the last frame."""
    if fraction <= 0:
        return None
    return (1.0 - fraction) ** (np.arange(n_frames) / max(n_frames - 1, 1))


def _pair_variations(p: dict[str, Any], box: np.ndarray, sim: dict[str, np.ndarray]) -> dict:
    """Touching and crossing pairs (in place on the unwrapped positions in ``sim``)."""
    out: dict[str, list] = {}
    if not (p.get("touching_pairs", 0) or p.get("crossing_pairs", 0)):
        return out
    n = sim["x"].shape[1]
    free = [k for k in range(n) if sim["mode"][0, k] != PASSIVE]
    if p.get("touching_pairs", 0):
        out["touching"] = variation.make_touching(
            sim,
            free,
            n_pairs=int(p["touching_pairs"]),
            gap_um=float(p.get("touching_gap_um", 1.0)),
            rng=variation.variation_rng(p["seed"], "touching"),
        )
    if p.get("crossing_pairs", 0):
        ny, nx = p["shape"]
        ps = p["pixel_size_um"]
        out["crossing"] = variation.make_crossings(
            sim,
            free,
            n_pairs=int(p["crossing_pairs"]),
            box=box,
            field_um=((nx - 1) * ps, (ny - 1) * ps),
            inset_um=float(p["visible_inset_um"]) + 1.0,
            rng=variation.variation_rng(p["seed"], "crossing"),
        )
    return out


def _variation_summary(cells: dict, turn_rate: np.ndarray | None, pairs: dict) -> dict:
    """What the opt-in variations drew, per slot (JSON-ready); empty when none is on."""
    out: dict[str, Any] = {}
    for key in ("bundle_length_um", "bundle_offset_um", "z_offset_um"):
        if cells.get(key) is not None:
            out[f"slot_{key}"] = [round(float(v), 4) for v in cells[key]]
    if cells.get("peak_snr") is not None:
        out["slot_peak_snr"] = [[round(float(v), 3) for v in ch] for ch in cells["peak_snr"]]
    if turn_rate is not None:
        out["slot_turn_rate_deg_s"] = [round(float(v), 2) for v in turn_rate]
    for key, val in pairs.items():
        out[f"{key}_slots"] = [[int(v) for v in t] for t in val]
    return out
