"""The two halves of an object taken for two: where their centres lie.

Shared by the detector's length split (:mod:`bacttrack.detect.elongated`) and the
pairing's split of merged bundles (:mod:`bacttrack.pair`); numpy only, so that importing
the pairing does not import the detector.
"""

from __future__ import annotations

import numpy as np

# Centroid of one half of an elongated object, in units of its axial standard deviation
# sigma = major / 4: sqrt(2 / pi) = 0.80 for a Gaussian profile, sqrt(3) / 2 = 0.87 for a
# uniform one; a blurred streak lies between the two.
HALF_OFFSET_SIGMA = 0.83


def half_offsets(
    major_um: np.ndarray, orientation_deg: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(dx, dy) in µm from an object's centre to the centre of its "+" half.

    The halves lie ``HALF_OFFSET_SIGMA * major / 4`` either side of the centre along the
    major axis (``orientation_deg`` from +x towards +y); the "-" half is at minus the
    offsets.
    """
    theta = np.radians(np.asarray(orientation_deg, float))
    off = HALF_OFFSET_SIGMA * np.asarray(major_um, float) / 4.0
    return off * np.cos(theta), off * np.sin(theta)
