"""Windowed relative velocity and per-frame swim-mode labels."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.baseline import frame_to_frame_modes
from bacttrack.drift import Drift
from bacttrack.modes import add_velocity, label_frames, shifted_rows
from bacttrack.params import ModeParams

FPS = 100.0
PARAMS = ModeParams()


def swimmers(
    n_cells=40, n_frames=200, *, speed=10.0, drift=(0.0, 0.0), seed=0, noise=(0.05, 0.1), p_len=2.0
):
    """Straight swimmers; even cells push, odd cells pull. Returns the paired table."""
    rng = np.random.default_rng(seed)
    rows = []
    t = np.arange(n_frames) / FPS
    for c in range(n_cells):
        a = rng.uniform(0, 2 * np.pi)
        u = np.array([np.cos(a), np.sin(a)])
        p = (1.0 if c % 2 == 0 else -1.0) * p_len * u
        body = rng.uniform(0, 100, 2) + np.outer(t, speed * u + np.asarray(drift))
        bundle = body - p + rng.normal(0, noise[1], body.shape)
        body = body + rng.normal(0, noise[0], body.shape)
        rows.append(
            pd.DataFrame(
                {
                    "cell_id": c,
                    "frame": np.arange(n_frames),
                    "x_um": body[:, 0],
                    "y_um": body[:, 1],
                    "green_track_id": pd.array([c] * n_frames, dtype="Int64"),
                    "flag_x_um": bundle[:, 0],
                    "flag_y_um": bundle[:, 1],
                    "true_mode": "push" if c % 2 == 0 else "pull",
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def line(v, frames, *, cell=0, start=(0.0, 0.0)):
    frames = np.asarray(frames)
    return pd.DataFrame(
        {
            "cell_id": cell,
            "frame": frames,
            "x_um": start[0] + v[0] * frames / FPS,
            "y_um": start[1] + v[1] * frames / FPS,
        }
    )


def test_shifted_rows():
    group = np.array([0, 0, 0, 1, 1])
    frame = np.array([3, 4, 6, 4, 5])
    assert shifted_rows(group, frame, 1).tolist() == [1, -1, -1, 4, -1]
    assert shifted_rows(group, frame, -1).tolist() == [-1, 0, -1, -1, 3]
    assert shifted_rows(group, frame, 2).tolist() == [-1, 2, -1, -1, -1]


def test_exact_velocity_with_gaps_ends_and_drift():
    frames = [0, 1, 2, 4, 5, 8, 9, 10, 11]
    t = pd.concat([line((30.0, -12.0), frames), line((1.0, 2.0), [0], cell=1)])
    drift = Drift(vx_um_s=10.0, vy_um_s=3.0)
    out = add_velocity(t, fps=FPS, drift=drift, params=PARAMS)
    c0 = out[out.cell_id == 0]
    assert np.allclose(c0.vx_um_s, 20.0) and np.allclose(c0.vy_um_s, -15.0)
    assert np.allclose(c0.speed_um_s, 25.0)
    assert out[out.cell_id == 1].vx_um_s.isna().all()  # one point: undefined
    assert np.allclose(out.time_s, out.frame / FPS)
    assert list(out.index) == list(t.index)  # row order kept


def test_isolated_frame_in_window_is_nan():
    t = line((30.0, 0.0), [0, 10, 11])
    out = add_velocity(t, fps=FPS, drift=Drift.zero(), params=PARAMS)
    assert np.isnan(out.vx_um_s.iloc[0])
    assert np.allclose(out.vx_um_s.iloc[1:], 30.0)


def test_window_reduces_noise():
    t = swimmers(n_cells=10, speed=20.0)
    narrow = add_velocity(
        t, fps=FPS, drift=Drift.zero(), params=PARAMS.replace(velocity_window_frames=3)
    )
    wide = add_velocity(
        t, fps=FPS, drift=Drift.zero(), params=PARAMS.replace(velocity_window_frames=9)
    )
    assert wide.speed_um_s.std() < 0.5 * narrow.speed_um_s.std()


def test_windowed_velocity_beats_frame_to_frame_with_drift():
    drift = Drift(vx_um_s=25.0, vy_um_s=-15.0)
    t = swimmers(speed=10.0, drift=(25.0, -15.0))
    ours = label_frames(
        add_velocity(t, fps=FPS, drift=drift, params=PARAMS), drift=drift, params=PARAMS
    )
    old = frame_to_frame_modes(t, fps=FPS, drift=drift, wrap_threshold_um=PARAMS.wrap_threshold_um)
    acc_ours = (ours["mode"] == ours["true_mode"]).mean()
    acc_old = (old["mode"] == old["true_mode"]).mean()
    assert acc_ours > 0.99
    assert acc_ours > acc_old + 0.04


def test_drift_must_be_subtracted():
    t = swimmers(n_cells=10, speed=10.0, drift=(40.0, 0.0))
    wrong = label_frames(
        add_velocity(t, fps=FPS, drift=Drift.zero(), params=PARAMS),
        drift=Drift.zero(),
        params=PARAMS,
    )
    assert (wrong["mode"] == wrong["true_mode"]).mean() < 0.9


def table(**cols):
    base = {"x_um": 0.0, "y_um": 0.0}
    base.update(cols)
    return pd.DataFrame(base)


def test_label_rules_and_precedence():
    t = table(
        flag_x_um=[-2.0, 2.0, -0.5, -2.0, -0.5, np.nan, -2.0, -2.0],
        flag_y_um=[0.0, 0.0, 0.0, 0.0, 0.0, np.nan, 0.0, 0.0],
        vx_um_s=[20.0, 20.0, 20.0, 0.5, 0.5, 0.5, np.nan, -20.0],
        vy_um_s=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.nan, 0.0],
    )
    drift = Drift(vx_um_s=5.0, sx_um_s=1.0, sy_um_s=1.0, n_tracks=3, n_steps=30)
    out = label_frames(t, drift=drift, params=PARAMS)
    assert out["mode"].tolist() == [
        "push",
        "pull",
        "wrapped",
        "passive",
        "passive",
        "unknown",
        "unknown",
        "pull",
    ]
    assert out.px_um.iloc[0] == 2.0 and out.py_um.iloc[0] == 0.0  # P = body - bundle
    assert out.p_len_um.iloc[2] == pytest.approx(0.5)
    # without a calibration spread nothing is passive
    plain = label_frames(t, drift=Drift(vx_um_s=5.0), params=PARAMS)
    assert plain["mode"].tolist()[3:5] == ["push", "wrapped"]
    # passive threshold scales with the factor
    loose = label_frames(t, drift=drift, params=PARAMS.replace(passive_spread_factor=20.0))
    assert loose["mode"].iloc[0] == "passive"


def test_wrap_threshold_parameter():
    t = table(flag_x_um=[-1.0, -1.2], flag_y_um=0.0, vx_um_s=10.0, vy_um_s=0.0)
    out = label_frames(t, drift=Drift.zero(), params=PARAMS)
    assert out["mode"].tolist() == ["wrapped", "push"]
    out = label_frames(t, drift=Drift.zero(), params=PARAMS.replace(wrap_threshold_um=0.5))
    assert out["mode"].tolist() == ["push", "push"]


def reversal(kink, *, p_change, noise_after=0.0, n_frames=21):
    """One cell that swims -x until frame ``kink`` and +x after it (the extreme position is
    at ``kink``), its bundle wrapped (|P| 0.4 µm) before frame ``p_change`` and pushing
    (bundle 2.8 µm behind, along -x) from it. ``noise_after`` (µm) jitters the positions
    after the kink so that the forward window fits worse than the backward one."""
    f = np.arange(n_frames)
    x = -20.0 * np.minimum(f, kink) / FPS + 20.0 * np.maximum(f - kink, 0) / FPS
    jitter = noise_after * np.where(f > kink, (-1.0) ** f, 0.0)
    p = np.where(f < p_change, 0.4, 2.8)
    return pd.DataFrame(
        {
            "cell_id": 0,
            "frame": f,
            "x_um": x + jitter,
            "y_um": 0.0,
            "flag_x_um": x + jitter - p,
            "flag_y_um": 0.0,
        }
    )


def test_edge_preserving_velocity_keeps_a_reversal_sharp():
    t = reversal(10, p_change=10)
    v = add_velocity(t, fps=FPS, drift=Drift.zero(), params=PARAMS)["vx_um_s"].to_numpy()
    c = add_velocity(
        t, fps=FPS, drift=Drift.zero(), params=PARAMS.replace(velocity_method="centred")
    )
    # one frame from the turn the one-sided window lies wholly on one side: full speed
    assert v[9] == pytest.approx(-20.0) and v[11] == pytest.approx(20.0)
    assert abs(c["vx_um_s"].to_numpy()[10]) < 5.0  # the centred window straddles it


@pytest.mark.parametrize("noise_after", [0.0, 0.002])
def test_turn_frame_takes_the_velocity_of_its_own_bundle_state(noise_after):
    # the image of frame 10 already shows the pushing bundle: its velocity is the new one,
    # even where the window on the other side of the turn fits better
    t = reversal(10, p_change=10, noise_after=noise_after)
    out = label_frames(
        add_velocity(t, fps=FPS, drift=Drift.zero(), params=PARAMS),
        drift=Drift.zero(),
        params=PARAMS,
    )
    assert out["vx_um_s"].iloc[10] > 15.0
    assert out["mode"].tolist() == ["wrapped"] * 10 + ["push"] * 11


@pytest.mark.parametrize("noise_before", [0.0, 0.002])
def test_turn_frame_keeps_the_old_velocity_while_its_bundle_is_old(noise_before):
    # the other convention: frame 10 still shows the old (pulling) bundle, so it keeps the
    # velocity it arrived with, even where the window after the turn fits better
    f = np.arange(21)
    x = 20.0 * np.minimum(f, 10) / FPS - 20.0 * np.maximum(f - 10, 0) / FPS
    x = x + noise_before * np.where(f < 10, (-1.0) ** f, 0.0)
    p = np.where(f <= 10, -2.8, 0.4)  # pull (bundle ahead, +x) up to frame 10, then wrapped
    t = pd.DataFrame(
        {"cell_id": 0, "frame": f, "x_um": x, "y_um": 0.0, "flag_x_um": x - p, "flag_y_um": 0.0}
    )
    out = label_frames(
        add_velocity(t, fps=FPS, drift=Drift.zero(), params=PARAMS),
        drift=Drift.zero(),
        params=PARAMS,
    )
    assert out["vx_um_s"].iloc[10] > 15.0
    assert out["mode"].tolist() == ["pull"] * 11 + ["wrapped"] * 10


def _reversals_between_frames(n_cells, *, sigma_um, drift, seed=1):
    """Cells pushing +x at 25.8 µm/s that reverse to pull (16.6 µm/s) at a uniformly
    random time between frames 10 and 11 (the bundle stays behind); positions with
    Gaussian noise ``sigma_um``. Returns the table and the true mode of each row."""
    rng = np.random.default_rng(seed)
    f = np.arange(21)
    rows = []
    for c in range(n_cells):
        tau = 10.0 + rng.uniform(0.0, 1.0)
        x = np.where(f <= tau, 25.8 * f, 25.8 * tau - 16.6 * (f - tau)) / FPS
        x = x + drift[0] * f / FPS + rng.normal(0.0, sigma_um, f.size)
        y = drift[1] * f / FPS + rng.normal(0.0, sigma_um, f.size)
        rows.append(
            pd.DataFrame(
                {"cell_id": c, "frame": f, "x_um": x, "y_um": y, "flag_x_um": x - 2.8}
            ).assign(flag_y_um=y)
        )
    truth = np.tile(np.where(f <= 10, "push", "pull"), n_cells)
    return pd.concat(rows, ignore_index=True), truth


@pytest.mark.parametrize("drift", [(0.0, 0.0), (60.0, -30.0)])
def test_a_reversal_between_frames_puts_each_frame_on_its_own_side(drift):
    # localisation noise of 0.05 µm is the real recording's; the kink is placed by one
    # continuous two-line fit (modes.reversal_sides) rather than by comparing the
    # residuals of the two one-sided windows, which often differ by noise alone
    table, truth = _reversals_between_frames(400, sigma_um=0.05, drift=drift)
    d = Drift(vx_um_s=drift[0], vy_um_s=drift[1]) if any(drift) else Drift.zero()
    edge = table["frame"].isin([10, 11]).to_numpy()
    acc = {}
    for locate in (False, True):
        p = PARAMS.replace(locate_reversals=locate)
        out = label_frames(add_velocity(table, fps=FPS, drift=d, params=p), drift=d, params=p)
        acc[locate] = float((out["mode"].to_numpy()[edge] == truth[edge]).mean())
        # away from the turn every frame is right either way
        assert (out["mode"].to_numpy()[~edge] == truth[~edge]).mean() > 0.995
    # at sigma / step = 0.05 / 0.42 the turn is placed to ~0.15 frame: >= 90 % of the two
    # frames next to it are right (residuals alone: ~80 %)
    assert acc[True] >= 0.90
    assert acc[True] - acc[False] >= 0.08
