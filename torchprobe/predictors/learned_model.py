"""The learned predictor's network, its features, its loss and its checkpoint format.

A small MLP, per agent, in the agent's own frame (origin at its current position,
x along its heading): it reads the agent's recent history, points sampled
along its three candidate lanes (keep, left, right), the ego's current state
and the current states of its ``neighbours`` nearest other agents (whether the
ego noses in and whether the car ahead brakes is what decides if a driver
yields), and outputs K modes of
``(μx, μy, log σx, log σy, ρ)`` per future step plus K mode logits, the
UniTraj/Wayformer convention, so :mod:`torchprobe.predictors.adapter` turns it
into a world-frame Gaussian mixture. Means are offsets from a constant-velocity
extrapolation, which the network only has to correct.

Shapes: B scenes, N agents, H history steps, C = 3 candidate lanes, P lane
points, K modes, T future steps.
"""
from __future__ import annotations

import hashlib
import json
import math
import pickle
import zipfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from ..config import CheckedConfig, ConfigError
from .adapter import LOG_SIGMA_MAX, LOG_SIGMA_MIN, RHO_LIMIT
from .lanes import interpolate_polyline, project_to_polyline

Tensor = torch.Tensor

#: Bumped whenever the checkpoint layout or the feature definition changes
#: (3: a sha256 digest of the weights and config, checked on load).
CHECKPOINT_VERSION = 3
#: The checkpoint's ``format`` entry.
CHECKPOINT_FORMAT = "torchprobe.learned_predictor"
#: Lane points are sampled this far apart along each candidate lane [m] ...
LANE_SPACING = 4.0
#: Features of the ego and of each neighbour: [x, y, vx, vy] in the agent frame / 10, present flag.
EGO_FEATURES = OTHER_FEATURES = 5
#: Relative positions are clipped to this many metres before scaling (far cars all look far).
CONTEXT_RANGE = 60.0


