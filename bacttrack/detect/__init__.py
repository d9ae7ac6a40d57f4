"""Detection of fluorescent objects (cell bodies, flagellar bundles) in one channel.

Pipeline per block of frames (``DetectParams.background_block_frames``):

1. static background = temporal percentile over a sample of the block's frames
   (:func:`background_estimate`), robust to moving cells and recomputed per block so
   that it follows bleaching;
2. hot pixels (bright in the background itself, far above its 3 x 3 spatial median)
   are replaced in every frame by the median of their eight neighbours;
3. robust noise sigma (MAD) of the background-subtracted residual;
4. matched filter: isotropic Gaussian of sigma = object width / 2.355 (3.5 px for the
   red body, 4.7 px for the green bundle at 0.1083 µm/px). For a 2.2 x 0.9 µm rod this
   gives 98 % of the best isotropic Gaussian's peak SNR (which is at 4-4.7 px), for
   fewer taps; the noise sigma of the filtered image is measured (MAD) on sample frames,
   so correlated camera noise is accounted for;
5. hysteresis threshold: seeds above ``threshold_sigma``, regions grown above
   ``low_threshold_sigma`` (filtered-noise units);
6. connected regions (``scipy.ndimage.label``), area filter;
7. per region, vectorised over all regions with ``np.bincount``: intensity-weighted
   centre, integrated intensity, area, second-moment ellipse, SNR.

Steps 4-6 run on the residual block-summed ``BIN`` x ``BIN`` (2: a quarter of the pixels,
filter sigma / 2); step 7 maps each region's pixels back to their full-resolution
children (filtered value bilinearly interpolated) and measures the full-resolution
residual: the children's sums are taken per binned pixel first (its children sit at
whole-pixel offsets from its first one), so the bincounts run over the binned pixels.
Local maxima for splitting touching objects are tested only at the pixels above the
seed threshold (gathers of their neighbours, no maximum filter), and all the regions of
a mosaic that need splitting (two or more maxima that a dip separates) are flooded by
one watershed call. Beyond the filter and the labels, whose cost grows with the pixels,
no step sorts or scans the labelled pixels per region.

With ``tile_skip`` a cheap first pass on the residual block-summed 4 x 4 and box-summed
to the object width (a matched filter at 1/16 of the pixels) finds where there is
signal; only those places (plus a margin of the filter radius) are filtered and
labelled at full resolution. All crops of a chunk are packed into one mosaic separated
by zero gaps of the filter radius, so one ``gaussian_filter`` and one ``label`` call
serve a whole chunk of frames. A crowded frame, whose crops would cover it whole
(``settings.DENSE_CROP_FRACTION``), is filtered whole instead.

The chunks of frames (``DetectParams.chunk_frames``, never crossing a background block)
are independent given their block's model, so :func:`detect_channel` hands them and the
block models to a thread pool (``threads``, every core by default) and joins the results
in frame order: the same detections, byte for byte, for any number of threads. Last,
streaks far longer than the recording's median streak (``split_length_factor``, the
green default: two bundles end to end) are replaced by their two halves
(:func:`~bacttrack.detect.elongated.split_elongated`), over the whole table at once.

Layout: :mod:`.background` (steps 1-3, :func:`block_model`), :mod:`.filter` (the matched
filter, block sums), :mod:`.crops` (tile-skip crops, mosaics, hot-pixel corrections),
:mod:`.objects` (steps 5-7), :mod:`.elongated` (the length split), :mod:`.channel`
(:func:`detect_channel`, the table) and :mod:`.settings` (the tuning constants).
"""

from . import settings
from .background import (
    BlockModel,
    background_estimate,
    block_model,
    hot_pixel_mask,
    robust_sigma,
    temporal_percentile,
)
from .channel import (
    DETECTION_COLUMNS,
    chunk_length,
    detect_channel,
    drop_edge_objects,
    edge_margin_um,
    empty_detections,
)
from .filter import matched_filter, matched_sigma_px

__all__ = [
    "DETECTION_COLUMNS",
    "BlockModel",
    "background_estimate",
    "block_model",
    "chunk_length",
    "detect_channel",
    "drop_edge_objects",
    "edge_margin_um",
    "empty_detections",
    "matched_filter",
    "temporal_percentile",
    "hot_pixel_mask",
    "matched_sigma_px",
    "robust_sigma",
    "settings",
]
