"""Run splitting: reversals, turns, persistent label changes, flickers and gaps."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bacttrack.drift import Drift
from bacttrack.modes import add_velocity, brief_reversals, label_frames
from bacttrack.params import ModeParams, RunParams
from bacttrack.runs import RUN_COLUMNS, smooth_blocks, split_runs

FPS = 100.0
PARAMS = RunParams()
TOL = 3  # frames


def path_frames(velocity, p_vec, *, cell=0, seed=0, frames=None, noise=(0.05, 0.1), drift=None):
    """Per-frame table from per-frame velocity (n, 2) and pointing vector P (n, 2).

    Positions integrate the velocity; the bundle sits at body - P. Runs through
    add_velocity and label_frames like the pipeline.
    """
    drift = drift or Drift.zero()
    rng = np.random.default_rng(seed)
    velocity = np.asarray(velocity, float)
    n = len(velocity)
    body = np.vstack([[0.0, 0.0], np.cumsum(velocity[:-1], axis=0) / FPS])
    bundle = body - np.asarray(p_vec, float) + rng.normal(0, noise[1], (n, 2))
    body = body + rng.normal(0, noise[0], (n, 2))
    t = pd.DataFrame(
        {
            "cell_id": cell,
            "frame": np.arange(n),
            "x_um": body[:, 0],
            "y_um": body[:, 1],
            "flag_x_um": bundle[:, 0],
            "flag_y_um": bundle[:, 1],
        }
    )
    if frames is not None:
        t = t[t.frame.isin(frames)]
    t = add_velocity(t, fps=FPS, drift=drift, params=ModeParams())
    return label_frames(t, drift=drift, params=ModeParams())


def const(vec, n):
    return np.tile(np.asarray(vec, float), (n, 1))


def starts(runs):
    return runs.start_frame.tolist()


@pytest.mark.parametrize("seed", range(4))
def test_reversal_push_to_pull(seed):
    v = np.vstack([const((25, 0), 100), const((-25, 0), 100)])
    frames = path_frames(v, const((2.2, 0), 200), seed=seed)
    out, runs = split_runs(frames, fps=FPS, params=PARAMS)
    assert runs["mode"].tolist() == ["push", "pull"]
    assert abs(runs.start_frame.iloc[1] - 100) <= TOL
    assert runs.mode_agreement.min() > 0.95


def test_reversal_without_label_change_splits_on_turn():
    v = np.vstack([const((0, 25), 80), const((0, -25), 120)])
    frames = path_frames(v, const((0, 0.4), 200))
    assert set(frames["mode"]) == {"wrapped"}
    _, runs = split_runs(frames, fps=FPS, params=PARAMS)
    assert len(runs) == 2 and abs(runs.start_frame.iloc[1] - 80) <= TOL
    assert runs["mode"].tolist() == ["wrapped", "wrapped"]


@pytest.mark.parametrize("turn_deg, n_runs", [(130.0, 2), (60.0, 1)])
def test_sharp_turn_splits_gentle_does_not(turn_deg, n_runs):
    a = np.radians(turn_deg)
    u2 = np.array([np.cos(a), np.sin(a)])
    v = np.vstack([const((25, 0), 100), const(25 * u2, 100)])
    p = np.vstack([const((2.2, 0), 100), const(2.2 * u2, 100)])  # pusher throughout
    _, runs = split_runs(path_frames(v, p), fps=FPS, params=PARAMS)
    assert len(runs) == n_runs
    if n_runs == 2:
        assert abs(runs.start_frame.iloc[1] - 100) <= TOL


@pytest.mark.parametrize("seed", range(3))
def test_pull_to_wrapped_transition(seed):
    v = const((20, 0), 240)
    p = np.vstack([const((-2.2, 0), 120), const((-0.4, 0), 120)])
    _, runs = split_runs(path_frames(v, p, seed=seed), fps=FPS, params=PARAMS)
    assert runs["mode"].tolist() == ["pull", "wrapped"]
    assert abs(runs.start_frame.iloc[1] - 120) <= TOL


def test_push_to_passive():
    drift = Drift(vx_um_s=0.0, vy_um_s=0.0, sx_um_s=3.0, sy_um_s=3.0, n_tracks=5, n_steps=50)
    v = np.vstack([const((25, 0), 100), const((0, 0), 100)])
    frames = path_frames(v, const((2.2, 0), 200), drift=drift)
    _, runs = split_runs(frames, fps=FPS, params=PARAMS)
    assert runs["mode"].tolist() == ["push", "passive"]
    assert abs(runs.start_frame.iloc[1] - 100) <= TOL


def labelled(modes, *, frames=None, cell=0, v=(20.0, 0.0)):
    modes = list(modes)
    n = len(modes)
    return pd.DataFrame(
        {
            "cell_id": cell,
            "frame": np.arange(n) if frames is None else frames,
            "vx_um_s": v[0],
            "vy_um_s": v[1],
            "speed_um_s": np.hypot(*v),
            "mode": modes,
        }
    )


def test_two_frame_flickers_do_not_split():
    modes = ["push"] * 150
    for s in (30, 80, 120):
        modes[s : s + 2] = ["pull", "pull"]
    modes[60:62] = ["wrapped", "unknown"]
    out, runs = split_runs(labelled(modes), fps=FPS, params=PARAMS)
    assert len(runs) == 1 and runs["mode"].iloc[0] == "push"
    assert runs.mode_agreement.iloc[0] == pytest.approx(142 / 150)
    assert out.run_id.eq(0).all()


def test_persistent_label_change_splits():
    modes = ["push"] * 50 + ["pull"] * 6 + ["push"] * 50
    _, runs = split_runs(labelled(modes), fps=FPS, params=PARAMS)
    assert starts(runs) == [0, 50, 56]
    assert runs["mode"].tolist() == ["push", "pull", "push"]


def test_unknown_stretch_does_not_split():
    modes = ["push"] * 40 + ["unknown"] * 30 + ["push"] * 40
    _, runs = split_runs(labelled(modes), fps=FPS, params=PARAMS)
    assert len(runs) == 1 and runs["mode"].iloc[0] == "push"
    assert runs.mode_agreement.iloc[0] == pytest.approx(80 / 110)


def test_gap_splitting():
    frames = np.r_[np.arange(0, 100), np.arange(130, 200)]  # 30 missing: longer than a bridge
    _, runs = split_runs(labelled(["push"] * len(frames), frames=frames), fps=FPS, params=PARAMS)
    assert starts(runs) == [0, 130]
    assert runs.end_frame.tolist() == [99, 199]
    no_bridge = RunParams(max_bridge_frames=0)
    frames = np.r_[np.arange(0, 100), np.arange(110, 200)]
    _, runs = split_runs(labelled(["push"] * len(frames), frames=frames), fps=FPS, params=no_bridge)
    assert starts(runs) == [0, 110]
    small = np.r_[np.arange(0, 100), np.arange(102, 200)]  # 2 missing frames: allowed
    _, runs = split_runs(labelled(["push"] * len(small), frames=small), fps=FPS, params=PARAMS)
    assert starts(runs) == [0]
    assert runs.n_frames.iloc[0] == 200 and runs.n_observed.iloc[0] == 198
    assert runs.duration_s.iloc[0] == pytest.approx(2.0)


def gap_pair(mode_a, mode_b, *, gap, v_b=(20.0, 0.0), n=40):
    """Two stretches of one cell with ``gap`` missing frames between them."""
    a = labelled([mode_a] * n)
    b = labelled([mode_b] * n, frames=np.arange(n + gap, 2 * n + gap), v=v_b)
    return pd.concat([a, b], ignore_index=True)


def test_bridge_joins_one_run_seen_twice():
    # a cell lost for 10 frames (out of focus, a crossing), same label and heading: one run
    out, runs = split_runs(gap_pair("push", "push", gap=10), fps=FPS, params=PARAMS)
    assert starts(runs) == [0] and runs.n_frames.iloc[0] == 90 and runs.n_observed.iloc[0] == 80
    assert out.run_id.nunique() == 1
    # the bridge's length limit
    limit = PARAMS.max_bridge_frames
    _, runs = split_runs(gap_pair("push", "push", gap=limit), fps=FPS, params=PARAMS)
    assert len(runs) == 1
    _, runs = split_runs(gap_pair("push", "push", gap=limit + 1), fps=FPS, params=PARAMS)
    assert starts(runs) == [0, 40 + limit + 1]


@pytest.mark.parametrize(
    ("mode_b", "v_b"),
    [("pull", (20.0, 0.0)), ("push", (-20.0, 0.0)), ("push", (-12.0, 16.0)), ("unknown", (20, 0))],
)
def test_bridge_keeps_cut_on_change(mode_b, v_b):
    # another label, a reversal or a turn beyond reversal_angle_deg across the gap: two runs
    # (unknown never bridges: nothing says the cell did not change)
    mode_a = "unknown" if mode_b == "unknown" else "push"
    _, runs = split_runs(gap_pair(mode_a, mode_b, gap=10, v_b=v_b), fps=FPS, params=PARAMS)
    assert starts(runs) == [0, 50]


def test_interpolated_body_rows_are_not_observed_frames():
    """Rows whose body was interpolated over a gap of its track (``body_interpolated``)
    belong to the run but are not counted in ``n_observed`` nor in ``mode_agreement``."""
    modes = ["push"] * 8 + ["unknown"] * 6 + ["push"] * 6
    interp = [False] * 8 + [True] * 6 + [False] * 6
    _, runs = split_runs(labelled(modes).assign(body_interpolated=interp), fps=FPS, params=PARAMS)
    assert len(runs) == 1 and runs["mode"].iloc[0] == "push"
    assert runs.n_frames.iloc[0] == 20 and runs.n_observed.iloc[0] == 14
    assert runs.mode_agreement.iloc[0] == pytest.approx(1.0)
    # the same rows as detections: observed, and not in agreement
    _, runs = split_runs(labelled(modes), fps=FPS, params=PARAMS)
    assert runs.n_observed.iloc[0] == 20
    assert runs.mode_agreement.iloc[0] == pytest.approx(14 / 20)


def test_run_label_needs_labelled_frames():
    k = PARAMS.min_labelled_frames
    modes = ["unknown"] * 20
    modes[5 : 5 + k - 1] = ["pull"] * (k - 1)
    _, runs = split_runs(labelled(modes), fps=FPS, params=PARAMS)
    assert runs["mode"].tolist() == ["unknown"]
    modes[5 : 5 + k] = ["pull"] * k
    _, runs = split_runs(labelled(modes), fps=FPS, params=PARAMS)
    assert runs["mode"].tolist() == ["pull"]


def test_short_runs_dropped_and_table_contract():
    a = labelled(["pull"] * 30, cell=5)
    b = labelled(["push"] * 2, cell=3)  # too short: no run
    c = labelled(["unknown"] * 10, cell=1)
    d = labelled(["push"] * 20 + ["wrapped"] * 20, cell=3, frames=np.arange(10, 50))
    frames = pd.concat([a, b, d, c], ignore_index=True)
    frames.loc[len(a) : len(a) + 1, "frame"] = [100, 101]  # cell 3: 2 frames then a gap
    out, runs = split_runs(frames, fps=FPS, params=PARAMS)
    assert list(runs.columns) == RUN_COLUMNS
    assert runs.run_id.tolist() == list(range(len(runs)))
    assert runs.cell_id.tolist() == [1, 3, 3, 5]  # ordered by cell_id, start_frame
    assert runs["mode"].tolist() == ["unknown", "push", "wrapped", "pull"]
    assert np.allclose(runs.duration_s, runs.n_frames / FPS)
    assert out.loc[len(a) : len(a) + 1, "run_id"].isna().all()
    assert str(out.run_id.dtype) == "Int64"
    assert list(out.index) == list(frames.index)
    assert runs.mode_agreement.tolist() == [1.0, 1.0, 1.0, 1.0]


def test_run_speed_is_mean_speed():
    f = labelled(["push"] * 20)
    f["speed_um_s"] = np.linspace(10, 30, 20)
    _, runs = split_runs(f, fps=FPS, params=PARAMS)
    assert runs.speed_um_s.iloc[0] == pytest.approx(20.0)


def test_smooth_blocks():
    lab = np.array([0] * 10 + [1] * 2 + [0] * 10 + [1] * 8)
    assert smooth_blocks(lab, 5).tolist() == [22]
    assert smooth_blocks(np.array([0, 1, 0, 1, 1, 1, 1, 1, 1]), 5).tolist() == []
    assert smooth_blocks(np.array([], dtype=int), 5).tolist() == []


def test_reversal_cut_lands_on_the_kink():
    # The body path's kink is at frame 100; its velocity is ambiguous there (the vertex),
    # so the cut may land on 100 or 101, never further off. (Taking the first row of the
    # change plateau instead put it anywhere in 98..103.)
    errors = []
    for seed in range(20):
        v = np.vstack([const((25, 0), 100), const((-25, 0), 100)])
        _, runs = split_runs(
            path_frames(v, const((2.2, 0), 200), seed=seed), fps=FPS, params=PARAMS
        )
        assert len(runs) == 2
        errors.append(int(runs.start_frame.iloc[1]) - 100)
    assert set(errors) <= {0, 1}


# --------------------------------------------------------------------------- brief reversals


def brief(m, *, back=-16.6, noise=0.02, seed=0, n=60):
    """A pusher at 25 µm/s that backs up at ``back`` µm/s for ``m`` frames from frame n."""
    v = np.vstack([const((25, 0), n), const((back, 0), m), const((25, 0), n)])
    return v, const((2.2, 0), len(v))


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("seed", range(3))
def test_brief_reversal_ends_the_run(m, seed):
    # a motor reversal shorter than the velocity window: the window averages it away
    # and the run smoothing absorbs the flicker, so the two push runs become one
    v, p = brief(m, seed=seed)
    frames = path_frames(v, p, seed=seed, noise=(0.02, 0.1))
    out, runs = split_runs(frames, fps=FPS, params=PARAMS)
    assert runs["mode"].tolist() == ["push", "push"]
    assert runs.start_frame.iloc[1] == 60 + m  # the second turning frame starts the run
    assert runs.end_frame.iloc[0] == 60
    # frames strictly inside the reversal move backwards on both sides: pull
    assert frames.set_index("frame").loc[61 : 59 + m, "mode"].eq("pull").all()
    assert "_run_cut" not in out.columns


def test_brief_reversal_can_be_turned_off():
    v, p = brief(2)
    frames = path_frames(v, p, noise=(0.02, 0.1))
    off = ModeParams(brief_reversal_frames=0)
    frames = label_frames(
        add_velocity(
            frames[["cell_id", "frame", "x_um", "y_um", "flag_x_um", "flag_y_um"]],
            fps=FPS,
            drift=Drift.zero(),
            params=off,
        ),
        drift=Drift.zero(),
        params=off,
    )
    _, runs = split_runs(frames, fps=FPS, params=PARAMS)
    assert runs["mode"].tolist() == ["push"]


def _reversals(table):
    group = pd.factorize(table["cell_id"])[0]
    rows, lengths = brief_reversals(
        group,
        table["frame"].to_numpy(),
        table["x_um"].to_numpy(float),
        table["y_um"].to_numpy(float),
        fps=FPS,
        max_frames=3,
        sigmas=ModeParams().brief_reversal_sigmas,
    )
    return table["frame"].to_numpy()[rows].tolist(), lengths.tolist()


@pytest.mark.parametrize("jump_um", [-0.4, 0.4])
def test_a_glitch_of_one_position_is_no_reversal(jump_um):
    rng = np.random.default_rng(1)
    f = np.arange(120)
    t = pd.DataFrame({"cell_id": 0, "frame": f, "x_um": 0.25 * f + rng.normal(0, 0.02, 120)})
    t["y_um"] = rng.normal(0, 0.02, 120)
    t.loc[60, "x_um"] += jump_um  # a merge or a hot pixel moves one centre
    assert _reversals(t) == ([], [])
    # the same cell that does back up for one frame is found
    x = np.concatenate([0.25 * f[:61], 0.25 * 60 - 0.166 + 0.25 * (f[61:] - 61)])
    t["x_um"] = x + rng.normal(0, 0.02, 120)
    assert _reversals(t) == ([60], [1])


@pytest.mark.parametrize("gap_um, found", [(2.0, False), (10.0, True)])
def test_brief_reversal_beside_another_cell_is_left(gap_um, found):
    v, p = brief(2)
    one = path_frames(v, p, noise=(0.02, 0.1))[["cell_id", "frame", "x_um", "y_um"]]
    other = one.assign(cell_id=1, y_um=one["y_um"] + gap_um, x_um=0.25 * one["frame"])
    got = _reversals(pd.concat([one, other], ignore_index=True))
    assert got == (([60], [2]) if found else ([], []))


def test_no_brief_reversals_in_straight_noisy_swimmers():
    # 40 swimmers x 300 frames at 5-30 µm/s with 0.05 µm localisation noise: a backward
    # step 5 sigmas from the forward one is a 3e-7 event, so none is expected
    rng = np.random.default_rng(3)
    parts = []
    for c in range(40):
        a, speed = rng.uniform(0, 2 * np.pi), rng.uniform(5, 30)
        f = np.arange(300)
        parts.append(
            pd.DataFrame(
                {
                    "cell_id": c,
                    "frame": f,
                    "x_um": 20 * c + speed * np.cos(a) * f / FPS + rng.normal(0, 0.05, 300),
                    "y_um": speed * np.sin(a) * f / FPS + rng.normal(0, 0.05, 300),
                }
            )
        )
    assert _reversals(pd.concat(parts, ignore_index=True)) == ([], [])


def test_run_records_the_share_of_its_frames_beside_another_cell():
    """Cell 0 swims 40 frames along y = 0; cell 1 sits 2 µm from its path's frames 10-19
    (within the 2.5 µm of an encounter) and 10 µm away otherwise, and its body is
    interpolated in frames 15-19, where it neither counts nor is counted. Cell 0's run:
    5 of its 40 observed frames are in an encounter; cell 1's run: 5 of its 35."""
    n = 40
    a = labelled(["push"] * n).assign(x_um=0.5 * np.arange(n), y_um=0.0)
    near = (np.arange(n) >= 10) & (np.arange(n) < 20)
    b = labelled(["push"] * n, cell=1).assign(
        x_um=0.5 * np.arange(n), y_um=np.where(near, 2.0, 10.0)
    )
    b["body_interpolated"] = (np.arange(n) >= 15) & (np.arange(n) < 20)
    a["body_interpolated"] = False
    _, runs = split_runs(pd.concat([a, b], ignore_index=True), fps=FPS, params=PARAMS)
    frac = runs.set_index("cell_id")["encounter_fraction"]
    assert frac[0] == pytest.approx(5 / 40) and frac[1] == pytest.approx(5 / 35)
    # without positions there is nothing to say
    _, runs = split_runs(labelled(["push"] * n), fps=FPS, params=PARAMS)
    assert runs["encounter_fraction"].isna().all()
