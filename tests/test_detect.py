"""Tests of bacttrack.detect: unit tests on a local rod renderer, accuracy on synth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from bacttrack import detect
from bacttrack.detect import DETECTION_COLUMNS, detect_channel, temporal_percentile
from bacttrack.detect.objects import _local_maxima
from bacttrack.params import DetectParams

PX = 0.1083
# accuracy targets (synthetic scenes at the synth's default SNR)
BODY_RMSE_UM = 0.06
BUNDLE_RMSE_UM = 0.12
MIN_RECALL = 0.97
MAX_FALSE = 0.02
MATCH_UM = 1.0
FALSE_UM = 1.5


def render_rods(
    n_frames: int = 20,
    shape: tuple[int, int] = (256, 256),
    spacing: int = 64,
    *,
    amp: float = 40.0,
    bg: float = 117.0,
    noise: float = 10.0,
    length_um: float = 2.2,
    width_um: float = 0.9,
    seed: int = 0,
) -> tuple[np.ndarray, pd.DataFrame]:
    """Rods (spherocylinders, PSF 0.1 µm) on a grid shifted every frame; (T, Y, X) uint16.

    Returns the stack and the truth (cell_id, frame, x_px, y_px).
    """
    rng = np.random.default_rng(seed)
    ny, nx = shape
    r_px, half = width_um / 2 / PX, (length_um - width_um) / 2 / PX
    gy, gx = np.mgrid[
        spacing // 2 + 8 : ny - spacing // 2 - 8 + 1 : spacing,
        spacing // 2 + 8 : nx - spacing // 2 - 8 + 1 : spacing,
    ]
    ss, rad = 4, int(half + r_px + 6)
    sub = (np.mgrid[0 : 2 * rad * ss, 0 : 2 * rad * ss] + 0.5) / ss - 0.5
    stack, truth = np.empty((n_frames, ny, nx), np.uint16), []
    for t in range(n_frames):
        img = np.zeros(shape)
        off = rng.uniform(-spacing / 4, spacing / 4, 2)
        for c, (y, x) in enumerate(zip(gy.ravel() + off[0], gx.ravel() + off[1], strict=True)):
            a = rng.uniform(0, np.pi)
            truth.append((c, t, x, y))
            y0, x0 = int(y) - rad, int(x) - rad
            dy, dx = sub[0] + y0 - y, sub[1] + x0 - x
            u, v = dx * np.cos(a) + dy * np.sin(a), -dx * np.sin(a) + dy * np.cos(a)
            d = np.hypot(np.clip(np.abs(u) - half, 0, None), v)
            prof = np.sqrt(np.clip(r_px**2 - d**2, 0, None)) / r_px
            img[y0 : y0 + 2 * rad, x0 : x0 + 2 * rad] += prof.reshape(
                2 * rad, ss, 2 * rad, ss
            ).mean(axis=(1, 3))
        frame = bg + amp * ndi.gaussian_filter(img, 0.1 / PX) + rng.normal(0, noise, shape)
        stack[t] = np.clip(np.rint(frame), 0, 65535)
    return stack, pd.DataFrame(truth, columns=["cell_id", "frame", "x_px", "y_px"])


def match(
    det: pd.DataFrame,
    truth: pd.DataFrame,
    cols: tuple[str, str] = ("x_px", "y_px"),
    tcols: tuple[str, str] = ("x_px", "y_px"),
    radius: float = 9.0,
) -> np.ndarray:
    """Distance from each truth row (in its order) to the nearest detection (inf: none)."""
    out = pd.Series(np.inf, index=truth.index)
    for f, g in truth.groupby("frame"):
        d = det[det.frame == f]
        if len(d) == 0:
            continue
        dist, _ = cKDTree(d[list(cols)].to_numpy()).query(g[list(tcols)].to_numpy())
        out.loc[g.index] = np.where(dist < radius, dist, np.inf)
    return out.to_numpy()


@pytest.fixture(scope="module")
def rods():
    return render_rods(20)


def test_columns_and_sorting(rods):
    stack, _ = rods
    det = detect_channel(stack, params=DetectParams.red(), pixel_size_um=PX)
    assert list(det.columns) == DETECTION_COLUMNS
    assert det.frame.is_monotonic_increasing
    assert det.frame.dtype == np.int64 and det.area_px.dtype == np.int64
    np.testing.assert_allclose(det.x_um, det.x_px * PX)
    assert det.orientation_deg.between(-90, 90, inclusive="right").all()


def test_local_rods_accuracy(rods):
    stack, truth = rods
    det = detect_channel(stack, params=DetectParams.red(), pixel_size_um=PX)
    dist = match(det, truth)
    found = np.isfinite(dist)
    rmse = float(np.sqrt(np.mean((dist[found] * PX) ** 2)))
    print(
        f"\nlocal rods (SNR 4): recall {found.mean():.3f}, RMSE {rmse:.4f} µm, "
        f"{len(det)} detections for {len(truth)} rods"
    )
    assert found.mean() >= MIN_RECALL
    assert rmse <= BODY_RMSE_UM
    assert len(det) <= len(truth) * (1 + MAX_FALSE)
    # shape: the rods are 2.2 x 0.9 µm (plus PSF and noise in the moments)
    assert 1.6 < det.major_um.median() < 3.0 and 0.6 < det.minor_um.median() < 1.4


def test_tile_skip_matches_full_pass(rods):
    stack, _ = rods
    tiled = detect_channel(stack, params=DetectParams.red(tile_skip=True), pixel_size_um=PX)
    full = detect_channel(stack, params=DetectParams.red(tile_skip=False), pixel_size_um=PX)
    strong = full[full.snr > 6]
    dist = match(tiled, strong, radius=3.0)
    assert np.isfinite(dist).all(), "tile skip lost an object the full pass found"
    assert np.max(dist) < 0.05  # px
    assert abs(len(tiled) - len(full)) <= max(2, 0.01 * len(full))


def test_chunking_does_not_change_results(rods):
    stack, _ = rods
    a = detect_channel(stack, params=DetectParams.red(chunk_frames=64), pixel_size_um=PX)
    b = detect_channel(stack, params=DetectParams.red(chunk_frames=3), pixel_size_um=PX)
    pd.testing.assert_frame_equal(a, b)


def test_lazy_stack_is_read_in_chunks(rods):
    stack, _ = rods

    class Lazy:
        def __init__(self, a):
            self.a, self.shape, self.reads = a, a.shape, []

        def __len__(self):
            return len(self.a)

        def __getitem__(self, sl):
            self.reads.append((sl.start, sl.stop))
            return self.a[sl].copy()

    lazy = Lazy(stack)
    det = detect_channel(lazy, params=DetectParams.red(chunk_frames=8), pixel_size_um=PX)
    assert max(b - a for a, b in lazy.reads) <= 20  # background sample <= block
    ref = detect_channel(stack, params=DetectParams.red(chunk_frames=8), pixel_size_um=PX)
    pd.testing.assert_frame_equal(det, ref)


def test_noise_only_and_empty():
    rng = np.random.default_rng(1)
    noise = np.clip(rng.normal(117, 10, (10, 128, 128)), 0, None).astype(np.uint16)
    det = detect_channel(noise, params=DetectParams.red(), pixel_size_um=PX)
    assert len(det) <= 2
    empty = detect_channel(
        np.zeros((0, 64, 64), np.uint16), params=DetectParams.red(), pixel_size_um=PX
    )
    assert list(empty.columns) == DETECTION_COLUMNS and len(empty) == 0


def test_hot_pixels_are_suppressed(rods):
    stack, truth = rods
    hot = stack.copy()
    ys, xs = np.array([5, 40, 130, 200]), np.array([7, 250, 3, 128])
    hot[:, ys, xs] = 4000
    det = detect_channel(hot, params=DetectParams.red(), pixel_size_um=PX)
    assert np.isfinite(match(det, truth)).mean() >= MIN_RECALL
    # a repaired hot pixel makes no object: every detection within 3 px of one is a true rod
    d_hot, _ = cKDTree(np.column_stack([ys, xs])).query(det[["y_px", "x_px"]].to_numpy())
    at_hot = det[d_hot <= 3]
    assert np.isfinite(match(truth, at_hot)).all()


def test_temporal_percentile_equals_numpy():
    rng = np.random.default_rng(2)
    for n in (1, 2, 7, 33, 60):
        a = rng.integers(0, 500, (n, 17, 9)).astype(np.uint16)
        for q in (0, 25, 50, 90, 100):
            np.testing.assert_allclose(
                temporal_percentile(a, q), np.percentile(a, q, axis=0), rtol=0, atol=1e-3
            )


def test_bad_input():
    from bacttrack.errors import InputError

    with pytest.raises(InputError):
        detect_channel(np.zeros((4, 4)), params=DetectParams.red(), pixel_size_um=PX)


# ----------------------------------------------------------------- synthetic ground truth

synth = pytest.importorskip("bacttrack.synth")


@pytest.fixture(scope="module")
def scene():
    rec = synth.draw_recording(n_cells=20, shape=(512, 512), n_frames=100, seed=11)
    red = detect_channel(
        rec.stack[:, 0], params=DetectParams.red(), pixel_size_um=rec.pixel_size_um
    )
    green = detect_channel(
        rec.stack[:, 1], params=DetectParams.green(), pixel_size_um=rec.pixel_size_um
    )
    return rec, red, green


def _accuracy(rec, det, xcol, ycol):
    truth = rec.frames.dropna(subset=[xcol, ycol])
    width = np.array(rec.stack.shape[-1:-3:-1]) * rec.pixel_size_um
    inside = truth[xcol].between(1, width[0] - 1) & truth[ycol].between(1, width[1] - 1)
    target = truth[truth.visible & truth.in_focus & inside]
    dist = match(det, target, ("x_um", "y_um"), (xcol, ycol), radius=MATCH_UM)
    iso = target.isolated.to_numpy() & np.isfinite(dist)
    rmse = float(np.sqrt(np.mean(dist[iso] ** 2)))
    vis = truth[truth.visible]
    d_all = match(det, vis, ("x_um", "y_um"), (xcol, ycol), radius=MATCH_UM)
    p95 = float(np.percentile(d_all[np.isfinite(d_all)], 95))
    # false: no truth object (any cell, in focus or not) within FALSE_UM
    tree_false = []
    for f, g in det.groupby("frame"):
        t = truth[truth.frame == f]
        d, _ = cKDTree(t[[xcol, ycol]].to_numpy()).query(g[["x_um", "y_um"]].to_numpy())
        tree_false.append(d > FALSE_UM)
    false = float(np.concatenate(tree_false).mean())
    return float(np.isfinite(dist).mean()), rmse, p95, false


def test_synth_body_accuracy(scene):
    rec, red, _ = scene
    recall, rmse, p95, false = _accuracy(rec, red, "x_um", "y_um")
    print(
        f"\nsynth red body: recall {recall:.4f}, RMSE (isolated, in focus) {rmse:.4f} µm, "
        f"p95 all visible {p95:.4f} µm, false {false:.4f}"
    )
    assert recall >= MIN_RECALL
    assert false <= MAX_FALSE
    assert rmse <= BODY_RMSE_UM


def test_synth_bundle_detection(scene):
    rec, _, green = scene
    recall, rmse, p95, false = _accuracy(rec, green, "flag_x_um", "flag_y_um")
    print(
        f"\nsynth green bundle: recall {recall:.4f}, RMSE (isolated, in focus) {rmse:.4f} µm, "
        f"p95 all visible {p95:.4f} µm, false {false:.4f}"
    )
    assert recall >= MIN_RECALL
    assert false <= MAX_FALSE


def test_synth_bundle_rmse(scene):
    rec, _, green = scene
    _, rmse, _, _ = _accuracy(rec, green, "flag_x_um", "flag_y_um")
    assert rmse <= BUNDLE_RMSE_UM


def _recalls(pixel_size_um: float) -> list[float]:
    """Body and bundle recall of a 30 µm field of 6 cells drawn at ``pixel_size_um``."""
    n = int(round(30.0 / pixel_size_um))
    rec = synth.draw_recording(
        n_cells=6, shape=(n, n), n_frames=20, pixel_size_um=pixel_size_um, seed=5
    )
    out = []
    for ch, params, cols in (
        (0, DetectParams.red(), ("x_um", "y_um")),
        (1, DetectParams.green(), ("flag_x_um", "flag_y_um")),
    ):
        det = detect_channel(rec.stack[:, ch], params=params, pixel_size_um=pixel_size_um)
        out.append(_accuracy(rec, det, *cols)[0])
    return out


@pytest.mark.parametrize("pixel_size_um", [0.05, 0.15])
def test_objects_are_found_at_any_pixel_size(pixel_size_um):
    """Area limits are physical: at 0.05 µm/px a bundle covers ~4500 px, more than the old
    fixed 2000 px limit (which kept 23 of 132 green detections there), and at 0.15 µm/px a
    body ~140 px; both channels find as much as at the setup's 0.1083 µm/px (body 1.00,
    bundle 0.87 in this small scene), within 3 points."""
    here, default = _recalls(pixel_size_um), _recalls(6.5 / 60.0)
    for ch in (0, 1):
        assert here[ch] >= default[ch] - 0.03 and here[ch] >= 0.8, (ch, here, default)


def test_area_limits_follow_the_pixel_size():
    p = DetectParams.green()
    lo, hi = p.area_limits_px(6.5 / 60.0)
    assert 11 < lo <= 12 and 2000 <= hi < 2001  # the former pixel limits at the default size
    lo2, hi2 = p.area_limits_px(6.5 / 120.0)
    assert lo2 == pytest.approx(4 * lo) and hi2 == pytest.approx(4 * hi)
    assert p.replace(max_area_px=500).area_limits_px(0.05) == (
        pytest.approx(lo2 * (6.5 / 120 / 0.05) ** 2),
        500.0,
    )
    with pytest.raises(ValueError, match="max_area_um2"):
        DetectParams(min_area_um2=5.0, max_area_um2=1.0)


def test_module_constants_documented():
    assert 0 < detect.settings.CENTROID_FRACTION < 1 and 0 < detect.settings.SPLIT_DEPTH < 1


def test_local_maxima_equal_maximum_filter():
    rng = np.random.default_rng(5)
    img = ndi.gaussian_filter(rng.normal(size=(60, 70)), 2).astype(np.float32)
    for size in (3, 5, 7):
        r = size // 2
        inner = np.zeros(img.shape, bool)
        inner[r:-r, r:-r] = True
        cand = np.flatnonzero(inner & (img > 0))
        got = _local_maxima(img.ravel(), cand, img.shape[1], size)
        ref = np.flatnonzero(inner & (img > 0) & (img == ndi.maximum_filter(img, size)))
        np.testing.assert_array_equal(np.sort(got), ref)


def test_binned_pass_matches_full_resolution(rods, monkeypatch):
    stack, truth = rods
    binned = detect_channel(stack, params=DetectParams.red(), pixel_size_um=PX)
    monkeypatch.setattr(detect.settings, "BIN", 1)
    full = detect_channel(stack, params=DetectParams.red(), pixel_size_um=PX)
    dist = match(binned, full, radius=3.0)
    assert np.isfinite(dist).mean() >= 0.99
    assert np.sqrt(np.mean(dist[np.isfinite(dist)] ** 2)) * PX < 0.02  # µm
    assert abs(len(binned) - len(full)) <= max(2, 0.01 * len(full))


def test_input_frames_are_not_modified(rods):
    stack, _ = rods
    hot = stack.copy()
    hot[:, 40, 250] = 4000
    before = hot.copy()
    detect_channel(hot, params=DetectParams.red(), pixel_size_um=PX)
    np.testing.assert_array_equal(hot, before)


# ------------------------------------------------- the vectorised parts, against direct forms


def _direct_moments(yy, xx, w, region, n):
    """Per region, one at a time: weighted centre (mean of the pixels where the weights sum
    to <= 0) and the second-moment ellipse of the clipped weights from ``np.linalg.eigh``."""
    out = {k: np.zeros(n) for k in ("y", "x", "major", "minor", "orientation_deg")}
    for r in range(n):
        m = region == r
        y, x, wr = yy[m], xx[m], w[m]
        if wr.sum() > 0:
            out["y"][r], out["x"][r] = (wr * y).sum() / wr.sum(), (wr * x).sum() / wr.sum()
        else:
            out["y"][r], out["x"][r] = y.mean(), x.mean()
        ws = np.clip(wr, 0, None)
        my, mx = (ws * y).sum() / ws.sum(), (ws * x).sum() / ws.sum()
        cov = np.cov(np.vstack([x - mx, y - my]), aweights=ws, bias=True)
        lam, vec = np.linalg.eigh(cov)  # ascending; columns (x, y)
        out["major"][r], out["minor"][r] = 4 * np.sqrt(lam[1]), 4 * np.sqrt(max(lam[0], 0))
        ang = np.degrees(np.arctan2(vec[1, 1], vec[0, 1]))
        out["orientation_deg"][r] = (ang + 90) % 180 - 90 if (ang + 90) % 180 else 90.0
    return out


def test_child_moments_equal_a_direct_per_region_computation():
    from bacttrack.detect.objects import _moments

    rng = np.random.default_rng(8)
    n, p, b = 5, 400, 2
    lab = rng.integers(0, n, p)
    lab[:n] = np.arange(n)
    centre = rng.uniform(20, 300, (n, 2))
    # parents (binned px) scattered around their region's centre, children b x b each
    py = np.rint(centre[lab, 0] / b + rng.normal(0, 3, p)).astype(int)
    px = np.rint(centre[lab, 1] / b + rng.normal(0, 1.5, p)).astype(int)
    dys, dxs = np.repeat(np.arange(b), b), np.tile(np.arange(b), b)
    w = rng.normal(5, 4, (b * b, p)).astype(np.float32)
    w[:, lab == 3] = -np.abs(w[:, lab == 3])  # region 3: weights sum <= 0 -> pixel mean
    w[0, lab == 3] = 1.0  # ... but some clipped weight for its shape
    core = rng.random((b * b, p)) < 0.8
    core[0] = True
    got = _moments(b * py, b * px, dys, dxs, lab, w, core, n)
    k, j = np.nonzero(core)
    yy, xx = (b * py[j] + dys[k]).astype(float), (b * px[j] + dxs[k]).astype(float)
    ref = _direct_moments(yy, xx, w[k, j].astype(float), lab[j], n)
    for key in ("y", "x", "major", "minor"):
        np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=1e-8, err_msg=key)
    dang = (got["orientation_deg"] - ref["orientation_deg"] + 90) % 180 - 90
    np.testing.assert_allclose(dang, 0, atol=1e-6)
    assert (got["orientation_deg"] > -90).all() and (got["orientation_deg"] <= 90).all()


def test_hot_pixel_children_equal_the_corrected_residual():
    from bacttrack.detect.background import BlockModel
    from bacttrack.detect.crops import _HotPixels
    from bacttrack.detect.filter import _bin

    rng = np.random.default_rng(9)
    n, ny, nx, b = 3, 21, 30, 2  # odd height: the last row has no binned parent
    raw = rng.integers(100, 300, (n, ny, nx)).astype(np.uint16)
    bg = rng.uniform(100, 200, (ny, nx)).astype(np.float32)
    hy, hx = np.array([0, 5, 5, 20, 9]), np.array([0, 7, 8, 3, 29])
    raw[:, hy, hx] = 60000
    model = BlockModel(0, n, bg, hy, hx, 1.0, 1.0, 1.0, np.zeros((1, 1), np.float32))
    # the direct form: every hot pixel replaced by background + median of its neighbours'
    # residual (rounded, raw dtype), then the whole frame minus the background
    fixed = raw.astype(np.float32)
    for y, x in zip(hy, hx, strict=True):
        nb = [
            (min(max(y + dy, 0), ny - 1), min(max(x + dx, 0), nx - 1))
            for dy in (-1, 0, 1)
            for dx in (-1, 0, 1)
            if dy or dx
        ]
        for t in range(n):
            med = np.median([raw[t, a, c] - np.float32(bg[a, c]) for a, c in nb])
            fixed[t, y, x] = np.float32(np.rint(med + bg[y, x]))
    resid = fixed - bg
    t, py, px = (a.ravel() for a in np.meshgrid(*map(np.arange, (n, ny // b, nx // b))))
    dys, dxs = np.repeat(np.arange(b), b), np.tile(np.arange(b), b)
    want = resid[t[None], b * py[None] + dys[:, None], b * px[None] + dxs[:, None]]
    wide = np.zeros((n, ny, nx + 5), np.uint16)
    wide[..., :nx] = raw
    for frames in (raw, wide[..., :nx]):  # C-contiguous and strided chunks
        braw = _bin(frames, b)
        hot = _HotPixels(frames, model, b, braw)
        got = hot.children(t, py, px, dys, dxs)
        # hot children: (raw - bg) + (fixed - raw) in float32, 60000 counts -> ulp 0.004
        is_hot = np.zeros((ny, nx), bool)
        is_hot[hy, hx] = True
        at_hot = is_hot[b * py[None] + dys[:, None], b * px[None] + dxs[:, None]]
        assert at_hot.sum() == n * 4  # (20, 3) has no parent
        np.testing.assert_array_equal(got[~at_hot], want[~at_hot])
        np.testing.assert_allclose(got[at_hot], want[at_hot], rtol=0, atol=0.01)
        # the binned chunk got the same corrections
        np.testing.assert_allclose(braw, _bin(fixed, b), rtol=0, atol=1e-3)


def _shelves_direct(h, w, gap, width):
    """Shelf packing one crop at a time (tallest first, stable)."""
    origin, y, x, shelf = np.zeros((len(h), 2), int), gap, gap, 0
    for i in np.argsort(-h, kind="stable"):
        if x + w[i] + gap > width:
            y, x, shelf = y + shelf + gap, gap, 0
        origin[i] = (y, x)
        x += w[i] + gap
        shelf = max(shelf, h[i])
    return origin, (y + shelf + gap, width)


def test_layout_equals_one_crop_at_a_time_and_packs_frames_tightly():
    from bacttrack.detect.crops import _layout, _packed

    rng = np.random.default_rng(10)
    for _ in range(50):
        m, gap = int(rng.integers(1, 120)), int(rng.integers(1, 9))
        h, w = rng.integers(1, 50, m), rng.integers(1, 50, m)
        crops = np.column_stack([np.zeros(m, int), np.zeros(m, int), h, np.zeros(m, int), w])
        width = int(w.max()) + 2 * gap + int(rng.integers(0, 200))
        origin, shape = _layout(crops, gap, width)
        ref_origin, ref_shape = _shelves_direct(h, w, gap, width)
        assert shape == ref_shape
        np.testing.assert_array_equal(origin, ref_origin)
        # packed: every crop inside, at least ``gap`` from the others and from the border
        origin, (hh, ww) = _packed(crops, gap)
        img = np.zeros((hh + gap, ww + gap), int)
        for (oy, ox), a, c in zip(origin, h, w, strict=True):
            img[oy - gap : oy + a, ox - gap : ox + c] += 1
        assert img.max() == 1 and origin.min() >= gap
        assert (origin[:, 0] + h <= hh - gap).all() and (origin[:, 1] + w <= ww - gap).all()
    # 16 whole frames: 4 shelves of 4, not the ragged 3-per-shelf square-root width
    frames = np.tile([0, 0, 256, 0, 256], (16, 1))
    _, (hh, ww) = _packed(frames, 8)
    assert hh * ww <= 1.03 * 16 * (256 + 8) ** 2


def test_frame_boxes_equal_find_objects():
    from bacttrack.detect.crops import _frame_boxes

    rng = np.random.default_rng(11)
    active = ndi.gaussian_filter(rng.normal(size=(4, 40, 50)), (0, 2, 2)) > 0.15
    struct = np.zeros((3, 3, 3), bool)
    struct[1] = True  # 8-connected within a frame, as the coarse pass
    lab, n = ndi.label(active, structure=struct)
    assert n > 10
    want = [
        (s[0].start, s[1].start, s[1].stop, s[2].start, s[2].stop) for s in ndi.find_objects(lab)
    ]
    np.testing.assert_array_equal(_frame_boxes(active, lab, n), np.array(want))


def test_touching_objects_split_like_one_watershed_per_region():
    from skimage.segmentation import watershed

    from bacttrack.detect.objects import _regions

    yy, xx = np.mgrid[0:90, 0:140]

    def blob(y, x, a):
        return a * np.exp(-((yy - y) ** 2 + (xx - x) ** 2) / (2 * 3.0**2))

    # two pairs of touching blobs (one pair tall, one wide), one lone blob, one triple;
    # unequal amplitudes and sub-pixel centres: no exactly equal values, whose order in
    # the flood would depend on where a region sits in the watershed image
    peaks = [(20, 20), (20, 34), (60, 25), (74, 25), (45, 70), (30, 105), (30, 119), (44, 112)]
    amp = [1.0, 0.93, 0.87, 1.1, 0.8, 1.05, 0.97, 0.9]
    filt = sum(
        blob(y + 0.13 * i, x - 0.07 * i, a)
        for i, ((y, x), a) in enumerate(zip(peaks, amp, strict=True))
    ).astype(np.float32)
    owner = np.zeros(filt.shape, np.int32)
    owner[:, -3:] = owner[:, :3] = owner[:3] = owner[-3:] = -1
    idx, lab, peak = _regions(
        filt, owner, high=0.5, low=0.1, min_area=1, max_area=1e9, split_size=5
    )
    assert len(peak) == len(peaks)
    got = np.full(filt.size, -1)
    got[idx] = lab
    got = got.reshape(filt.shape)
    assert sorted(got[y, x] for y, x in peaks) == list(range(len(peaks)))
    # reference: each hysteresis region flooded alone from its own maxima
    regions, n = ndi.label((filt > 0.1) & (owner >= 0))
    for r in range(1, n + 1):
        mine = [(y, x) for y, x in peaks if regions[y, x] == r]
        seeds = np.zeros(filt.shape, np.int32)
        for i, (y, x) in enumerate(mine):
            seeds[y, x] = i + 1
        ws = watershed(-filt, seeds, mask=regions == r)
        for i, (y, x) in enumerate(mine):
            np.testing.assert_array_equal(got == got[y, x], ws == i + 1)


@pytest.mark.parametrize("f", [1, 2, 3, 4])
@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_block_sums_equal_a_reshaped_sum(f, dtype):
    from bacttrack.detect.filter import _bin

    rng = np.random.default_rng(f)
    images = (rng.random((3, 37, 50)) * 4000).astype(dtype)  # neither side a multiple of f
    yc, xc = 37 // f, 50 // f
    want = images[:, : yc * f, : xc * f].astype(np.float64).reshape(3, yc, f, xc, f).sum((2, 4))
    got = _bin(images, f)
    assert got.dtype == np.float32 and got.shape == (3, yc, xc)
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_background_sample_of_spread_frames_is_read_whole():
    from bacttrack.detect.background import _read_frames

    stack = np.arange(10 * 4 * 5, dtype=np.uint16).reshape(10, 4, 5)
    for idx in ([0, 3, 9], [2, 3, 4], [7]):
        np.testing.assert_array_equal(_read_frames(stack, np.array(idx)), stack[idx])
