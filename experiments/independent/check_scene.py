"""Compare a drawn scene with the real recording: background, noise, object peaks, flux.

    python experiments/independent/check_scene.py [--out /tmp/indep] [--seed 1]

Draws a 256 x 256, 60-frame, 8-cell scene (and four 150-frame ones with a 50 µm/s flow, whose
wrapped cells move like the real recording's swimmer), measures both the same way as the
real recording and prints the numbers side by side; writes a PNG of one frame of each
channel next to a frame of the real recording. Nothing is written into the repository.
"""

from __future__ import annotations

import argparse
import struct
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import tifffile
from scipy import ndimage as ndi

sys.path.insert(0, str(Path(__file__).resolve().parent))
import draw_scene as ds  # noqa: E402

REAL = Path("/work/shared/real_data/Substack_01_wrap.tif")
PX = 0.1083
SMOOTH_PX = 1.0  # the peak estimator: max of the image smoothed with this Gaussian


def robust_sd(v: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(v - np.median(v))))


def measure_real() -> dict:
    a = tifffile.imread(REAL).astype(float)  # (T, C, Y, X)
    out: dict = {"shape": a.shape}
    both = ndi.gaussian_filter(a[:, 0] + a[:, 1] / 2, (0, 2, 2))
    cy = np.array([np.unravel_index(np.argmax(f), f.shape)[0] for f in both])
    cx = np.array([np.unravel_index(np.argmax(f), f.shape)[1] for f in both])
    bg_mask = np.abs(np.arange(a.shape[2])[None, :] - cy[:, None]) > 20  # (T, Y)
    for c, name in enumerate(("red", "green")):
        x = a[:, c]
        bgv = x.transpose(0, 2, 1)[np.broadcast_to(bg_mask[:, None, :], x.transpose(0, 2, 1).shape)]
        bg, sd = float(np.median(bgv)), robust_sd(bgv)
        sm = ndi.gaussian_filter(x, (0, SMOOTH_PX, SMOOTH_PX))
        peaks = np.array(
            [
                sm[f, max(cy[f] - 8, 0) : cy[f] + 9, max(cx[f] - 8, 0) : cx[f] + 9].max() - bg
                for f in range(len(x))
            ]
        )
        flux = np.array(
            [(x[f, max(cy[f] - 16, 0) : cy[f] + 17] - np.mean(bgv)).sum() for f in range(len(x))]
        )
        out[name] = {
            "bg_mean": float(np.mean(bgv)),
            "bg_median": bg,
            "bg_std": float(np.std(bgv)),
            "bg_robust_sd": sd,
            "peaks": peaks,
            "flux": flux,
        }
    # in-focus frames: red smoothed peak >= 70 % of its best
    rp = out["red"]["peaks"]
    out["focus_frames"] = np.flatnonzero(rp >= 0.7 * rp.max())
    return out


def measure_synth(stack, truth, expected=None, frames=None, select=None):
    """Background statistics and per-object peaks of in-focus isolated cells, by mode."""
    t_n, _, ny, nx = stack.shape
    frames = range(t_n) if frames is None else frames
    res = {}
    ok = truth["visible"] & truth["in_focus"] & truth["isolated"]
    rows = truth[ok if select is None else ok & select]
    inset = 3.0
    w, h = (nx - 1) * PX, (ny - 1) * PX
    rows = rows[
        (rows.x_um > inset)
        & (rows.x_um < w - inset)
        & (rows.y_um > inset)
        & (rows.y_um < h - inset)
    ]
    rows = rows[rows.frame.isin(list(frames))]
    yy, xx = np.mgrid[0:ny, 0:nx] * PX
    for c, name in enumerate(("red", "green")):
        img = stack[:, c].astype(float)
        # background: pixels > 8 µm from every body centre in the box
        far = []
        for f in list(frames)[::5]:
            t = truth[truth.frame == f]
            d = np.full((ny, nx), np.inf)
            for x0, y0 in zip(t.x_um, t.y_um, strict=True):
                d = np.minimum(d, np.hypot(xx - x0, yy - y0))
            far.append(img[f][d > 8.0])
        far = np.concatenate(far)
        bg, sd = float(np.median(far)), robust_sd(far)
        sm = ndi.gaussian_filter(img, (0, SMOOTH_PX, SMOOTH_PX))
        peaks, snr_true = [], []
        for r in rows.itertuples():
            if c == 0:
                x0, y0, rad = r.x_um, r.y_um, 0.8
            else:
                x0, y0, rad = r.flag_x_um, r.flag_y_um, 1.5
            m = np.hypot(xx - x0, yy - y0) <= rad
            peaks.append(sm[r.frame][m].max() - bg)
            if expected is not None:
                snr_true.append(expected[r.frame, c][m].max() * ds.GAIN_ADU_PER_E / sd)
        res[name] = {
            "bg_mean": float(np.mean(far)),
            "bg_median": bg,
            "bg_std": float(np.std(far)),
            "bg_robust_sd": sd,
            "peaks": pd.Series(peaks, index=rows["mode"].to_numpy(), dtype=float),
            "snr_true": pd.Series(snr_true, index=rows["mode"].to_numpy()[: len(snr_true)]),
        }
    return res


