"""Figures build from a synthetic result with known values and save non-empty
PNGs; the ellipse and weighted-moment helpers match hand-computed values;
metric_bars refuses malformed rows naming the key."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from torchprobe.report import figures  # noqa: E402

S, N, K, T, M = 6, 2, 2, 5, 4


def synthetic_result():
    """An EpisodeResult look-alike: ego and agents driving along x at 20 m/s, two
    modes (keep lane p = 0.8, change lane p = 0.2), particles with known weights."""
    t = np.arange(S + 1) * 0.1
    ego = np.stack([20 * t, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 20.0)], -1)
    agents = np.stack([np.stack([20 * t - 10 + 15 * i, np.full_like(t, 4.0), 0 * t, 20 + 0 * t], -1)
                       for i in range(N)], 1)
    h = np.arange(1, T + 1) * 0.1
    means = np.zeros((S, N, K, T, 2))
    means[..., 0] = agents[:S, :, None, None, 0] + 20 * h
    means[:, :, 0, :, 1] = 4.0
    means[:, :, 1, :, 1] = 4.0 + 4.0 * h / h[-1]
    covs = np.broadcast_to(np.diag([4.0, 1.0]), (S, N, K, T, 2, 2)).copy()
    probs = np.broadcast_to([0.8, 0.2], (S, N, K)).copy()
    plan = np.zeros((S, T + 1, 4))
    plan[..., 0] = ego[:S, None, 0] + 20 * np.arange(T + 1) * 0.1
    risk = np.stack([np.linspace(0.1, 1.0, S)] * N * K, -1).reshape(S, N, K)
    particles = np.zeros((S + 1, N, M, 3))
    particles[..., 1] = [0.2, 0.4, 0.6, 0.8]
    log_weights = np.log(np.broadcast_to([0.1, 0.2, 0.3, 0.4], (S + 1, N, M)))
    traj = dict(ego=ego, agents=agents, pred_means=means, pred_covs=covs, probs=probs, plan=plan, risk=risk,
                particles=particles, log_weights=log_weights)
    return SimpleNamespace(scene="A.2", seed=0, planner="probing", trajectory=traj,
                           agent_phi=np.array([[0.5, 0.25, 0.25], [0.2, 0.6, 0.2]]),
                           phi_mean=np.full((S + 1, N, 3), 0.5))


def _png(fig, path):
    out = figures.save(fig, path)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    return out


def test_covariance_ellipse_axis_aligned():
    a, b, ang = figures.covariance_ellipse(np.diag([4.0, 1.0]))
    assert (a, b) == pytest.approx((2.0, 1.0)) and ang == pytest.approx(0.0, abs=1e-9)
    a, b, ang = figures.covariance_ellipse(np.diag([1.0, 9.0]), n_std=2.0)
    assert (a, b) == pytest.approx((6.0, 2.0)) and abs(ang) == pytest.approx(90.0)


def test_covariance_ellipse_rotated():
    th = math.radians(30.0)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    a, b, ang = figures.covariance_ellipse(R @ np.diag([4.0, 1.0]) @ R.T)
    assert (a, b) == pytest.approx((2.0, 1.0)) and ang == pytest.approx(30.0)
    with pytest.raises(ValueError, match="cov"):
        figures.covariance_ellipse(np.eye(3))


def test_weighted_moments_known():
    mean, std = figures.weighted_moments([[0.0], [1.0]], np.log([0.25, 0.75]) + 7.0)  # unnormalised
    assert mean[0] == pytest.approx(0.75) and std[0] == pytest.approx(math.sqrt(0.1875))


def test_trajectory_plot(tmp_path):
    r = synthetic_result()
    fig = figures.trajectory_plot(r, steps=[0, 3], horizon_steps=[1, 4])
    assert len(fig.axes) == 2  # one snapshot per step
    for ax, s in zip(fig.axes, [0, 3]):
        assert ax.yaxis_inverted()  # highway-env: y points down on screen
        # an outline and a fill per (agent, mode, horizon step)
        assert len(ax.patches) == 2 * N * K * 2
        lo, hi = ax.get_xlim()  # a window around the ego at that step
        assert lo == pytest.approx(r.trajectory["ego"][s, 0] + figures.WINDOW[0])
        assert hi == pytest.approx(r.trajectory["ego"][s, 0] + figures.WINDOW[1])
    ax = fig.axes[0]
    w, h = ax.patches[0].width, ax.patches[0].height
    assert (w, h) == pytest.approx((4.0, 2.0))  # full axes of the 1-σ ellipse of diag(4, 1)
    alphas = sorted({round(p.get_alpha(), 3) for p in ax.patches if p.get_fill() is False})
    assert alphas == pytest.approx([0.05 + 0.9 * 0.2, 0.05 + 0.9 * 0.8])  # opacity follows the mode probability
    _png(fig, tmp_path / "traj.png")
    with pytest.raises(ValueError, match="steps"):
        figures.trajectory_plot(r, steps=[S])
    with pytest.raises(ValueError, match="record=True"):
        figures.trajectory_plot(SimpleNamespace(trajectory=None))


def test_risk_figure(tmp_path):
    r = synthetic_result()
    fig = figures.risk_figure(r, threshold=0.5)
    lines = [ln for ln in fig.axes[0].lines if ln.get_label().startswith("vehicle")]
    assert len(lines) == N * K
    np.testing.assert_allclose(lines[0].get_xdata(), np.arange(S) * 0.1)
    np.testing.assert_allclose(lines[0].get_ydata(), r.trajectory["risk"][:, 0, 0])
    _png(fig, tmp_path / "risk.png")


def test_phi2_figure(tmp_path):
    r = synthetic_result()
    fig = figures.phi2_figure([r, r])
    assert len(fig.axes) == 2
    line = fig.axes[0].lines[0]
    np.testing.assert_allclose(line.get_ydata(), 0.6)  # 0.1·0.2 + 0.2·0.4 + 0.3·0.6 + 0.4·0.8
    true = [ln.get_ydata()[0] for ln in fig.axes[0].lines if ln.get_linestyle() == "--" and len(ln.get_ydata())]
    assert true[:2] == pytest.approx([0.25, 0.6])
    _png(fig, tmp_path / "phi2.png")
    # without particles it falls back to phi_mean (no band)
    r.trajectory = None
    mean, std = figures.phi2_series(r)
    assert std is None and mean.shape == (S + 1, N) and np.allclose(mean, 0.5)
    _png(figures.phi2_figure(r), tmp_path / "phi2_mean.png")


ROWS = [dict(planner=p, metric=m, label=m, value=v, lo=v - 0.1 if v is not None else None,
             hi=v + 0.1 if v is not None else None, n=20)
        for p in ("no_probing", "probing") for m, v in (("success", 0.7), ("mean_speed", 21.0), ("gap_ahead", None))]


def test_metric_bars(tmp_path):
    fig = figures.metric_bars(ROWS + [dict(ROWS[0], row="paired", planner="x")])  # paired rows are skipped
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert len(visible) == 3
    bars = visible[0].patches
    assert [b.get_height() for b in bars] == pytest.approx([0.7, 0.7])
    assert len(visible[2].patches) == 0  # undefined cells draw no bar
    _png(fig, tmp_path / "bars.png")
    fig = figures.metric_bars(ROWS, metrics=["mean_speed"])
    assert len([ax for ax in fig.axes if ax.get_visible()]) == 1


def test_metric_bars_malformed():
    bad = [dict(ROWS[0])]
    del bad[0]["hi"]
    with pytest.raises(KeyError, match="'hi'"):
        figures.metric_bars(bad)
    with pytest.raises(ValueError, match="'value'"):
        figures.metric_bars([dict(ROWS[0], value="high")])
    with pytest.raises(KeyError, match="nope"):
        figures.metric_bars(ROWS, metrics=["nope"])
    with pytest.raises(ValueError, match="no summary rows"):
        figures.metric_bars([])


def test_legends_name_the_modes():
    r = synthetic_result()
    r.trajectory["mode_names"] = ("keep lane", "left lane")
    labels = {ln.get_label() for ln in figures.risk_figure(r).axes[0].lines}
    assert {"vehicle 1, keep lane", "vehicle 2, left lane"} <= labels
    fig = figures.trajectory_plot(r, steps=[1])
    assert {"keep lane", "left lane"} <= {t.get_text() for t in fig.legends[0].get_texts()}


def test_annotated_frames_put_a_panel_under_each_frame():
    from torchprobe.report.annotate import annotated_frames

    r = synthetic_result()
    frames = np.full((S + 1, 40, 320, 3), 7, dtype=np.uint8)
    r.trajectory["frames"] = frames
    r.target_lane_y = 4.0
    out = annotated_frames(r, panel_height=120, dpi=50)
    assert out.shape == (S + 1, 40 + 120, 320, 3) and out.dtype == np.uint8
    assert (out[:, :40] == 7).all()  # the frames themselves untouched
    panel = out[:, 40:].astype(int)
    assert (panel.std(axis=(1, 2, 3)) > 10).all()  # something drawn on every panel
    assert not np.array_equal(panel[0], panel[-1])  # the view follows the episode
    with pytest.raises(ValueError, match="frames"):
        annotated_frames(SimpleNamespace(trajectory={k: v for k, v in r.trajectory.items() if k != "frames"}))


def test_estimator_figure(tmp_path):
    """The reliability diagram's points are the bins' mean P and share defensive."""
    p = np.array([0.05, 0.15, 0.15, 0.85, 0.95, 0.95])
    y = np.array([False, False, True, True, True, False])
    arms = {"probing": dict(p=p, y=y, t=np.arange(5) * 0.1, share=np.linspace(0.5, 0.9, 5)),
            "no_probing": dict(p=np.zeros(0), y=np.zeros(0, bool), t=np.zeros(0), share=np.zeros(0))}
    fig = figures.estimator_figure(arms)
    cal, over = fig.axes
    x, freq = cal.lines[1].get_data()  # lines[0]: the diagonal
    np.testing.assert_allclose(x, [0.05, 0.15, 0.85, 0.95])
    np.testing.assert_allclose(freq, [0.0, 0.5, 1.0, 0.5])
    assert "Brier" in cal.get_legend().get_texts()[0].get_text()
    np.testing.assert_allclose(over.lines[0].get_data()[1], 100 * np.linspace(0.5, 0.9, 5))
    assert figures.save(fig, tmp_path / "estimator.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="at least one"):
        figures.estimator_figure({})
