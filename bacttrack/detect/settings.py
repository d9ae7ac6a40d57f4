"""Tuning constants of the detector, in one place.

The detection modules read them as ``settings.NAME`` at call time, so a benchmark or a
test may change one (``monkeypatch.setattr(bacttrack.detect.settings, "BIN", 1)``) and
every stage sees the new value.
"""

from __future__ import annotations

# Gaussian kernels are cut at 3 sigma: < 1 % of the weight is lost, 25 % fewer taps.
TRUNCATE = 3.0
# Block-sum factor of the tile-skip pass: 4 x 4 px per coarse pixel (16x fewer pixels).
COARSE_FACTOR = 4
# A coarse pixel is active above this fraction of ``threshold_sigma`` (coarse-noise
# units). The coarse box filter has ~0.9x the SNR of the fine Gaussian, so 0.75 keeps
# every object the full pass seeds while noise opens ~1 spurious crop per frame.
COARSE_THRESHOLD_FRACTION = 0.85
# Centre and shape use the pixels of a region above this fraction of its filtered peak.
CENTROID_FRACTION = 0.25
# Two maxima of one region are distinct objects when the filtered profile between them
# dips below this fraction of the lower peak (two bundles 2 µm apart dip to ~0.5, closer
# ones less; the lobes of one rotating helix, smoothed by the matched filter, hardly dip
# at all). 0.85 against 0.75 on the validation suite (seed 0, 13 strict conditions):
# paired 0.936 -> 0.946, identity changes 1.66 -> 1.44 per 1000, body recall +0.2
# points; over-splitting stays rare (20 cells, 300 frames: 4 of 4313 cell-frames with
# two green detections within 1.2 µm, 2 before; none in red).
SPLIT_DEPTH = 0.85
# Objects of a recording with fewer detections than this are never split for length
# (detect.elongated: the median major axis of a handful of objects says too little).
SPLIT_LENGTH_MIN_OBJECTS = 50
# ... and only objects at least this many times longer than wide: two bundles in a line
# are streaks (a single bundle's smear is 2.4-3 x as long as wide), while a large round blob
# (a defocused or wrapped bundle, noise) is not two bundles end to end.
SPLIT_LENGTH_MIN_ASPECT = 2.0
# Frames (of the sample) whose residual is filtered to measure the filtered noise.
NOISE_FRAMES = 3
# Largest mosaic (pixels) filtered at once; bounds memory of the full pass.
MAX_CANVAS_PX = 4_000_000
# The matched filter, thresholds and labels work on the residual block-summed BIN x BIN
# (filter sigma / BIN: 1/BIN**2 of the pixels); centres and shapes are measured on the
# full-resolution residual. 1: everything at full resolution. Must divide COARSE_FACTOR.
BIN = 2
# "gauss" (default: lowest centroid RMSE in tests), "box" or "box2" (cheaper, 10-20 % worse)
MATCHED_FILTER = "gauss"
# pixels processed at once: bounds the float32 work arrays (about 10 per pixel) to a
# few hundred MB per channel whatever the frame size
CHUNK_PIXELS = 1 << 22
# A frame whose tile-skip crops (with their margins) cover at least this fraction of it is
# processed whole: packing, filtering and sorting out overlapping crops costs more than
# the frame itself past about half of it (2 x 512² x 300, one thread: 40 cells 2.3 -> 1.9
# s, 150 cells 4.0 -> 3.5 s against 1.0; 1024 x 2048, 80 cells: unchanged, no frame is
# that full). None: always the crops.
DENSE_CROP_FRACTION = 0.6
# Touching bodies (detect.merged): the single bodies that set the reference shape are the
# objects of at most this many times the median area ...
MERGED_SINGLE_AREA_FACTOR = 1.2
# ... a blob is split only where its moments put the two centres at least twice this far
# apart (closer, two bodies read as one slightly fat one) ...
MERGED_MIN_HALF_SEP_UM = 0.3
# ... and the two mirror solutions of an oblique blob count as one below this distance.
MERGED_MIRROR_TOL_UM = 0.2
# Bodies of the frame before (or after) farther than this from a half do not vote.
MERGED_MIRROR_REACH_UM = 1.5
# A blob is round (its moments do not say which way two bodies in it lie) below this
# ratio of its second-moment eigenvalues; its bodies' axis is then taken from its motion
# between this many frames before and after, ...
MERGED_ROUND_RATIO = 1.5
MERGED_MOTION_FRAMES = 5
# ... counting the nearest object within this many µm per frame there, ...
MERGED_MOTION_REACH_UM = 1.0
# ... when it moved at least this far.
MERGED_MIN_MOTION_UM = 0.5
# A blob over this many times the median body's area holds more than two bodies: the
# two-body model does not apply and it is left whole.
MERGED_MAX_AREA_FACTOR = 2.4
