"""Synthetic two-channel recordings of swimming *P. putida* with ground truth.

In the style of trackpy's ``artificial.py``: small drawing functions
(:func:`draw_points`, :func:`draw_rod`, :func:`draw_helix`) and a scene generator
(:func:`draw_recording`) that returns the image stack together with the truth as
tables. Randomness always comes from an explicit seed or ``np.random.Generator``;
nothing touches numpy's global state.

The scene
---------
``n_cells`` cells live in a periodic box made of the field of view plus ``margin_um``
on every side. They start inside the field (or, with ``density``, uniformly in the
box). A cell that crosses the box edge re-enters on the opposite side *under a new
cell_id* (and new run_ids), out of view, so truth trajectories never jump.

Each cell has a body axis angle ``alpha`` (unit vector from the flagellated pole to the
free pole; ``orientation_deg`` in the truth) and a swim mode:

* ``push``  - velocity along +axis, bundle trails behind the flagellated pole;
* ``pull``  - velocity along -axis (a reversal keeps the axis), bundle leads;
* ``wrapped`` - velocity along -axis like pull (pull -> wrapped keeps the direction),
  bundle coiled around the body, its centre ~0.45 µm from the body centre;
* ``passive`` - no swimming; Brownian motion only (used to calibrate drift).

Switching is a Markov chain push -> pull, pull -> wrapped (``p_pull_to_wrapped``) or
push, wrapped -> push, with exponential run times (means ``RUN_TIME_S``) and a speed
drawn per run (means ``SPEED_UM_S``, relative spread ``speed_spread``). A run's length is
a whole number of frames; with ``subframe_switching`` the switch itself falls at a uniform
random moment between the run's last frame and the next run's first, so the step between
them mixes the two velocities (the validation suite's scenes). Without it (the default,
kept so that old scenes redraw the same) the switch falls on the new run's first frame,
whose position was still reached at the old velocity.

Orientation: rotational diffusion ``D_r`` plus a nematic restoring torque
``d alpha = -K sin(2 (alpha - alpha_flow)) dt + sqrt(2 D_r) dW`` whose stationary law
is a von Mises distribution of the doubled angle ``2 (alpha - alpha_flow)`` with
concentration ``kappa = K / (2 D_r)``. ``alignment`` is the target
``<cos 2 theta> = I1(kappa) / I0(kappa)`` of the swimming direction theta relative to
the flow direction (unit vector of the drift, +y when there is no drift); initial
angles are drawn from the stationary law, so histograms are stationary.

The package: :mod:`~bacttrack.synth.scene` (:class:`SceneSpec`, the frozen scene
description, and the recording object), :mod:`~bacttrack.synth.simulate` (the random
draws and :func:`draw_recording`), :mod:`~bacttrack.synth.render` (drawing and frame
rendering), :mod:`~bacttrack.synth.io` (truth tables and files) and
:mod:`~bacttrack.synth.variation` (opt-in per-cell ranges, bleaching, crossing, touching
and turning cells). ``draw_recording(**kwargs)`` and ``draw_recording(scene=SceneSpec(...))``
draw the same recording.

Coordinates follow the project: x = column, y = row, µm = pixel index x pixel size,
the centre of pixel (0, 0) is (0, 0).

Truth tables
------------
``frames`` (one row per simulated cell and frame, also outside the field of view):
``cell_id, frame, time_s``; ``x_um, y_um`` (``x_px, y_px``) body centre; ``flag_x_um,
flag_y_um`` centre of mass of the rendered bundle (NaN without a rendered bundle);
``px_um, py_um, p_len_um`` the pointing vector P = r_body - r_bundle; ``mode``;
``run_id``; ``visible`` (body centre inside the field, >= ``visible_inset_um`` from its
edges); ``in_focus`` (|z| < 0.35 µm); ``isolated`` (no other body centre within
``isolation_radius_um``); ``vx_um_s, vy_um_s, speed_um_s`` swimming velocity relative
to the fluid (0 for passive cells; Brownian steps not included); ``orientation_deg``
body axis (flagellated -> free pole) from +x towards +y in (-180, 180]; ``z_um``.

``runs``: ``run_id, cell_id, mode, start_frame, end_frame`` (inclusive), ``n_frames,
duration_s, speed_um_s`` and ``censored`` (the simulated run began before frame 0, ran
past the last frame, or was cut by a box re-entry: its duration is not a full
exponential draw).
"""

from __future__ import annotations

from .io import read_truth, truth_tables, write_recording
from .render import (
    draw_helix,
    draw_point_sets,
    draw_points,
    draw_rod,
    helix_points,
    helix_template,
    iter_frames,
    render_frames,
    rod_template,
)
from .scene import (
    BODY_LENGTH_UM,
    BODY_WIDTH_UM,
    BUNDLE_LENGTH_UM,
    BUNDLE_OFFSET_UM,
    BUNDLE_PITCH_UM,
    BUNDLE_RADIUS_UM,
    DEPTH_OF_FIELD_UM,
    FRAME_COLUMNS,
    MODES,
    PSF_SIGMA_UM,
    RUN_COLUMNS,
    RUN_TIME_S,
    SPEED_UM_S,
    TRUTH_FRAME_COLUMNS,
    TRUTH_RUN_COLUMNS,
    WRAP_OFFSET_UM,
    SceneSpec,
    SynthRecording,
)
from .simulate import (
    alignment_kappa,
    draw_recording,
    flow_angle,
    simulate_angles,
    simulate_modes,
    simulate_positions,
    simulate_z,
)

__all__ = [
    "BODY_LENGTH_UM",
    "BODY_WIDTH_UM",
    "BUNDLE_LENGTH_UM",
    "BUNDLE_OFFSET_UM",
    "BUNDLE_PITCH_UM",
    "BUNDLE_RADIUS_UM",
    "DEPTH_OF_FIELD_UM",
    "FRAME_COLUMNS",
    "MODES",
    "PSF_SIGMA_UM",
    "RUN_COLUMNS",
    "RUN_TIME_S",
    "SPEED_UM_S",
    "TRUTH_FRAME_COLUMNS",
    "TRUTH_RUN_COLUMNS",
    "WRAP_OFFSET_UM",
    "SceneSpec",
    "SynthRecording",
    "alignment_kappa",
    "draw_helix",
    "draw_point_sets",
    "draw_points",
    "draw_recording",
    "draw_rod",
    "flow_angle",
    "helix_points",
    "helix_template",
    "iter_frames",
    "read_truth",
    "render_frames",
    "rod_template",
    "simulate_angles",
    "simulate_modes",
    "simulate_positions",
    "simulate_z",
    "truth_tables",
    "write_recording",
]
