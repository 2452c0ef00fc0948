"""Batched tensor types: predictions, ego state and plan, particle beliefs.

Shape letters (see docs/shapes.md): B scenes, N agents, K modes, T steps,
M particles, D behaviour dimensions, S = 4 ego state dims, U = 2 control dims.

Every type has ``validate()``, which raises ``ValueError`` naming the field and
what it saw, and ``to(device, dtype)``. Validation is for the boundary (user
input); kernels assume validated data and do not re-check.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Optional

import torch

Tensor = torch.Tensor

#: Tolerance on probabilities summing to one and log-weights being normalised.
PROB_ATOL = 1e-4
#: Relative tolerance on covariance symmetry.
SYM_RTOL = 1e-5


def _shape(t: Tensor) -> str:
    return "(" + ", ".join(str(s) for s in t.shape) + ")"


#: Largest magnitude accepted in positions, speeds and covariances [m, m/s, m²]:
#: no road scene has more, and squares of more overflow float32.
MAX_ABS = 1e6


def _check_tensor(name: str, t, ndim: int | None = None, last: tuple = (), floating: bool = False) -> None:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if floating and not t.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name}: expected {ndim} dims, got shape {_shape(t)}")
    if last and tuple(t.shape[t.dim() - len(last):]) != tuple(last):
        raise ValueError(
            f"{name}: expected trailing dims {tuple(last)}, got shape {_shape(t)}"
        )


def _check_finite(name: str, t: Tensor, where: Optional[Tensor] = None) -> None:
    bad = ~torch.isfinite(t)
    if where is not None:
        bad = bad & where
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name}: {int(bad.sum())} non-finite value(s) (NaN/Inf), first at index "
            f"{idx}: {t[idx].item()}"
        )


def _check_probability_rows(name: str, probs: Tensor, real: Tensor, rows: str) -> None:
    """Raise unless ``probs (..., K)`` is non-negative and sums to 1 over K where
    ``real (...)``; ``rows`` names the leading dims in the message."""
    neg = (probs < 0) & real[..., None]
    if bool(neg.any()):
        idx = tuple(int(i) for i in neg.nonzero()[0])
        raise ValueError(f"{name}: negative probability {probs[idx].item():.3g} at index {idx}")
    sums = probs.sum(-1)
    off = ((sums - 1).abs() > PROB_ATOL) & real
    if bool(off.any()):
        idx = tuple(int(i) for i in off.nonzero()[0])
        raise ValueError(f"{name}: row at {rows} {idx} sums to {sums[idx].item():.6g}, not 1")


def _check_magnitude(name: str, t: Tensor, where: Optional[Tensor] = None, bound: float = MAX_ABS) -> None:
    bad = t.abs() > bound
    if where is not None:
        bad = bad & where
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"{name}: {int(bad.sum())} value(s) beyond ±{bound:g}, first at index {idx}: {t[idx].item():.3g}")


def check_consistent(tensors: dict[str, Optional[Tensor]]) -> None:
    """Raise ``ValueError`` unless every floating tensor given shares the first one's
    dtype and device (``None`` entries are skipped); the message names the field."""
    ref_name, ref = None, None
    for name, t in tensors.items():
        if t is None or not t.is_floating_point():
            continue
        if ref is None:
            ref_name, ref = name, t
            continue
        if t.dtype != ref.dtype:
            raise ValueError(f"{name}: dtype {t.dtype} differs from {ref_name}'s {ref.dtype} "
                             f"(convert the inputs with .to(dtype=...))")
        if t.device != ref.device:
            raise ValueError(f"{name}: on device {t.device}, {ref_name} on {ref.device} "
                             f"(move the inputs with .to(device=...))")


def check_spd(name: str, covs: Tensor, where: Optional[Tensor] = None) -> None:
    """Raise ``ValueError`` unless ``covs (..., n, n)`` is symmetric positive definite.

    ``where (...)`` (bool) restricts the check to selected matrices.
    """
    _check_finite(name, covs, None if where is None else where[..., None, None].expand_as(covs))
    asym = (covs - covs.transpose(-1, -2)).abs().amax(dim=(-1, -2))
    scale = covs.abs().amax(dim=(-1, -2)).clamp_min(1e-30)
    bad_sym = asym > SYM_RTOL * scale + 1e-12
    if where is not None:
        bad_sym = bad_sym & where
    if bool(bad_sym.any()):
        idx = tuple(int(i) for i in bad_sym.nonzero()[0])
        raise ValueError(
            f"{name}: not symmetric at index {idx} (|C - C^T| = {asym[idx].item():.3g})"
        )
    if covs.shape[-1] == 2:
        # 2x2: positive definite iff a > 0 and det > 0 (no eigen-solver needed)
        a, det = covs[..., 0, 0], covs[..., 0, 0] * covs[..., 1, 1] - covs[..., 0, 1] * covs[..., 1, 0]
        bad_pd = (a <= 0) | (det <= 0)
        if where is not None:
            bad_pd = bad_pd & where
        if bool(bad_pd.any()):
            idx = tuple(int(i) for i in bad_pd.nonzero()[0])
            raise ValueError(
                f"{name}: not positive definite at index {idx} "
                f"(C[0,0] = {a[idx].item():.3g}, det = {det[idx].item():.3g})"
            )
        return
    sym = 0.5 * (covs + covs.transpose(-1, -2))
    if where is not None:
        eye = torch.eye(covs.shape[-1], dtype=covs.dtype, device=covs.device)
        sym = torch.where(where[..., None, None], sym, eye)
    eig_min = torch.linalg.eigvalsh(sym.double())[..., 0]
    bad_pd = eig_min <= 0
    if bool(bad_pd.any()):
        idx = tuple(int(i) for i in bad_pd.nonzero()[0])
        raise ValueError(
            f"{name}: not positive definite at index {idx} "
            f"(smallest eigenvalue {eig_min[idx].item():.3g})"
        )


class _Batch:
    """Mixin: ``to()`` and ``detach()`` over all tensor fields of a dataclass."""

    def to(self, device=None, dtype=None):
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                # dtype applies to floating tensors only (masks stay bool)
                kw[f.name] = v.to(device=device, dtype=dtype if v.is_floating_point() else None)
        return replace(self, **kw)

    def detach(self):
        kw = {f.name: getattr(self, f.name).detach() for f in fields(self)
              if isinstance(getattr(self, f.name), torch.Tensor)}
        return replace(self, **kw)


@dataclass(frozen=True)
class GaussianMixture(_Batch):
    """Per agent, a K-mode Gaussian mixture over 2-D positions at each future step.

    Fields:
        means: (B, N, K, T, 2) mode means [m].
        covs:  (B, N, K, T, 2, 2) mode covariances [m^2], SPD for real agents.
        probs: (B, N, K) mode probabilities, each real agent's row sums to 1.
            A mode that does not exist (e.g. no left lane) has probability 0.
        mask:  (B, N) bool, True for real agents, False for padding. Padding
            entries may hold anything finite; they contribute nothing.
    """

    means: Tensor
    covs: Tensor
    probs: Tensor
    mask: Tensor

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_agents(self) -> int:
        return self.means.shape[1]

    @property
    def num_modes(self) -> int:
        return self.means.shape[2]

    @property
    def horizon(self) -> int:
        return self.means.shape[3]

    def validate(self) -> "GaussianMixture":
        _check_tensor("means", self.means, 5, (2,), floating=True)
        B, N, K, T, _ = self.means.shape
        _check_tensor("covs", self.covs, 6, (2, 2), floating=True)
        if tuple(self.covs.shape) != (B, N, K, T, 2, 2):
            raise ValueError(f"covs: expected shape {(B, N, K, T, 2, 2)}, got {_shape(self.covs)}")
        _check_tensor("probs", self.probs, 3, floating=True)
        if tuple(self.probs.shape) != (B, N, K):
            raise ValueError(f"probs: expected shape {(B, N, K)}, got {_shape(self.probs)}")
        _check_tensor("mask", self.mask, 2)
        if tuple(self.mask.shape) != (B, N):
            raise ValueError(f"mask: expected shape {(B, N)}, got {_shape(self.mask)}")
        if self.mask.dtype != torch.bool:
            raise ValueError(f"mask: expected dtype torch.bool, got {self.mask.dtype}")
        check_consistent({"means": self.means, "covs": self.covs, "probs": self.probs})
        if self.mask.device != self.means.device:
            raise ValueError(f"mask: on device {self.mask.device}, means on {self.means.device}")
        m = self.mask
        _check_finite("means", self.means, m[:, :, None, None, None].expand_as(self.means))
        _check_magnitude("means", self.means, m[:, :, None, None, None].expand_as(self.means))
        _check_finite("probs", self.probs, m[:, :, None].expand_as(self.probs))
        _check_magnitude("covs", self.covs, m[:, :, None, None, None, None].expand_as(self.covs), MAX_ABS ** 2)
        check_spd("covs", self.covs, m[:, :, None, None].expand(B, N, K, T))
        _check_probability_rows("probs", self.probs, m, "(scene, agent)")
        return self

    def sanitized(self) -> "GaussianMixture":
        """Replace padding agents by harmless values (zero means, identity covs,
        uniform probs) so that no NaN/Inf from padding can enter a computation,
        even through a product with zero."""
        m = self.mask
        K = self.num_modes
        eye = torch.eye(2, dtype=self.covs.dtype, device=self.covs.device)
        return GaussianMixture(
            means=torch.where(m[:, :, None, None, None], self.means, torch.zeros_like(self.means)),
            covs=torch.where(m[:, :, None, None, None, None], self.covs, eye),
            probs=torch.where(m[:, :, None], self.probs, torch.full_like(self.probs, 1.0 / K)),
            mask=m,
        )


@dataclass(frozen=True)
class EgoState(_Batch):
    """Ego state ``state (B, S=4)``: [x m, y m, heading rad, speed m/s]."""

    state: Tensor

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]

    def validate(self) -> "EgoState":
        _check_tensor("state", self.state, 2, (4,), floating=True)
        _check_finite("state", self.state)
        _check_magnitude("state", self.state)
        return self


@dataclass(frozen=True)
class Plan(_Batch):
    """An ego plan.

    Fields:
        controls: (B, T, U=2) [acceleration m/s^2, yaw rate rad/s].
        states:   (B, T+1, S=4) rolled-out states, ``states[:, 0]`` the start.
    """

    controls: Tensor
    states: Tensor

    @property
    def horizon(self) -> int:
        return self.controls.shape[1]

    def validate(self) -> "Plan":
        _check_tensor("controls", self.controls, 3, (2,), floating=True)
        B, T, _ = self.controls.shape
        _check_tensor("states", self.states, 3, (4,), floating=True)
        check_consistent({"controls": self.controls, "states": self.states})
        if tuple(self.states.shape) != (B, T + 1, 4):
            raise ValueError(f"states: expected shape {(B, T + 1, 4)}, got {_shape(self.states)}")
        _check_finite("controls", self.controls)
        _check_finite("states", self.states)
        return self


@dataclass(frozen=True)
class AgentReference(_Batch):
    """What the ego assumes each agent wants (inputs of the agent reward model).

    Fields:
        speed: (B, N) desired speed v̄ [m/s].
        path:  (B, N, T, 2) the agent's reference positions x̄^i(t) [m], e.g.
            its current lane's centre line advanced at its current speed.
    """

    speed: Tensor
    path: Tensor

    def validate(self, num_agents: Optional[int] = None, horizon: Optional[int] = None,
                 batch_size: Optional[int] = None) -> "AgentReference":
        _check_tensor("speed", self.speed, 2, floating=True)
        _check_tensor("path", self.path, 4, (2,), floating=True)
        check_consistent({"speed": self.speed, "path": self.path})
        B, N = self.speed.shape
        if batch_size is not None and B != batch_size:
            raise ValueError(f"agents.speed: expected batch {batch_size} (the ego's), got shape {_shape(self.speed)}")
        if tuple(self.path.shape[:2]) != (B, N):
            raise ValueError(f"path: expected leading dims {(B, N)}, got {_shape(self.path)}")
        if num_agents is not None and N != num_agents:
            raise ValueError(f"speed: expected {num_agents} agents, got shape {_shape(self.speed)}")
        if horizon is not None and self.path.shape[2] != horizon:
            raise ValueError(f"path: expected horizon {horizon}, got shape {_shape(self.path)}")
        _check_finite("speed", self.speed)
        _check_finite("path", self.path)
        _check_magnitude("speed", self.speed)
        _check_magnitude("path", self.path)
        return self


@dataclass(frozen=True)
class ParticleBelief(_Batch):
    """Particle belief over each agent's behaviour parameters φ.

    Fields:
        particles:   (B, N, M, D) particle values φ_m.
        log_weights: (B, N, M) normalised log-weights (logsumexp over M is 0).
    """

    particles: Tensor
    log_weights: Tensor

    @property
    def num_particles(self) -> int:
        return self.particles.shape[2]

    @property
    def dim(self) -> int:
        return self.particles.shape[3]

    def validate(self, dim: Optional[int] = None) -> "ParticleBelief":
        """``dim``: the behaviour dimension D the model expects (None: any)."""
        _check_tensor("particles", self.particles, 4, floating=True)
        B, N, M, D = self.particles.shape
        if dim is not None and D != dim:
            raise ValueError(f"particles: expected D = {dim} behaviour weights per particle (the reward model's "
                             f"features), got shape {_shape(self.particles)}")
        if M < 1:
            raise ValueError(f"particles: expected at least one particle, got shape {_shape(self.particles)}")
        _check_tensor("log_weights", self.log_weights, 3, floating=True)
        check_consistent({"particles": self.particles, "log_weights": self.log_weights})
        if tuple(self.log_weights.shape) != (B, N, M):
            raise ValueError(f"log_weights: expected shape {(B, N, M)}, got {_shape(self.log_weights)}")
        _check_finite("particles", self.particles)
        if bool(torch.isnan(self.log_weights).any()) or bool(torch.isposinf(self.log_weights).any()):
            raise ValueError("log_weights: NaN or +Inf present")
        lse = torch.logsumexp(self.log_weights, dim=-1)
        off = (lse.abs() > PROB_ATOL) | ~torch.isfinite(lse)
        if bool(off.any()):
            idx = tuple(int(i) for i in off.nonzero()[0])
            raise ValueError(
                f"log_weights: not normalised at (scene, agent) {idx}: logsumexp = {lse[idx].item():.6g}"
            )
        return self