def write_png(path: Path, img: np.ndarray) -> None:
    """8-bit greyscale or RGB PNG (stdlib zlib only)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    h, w = img.shape[:2]
    color = 2 if img.ndim == 3 else 0
    raw = b"".join(b"\x00" + img[i].tobytes() for i in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        body = tag + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    path.write_bytes(png)


def _scaled(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip((img - lo) / (hi - lo) * 255, 0, 255)


def panel(real: np.ndarray, synth: np.ndarray, f_real: int, f_syn: int, crop) -> np.ndarray:
    """Rows: red, green. Columns: real frame (76 px wide), synthetic crop, synthetic full."""
    tiles = []
    for c in range(2):
        r = real[f_real, c].astype(float)
        lo, hi = np.percentile(r, 1), np.percentile(r, 99.95)
        s = synth[f_syn, c].astype(float)
        y0, x0 = crop
        sc = s[y0 : y0 + r.shape[0], x0 : x0 + 120]
        full = s[: r.shape[0]]
        sep = np.full((r.shape[0], 6), 255.0)
        row = np.hstack([_scaled(r, lo, hi), sep, _scaled(sc, lo, hi), sep, _scaled(full, lo, hi)])
        tiles.append(row)
    img = np.vstack([tiles[0], np.full((6, tiles[0].shape[1]), 255.0), tiles[1]])
    return np.kron(img, np.ones((2, 2)))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("/tmp/indep"))
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    pngs = [args.out / n for n in ("compare.png", "zoom_rgb.png", "zoom_channels.png")]
    there = [str(p) for p in pngs if p.exists()]
    if there:  # never over a file this script may not have written
        print(f"{', '.join(there)}: exists; give another --out", file=sys.stderr)
        return 2
    if not REAL.exists():
        print(f"{REAL}: the real recording is not there; nothing to compare", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)

    real = measure_real()
    ff = real["focus_frames"]
    print(f"real {REAL.name} {real['shape']}; in-focus frames {ff.min()}-{ff.max()}")

    t0 = time.perf_counter()
    kw = {"n_cells": 8, "n_frames": 60, "shape": (256, 256), "seed": args.seed}
    stack, truth = ds.draw_scene(**kw)
    print(f"drew 256x256x60, 8 cells in {time.perf_counter() - t0:.1f} s")
    n_exp = 30
    expected, _ = ds.draw_scene(**{**kw, "n_frames": n_exp}, _noise=False, _photon_scale=30.0)
    syn = measure_synth(stack, truth, expected, frames=range(n_exp))
    syn_all = measure_synth(stack, truth)
    # flow scenes: wrapped cells moving at 55-85 µm/s overall like the real swimmer (~70),
    # pooled over four seeds (the per-cell brightness spread makes one scene noisy)
    fast_peaks = {"red": [], "green": []}
    for s in range(args.seed + 1, args.seed + 5):
        stack_f, truth_f = ds.draw_scene(
            n_cells=12, n_frames=150, shape=(256, 256), seed=s, flow_um_s=(0.0, -50.0)
        )
        fast = (truth_f.speed_um_s > 55) & (truth_f.speed_um_s < 85)
        m = measure_synth(stack_f, truth_f, select=fast)
        for n in fast_peaks:
            fast_peaks[n].append(m[n]["peaks"])
    syn_f = {n: {"peaks": pd.concat(v)} for n, v in fast_peaks.items()}
    vis = truth[truth.visible & truth.in_focus]
    print(f"scene: {truth.cell_id.nunique()} cells, visible in-focus cell-frames by mode:")
    print("  " + vis["mode"].value_counts().to_string().replace("\n", "; "))

    print(f"\n{'':34s}{'red real':>10s}{'red synth':>11s}{'green real':>12s}{'green synth':>12s}")

    def line(label, rv, sv, fmt="{:.1f}"):
        cells = [fmt.format(v) if np.isfinite(v) else "-" for v in rv + sv]
        print(f"{label:34s}{cells[0]:>10s}{cells[2]:>11s}{cells[1]:>12s}{cells[3]:>12s}")

    for key, lab in (
        ("bg_mean", "background mean (ADU)"),
        ("bg_median", "background median"),
        ("bg_std", "background std"),
        ("bg_robust_sd", "background robust sd"),
    ):
        line(lab, [real["red"][key], real["green"][key]], [syn["red"][key], syn["green"][key]])
    for mode in ("push", "pull", "wrapped"):
        sv = [
            float(np.median(syn_all[n]["peaks"].get(mode, pd.Series([np.nan]))))
            for n in ("red", "green")
        ]
        rv = [np.nan, np.nan]
        if mode == "wrapped":
            rv = [float(np.median(real[n]["peaks"][ff])) for n in ("red", "green")]
        line(f"smoothed peak - bg, {mode}", rv, sv)
        line(
            f"  / noise sd ({mode})",
            [rv[i] / real[n]["bg_robust_sd"] for i, n in enumerate(("red", "green"))],
            [sv[i] / syn_all[n]["bg_robust_sd"] for i, n in enumerate(("red", "green"))],
        )
    wf = [
        float(np.median(syn_f[n]["peaks"].get("wrapped", pd.Series([np.nan]))))
        for n in ("red", "green")
    ]
    rv = [float(np.median(real[n]["peaks"][ff])) for n in ("red", "green")]
    n_f = int((syn_f["red"]["peaks"].index == "wrapped").sum())
    line(f"wrapped at 55-85 um/s (n={n_f}): peak", rv, wf)
    line(
        "  / noise sd",
        [rv[i] / real[n]["bg_robust_sd"] for i, n in enumerate(("red", "green"))],
        [wf[i] / syn_all[n]["bg_robust_sd"] for i, n in enumerate(("red", "green"))],
    )
    for mode in ("push", "pull", "wrapped"):
        sv = [
            float(np.median(syn[n]["snr_true"].get(mode, pd.Series([np.nan]))))
            for n in ("red", "green")
        ]
        line(f"noise-free peak SNR, {mode}", [np.nan, np.nan], sv)
    fl = [float(np.median(real[n]["flux"][ff])) for n in ("red", "green")]
    line(
        "flux per cell (ADU, in focus)",
        fl,
        [ds.SIGNAL_E[0] * ds.GAIN_ADU_PER_E, ds.SIGNAL_E[1] * ds.GAIN_ADU_PER_E],
        "{:.0f}",
    )

    # picture: frame of the real recording next to a synthetic frame (crop around a cell)
    a = tifffile.imread(REAL)
    f_real = int(ff[len(ff) // 2])
    cand = truth[truth.visible & truth.in_focus & truth.isolated]
    cand = cand[(cand.x_px > 60) & (cand.x_px < 196) & (cand.y_px > 60) & (cand.y_px < 196)]
    pick = cand.iloc[len(cand) // 2]
    f_syn = int(pick.frame)
    crop = (int(np.clip(pick.y_px - 124, 0, 256 - 249)), int(np.clip(pick.x_px - 60, 0, 136)))
    write_png(args.out / "compare.png", panel(a, stack, f_real, f_syn, crop))
    zoom = []
    for c in range(2):
        s = stack[f_syn, c].astype(float)
        y0, x0 = int(pick.y_px) - 40, int(pick.x_px) - 40
        s = s[max(y0, 0) : y0 + 81, max(x0, 0) : x0 + 81]
        lo, hi = np.percentile(a[f_real, c], 1), np.percentile(a[f_real, c], 99.95)
        zoom.append(_scaled(s, lo, hi))
    rgb = np.zeros(zoom[0].shape + (3,))
    rgb[..., 0], rgb[..., 1] = zoom[0], zoom[1]
    write_png(args.out / "zoom_rgb.png", np.kron(rgb, np.ones((4, 4, 1))))
    write_png(
        args.out / "zoom_channels.png",
        np.kron(
            np.hstack([zoom[0], np.full((zoom[0].shape[0], 3), 255.0), zoom[1]]), np.ones((4, 4))
        ),
    )
    print(
        f"\nPNGs in {args.out}: compare.png (real frame {f_real} | synthetic frame {f_syn}, "
        f"cell {int(pick.cell_id)} {pick['mode']}, z {pick.z_um:.2f} µm), zoom_*.png"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
