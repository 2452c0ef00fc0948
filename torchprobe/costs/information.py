"""Information term: -Σ_i Info^i, the probing reward as a cost (DESIGN.md item 8)."""
from __future__ import annotations

import torch

from ..behaviour import distance_feature
from ..fused import particle_kl
from ..native import resolve
from ..information import agent_info, expected_info_gain, risk_cutoff_mask
from .base import CostTerm, Evaluation, register_cost_term


@register_cost_term("information")
class InformationTerm(CostTerm):
    """Value = -Σ_i Info^i (B,); diagnostics ``info_per_agent`` (B, N) and
    ``probe_allowed`` (B, N, K)."""

    def value(self, ev: Evaluation):
        s = ev.scene
        cfg = s.cfg
        if s.static_logits is None:
            raise ValueError("information term needs a belief and agent references (prepare_scene(belief=..., agents=...))")
        dist = distance_feature(s.prediction.means, ev.ego_pos, cfg.behaviour.distance_cap)  # (B, N, K)
        S, C, phi = s.info_static
        if cfg.info.variant == "kl":
            # fused kernel with an analytic gradient (fused.ParticleKL); equal to
            # information.info_gain on log_softmax of the logits (tests/test_fused.py)
            per_mode = particle_kl(dist, s.static_logits, phi, s.log_weights, S, C,
                                   native=resolve(self.backend, dist.device))
        else:
            logits = torch.addcmul(s.static_logits, phi, dist[..., None])  # (B, N, K, M)
            per_mode = expected_info_gain(torch.log_softmax(logits, dim=-2), s.log_weights, particle_dim=-1)
        allowed = risk_cutoff_mask(ev.risk, s.prediction.probs, cfg.info.tau, cfg.info.tau_scale)
        allowed = allowed & (s.prediction.probs > 0)
        if cfg.info.variant == "expected":
            # the mutual information is a sum over modes, not the paper's mean
            per_agent = agent_info(per_mode, allowed, s.mask) * per_mode.shape[-1]
        else:
            per_agent = agent_info(per_mode, allowed, s.mask)
        ev.diagnostics["info_per_agent"] = per_agent
        ev.diagnostics["probe_allowed"] = allowed
        return -per_agent.sum(dim=-1)
