"""Independent synthetic two-channel scenes of swimming P. putida, with ground truth.

Written from the physics, without any code of the ``bacttrack`` package, so that the
tracker can be tested on scenes its own generator did not make. See README.md in this
folder for the model, the numbers and how the brightness was calibrated against the real
recording.

Usage::

    python experiments/independent/draw_scene.py --out DIR --cells N --frames T --seed S \
        [--size 512] [--flow VX VY]

writes ``DIR/scene.tif`` (ImageJ hyperstack, TCYX, uint16, channel 0 red = body,
channel 1 green = bundle) and ``DIR/truth_frames.csv``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import tifffile

# ----------------------------------------------------------------------------- geometry
BODY_LENGTH_UM = 2.2  # tip to tip
BODY_RADIUS_UM = 0.45  # width 0.9 µm
HALF_LENGTH_UM = BODY_LENGTH_UM / 2.0
BUNDLE_GAP_UM = 0.05  # pole to the start of the attached bundle
HELIX_RADIUS_UM = 0.35
HELIX_PITCH_UM = 2.0
TUBE_SIGMA_UM = 0.03  # spread of the dye about the helix centre line (tube ~0.1 µm)
WRAP_RADIUS_UM = 0.6  # radius of the coil wound around the body in wrapped mode
WRAP_CENTRE_UM = (0.3, 0.6)  # bundle centre -> body centre distance when wrapped
ROTATION_HZ = (80.0, 120.0)  # bundle rotation rate, per cell

# ----------------------------------------------------------------------------- optics
SIGMA0_UM = 0.12  # in-focus PSF sigma
Z_RAYLEIGH_UM = 0.4  # sigma(z) = SIGMA0 * sqrt(1 + (z / Z_R)^2)
IN_FOCUS_UM = 0.3

# ----------------------------------------------------------------------------- motion
N_SUB = 9  # sub-steps per exposure (odd: the middle one falls on the frame time)
Z_MAX_UM = 0.6  # z walk reflected at +-Z_MAX
Z_SD_UM = 0.3  # stationary spread of the (unreflected) z walk
Z_TAU_S = 1.0  # its correlation time
TILT_SD_DEG = 4.0  # body axis elevation out of the image plane (OU process)
TILT_TAU_S = 0.5
RUN_MEAN_S = 0.4  # runs: RUN_MIN + exponential, mean RUN_MEAN
RUN_MIN_S = 0.1
SWITCH_KICK_DEG = 6.0  # spread of the axis turn at a mode switch
MODES = ("push", "pull", "wrapped")
SPEED_UM_S = {"push": (25.0, 40.0), "pull": (22.0, 36.0), "wrapped": (20.0, 28.0)}
TRANSITIONS = {  # next mode at the end of a run (a run always ends in a switch)
    "push": {"pull": 0.75, "wrapped": 0.25},
    "pull": {"push": 0.6, "wrapped": 0.4},
    "wrapped": {"push": 0.85, "pull": 0.15},
}
# velocity along the body axis e (flagellated -> free pole): push +1, pull and wrapped -1
# (flagellated pole first; pull -> wrapped keeps the direction, wrapped -> push reverses)
DIRECTION = {"push": 1.0, "pull": -1.0, "wrapped": -1.0}
# helix phase rotation sense: push: helical wave runs away from the body; pull, wrapped:
# towards it (motor counter-clockwise vs clockwise for a left-handed filament)
SPIN = {"push": -1.0, "pull": 1.0, "wrapped": 1.0}
_DIRECTION = np.array([DIRECTION[m] for m in MODES])
_SPIN = np.array([SPIN[m] for m in MODES])
ISOLATION_UM = 3.0

# ----------------------------------------------------------------------------- camera
# calibrated against /work/shared/real_data/Substack_01_wrap.tif (README.md)
OFFSET_ADU = 100.0
GAIN_ADU_PER_E = 4.4
READ_NOISE_ADU = 6.0
BACKGROUND_E = (17.4 / GAIN_ADU_PER_E, 99.9 / GAIN_ADU_PER_E)  # red, green per pixel
SIGNAL_E = (1340.0, 2590.0)  # mean detected photo-electrons per cell and frame
BRIGHTNESS_SPREAD = 0.2  # per-cell lognormal sigma of each channel's brightness


def psf_sigma_um(z_um: np.ndarray) -> np.ndarray:
    """Gaussian PSF sigma for an emitter at height z above/below the focal plane."""
    return SIGMA0_UM * np.sqrt(1.0 + (np.asarray(z_um) / Z_RAYLEIGH_UM) ** 2)


def _axes(phi: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body frame: axis a (flagellated -> free pole), n1 horizontal, n2 = a x n1."""
    cb, sb, cp, sp = np.cos(beta), np.sin(beta), np.cos(phi), np.sin(phi)
    a = np.stack([cb * cp, cb * sp, sb], axis=-1)
    n1 = np.stack([-sp, cp, np.zeros_like(phi)], axis=-1)
    n2 = np.stack([-sb * cp, -sb * sp, cb], axis=-1)
    return a, n1, n2


