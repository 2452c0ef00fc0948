"""The learned predictor (``learned``): the MLP of :mod:`.learned_model`, loaded from
a checkpoint, turned into a world-frame mixture by the external-model adapter's
conversion. The set-up ships a checkpoint trained by ``torchprobe predictors
train`` on the project's own lane-change scenes (see docs/predictors.md)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..config import ConfigError
from ..observation import SceneObservation
from .adapter import LOG_SIGMA_MAX, LOG_SIGMA_MIN, RHO_LIMIT, sanitize_observation, trajectories_to_mixture
from .base import MAX_ABS, Predictor, PredictorConfig, PredictorOutput, check_history, register_predictor
from .learned_model import build_features, load_checkpoint, nearest_others, sample_lane_points

#: The checkpoint shipped with the package.
DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "learned_lane_change.pt"


@dataclass(frozen=True)
class LearnedConfig(PredictorConfig):
    """Learned predictor settings; K and T must match the checkpoint's."""

    checkpoint: str = ""  # path; empty: the checkpoint shipped with torchprobe
    device: str = "cpu"

    def check(self, path: str) -> None:
        super().check(path)


@register_predictor("learned")
class LearnedPredictor(Predictor):
    """Per agent: its last H states, its candidate lanes, the ego's state and its
    ``neighbours`` nearest other agents (all from the one observation) through the
    checkpoint's MLP. Stateless; fallback for short_history / stale / non_finite
    agents as every predictor, and for invalid_output (a non-finite network
    output, or a mixture beyond the config's ``max_mean_distance`` /
    ``max_sigma``, checked by :meth:`Predictor.finish` as for every predictor).
    The network is the package's own, so an exception in it is a programming
    error and raises (no ``model_error``). Garbage (NaN/Inf, |x| > MAX_ABS) in an older history step, another
    agent or the ego counts as unobserved: it never reaches the network."""

    config_class = LearnedConfig

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        path = Path(self.config.checkpoint) if self.config.checkpoint else DEFAULT_CHECKPOINT
        try:
            self.model, self.meta = load_checkpoint(path, self.num_modes, self.horizon, self.config.device)
        except ValueError as e:
            raise ConfigError(f"{self.name}.checkpoint: {e}") from None
        if abs(self.model.cfg.dt - self.dt) > 1e-9:
            raise ConfigError(f"{self.name}.checkpoint: trained at dt = {self.model.cfg.dt} s, asked for {self.dt} s")
        self.model.to(self.config.device)

    def predict(self, obs: SceneObservation, state=None) -> PredictorOutput:
        obs.validate(strict=False)
        mc = self.model.cfg
        hist = check_history(obs, self.config.min_history)
        x = sanitize_observation(obs)
        # only finite, observed, in-range entries reach the network (garbage counts as unobserved)
        seen_all = hist.finite
        x_hist = torch.where(seen_all[..., None], x.history, torch.zeros_like(x.history))
        H = mc.history
        h, hm = x_hist[:, :, -H:], seen_all[:, :, -H:]
        if h.shape[2] < H:  # shorter history than trained for: pad the past as unobserved
            pad = H - h.shape[2]
            h = torch.cat([h[:, :, :1].expand(-1, -1, pad, -1), h], dim=2)
            hm = torch.cat([torch.zeros_like(hm[:, :, :1]).expand(-1, -1, pad), hm], dim=2)
        # the network is fed the checked current state (zeros where unusable)
        h = torch.cat([h[:, :, :-1], hist.current[:, :, None]], dim=2)
        dev, dtype = self.config.device, torch.float32
        pts, lmask = sample_lane_points(x.lanes.centerlines, x.lanes.mask, hist.current[..., :2], mc.lane_points)
        B, N = obs.agent_mask.shape
        ego = x.ego[:, None].expand(B, N, 4)
        ego_ok = (torch.isfinite(obs.ego) & (obs.ego.abs() < MAX_ABS)).all(-1)[:, None].expand(B, N)
        # every other agent observed now is a candidate neighbour (an agent never counts itself)
        cur = x_hist[:, :, -1]
        seen = seen_all[:, :, -1]
        pair = seen[:, None, :] & ~torch.eye(N, dtype=torch.bool, device=seen.device)
        others, omask = nearest_others(hist.current[..., :2], cur[:, None].expand(B, N, N, 4), pair, mc.neighbours)
        with torch.no_grad():
            feats, cv = build_features(h.to(dev, dtype), hm.to(dev), pts.to(dev, dtype), lmask.to(dev), mc,
                                       ego.to(dev, dtype), others.to(dev, dtype), omask.to(dev),
                                       ego_ok.to(dev))
            traj, logits = self.model(feats, cv)
        traj = traj.to(obs.history.dtype).to(obs.history.device)
        logits = logits.to(obs.history.dtype).to(obs.history.device)
        bad = ~torch.isfinite(traj).flatten(2).all(-1) | ~torch.isfinite(logits).all(-1)
        traj = torch.where(bad[..., None, None, None], torch.zeros_like(traj), traj)
        logits = torch.where(bad[..., None], torch.zeros_like(logits), logits)
        mix = trajectories_to_mixture(traj, logits, hist.current[..., :2], hist.current[..., 2], "agent",
                                      obs.agent_mask, LOG_SIGMA_MIN, LOG_SIGMA_MAX, RHO_LIMIT)
        reason = dict(hist.reason)
        reason["invalid_output"] = bad & obs.agent_mask
        return self.finish(obs, mix.means, mix.covs, mix.probs, reason)
