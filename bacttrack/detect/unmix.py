"""Green light in the red channel: its measure per recording and its removal.

The bundle dye's emission has a tail that passes the red filter, so a bright bundle
shows faintly in the red channel, where the body detector takes it for a dim body (a
ghost cell that pairs with its own bundle as ``wrapped``). The bled signal is a scaled
copy of the green image at the same place, ``red = body + k * green``, so it is removed
by linear unmixing, ``red - k * green`` (plus a constant that keeps the counts where they
were; whatever static pattern the green background leaves is taken up by the red
background model).

``k`` is measured on the recording itself (:func:`estimate_bleed_through`): over the
bright bundle pixels of a sample of frames, red is regressed on green while pixels with
more red than the fit allows (a body under the bundle) are left out, again and again, so
the fit rests on bundle pixels with no body beneath. Where every bundle lies on a body
(wrapped cells only) that lower envelope is the body's and not the bleed's; the fit
then keeps fewer of the pixels and their residuals spread wider than the red channel's
noise, and the estimate is not used (``kept_share``, ``residual_ratio``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .background import temporal_percentile
from .filter import _bin

__all__ = [
    "AUTO_MAX_RESIDUAL_RATIO",
    "AUTO_MIN_KEPT_SHARE",
    "AUTO_MIN_FRACTION",
    "UnmixedChannel",
    "bleed_correction",
    "estimate_bleed_through",
]

# an estimate is applied by itself only when it is at least this large (below it the
# ghosts are too faint to be detected: 3 % of the signal leaves the suite's figures
# within noise) ...
AUTO_MIN_FRACTION = 0.03
# ... and the kept pixels' residuals spread at most this much more than the red noise
# (bleed only: 0.93-1.17 in the suite's scenes; every bundle on its body, where the fit
# finds the body: 1.29-1.31; the real wrapped recording 1.49)
AUTO_MAX_RESIDUAL_RATIO = 1.25
# ... and the final fit keeps at least this share of the bundle pixels (0.70-0.84 where
# bundles lie off their bodies; 0.46 where every bundle lies on its body, 0.52 in the
# real wrapped recording)
AUTO_MIN_KEPT_SHARE = 0.55
MAX_FRACTION = 0.5
SAMPLE_FRAMES = 24
MAX_SIDE_PX = 1024  # the estimate looks at a central crop of at most this size
SELECT_SIGMA = 8.0  # bundle pixels: smoothed green above this many of its noise sigmas
CLIP_SIGMA = 2.5  # a pixel with more red than the fit by this many sigmas is left out
MIN_PIXELS = 200
BACKGROUND_PERCENTILE = 10.0
BIN_UM = 0.3  # the fit sums pixels in blocks of about this size (bundles are 0.7 µm wide)


def _robust_sigma(a: np.ndarray) -> float:
    a = a.ravel()
    m = np.median(a)
    return float(1.4826 * np.median(np.abs(a - m)))


def _crop(shape: tuple[int, int]) -> tuple[slice, slice]:
    out = []
    for n in shape:
        m = min(n, MAX_SIDE_PX)
        a = (n - m) // 2
        out.append(slice(a, a + m))
    return out[0], out[1]


def estimate_bleed_through(
    red: Any, green: Any, *, n_sample: int = SAMPLE_FRAMES, pixel_size_um: float = 0.1083
) -> dict[str, float]:
    """The fraction of the green signal that appears in the red channel.

    Parameters
    ----------
    red, green : lazy stacks, shape (T, Y, X)
        The two channels, registered (anything sliceable as ``stack[i]`` -> (Y, X)).
    n_sample : int
        Frames looked at, spread evenly over the recording.
    pixel_size_um : float
        µm per pixel: pixels are summed in blocks of about ``BIN_UM`` (0.3 µm) for the
        fit and twice that for choosing the bundle pixels, whatever the pixel.

    Returns
    -------
    dict
        ``fraction`` (k, NaN when too few bundle pixels were seen), ``pixels`` (bundle
        pixels used, in ``BIN_UM`` blocks), ``kept_share`` (of them, the share the final fit
        kept) and ``residual_ratio`` (robust spread of the kept residuals over the red
        noise; about 1 when the red under the bundles is noise plus bleed).
    """
    n = len(red)
    out = {"fraction": float("nan"), "pixels": 0, "kept_share": float("nan")}
    out["residual_ratio"] = float("nan")
    if n == 0:
        return out
    idx = np.unique(np.linspace(0, n - 1, min(n_sample, n)).round().astype(int))
    ys, xs = _crop(tuple(red.shape[1:]))
    b = max(1, int(round(BIN_UM / pixel_size_um)))
    rg = []
    for ch in (red, green):
        a = np.stack([np.asarray(ch[int(i)])[ys, xs] for i in idx])
        # a low per-pixel percentile over the sample is the background (hot pixels and
        # uneven illumination included) even where slow cells sit in several sampled
        # frames (the median reads 0.045-0.062 for 0.1 in 60-frame scenes, this 0.066-0.078);
        # the noise's offset it leaves is taken out after the bundles are found
        a = _bin(a, b) - _bin(temporal_percentile(a, BACKGROUND_PERCENTILE)[None], b)
        rg.append(a[:, : a.shape[1] // 2 * 2, : a.shape[2] // 2 * 2])
    r, g = rg
    # bundle pixels are chosen on a coarser green than the one fitted, which keeps the
    # fit free of the choice's own noise (pixels picked because their noise was high)
    coarse = _bin(g, 2)
    g_sel = np.repeat(np.repeat(coarse, 2, axis=1), 2, axis=2)
    sub = (slice(None), slice(None, None, 2), slice(None, None, 2))
    s_red = max(_robust_sigma(r[sub]), 1e-6)
    thr = SELECT_SIGMA * max(_robust_sigma(coarse), 1e-6)
    sel = g_sel > thr + np.median(coarse)
    quiet = g_sel < 0.25 * thr + np.median(coarse)  # neither bundle nor its blur
    r -= np.median(r[quiet])
    g -= np.median(g[quiet])
    sel &= g > 0
    x, y = g[sel].astype(np.float64), r[sel].astype(np.float64)
    out["pixels"] = int(x.size)
    if x.size < MIN_PIXELS:
        return out
    k = float(np.median(y / x))
    for _ in range(30):
        keep = (y - k * x) < CLIP_SIGMA * s_red
        if not keep.any():
            return out
        k_new = float((x[keep] * y[keep]).sum() / (x[keep] ** 2).sum())
        done = abs(k_new - k) < 1e-5
        k = k_new
        if done:
            break
    res = y - k * x
    kept = np.abs(res) < CLIP_SIGMA * s_red
    spread = 1.4826 * np.median(np.abs(res[kept])) if kept.any() else np.inf
    out.update(
        fraction=k,
        kept_share=float(kept.mean()),
        residual_ratio=float(spread / s_red),
    )
    return out


class UnmixedChannel:
    """The red channel with ``fraction`` x the green channel taken out, read lazily.

    ``stack[key]`` reads both channels and returns ``red - fraction * (green - offset)``
    as float32 (``offset``: the green background level, so the red counts stay where
    they were); ``len``, ``shape``, ``ndim`` as the red channel.
    """

    def __init__(self, red: Any, green: Any, fraction: float, offset: float) -> None:
        if tuple(red.shape) != tuple(green.shape):
            raise ValueError(f"red {red.shape} and green {green.shape} differ in shape")
        self.red, self.green = red, green
        self.fraction, self.offset = float(fraction), float(offset)
        self.shape = tuple(red.shape)
        self.dtype = np.dtype(np.float32)
        self.ndim = 3
        self.name = getattr(red, "name", "red")

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key: Any) -> np.ndarray:
        # a copy: a float32 array given as the red channel must not be changed in place
        r = np.array(self.red[key], dtype=np.float32, copy=True)
        g = np.asarray(self.green[key], dtype=np.float32)
        r -= np.float32(self.fraction) * g
        r += np.float32(self.fraction * self.offset)
        return r

    def __repr__(self) -> str:
        return f"UnmixedChannel({self.red!r}, fraction={self.fraction:.4f})"


def bleed_correction(
    red: Any, green: Any, *, fraction: float | None, pixel_size_um: float
) -> tuple[Any, dict[str, Any]]:
    """The red channel to detect bodies in, and what was measured and done.

    ``fraction``: None measures it (:func:`estimate_bleed_through`) and applies it when
    it is at least :data:`AUTO_MIN_FRACTION` and clean
    (``residual_ratio <= AUTO_MAX_RESIDUAL_RATIO``, ``kept_share >=
    AUTO_MIN_KEPT_SHARE``); 0 leaves the red channel alone
    (nothing is measured); a value applies that fraction.

    Returns ``(stack, info)``; ``info`` (for ``summary.json``) has ``source``
    (``"measured"``, ``"given"``, ``"off"``), ``applied`` (the fraction taken out, 0 for
    none) and, where measured, ``estimate``, ``pixels``, ``kept_share`` and
    ``residual_ratio``.
    """
    if fraction == 0:
        return red, {"source": "off", "applied": 0.0}
    info: dict[str, Any]
    if fraction is None:
        est = estimate_bleed_through(red, green, pixel_size_um=pixel_size_um)
        k = est["fraction"]
        ok = (
            np.isfinite(k)
            and AUTO_MIN_FRACTION <= k <= MAX_FRACTION
            and est["residual_ratio"] <= AUTO_MAX_RESIDUAL_RATIO
            and est["kept_share"] >= AUTO_MIN_KEPT_SHARE
        )
        info = {"source": "measured", "applied": float(k) if ok else 0.0}
        info.update({"estimate": est.pop("fraction"), **est})
    else:
        info = {"source": "given", "applied": float(fraction)}
    if info["applied"] == 0:
        return red, info
    # the level only keeps the counts positive (the red background model takes up any
    # constant), so the middle frame's median does; no second pass over the sample
    ys, xs = _crop(tuple(green.shape[1:]))
    offset = float(np.median(np.asarray(green[len(green) // 2])[ys, xs]))
    return UnmixedChannel(red, green, info["applied"], offset), info
