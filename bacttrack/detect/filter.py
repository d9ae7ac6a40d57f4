"""The matched filter and the block sums shared by the fine and the coarse pass."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from ..params import DetectParams
from . import settings


def matched_filter(image: np.ndarray, sigma: float) -> np.ndarray:
    """Matched filter of a 2-D residual image (zero padding outside)."""
    if settings.MATCHED_FILTER == "gauss":
        return ndi.gaussian_filter(image, sigma, mode="constant", truncate=settings.TRUNCATE)
    if settings.MATCHED_FILTER == "box":
        b = 2 * int(round(sigma * np.sqrt(12) / 2)) + 1
        return ndi.uniform_filter(image, b, mode="constant")
    b = 2 * int(round(sigma * np.sqrt(6) / 2)) + 1
    return ndi.uniform_filter(ndi.uniform_filter(image, b, mode="constant"), b, mode="constant")


def matched_sigma_px(params: DetectParams, pixel_size_um: float) -> float:
    """Sigma (px) of the isotropic Gaussian matched filter: object width / 2.355."""
    return params.object_width_um / 2.355 / pixel_size_um


def _bin(images: np.ndarray, f: int) -> np.ndarray:
    """Block-sum (n, Y, X) by f x f into float32 (n, Y // f, X // f), strided adds."""
    yc, xc = images.shape[-2] // f, images.shape[-1] // f
    a = images[..., : yc * f, : xc * f]
    if f == 1:
        return a.astype(np.float32)
    rows = np.add(a[..., 0::f, :], a[..., 1::f, :], dtype=np.float32)
    for i in range(2, f):
        rows += a[..., i::f, :]
    if f == 2 and xc:
        # the column pairs as the two halves of a complex64: the same additions as the
        # strided ones below, about 1.5x faster
        pairs = rows.view(np.complex64)
        return pairs.real + pairs.imag
    out = np.add(rows[..., 0::f], rows[..., 1::f])
    for i in range(2, f):
        out += rows[..., i::f]
    return out


def _box(images: np.ndarray, k: int) -> np.ndarray:
    """Sum over k x k windows (valid part): (n, Y, X) -> (n, Y - k + 1, X - k + 1)."""
    rows = images[..., : images.shape[-2] - k + 1, :].copy()
    for i in range(1, k):
        rows += images[..., i : i + rows.shape[-2], :]
    out = rows[..., : rows.shape[-1] - k + 1].copy()
    for i in range(1, k):
        out += rows[..., i : i + out.shape[-1]]
    return out


def _coarse_box(params: DetectParams, pixel_size_um: float) -> int:
    """Box size (coarse px) of the tile-skip matched filter: about the object width."""
    width_px = params.object_width_um / pixel_size_um
    return max(1, int(round(width_px / settings.COARSE_FACTOR)))
