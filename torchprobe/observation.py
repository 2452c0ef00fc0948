"""The observed scene a predictor sees: agent histories and candidate lanes.

Road-agnostic: a scenario (highway-env, a dataset loader, a test) fills these
from whatever road model it has; predictors only see tensors.

Shape letters (docs/shapes.md): B scenes, N agents, H history steps (last
index = now), C candidate lanes per agent (3: keep, left, right), P polyline
points per lane.

Conventions:
    * Agent state ``[x m, y m, heading rad, speed m/s]`` (as the ego's S = 4).
    * "Left" is the neighbour at positive lateral offset, i.e. counter-clockwise
      from the driving direction in the x-y frame of the data. In highway-env,
      whose y axis is drawn downwards, that neighbour is drawn *below* on screen;
      the predictors never care which is which beyond the prior.
    * Masked entries (``history_mask``, ``agent_mask``, ``lanes.mask`` False) may
      hold anything, NaN included.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import torch

from .types import _Batch, _check_finite, _check_tensor, _shape

Tensor = torch.Tensor

#: Candidate-lane indices along C (and GLK's mode indices along K).
KEEP, LEFT, RIGHT = 0, 1, 2
#: Names of the candidate lanes, in order.
LANE_NAMES = ("keep", "left", "right")


def _check_bool(name: str, t: Tensor, shape: tuple) -> None:
    _check_tensor(name, t, len(shape))
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {_shape(t)}")
    if t.dtype != torch.bool:
        raise ValueError(f"{name}: expected dtype torch.bool, got {t.dtype}")


def _check_float(name: str, t: Tensor) -> None:
    if not t.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")


@dataclass(frozen=True)
class AgentLanes(_Batch):
    """Candidate lanes per agent, as centre-line polylines.

    Fields:
        centerlines: (B, N, C, P, 2) [m] centre line of each candidate lane, C = 3
            in the order (keep = the agent's current lane, left, right), left and
            right as the driver sees them (in highway-env, whose y axis points down
            on screen, left is the lane with the lower index, drawn above). Each
            polyline is ordered in the driving direction and starts at or behind
            the agent's projection onto it (predictors extrapolate along the first
            and last segments, so a short polyline degrades gracefully).
        widths: (B, N, C) [m] lane widths.
        mask: (B, N, C) bool, True where the candidate exists (no left lane on the
            leftmost lane: False).
    """

    centerlines: Tensor
    widths: Tensor
    mask: Tensor

    @property
    def batch_size(self) -> int:
        return self.centerlines.shape[0]

    @property
    def num_agents(self) -> int:
        return self.centerlines.shape[1]

    @property
    def num_candidates(self) -> int:
        return self.centerlines.shape[2]

    @property
    def num_points(self) -> int:
        return self.centerlines.shape[3]

    @classmethod
    def empty(cls, batch_size: int, num_agents: int, num_points: int = 2, device=None,
              dtype=torch.float32) -> "AgentLanes":
        """No lanes at all (every candidate masked): for scenes without a road model."""
        B, N, C, P = batch_size, num_agents, len(LANE_NAMES), num_points
        return cls(centerlines=torch.zeros(B, N, C, P, 2, device=device, dtype=dtype),
                   widths=torch.ones(B, N, C, device=device, dtype=dtype),
                   mask=torch.zeros(B, N, C, dtype=torch.bool, device=device))

    def validate(self, strict: bool = True, agent_mask: Optional[Tensor] = None) -> "AgentLanes":
        """Check shapes and dtypes; with ``strict`` also that every existing lane of a
        real agent (``agent_mask (B, N)``, default all) is finite, has a positive
        width and a positive length. Raises ``ValueError`` naming the field."""
        _check_tensor("lanes.centerlines", self.centerlines, 5, (2,))
        _check_float("lanes.centerlines", self.centerlines)
        B, N, C, P, _ = self.centerlines.shape
        if C != len(LANE_NAMES):
            raise ValueError(f"lanes.centerlines: expected C = {len(LANE_NAMES)} candidates "
                             f"({', '.join(LANE_NAMES)}), got shape {_shape(self.centerlines)}")
        if P < 2:
            raise ValueError(f"lanes.centerlines: expected at least 2 points per polyline, "
                             f"got shape {_shape(self.centerlines)}")
        _check_tensor("lanes.widths", self.widths, 3)
        _check_float("lanes.widths", self.widths)
        if tuple(self.widths.shape) != (B, N, C):
            raise ValueError(f"lanes.widths: expected shape {(B, N, C)}, got {_shape(self.widths)}")
        _check_bool("lanes.mask", self.mask, (B, N, C))
        if not strict:
            return self
        where = self.mask
        if agent_mask is not None:
            where = where & agent_mask[:, :, None]
        _check_finite("lanes.centerlines", self.centerlines, where[..., None, None].expand_as(self.centerlines))
        _check_finite("lanes.widths", self.widths, where)
        bad_w = (self.widths <= 0) & where
        if bool(bad_w.any()):
            idx = tuple(int(i) for i in bad_w.nonzero()[0])
            raise ValueError(f"lanes.widths: expected > 0 for an existing lane, got "
                             f"{self.widths[idx].item():.3g} at index {idx}")
        length = (self.centerlines[..., 1:, :] - self.centerlines[..., :-1, :]).norm(dim=-1).sum(-1)
        bad_l = (length <= 0) & where
        if bool(bad_l.any()):
            idx = tuple(int(i) for i in bad_l.nonzero()[0])
            raise ValueError(f"lanes.centerlines: existing lane of zero length at index {idx}")
        return self


@dataclass(frozen=True)
class SceneObservation(_Batch):
    """What a predictor observes at one control step.

    Fields:
        history: (B, N, H, 4) agent states [x m, y m, heading rad, speed m/s] over
            the last H steps, spaced by ``dt``; ``history[:, :, -1]`` is now.
        history_mask: (B, N, H) bool, True where the step was observed.
        agent_mask: (B, N) bool, True for real agents, False for padding.
        ego: (B, 4) the ego's state [x, y, heading, speed] now.
        lanes: the agents' candidate lanes (:class:`AgentLanes`, leading dims (B, N)).
        dt: [s] spacing of the history steps (the control period).

    ``validate(strict=True)`` is for the boundary: it also rejects NaN/Inf in any
    observed entry of a real agent. Predictors call ``validate(strict=False)``
    (shapes and types only) and handle bad values with their documented fallback.
    """

    history: Tensor
    history_mask: Tensor
    agent_mask: Tensor
    ego: Tensor
    lanes: AgentLanes
    dt: float

    @property
    def batch_size(self) -> int:
        return self.history.shape[0]

    @property
    def num_agents(self) -> int:
        return self.history.shape[1]

    @property
    def history_len(self) -> int:
        return self.history.shape[2]

    @property
    def current(self) -> Tensor:
        """(B, N, 4) the states at the last history step (now); may hold NaN."""
        return self.history[:, :, -1]

    def to(self, device=None, dtype=None) -> "SceneObservation":
        out = super().to(device, dtype)
        return replace(out, lanes=self.lanes.to(device, dtype))

    def detach(self) -> "SceneObservation":
        out = super().detach()
        return replace(out, lanes=self.lanes.detach())

    def validate(self, strict: bool = True) -> "SceneObservation":
        """Raise ``ValueError`` naming the field on a bad shape, dtype or ``dt``;
        with ``strict`` also on NaN/Inf in an observed entry of a real agent, in the
        ego state, or in an existing lane of a real agent."""
        _check_tensor("history", self.history, 4, (4,))
        _check_float("history", self.history)
        B, N, H, _ = self.history.shape
        if H < 1:
            raise ValueError(f"history: expected at least one step, got shape {_shape(self.history)}")
        _check_bool("history_mask", self.history_mask, (B, N, H))
        _check_bool("agent_mask", self.agent_mask, (B, N))
        _check_tensor("ego", self.ego, 2, (4,))
        _check_float("ego", self.ego)
        if self.ego.shape[0] != B:
            raise ValueError(f"ego: expected shape {(B, 4)}, got {_shape(self.ego)}")
        if isinstance(self.dt, bool) or not isinstance(self.dt, (int, float)):
            raise ValueError(f"dt: expected a number of seconds, got {type(self.dt).__name__} {self.dt!r}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt: expected a finite value > 0 [s], got {self.dt}")
        if not isinstance(self.lanes, AgentLanes):
            raise ValueError(f"lanes: expected AgentLanes, got {type(self.lanes).__name__}")
        if (self.lanes.centerlines.dim() >= 2
                and tuple(self.lanes.centerlines.shape[:2]) != (B, N)):
            raise ValueError(f"lanes.centerlines: expected leading dims {(B, N)} (as history), "
                             f"got shape {_shape(self.lanes.centerlines)}")
        self.lanes.validate(strict=strict, agent_mask=self.agent_mask)
        if strict:
            where = (self.history_mask & self.agent_mask[:, :, None])[..., None].expand_as(self.history)
            _check_finite("history", self.history, where)
            _check_finite("ego", self.ego)
        return self