@dataclass(frozen=True)
class ModelConfig(CheckedConfig):
    """Architecture and the input/output sizes it was trained for."""

    num_modes: int = 3  # K
    horizon: int = 25  # T future steps
    history: int = 10  # H past steps (including now)
    lane_points: int = 12  # P points per candidate lane, LANE_SPACING apart, starting at the agent
    hidden: int = 256  # width of the two hidden layers
    dt: float = 0.1  # [s] step of history and future
    neighbours: int = 2  # M nearest other agents whose current state is an input

    def check(self, path: str) -> None:
        for name in ("num_modes", "horizon", "history", "lane_points", "hidden"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{path}.{name}: expected an integer >= 1, got {getattr(self, name)}")
        if self.neighbours < 0:
            raise ConfigError(f"{path}.neighbours: expected an integer >= 0, got {self.neighbours}")
        if not self.dt > 0:
            raise ConfigError(f"{path}.dt: expected a value > 0, got {self.dt}")

    @property
    def input_size(self) -> int:
        return self.history * 6 + 3 * (self.lane_points * 2 + 1) + EGO_FEATURES + self.neighbours * OTHER_FEATURES


class TrajectoryMLP(nn.Module):
    """features (..., F) -> trajectories (..., K, T, 5) in the agent frame, logits (..., K)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        K, T = cfg.num_modes, cfg.horizon
        self.body = nn.Sequential(
            nn.Linear(cfg.input_size, cfg.hidden), nn.GELU(),
            nn.Linear(cfg.hidden, cfg.hidden), nn.GELU(),
        )
        self.traj = nn.Linear(cfg.hidden, K * T * 5)
        self.logits = nn.Linear(cfg.hidden, K)

    def forward(self, features: Tensor, cv_offsets: Tensor) -> tuple[Tensor, Tensor]:
        """features (..., F); cv_offsets (..., T, 2) the constant-velocity path in the agent frame."""
        K, T = self.cfg.num_modes, self.cfg.horizon
        h = self.body(features)
        out = self.traj(h).unflatten(-1, (K, T, 5))
        mu = out[..., :2] + cv_offsets[..., None, :, :]
        return torch.cat([mu, out[..., 2:]], dim=-1), self.logits(h)


def to_agent_frame(points: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """World points (..., P, 2) into the frame of an agent at origin (..., 2), heading (...)."""
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    d = points - origin[..., None, :]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def sample_lane_points(centerlines: Tensor, lane_mask: Tensor, position: Tensor, num_points: int,
                       spacing: float = LANE_SPACING) -> tuple[Tensor, Tensor]:
    """Points along each candidate lane from the agent's projection onward.

    Args:
        centerlines: (..., C, P_in, 2); lane_mask: (..., C); position: (..., 2).
    Returns:
        points (..., C, num_points, 2), mask (..., C) (a lane with non-finite
        geometry is dropped).
    """
    finite = torch.isfinite(centerlines).flatten(-2).all(-1)
    mask = lane_mask & finite
    lines = torch.where(mask[..., None, None], centerlines, torch.zeros_like(centerlines))
    # a dropped lane is replaced by a short dummy segment so the geometry stays finite
    dummy = torch.zeros_like(lines)
    dummy[..., 1, 0] = 1.0
    lines = torch.where(mask[..., None, None], lines, dummy)
    proj = project_to_polyline(position[..., None, :], lines)
    s = proj.s[..., None] + spacing * torch.arange(num_points, dtype=lines.dtype, device=lines.device)
    pts, _ = interpolate_polyline(lines, s)
    return torch.where(mask[..., None, None], pts, torch.zeros_like(pts)), mask


def nearest_others(position: Tensor, others: Tensor, valid: Tensor, count: int) -> tuple[Tensor, Tensor]:
    """The ``count`` nearest of some other vehicles, nearest first.

    Args:
        position: (..., 2) the agent's position; others: (..., J, 4) states;
        valid: (..., J) bool (the agent itself must be False).
    Returns:
        states (..., count, 4) (zeros where missing), mask (..., count).
    """
    J = others.shape[-2]
    if J < count:  # pad with missing entries
        pad = count - J
        others = torch.cat([others, others.new_zeros(*others.shape[:-2], pad, 4)], -2)
        valid = torch.cat([valid, valid.new_zeros(*valid.shape[:-1], pad)], -1)
    d = (others[..., :2] - position[..., None, :]).norm(dim=-1)
    d = torch.where(valid, d, torch.full_like(d, float("inf")))
    idx = d.argsort(dim=-1)[..., :count]
    states = torch.gather(others, -2, idx[..., None].expand(*idx.shape, 4))
    mask = torch.gather(valid, -1, idx)
    return torch.where(mask[..., None], states, torch.zeros_like(states)), mask


def _context_features(states: Tensor, mask: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """(..., M, 4) states of other vehicles -> (..., M, 5) [x, y, vx, vy] in the agent frame / 10, flag.
    Masked entries may hold anything (they become zeros)."""
    states = torch.where(mask[..., None], states, torch.zeros_like(states))
    rel = to_agent_frame(states[..., :2], origin, heading).clamp(-CONTEXT_RANGE, CONTEXT_RANGE)
    dh = states[..., 2] - heading[..., None]
    vel = torch.stack([states[..., 3] * torch.cos(dh), states[..., 3] * torch.sin(dh)], -1)
    m = mask[..., None].to(states.dtype)
    return torch.cat([rel * m / 10.0, vel * m / 10.0, m], dim=-1)


def build_features(history: Tensor, history_mask: Tensor, lane_points: Tensor, lane_mask: Tensor,
                   cfg: ModelConfig, ego: Tensor | None = None, others: Tensor | None = None,
                   others_mask: Tensor | None = None, ego_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Network inputs for each agent.

    Args:
        history: (..., H, 4) [x, y, heading, speed], last = now; finite where valid.
        history_mask: (..., H) bool.
        lane_points: (..., C=3, P, 2) world points along each candidate lane ahead of the agent.
        lane_mask: (..., C) bool.
        ego: (..., 4) the ego's state now (None: absent); ego_mask (...) bool, where
            it is usable (default everywhere).
        others: (..., M, 4) the nearest other agents now (:func:`nearest_others`),
            others_mask (..., M) (None: none).
    Returns:
        features (..., F), cv_offsets (..., T, 2) in the agent frame.
    """
    now = history[..., -1, :]
    origin, heading, speed = now[..., :2], now[..., 2], now[..., 3]
    m = history_mask[..., None].to(history.dtype)
    hist = torch.where(history_mask[..., None], history, now[..., None, :].expand_as(history))
    rel = to_agent_frame(hist[..., :2], origin, heading)
    dh = hist[..., 2] - heading[..., None]
    hist_feat = torch.cat([rel / 10.0, torch.sin(dh)[..., None], torch.cos(dh)[..., None],
                           hist[..., 3:4] / 10.0, m], dim=-1)  # (..., H, 6)
    lp = to_agent_frame(lane_points.flatten(-3, -2), origin, heading).unflatten(-2, lane_points.shape[-3:-1])
    lm = lane_mask[..., None, None].to(lp.dtype)
    lane_feat = torch.cat([(lp * lm / 10.0).flatten(-2), lane_mask[..., None].to(lp.dtype)], dim=-1)  # (..., C, 2P+1)
    batch = now.shape[:-1]
    if ego is None:
        ego_feat = now.new_zeros(*batch, EGO_FEATURES)
    else:
        em = torch.ones(batch, dtype=torch.bool, device=now.device) if ego_mask is None else ego_mask.expand(batch)
        ego_feat = _context_features(ego[..., None, :], em[..., None], origin, heading)[..., 0, :]
    M = cfg.neighbours
    if others is None or M == 0:
        other_feat = now.new_zeros(*batch, M * OTHER_FEATURES)
    else:
        if tuple(others.shape[-2:]) != (M, 4):
            raise ValueError(f"others: expected trailing dims {(M, 4)} (cfg.neighbours = {M}), "
                             f"got {tuple(others.shape)}")
        other_feat = _context_features(others, others_mask, origin, heading).flatten(-2)
    features = torch.cat([hist_feat.flatten(-2), lane_feat.flatten(-2), ego_feat, other_feat], dim=-1)
    t = torch.arange(1, cfg.horizon + 1, dtype=history.dtype, device=history.device) * cfg.dt
    cv = torch.stack([speed[..., None] * t, torch.zeros_like(speed[..., None] * t)], dim=-1)
    return features, cv


def mode_log_likelihood(traj: Tensor, future: Tensor, future_mask: Tensor,
                        log_sigma_range: tuple[float, float] = (LOG_SIGMA_MIN, LOG_SIGMA_MAX),
                        rho_max: float = RHO_LIMIT) -> Tensor:
    """log N of the true future under each mode, summed over the valid steps, with
    log σ and ρ clamped exactly as the adapter clamps them at prediction time.

    Args:
        traj: (..., K, T, 5) agent frame; future: (..., T, 2) agent frame;
        future_mask: (..., T) bool (steps to score).
    Returns:
        (..., K) [nats].
    """
    ls = traj[..., 2:4].clamp(*log_sigma_range)
    rho = traj[..., 4].clamp(-rho_max, rho_max)
    d = (future[..., None, :, :] - traj[..., :2]) / ls.exp()
    one_r2 = 1.0 - rho * rho
    z = (d[..., 0] ** 2 - 2 * rho * d[..., 0] * d[..., 1] + d[..., 1] ** 2) / one_r2
    logp = -0.5 * z - ls.sum(-1) - 0.5 * torch.log(one_r2) - math.log(2 * math.pi)  # (..., K, T)
    return (logp * future_mask[..., None, :].to(logp.dtype)).sum(-1)


def mixture_nll(traj: Tensor, logits: Tensor, future: Tensor, future_mask: Tensor,
                log_sigma_range: tuple[float, float] = (LOG_SIGMA_MIN, LOG_SIGMA_MAX), rho_max: float = RHO_LIMIT) -> Tensor:
    """Negative log-likelihood of the true future under the trajectory mixture
    (:func:`mode_log_likelihood` per mode).

    Args:
        traj: (..., K, T, 5) agent frame; logits: (..., K).
        future: (..., T, 2) agent frame; future_mask: (..., T) bool (steps to score).
    Returns:
        (...,) NLL per agent, summed over valid steps [nats].
    """
    logp = mode_log_likelihood(traj, future, future_mask, log_sigma_range, rho_max)
    return -torch.logsumexp(torch.log_softmax(logits, dim=-1) + logp, dim=-1)


def training_loss(traj: Tensor, logits: Tensor, future: Tensor, future_mask: Tensor,
                  wta_weight: float = 0.0) -> tuple[Tensor, Tensor]:
    """Per-sample loss [nats per valid step] and the mixture NLL part of it.

    ``nll / n + wta_weight (-log N(future; best mode) / n + CE(logits, best))``,
    n the valid steps and "best" the mode with the smallest mean displacement
    (winner takes all: only that mode's trajectory is pulled towards the truth,
    which keeps the modes apart, and the logits learn to pick it).

    Returns:
        loss (S,), nll (S,) [nats per step].
    """
    n = future_mask.sum(-1).clamp_min(1).to(traj.dtype)
    ll = mode_log_likelihood(traj, future, future_mask)  # (S, K)
    logq = torch.log_softmax(logits, dim=-1)
    nll = -torch.logsumexp(logq + ll, dim=-1) / n
    if wta_weight <= 0:
        return nll, nll
    with torch.no_grad():
        err = (traj[..., :2] - future[..., None, :, :]).norm(dim=-1)  # (S, K, T)
        best = (err * future_mask[..., None, :]).sum(-1).argmin(-1)  # (S,)
    wta = -ll.gather(-1, best[..., None])[..., 0] / n - logq.gather(-1, best[..., None])[..., 0]
    return nll + wta_weight * wta, nll


# ------------------------------------------------------------------ checkpoints


class CheckpointError(ValueError):
    """A file that is not a torchprobe learned-predictor checkpoint, or one that does
    not fit what is asked of it."""


def checkpoint_digest(config: Mapping, state_dict: Mapping) -> str:
    """sha256 (hex) of a checkpoint's config and weights.

    Hashed: the format and version, the config as JSON with sorted keys, then per
    tensor in sorted name order its name, dtype, shape and raw bytes (C order, on
    the CPU). A flipped bit in any weight, a changed config entry or a renamed,
    added or removed tensor changes it.

    Raises:
        TypeError: the config is not JSON-serialisable or the state dict holds
            something other than tensors.
    """
    h = hashlib.sha256()
    h.update(f"{CHECKPOINT_FORMAT}\0{CHECKPOINT_VERSION}\0".encode())
    h.update(json.dumps(dict(config), sort_keys=True, allow_nan=True).encode())
    for name in sorted(state_dict):
        t = state_dict[name]
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"state_dict[{name!r}]: expected a tensor, got {type(t).__name__}")
        t = t.detach().cpu().contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: str | Path, model: TrajectoryMLP, extra: dict | None = None) -> None:
    """Weights, the config they were trained for and their sha256
    (:func:`checkpoint_digest`), loadable with weights_only=True."""
    config, state = asdict(model.cfg), model.state_dict()
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": config,
        "state_dict": state,
        "sha256": checkpoint_digest(config, state),
        "extra": dict(extra or {}),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, path)