def _body_pool(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points uniform in the spherocylinder volume, body frame (h along the axis, q1, q2)."""
    out = []
    core = HALF_LENGTH_UM - BODY_RADIUS_UM
    while sum(len(o) for o in out) < n:
        p = rng.uniform(-1.0, 1.0, size=(2 * n, 3)) * [
            HALF_LENGTH_UM,
            BODY_RADIUS_UM,
            BODY_RADIUS_UM,
        ]
        dh = np.maximum(np.abs(p[:, 0]) - core, 0.0)
        keep = dh**2 + p[:, 1] ** 2 + p[:, 2] ** 2 <= BODY_RADIUS_UM**2
        out.append(p[keep])
    return np.concatenate(out)[:n]


def _bundle_body_frame(
    s: np.ndarray, wrapped: np.ndarray, blen: np.ndarray, wrap_c: np.ndarray, psi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left-handed helix points in the body frame for fractions s in [0, 1] of its length.

    Attached: radius 0.35 µm, pitch 2 µm, from the flagellated pole (h = -L/2 - gap)
    outwards along -a over the axial length ``blen``. Wrapped: the same filament (same
    contour length) coiled at radius 0.6 µm around the body from the flagellated pole back
    towards the free pole, its axial centre ``wrap_c`` from the body centre.
    """
    contour = blen * np.sqrt(1.0 + (2.0 * np.pi * HELIX_RADIUS_UM / HELIX_PITCH_UM) ** 2)
    l_wrap = 2.0 * (HALF_LENGTH_UM - wrap_c)
    turns = np.sqrt(np.maximum(contour**2 - l_wrap**2, 1e-6)) / (2.0 * np.pi * WRAP_RADIUS_UM)
    h = np.where(
        wrapped,
        -HALF_LENGTH_UM + s * l_wrap,
        -(HALF_LENGTH_UM + BUNDLE_GAP_UM + s * blen),
    )
    radius = np.where(wrapped, WRAP_RADIUS_UM, HELIX_RADIUS_UM)
    pitch = np.where(wrapped, l_wrap / turns, HELIX_PITCH_UM)
    # left-handed: the angle decreases as the axial coordinate h increases along a
    theta = psi - 2.0 * np.pi * h / pitch
    return h, radius * np.cos(theta), radius * np.sin(theta)


# ----------------------------------------------------------------------------- simulation
def _initial_mode_probs() -> np.ndarray:
    m = np.array([[TRANSITIONS[a].get(b, 0.0) for b in MODES] for a in MODES])
    w, v = np.linalg.eig(m.T)
    p = np.real(v[:, np.argmin(np.abs(w - 1.0))])
    return p / p.sum()


class _Cells:
    """State of the cell slots of the periodic box, advanced in sub-steps."""

    def __init__(self, rng, n, box, blen_range, rot_diff, turn_sd_rad_s):
        self.rng, self.n, self.box = rng, n, box
        self.blen_range = blen_range
        self.rot_diff, self.turn_sd = rot_diff, turn_sd_rad_s
        self.next_cell = 0
        self.next_run = 0
        f = np.zeros
        self.x, self.y, self.z, self.phi, self.beta = f(n), f(n), f(n), f(n), f(n)
        self.mode = np.zeros(n, int)
        self.speed, self.t_left, self.omega, self.psi = f(n), f(n), f(n), f(n)
        self.wrap_c, self.blen, self.frot, self.dr = f(n), f(n), f(n), f(n)
        self.bright = np.ones((n, 2))
        self.cell_id = np.zeros(n, int)
        self.run_id = np.zeros(n, int)
        self.pos_init()
        for i in range(n):
            self.new_identity(i)
            self.phi[i] = rng.uniform(-np.pi, np.pi)

    def pos_init(self) -> None:
        # uniform in the box, keeping centres >= 2.5 µm apart where that is possible
        (x0, x1), (y0, y1) = self.box
        pts: list[tuple[float, float]] = []
        for i in range(self.n):
            for _ in range(200):
                p = (self.rng.uniform(x0, x1), self.rng.uniform(y0, y1))
                if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 > 2.5**2 for q in pts):
                    break
            pts.append(p)
            self.x[i], self.y[i] = p

    def new_identity(self, i: int) -> None:
        rng = self.rng
        self.cell_id[i] = self.next_cell
        self.next_cell += 1
        z = rng.normal(0.0, Z_SD_UM)
        self.z[i] = _reflect(np.array([z]), Z_MAX_UM)[0]
        self.beta[i] = np.deg2rad(rng.normal(0.0, TILT_SD_DEG))
        self.blen[i] = self.bundle_length()
        self.frot[i] = rng.uniform(*ROTATION_HZ)
        self.psi[i] = rng.uniform(0.0, 2.0 * np.pi)
        self.dr[i] = rng.uniform(*self.rot_diff)
        self.bright[i] = np.exp(rng.normal(0.0, BRIGHTNESS_SPREAD, size=2))
        self.mode[i] = rng.choice(3, p=_initial_mode_probs())
        self.start_run(i)

    def bundle_length(self) -> float:
        lo, hi = self.blen_range
        # triangular with its mode placed so that the mean is ~3.5 µm inside [2.5, 5]
        mode = float(np.clip(3.0 * 3.5 - lo - hi, lo, hi))
        return float(self.rng.triangular(lo, mode, hi)) if hi > lo else float(lo)

    def start_run(self, i: int) -> None:
        rng = self.rng
        m = MODES[self.mode[i]]
        self.speed[i] = rng.uniform(*SPEED_UM_S[m])
        self.t_left[i] = RUN_MIN_S + rng.exponential(RUN_MEAN_S - RUN_MIN_S)
        self.omega[i] = rng.normal(0.0, self.turn_sd)
        self.wrap_c[i] = rng.uniform(*WRAP_CENTRE_UM)
        self.run_id[i] = self.next_run
        self.next_run += 1

    def switch(self, i: int) -> None:
        row = TRANSITIONS[MODES[self.mode[i]]]
        names = list(row)
        self.mode[i] = MODES.index(names[self.rng.choice(len(names), p=list(row.values()))])
        self.phi[i] += np.deg2rad(self.rng.normal(0.0, SWITCH_KICK_DEG))
        self.start_run(i)

    def respawn_outside(self) -> None:
        (x0, x1), (y0, y1) = self.box
        out = (self.x < x0) | (self.x >= x1) | (self.y < y0) | (self.y >= y1)
        for i in np.flatnonzero(out):
            self.x[i] = x0 + (self.x[i] - x0) % (x1 - x0)
            self.y[i] = y0 + (self.y[i] - y0) % (y1 - y0)
            self.new_identity(i)  # a new cell enters; heading kept so density stays uniform

    def switch_due(self) -> None:
        # called between exposures: a run ends at the first frame boundary after its
        # drawn duration, so every exposure shows one mode and one bundle geometry
        for i in np.flatnonzero(self.t_left <= 1e-9):
            self.switch(i)

    def step(self, dt: float, flow: tuple[float, float]) -> None:
        rng, n = self.rng, self.n
        self.t_left -= dt
        direction = _DIRECTION[self.mode]
        spin = _SPIN[self.mode]
        v = self.speed * direction * np.cos(self.beta)
        self.x += (v * np.cos(self.phi) + flow[0]) * dt
        self.y += (v * np.sin(self.phi) + flow[1]) * dt
        self.phi += self.omega * dt + np.sqrt(2.0 * self.dr * dt) * rng.standard_normal(n)
        tilt_sd = np.deg2rad(TILT_SD_DEG)
        self.beta += -self.beta / TILT_TAU_S * dt + tilt_sd * np.sqrt(
            2.0 * dt / TILT_TAU_S
        ) * rng.standard_normal(n)
        self.z += -self.z / Z_TAU_S * dt + Z_SD_UM * np.sqrt(2.0 * dt / Z_TAU_S) * (
            rng.standard_normal(n)
        )
        self.z = _reflect(self.z, Z_MAX_UM)
        self.psi += spin * 2.0 * np.pi * self.frot * dt

    def velocity(self, flow: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        direction = _DIRECTION[self.mode]
        v = self.speed * direction * np.cos(self.beta)
        return v * np.cos(self.phi) + flow[0], v * np.sin(self.phi) + flow[1]


def _reflect(z: np.ndarray, zmax: float) -> np.ndarray:
    z = np.where(z > zmax, 2 * zmax - z, z)
    return np.where(z < -zmax, -2 * zmax - z, z)


_STEP_FIELDS = ("x", "y", "z", "phi", "beta", "mode", "psi", "wrap_c", "blen")


def _simulate(rng, n_slots, n_frames, box, fps, flow, blen_range, rot_diff, turn_sd):
    """Per sub-step states (n_frames, N_SUB, n_slots) and per-frame labels (n_frames, n_slots)."""
    cells = _Cells(rng, n_slots, box, blen_range, rot_diff, turn_sd)
    dt = 1.0 / (fps * N_SUB)
    # first sub-step of frame 0 lies (N_SUB - 1) / 2 sub-steps before t = 0
    st = {k: np.zeros((n_frames, N_SUB, n_slots)) for k in _STEP_FIELDS}
    lab = {k: np.zeros((n_frames, n_slots)) for k in ("cell_id", "run_id", "mode", "vx", "vy")}
    lab["bright"] = np.zeros((n_frames, n_slots, 2))
    mid = (N_SUB - 1) // 2
    for k in range(n_frames):
        cells.respawn_outside()
        cells.switch_due()
        lab["cell_id"][k] = cells.cell_id
        lab["bright"][k] = cells.bright
        for j in range(N_SUB):
            for name in _STEP_FIELDS:
                st[name][k, j] = getattr(cells, name)
            if j == mid:
                lab["run_id"][k] = cells.run_id
                lab["mode"][k] = cells.mode
                lab["vx"][k], lab["vy"][k] = cells.velocity(flow)
            cells.step(dt, flow)
    return st, lab


# ----------------------------------------------------------------------------- rendering
def _illumination(shape, falloff, rng):
    """Mild uneven illumination: a broad quadratic roll-off, peak slightly off centre."""
    ny, nx = shape
    cy, cx = (ny - 1) / 2 + rng.normal(0, 0.1 * ny), (nx - 1) / 2 + rng.normal(0, 0.1 * nx)
    yy, xx = np.mgrid[0:ny, 0:nx]
    r2 = ((yy - cy) ** 2 + (xx - cx) ** 2) / ((ny / 2) ** 2 + (nx / 2) ** 2)
    illum = np.clip(1.0 - falloff * r2, 0.5, 1.0)
    return illum / illum.mean()  # mean 1 over the field: the calibrated levels are means


def _photon_positions(rng, channel, st, k, slots, n_ph, pool):
    """3D emitter positions (µm) of every photon of frame k for the given cell slots."""
    n_slots = st["x"].shape[2]
    lin = rng.integers(0, N_SUB, size=int(n_ph.sum())) * n_slots + np.repeat(slots, n_ph)
    # body frame of every (sub-step, slot) pair of this frame, gathered per photon
    a, n1, n2 = _axes(st["phi"][k], st["beta"][k])
    centre = np.stack([st["x"][k], st["y"][k], st["z"][k]], axis=-1)
    pose = np.concatenate([centre, a, n1, n2], axis=-1).reshape(-1, 12)
    pose = np.take(pose, lin, axis=0)
    if channel == 0:
        h, q1, q2 = np.take(pool, rng.integers(0, len(pool), size=lin.size), axis=0).T
    else:

        def g(name):
            return np.take(st[name][k].ravel(), lin)

        s = rng.random(lin.size)
        h, q1, q2 = _bundle_body_frame(s, g("mode") == 2, g("blen"), g("wrap_c"), g("psi"))
    p = pose[:, 0:3] + h[:, None] * pose[:, 3:6] + q1[:, None] * pose[:, 6:9]
    p += q2[:, None] * pose[:, 9:12]
    if channel == 1:
        p += rng.normal(0.0, TUBE_SIGMA_UM, size=p.shape)
    return p


def _render_counts(rng, channel, st, k, slots, n_ph, pool, shape, px):
    """Detected photo-electrons per pixel from the cells (each photon blurred by sigma(z))."""
    ny, nx = shape
    img = np.zeros(ny * nx)
    if len(slots) == 0 or n_ph.sum() == 0:
        return img.reshape(shape)
    p = _photon_positions(rng, channel, st, k, slots, n_ph, pool)
    sig = psf_sigma_um(p[:, 2])
    xs = p[:, 0] + sig * rng.standard_normal(len(p))
    ys = p[:, 1] + sig * rng.standard_normal(len(p))
    ix = np.floor(xs / px + 0.5).astype(np.int64)
    iy = np.floor(ys / px + 0.5).astype(np.int64)
    ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    img += np.bincount(iy[ok] * nx + ix[ok], minlength=ny * nx)
    return img.reshape(shape)


def _slots_near_field(st, k, field_um, reach_um=7.5):
    x, y = st["x"][k], st["y"][k]
    w, h = field_um
    near = (x > -reach_um) & (x < w + reach_um) & (y > -reach_um) & (y < h + reach_um)
    return np.flatnonzero(near.any(axis=0))


def _camera(rng, electrons):
    adu = GAIN_ADU_PER_E * rng.poisson(electrons) + OFFSET_ADU
    adu = adu + rng.normal(0.0, READ_NOISE_ADU, size=electrons.shape)
    return np.clip(np.rint(adu), 0, 65535).astype(np.uint16)


# ----------------------------------------------------------------------------- truth
def _truth_table(st, lab, field_um, px, fps, n_q=64):
    n_frames, _, n_slots = st["x"].shape
    mid = (N_SUB - 1) // 2
    # body centre: mean over the exposure's sub-steps (the centroid of the blurred body)
    bx, by = st["x"].mean(axis=1), st["y"].mean(axis=1)
    # bundle centre: expected mean of its emitters over the exposure (quadrature along s)
    s = (np.arange(n_q) + 0.5) / n_q
    e = {k: st[k][..., None] for k in _STEP_FIELDS}
    h, q1, q2 = _bundle_body_frame(s, e["mode"] == 2, e["blen"], e["wrap_c"], e["psi"])
    a, n1, n2 = _axes(st["phi"], st["beta"])
    fx = st["x"] + (h.mean(-1) * a[..., 0] + q1.mean(-1) * n1[..., 0] + q2.mean(-1) * n2[..., 0])
    fy = st["y"] + (h.mean(-1) * a[..., 1] + q1.mean(-1) * n1[..., 1] + q2.mean(-1) * n2[..., 1])
    fx, fy = fx.mean(axis=1), fy.mean(axis=1)
    w, hgt = field_um
    visible = (bx >= 0) & (bx <= w) & (by >= 0) & (by <= hgt)
    d = np.hypot(bx[:, :, None] - bx[:, None, :], by[:, :, None] - by[:, None, :])
    d[:, np.arange(n_slots), np.arange(n_slots)] = np.inf
    isolated = d.min(axis=2) > ISOLATION_UM
    z = st["z"][:, mid]
    phi = st["phi"][:, mid]
    frame = np.repeat(np.arange(n_frames), n_slots)
    vx, vy = lab["vx"].ravel(), lab["vy"].ravel()
    df = pd.DataFrame(
        {
            "cell_id": lab["cell_id"].ravel().astype(int),
            "frame": frame,
            "time_s": frame / fps,
            "x_um": bx.ravel(),
            "y_um": by.ravel(),
            "x_px": bx.ravel() / px,
            "y_px": by.ravel() / px,
            "flag_x_um": fx.ravel(),
            "flag_y_um": fy.ravel(),
            "px_um": (bx - fx).ravel(),
            "py_um": (by - fy).ravel(),
            "p_len_um": np.hypot(bx - fx, by - fy).ravel(),
            "mode": np.array(MODES)[lab["mode"].ravel().astype(int)],
            "run_id": lab["run_id"].ravel().astype(int),
            "visible": visible.ravel(),
            "in_focus": (np.abs(z) <= IN_FOCUS_UM).ravel(),
            "isolated": isolated.ravel(),
            "vx_um_s": vx,
            "vy_um_s": vy,
            "speed_um_s": np.hypot(vx, vy),
            "orientation_deg": np.rad2deg(np.arctan2(np.sin(phi), np.cos(phi))).ravel(),
            "z_um": z.ravel(),
        }
    )
    return df.sort_values(["cell_id", "frame"], kind="stable").reset_index(drop=True)


# ----------------------------------------------------------------------------- entry point
def draw_scene(
    *,
    n_cells: int,
    n_frames: int,
    shape: tuple[int, int] = (512, 512),
    seed: int,
    flow_um_s: tuple[float, float] = (0.0, 0.0),
    pixel_size_um: float = 0.1083,
    fps: float = 100.0,
    bundle_length_um: tuple[float, float] = (2.5, 5.0),
    margin_um: float = 8.0,
    rot_diff_rad2_s: tuple[float, float] = (0.1, 0.3),
    turn_rate_sd_deg_s: float = 10.0,
    illumination_falloff: float = 0.04,
    signal_e: tuple[float, float] = SIGNAL_E,
    _photon_scale: float = 1.0,
    _noise: bool = True,
) -> tuple[np.ndarray, pd.DataFrame]:
    """Draw a two-channel scene and its per-cell, per-frame truth.

    ``n_cells`` is the mean number of cell bodies inside the field: the simulation box
    (the field plus ``margin_um`` on every side) holds that density. Returns ``stack``
    (n_frames, 2, Y, X) uint16 (float electrons without the camera when ``_noise`` is
    False, for calibration) and the truth DataFrame (columns in README.md).
    """
    ny, nx = shape
    px = float(pixel_size_um)
    field_um = ((nx - 1) * px, (ny - 1) * px)  # (width, height), pixel centre 0 .. last
    box = ((-margin_um, field_um[0] + margin_um), (-margin_um, field_um[1] + margin_um))
    box_area = (box[0][1] - box[0][0]) * (box[1][1] - box[1][0])
    n_slots = max(1, int(round(n_cells * box_area / (nx * px * ny * px))))
    root = np.random.SeedSequence(seed)
    rng_sim, rng_img, rng_cam, rng_misc = (np.random.default_rng(s) for s in root.spawn(4))
    st, lab = _simulate(
        rng_sim,
        n_slots,
        n_frames,
        box,
        fps,
        flow_um_s,
        bundle_length_um,
        rot_diff_rad2_s,
        np.deg2rad(turn_rate_sd_deg_s),
    )
    illum = _illumination(shape, illumination_falloff, rng_misc)
    pool = _body_pool(rng_misc, 1 << 16)
    out_dtype = np.uint16 if _noise else np.float64
    stack = np.zeros((n_frames, 2, ny, nx), dtype=out_dtype)
    for k in range(n_frames):
        slots = _slots_near_field(st, k, field_um)
        cx = np.clip(st["x"][k, N_SUB // 2, slots] / px, 0, nx - 1).astype(int)
        cy = np.clip(st["y"][k, N_SUB // 2, slots] / px, 0, ny - 1).astype(int)
        for c in range(2):
            mean_e = signal_e[c] * lab["bright"][k, slots, c] * illum[cy, cx] * _photon_scale
            n_ph = rng_img.poisson(mean_e) if _noise else np.rint(mean_e).astype(int)
            sig = _render_counts(rng_img, c, st, k, slots, n_ph, pool, shape, px)
            if _noise:
                stack[k, c] = _camera(rng_cam, sig + BACKGROUND_E[c] * illum)
            else:
                stack[k, c] = sig / _photon_scale
    truth = _truth_table(st, lab, field_um, px, fps)
    return stack, truth


def write_scene(
    out_dir: Path, stack: np.ndarray, truth: pd.DataFrame, px: float = 0.1083, fps: float = 100.0
) -> None:
    """``out_dir/scene.tif`` (ImageJ TCYX hyperstack with calibration) and the truth CSV.

    Never over an existing file: raises FileExistsError if either is there. Each is
    written under a temporary name first, so an interrupted run leaves no partial file
    under the final name.
    """
    out_dir = Path(out_dir)
    names = (out_dir / "scene.tif", out_dir / "truth_frames.csv")
    there = [str(p) for p in names if p.exists()]
    if there:
        raise FileExistsError(f"{', '.join(there)}: exists; choose another folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = [p.with_name(f".{p.name}.{os.getpid()}.part") for p in names]
    try:
        tifffile.imwrite(
            tmp[0],
            stack,
            imagej=True,
            resolution=(1.0 / px, 1.0 / px),
            metadata={"axes": "TCYX", "unit": "um", "finterval": 1.0 / fps},
        )
        truth.to_csv(tmp[1], index=False)
        for t, p in zip(tmp, names, strict=True):
            os.link(t, p)  # fails rather than replace a file that appeared meanwhile
    finally:
        for t in tmp:
            t.unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--cells", type=int, required=True, help="mean number of cells in the field")
    ap.add_argument("--frames", type=int, required=True)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--size", type=int, default=512, help="field width = height (pixels)")
    ap.add_argument("--flow", type=float, nargs=2, default=(0.0, 0.0), metavar=("VX", "VY"))
    ap.add_argument("--pixel-size", type=float, default=0.1083, help="µm")
    ap.add_argument("--fps", type=float, default=100.0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    stack, truth = draw_scene(
        n_cells=args.cells,
        n_frames=args.frames,
        shape=(args.size, args.size),
        seed=args.seed,
        flow_um_s=tuple(args.flow),
        pixel_size_um=args.pixel_size,
        fps=args.fps,
    )
    try:
        write_scene(args.out, stack, truth, args.pixel_size, args.fps)
    except FileExistsError as exc:
        print(exc, file=sys.stderr)
        return 2
    vis = truth[truth["visible"]]
    print(
        f"{args.out}: {stack.shape} in {time.perf_counter() - t0:.1f} s; "
        f"{truth['cell_id'].nunique()} cells ({vis['cell_id'].nunique()} seen), "
        f"{truth['run_id'].nunique()} runs, visible modes "
        + ", ".join(f"{m} {int((vis['mode'] == m).sum())}" for m in MODES)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
