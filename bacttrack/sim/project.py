"""Project simulated trajectories onto the focal plane in the frames.csv schema.

The simulator's shear flow ``u = (0, γz, 0)`` is zero in the focal plane, so the simulated
velocities are already relative (drift-subtracted) velocities and the flow direction is
``+y``.  Angles follow the CONTRACT convention, atan2(f × a, f · a) in degrees in (−180, 180],
with ``f`` the flow direction; θ uses the body displacement over ``lag_s`` (0.05 s), ψ the
pointing vector P = r_body − r_bundle.  The bundle centre is the body centroid minus the
distance ``bundle_offset_um`` along the body axis (the flagellum trails the flagellated
pole; for the wrapped mode the bundle surrounds the body, at a small offset).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["to_frames", "signed_angle_deg", "BUNDLE_OFFSET_UM"]

#: Body-centre to bundle-centre distance (µm) by mode: half the body (1.1 µm) plus the hook
#: and half the 3.5 µm helix for push/pull; a coil around the body for wrapped.
BUNDLE_OFFSET_UM = {"push": 1.1 + 0.12 + 1.75, "pull": 1.1 + 0.12 + 1.75, "wrapped": 0.3}


def signed_angle_deg(
    ax: np.ndarray, ay: np.ndarray, fx: float = 0.0, fy: float = 1.0
) -> np.ndarray:
    """Angle of ``a`` from ``f`` in degrees, atan2(f × a, f · a), in (−180, 180]."""
    ang = np.degrees(np.arctan2(fx * ay - fy * ax, fx * ax + fy * ay))
    return np.where(ang <= -180.0, ang + 360.0, ang)


def to_frames(
    traj: pd.DataFrame,
    *,
    fps: float = 100.0,
    cell_id: int = 0,
    mode: str = "push",
    lag_s: float = 0.05,
    bundle_offset_um: float | None = None,
    run_id: int | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Resample one simulated trajectory at ``fps`` and build frames/runs tables.

    Parameters
    ----------
    traj : DataFrame
        Simulator output (``time_s, x_um, y_um, z_um, axis_x, axis_y, axis_z``, …) for one
        initial phase.
    fps : float
        Frame rate of the virtual recording.
    cell_id : int
        Cell identifier to write.
    mode : str
        Swim mode label (``push``, ``pull``, ``wrapped``); every frame is one run.
    lag_s : float
        Lag ΔT for θ (s).
    bundle_offset_um : float, optional
        Body-to-bundle distance; default from :data:`BUNDLE_OFFSET_UM`.
    run_id : int, optional
        Run identifier (default ``cell_id``).

    Returns
    -------
    frames, runs : DataFrame
        Tables in the frames.csv / runs.csv schema of the CONTRACT.
    """
    if fps <= 0:
        raise ValueError("fps must be positive")
    t = traj["time_s"].to_numpy(float)
    if t.size < 2:
        raise ValueError("trajectory needs at least two samples")
    n = int(np.floor((t[-1] - t[0]) * fps + 1e-9)) + 1
    tf = t[0] + np.arange(n) / fps
    x = np.interp(tf, t, traj["x_um"].to_numpy(float))
    y = np.interp(tf, t, traj["y_um"].to_numpy(float))
    axx = np.interp(tf, t, traj["axis_x"].to_numpy(float))
    axy = np.interp(tf, t, traj["axis_y"].to_numpy(float))
    off = BUNDLE_OFFSET_UM.get(mode, 2.0) if bundle_offset_um is None else bundle_offset_um
    fx, fy = x - off * axx, y - off * axy
    px, py = x - fx, y - fy
    p_len = np.hypot(px, py)
    vx = np.gradient(x, tf) if n > 1 else np.zeros(n)
    vy = np.gradient(y, tf) if n > 1 else np.zeros(n)
    lag = max(1, int(round(lag_s * fps)))
    theta = np.full(n, np.nan)
    if n > lag:
        dx, dy = x[lag:] - x[:-lag], y[lag:] - y[:-lag]
        theta[:-lag] = signed_angle_deg(dx, dy)
    psi = signed_angle_deg(px, py)
    if mode == "wrapped":
        psi = np.full(n, np.nan)
    rid = cell_id if run_id is None else run_id
    frames = pd.DataFrame(
        {
            "cell_id": cell_id,
            "frame": np.arange(n),
            "time_s": tf - t[0],
            "x_um": x,
            "y_um": y,
            "flag_x_um": fx,
            "flag_y_um": fy,
            "p_len_um": p_len,
            "vx_um_s": vx,
            "vy_um_s": vy,
            "speed_um_s": np.hypot(vx, vy),
            "mode": mode,
            "run_id": rid,
            "theta_deg": theta,
            "psi_deg": psi,
        }
    )
    runs = pd.DataFrame(
        [
            {
                "run_id": rid,
                "cell_id": cell_id,
                "mode": mode,
                "start_frame": 0,
                "end_frame": n - 1,
                "n_frames": n,
                "duration_s": (n - 1) / fps,
                "speed_um_s": float(np.mean(np.hypot(vx, vy))),
                "mode_agreement": 1.0,
            }
        ]
    )
    return frames, runs
