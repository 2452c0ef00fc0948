"""Annotated episode videos: each rendered frame with a panel below it showing
what the planner saw and decided at that step.

The panel has a top view around the ego (the agents' predicted modes with 1-σ
ellipses, opacity by probability, the ego's chosen plan; see
:func:`torchprobe.report.figures.draw_step`) and, beside it, the belief: φ̂₂
(the safety weight) per vehicle with ±1 std, the drawn true φ₂ as a black tick.
Drawn beside the frame rather than on it: the env's camera transform is the
env's business, and the panel stays readable at any render scale.

Needs the ``plots`` extra (matplotlib). Shapes as in
:class:`~torchprobe.runner.metrics.EpisodeResult`: frames (S+1, H, W, 3), S steps.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from . import figures


def _belief_std(traj, s: int) -> Optional[np.ndarray]:
    """(N,) posterior std of φ₂ at belief step ``s`` from the particles, or None."""
    parts, logw = traj.get("particles"), traj.get("log_weights")
    if parts is None or logw is None:
        return None
    x, lw = np.asarray(parts[s], dtype=float)[..., 1], np.asarray(logw[s], dtype=float)
    w = np.exp(lw - lw.max(-1, keepdims=True))
    w = w / w.sum(-1, keepdims=True)
    m = (w * x).sum(-1)
    return np.sqrt(np.clip((w * (x - m[:, None]) ** 2).sum(-1), 0.0, None))


def annotated_frames(result, panel_height: int = 260, horizon_steps: Optional[Sequence[int]] = None,
                     dpi: int = 100) -> np.ndarray:
    """Frames (S+1, H + panel_height, W, 3) uint8: each recorded frame above its panel.

    Args:
        result: a recorded EpisodeResult with frames and predictions
            (``record=True, render=True``).
        panel_height: [px] height of the panel (its width is the frame's).
        horizon_steps: prediction steps (indices into T) that get an ellipse
            (default T/2 and T-1).
    """
    Figure, _ = figures._plt()
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    traj = figures._trajectory(result)
    figures._need(traj, "frames", "ego", "agents", "pred_means", "pred_covs", "probs", "plan")
    frames = np.asarray(traj["frames"])
    F, H, W, _ = frames.shape
    means = np.asarray(traj["pred_means"])
    S, N, K, T = means.shape[:4]
    if S == 0:
        return frames
    if horizon_steps is None:
        horizon_steps = sorted({T // 2 - 1, T - 1})
    names = figures.mode_names(traj, K)
    phi = np.asarray(getattr(result, "phi_mean", np.zeros((0, N, 3))), dtype=float)
    true = np.asarray(getattr(result, "agent_phi", np.zeros((0, 3))), dtype=float)
    straight = np.isfinite(float(getattr(result, "target_lane_y", 0.0) or 0.0))
    dt = float(getattr(result, "dt", 0.1) or 0.1)
    colors = figures._colors(N)

    fig = Figure(figsize=(W / dpi, panel_height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    # drawn once: the axes, the road, the legend; per frame only the step's artists change
    ax = fig.add_axes((0.07, 0.3, 0.63, 0.6))
    if straight:
        figures.draw_road(ax)
    ax.tick_params(labelsize=6)
    figures._legend_handles(ax, N, names)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), fontsize=6, ncol=-(-(N + 2 + K) // 2),
              frameon=False)
    bx = fig.add_axes((0.8, 0.3, 0.17, 0.6))
    y = np.arange(N)
    has_phi = phi.ndim == 3 and len(phi) > 0
    if has_phi:
        bars = bx.barh(y, np.zeros(N), color=colors, alpha=0.8)
        err = bx.errorbar(np.zeros(N), y, xerr=np.zeros(N), fmt="none", ecolor="black", capsize=2, lw=1)
        if true.ndim == 2 and len(true) >= N:
            bx.plot(true[:N, 1], y, "|", color="black", ms=12, mew=2)
        bx.set_yticks(y, [f"vehicle {i + 1}" for i in range(N)], fontsize=6)
        bx.invert_yaxis()
    bx.set_xlim(0.0, 1.0)
    bx.tick_params(labelsize=6)
    bx.set_title("φ̂₂ (safety weight), true |", fontsize=8)
    out = np.empty((F, H + panel_height, W, 3), dtype=np.uint8)
    for f in range(F):
        s = min(f, S - 1)  # the last frame shows the state after the last step, with its last plan
        n_lines, n_patches = len(ax.lines), len(ax.patches)
        figures.draw_step(ax, traj, s, horizon_steps, names=names)
        figures.local_limits(ax, traj, s, figures.LANE_CENTERS, figures.LANE_WIDTH, straight)
        ax.set_title(f"t = {s * dt:.1f} s: predictions and plan", fontsize=8)
        if has_phi:
            b = min(f, len(phi) - 1)
            std = _belief_std(traj, b)
            std = np.zeros(N) if std is None else std
            for bar, v in zip(bars, phi[b, :, 1]):
                bar.set_width(v)
            err.remove()
            err = bx.errorbar(phi[b, :, 1], y, xerr=std, fmt="none", ecolor="black", capsize=2, lw=1)
        canvas.draw()
        panel = np.asarray(canvas.buffer_rgba())[..., :3]
        ph, pw = min(panel.shape[0], panel_height), min(panel.shape[1], W)
        out[f, :H] = frames[f]
        out[f, H:] = 255
        out[f, H:H + ph, :pw] = panel[:ph, :pw]
        for artist in ax.lines[n_lines:] + ax.patches[n_patches:]:
            artist.remove()
    return out