def load_checkpoint(path: str | Path, num_modes: int | None = None, horizon: int | None = None,
                    map_location="cpu") -> tuple[TrajectoryMLP, dict]:
    """Load a checkpoint safely (``weights_only=True``), verify its digest and check it fits.

    Raises:
        CheckpointError: not a checkpoint (unreadable, not a torchprobe one, a
            different version, no digest), corrupt or modified (the sha256 of its
            config and weights differs from the one stored), or trained for a
            different K or T than asked.
    """
    path = Path(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path}: no such file") from None
    except Exception as e:  # unpickling refused or not a torch file at all
        if path.is_file() and not zipfile.is_zipfile(path):
            why = "not a file written by torch.save"
        elif isinstance(e, pickle.UnpicklingError):
            why = ("it holds objects other than tensors and plain containers, "
                   "which torch.load(weights_only=True) refuses")
        else:
            why = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
        raise CheckpointError(f"checkpoint {path}: not a valid torch checkpoint ({why})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path}: not a torchprobe learned-predictor checkpoint")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {payload.get('version')}, this torchprobe reads {CHECKPOINT_VERSION}")
    stored = payload.get("sha256")
    if not isinstance(stored, str):
        raise CheckpointError(f"checkpoint {path}: no sha256 digest of its weights (not written by "
                              f"torchprobe's save_checkpoint), refused")
    if not isinstance(payload.get("config"), Mapping) or not isinstance(payload.get("state_dict"), Mapping):
        raise CheckpointError(f"checkpoint {path}: config or state_dict missing or not a mapping")
    try:
        digest = checkpoint_digest(payload["config"], payload["state_dict"])
    except (TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path}: cannot digest its config and weights ({e})") from None
    if digest != stored:
        raise CheckpointError(f"checkpoint {path}: digest mismatch: the file is corrupt or was modified")
    try:
        cfg = ModelConfig(**payload["config"])
    except (TypeError, ConfigError) as e:
        raise CheckpointError(f"checkpoint {path}: bad config ({e})") from None
    if num_modes is not None and cfg.num_modes != num_modes:
        raise CheckpointError(f"checkpoint {path}: trained for K = {cfg.num_modes} modes, asked for K = {num_modes}")
    if horizon is not None and cfg.horizon != horizon:
        raise CheckpointError(f"checkpoint {path}: trained for T = {cfg.horizon} steps, asked for T = {horizon}")
    model = TrajectoryMLP(cfg)
    try:
        model.load_state_dict(payload["state_dict"])
    except (RuntimeError, KeyError) as e:
        raise CheckpointError(f"checkpoint {path}: weights do not match the architecture ({e})") from None
    model.eval()
    return model, payload.get("extra", {})
