"""The belief's reward model fitted to recorded updates (``torchprobe behaviour``).

The ego's model of a driver (:mod:`torchprobe.behaviour`) is not the drivers' own
(:mod:`torchprobe.driver_model`): another distance cap, horizon and features. Its
free parameters (rationality λ, distance cap d_max, and scales of the speed and
lane features; the distance feature's scale is 1, λ carries the common one) are
fitted here by maximum likelihood on what the filter scored in closed loop:

    max_θ Σ_(episode, step, agent) log Σ_k p̂_k(φ_true; θ) N_k

each update's parts recorded by :func:`record_updates` (:mod:`.update_inputs`)
with the driver's true φ, which the simulator knows. The fitted θ is for the
belief's update (``loop.belief.update_model``); the planner's information term
and mode probabilities keep ``planner.objective.behaviour``.

:func:`type_scores` measures what a fit buys the estimator offline: each driver's
log-likelihood ratio of the two types' mean φ summed over its updates, read as
P(defensive) at its last update (classified, Brier). The closed-loop figures come
from ``torchprobe eval`` with the fitted ``--set`` lines.

Shapes: S recorded updates (one agent at one step), K modes, T steps, D = 3.
"""
from __future__ import annotations

import dataclasses
import math
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..config import BehaviourConfig, BeliefConfig, PlannerConfig
from .config import LoopConfig
from .update_inputs import UpdateInputs, update_log_likelihood

FORMAT = "torchprobe.update_recording"
VERSION = 1
#: What a fit may free: λ, d_max, and the speed and lane features' scales.
PARAMETERS = ("rationality", "distance_cap", "speed_scale", "lane_scale")
_ARRAYS = ("distances", "speed", "lane", "log_probs", "log_obs", "phi", "defensive", "episode", "step", "agent")


@dataclass
class UpdateRecord:
    """Recorded belief updates, one row per (episode, step, agent) updated.

    Fields:
        distances: (S, K, T) [m]; speed, lane, log_probs, log_obs: (S, K) (the
            :class:`~.update_inputs.UpdateInputs` of each update);
        phi: (S, 3) the driver's true φ; defensive: (S,) bool its true type;
        episode, step, agent: (S,) int the episode's seed, control step, slot;
        scene, planner: names; dt: [s] control step.
    """

    distances: np.ndarray
    speed: np.ndarray
    lane: np.ndarray
    log_probs: np.ndarray
    log_obs: np.ndarray
    phi: np.ndarray
    defensive: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    agent: np.ndarray
    scene: str = ""
    planner: str = ""
    dt: float = 0.1

    def __len__(self) -> int:
        return int(self.distances.shape[0])

    def validate(self) -> "UpdateRecord":
        """Shapes agree and values are usable; raises ValueError naming the field."""
        if self.distances.ndim != 3:
            raise ValueError(f"distances: expected (S, K, T), got shape {self.distances.shape}")
        S, K, _ = self.distances.shape
        for name in ("speed", "lane", "log_probs", "log_obs"):
            if getattr(self, name).shape != (S, K):
                raise ValueError(f"{name}: expected shape {(S, K)}, got {getattr(self, name).shape}")
        if self.phi.shape != (S, 3):
            raise ValueError(f"phi: expected shape {(S, 3)}, got {self.phi.shape}")
        for name in ("defensive", "episode", "step", "agent"):
            if getattr(self, name).shape != (S,):
                raise ValueError(f"{name}: expected shape {(S,)}, got {getattr(self, name).shape}")
        for name in ("distances", "speed", "lane", "log_obs", "phi"):
            a = getattr(self, name)
            if not np.isfinite(a).all():
                raise ValueError(f"{name}: {int((~np.isfinite(a)).sum())} values are not finite")
        if np.isnan(self.log_probs).any() or (self.log_probs > 1e-6).any():
            raise ValueError("log_probs: expected log-probabilities (<= 0, -inf allowed), got NaN or values above 0")
        if not np.isfinite(self.log_probs).any(-1).all():
            raise ValueError("log_probs: a row has no mode with a positive probability")
        if (self.distances < 0).any():
            raise ValueError("distances: expected values >= 0, got negative ones")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"dt: expected a positive step, got {self.dt}")
        return self

    def take(self, rows: np.ndarray) -> "UpdateRecord":
        """The record of ``rows`` (a bool mask or indices)."""
        return dataclasses.replace(self, **{k: getattr(self, k)[rows] for k in _ARRAYS})

    def inputs(self, dtype=torch.float64) -> tuple[UpdateInputs, torch.Tensor]:
        """The updates as (S, 1, ...) :class:`UpdateInputs` and the true φ as one
        particle each, (S, 1, 1, 3)."""
        t = {k: torch.as_tensor(getattr(self, k), dtype=dtype)[:, None]
             for k in ("distances", "speed", "lane", "log_probs", "log_obs")}
        return UpdateInputs(**t), torch.as_tensor(self.phi, dtype=dtype)[:, None, None]

    def split(self, val_fraction: float, seed: int = 0) -> tuple["UpdateRecord", "UpdateRecord"]:
        """(train, held out) by episode: ``val_fraction`` of the episodes, drawn with ``seed``."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction: expected a value in (0, 1), got {val_fraction}")
        ids = np.unique(self.episode)
        if len(ids) < 2:
            raise ValueError(f"episode: a split needs at least 2 episodes, got {len(ids)}")
        n_val = min(max(1, int(round(val_fraction * len(ids)))), len(ids) - 1)
        held = np.random.default_rng(seed).permutation(ids)[:n_val]
        out = np.isin(self.episode, held)
        return self.take(~out), self.take(out)

    def save(self, path: str | Path) -> None:
        """One ``.npz`` (no pickles)."""
        self.validate()
        np.savez_compressed(path, format=FORMAT, version=VERSION, scene=self.scene, planner=self.planner,
                            dt=self.dt, **{k: getattr(self, k) for k in _ARRAYS})

    @classmethod
    def load(cls, path: str | Path) -> "UpdateRecord":
        """Read a file :meth:`save` wrote; ValueError for anything else."""
        try:
            z = np.load(path, allow_pickle=False)
        except (ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not an update recording (a single array, not an .npz)")
        with z:
            if "format" not in z.files or str(z["format"]) != FORMAT:
                raise ValueError(f"{path}: not an update recording (expected format {FORMAT!r})")
            if int(z["version"]) != VERSION:
                raise ValueError(f"{path}: version {int(z['version'])}, this torchprobe reads {VERSION}")
            missing = [k for k in _ARRAYS if k not in z.files]
            if missing:
                raise ValueError(f"{path}: missing arrays {missing}")
            rec = cls(**{k: z[k] for k in _ARRAYS}, scene=str(z["scene"]), planner=str(z["planner"]),
                      dt=float(z["dt"]))
        return rec.validate()


def record_updates(scene: str, planner_cfg: PlannerConfig, seeds: Sequence[int], loop: Optional[LoopConfig] = None,
                   batch_size: int = 25, max_steps: Optional[int] = None, progress=None) -> UpdateRecord:
    """Run ``scene`` in closed loop on ``seeds`` (``batch_size`` episodes a batch, at
    most ``max_steps`` steps each) and keep every belief update's parts with the
    drivers' true φ. ``progress``: called with the number of episodes done."""
    from .closed_loop import ClosedLoop

    loop = loop or LoopConfig()
    if loop.belief.observation == "driver":
        raise ValueError("loop.belief.observation: 'driver' scores the drivers' own model, which has nothing to fit "
                         "here; use 'speed_modes' or 'prediction'")
    rows: list[dict] = []
    ids: list[int] = []
    seeds = [int(s) for s in seeds]
    for k in range(0, len(seeds), batch_size):
        chunk = seeds[k:k + batch_size]
        runner = ClosedLoop(scene, planner_cfg, loop, record=False, log_updates=True)
        runner.run(chunk, max_steps)
        for seed, log in zip(chunk, runner.update_log()):
            rows.extend(log)
            ids.extend([seed] * len(log))
        if progress is not None:
            progress(k + len(chunk))
    if not rows:
        raise ValueError(f"scene {scene!r}: no belief update was recorded (no agents with types?)")
    stack = {k: np.stack([r[k] for r in rows]) for k in ("distances", "speed", "lane", "log_probs", "log_obs", "phi")}
    return UpdateRecord(
        **{k: v.astype(np.float64 if k == "phi" else np.float32) for k, v in stack.items()},
        defensive=np.array([r["defensive"] for r in rows], dtype=bool), episode=np.array(ids, dtype=np.int64),
        step=np.array([r["step"] for r in rows], dtype=np.int64), agent=np.array([r["agent"] for r in rows],
                                                                               dtype=np.int64),
        scene=scene, planner=planner_cfg.name, dt=planner_cfg.effective_objective().dt).validate()


@dataclass(frozen=True)
class ModelParams:
    """λ, d_max [m] and the speed and lane features' scales of the update's model."""

    rationality: float
    distance_cap: float
    speed_scale: float = 1.0
    lane_scale: float = 1.0

    def __post_init__(self) -> None:
        for name, value in dataclasses.asdict(self).items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ModelParams.{name}: expected a positive finite value, got {value}")

    @classmethod
    def of(cls, behaviour: BehaviourConfig, belief: Optional[BeliefConfig] = None) -> "ModelParams":
        """What the filter uses with these configs (``belief.update_model`` over ``behaviour``)."""
        lam, cap, (s1, _, s3) = (belief or BeliefConfig()).update_model.resolve(behaviour)
        return cls(lam, cap, s1, s3)

    def log_likelihood(self, inputs: UpdateInputs, particles: torch.Tensor) -> torch.Tensor:
        """:func:`update_log_likelihood` under these parameters, (S, 1, M)."""
        return update_log_likelihood(inputs, particles, self.rationality, self.distance_cap,
                                     (self.speed_scale, 1.0, self.lane_scale))

    def set_lines(self) -> list[str]:
        """The ``--set`` overrides that make ``torchprobe eval`` / ``run`` use this model in the update."""
        m = "loop.belief.update_model"
        return [f"{m}.rationality={self.rationality:.4g}", f"{m}.distance_cap={self.distance_cap:.4g}",
                f"{m}.feature_scales=[{self.speed_scale:.4g},1,{self.lane_scale:.4g}]"]


def mean_log_likelihood(record: UpdateRecord, params: ModelParams) -> float:
    """The mean log-likelihood per update [nats] of ``record`` under ``params``, true φ."""
    inputs, phi = record.inputs()
    with torch.no_grad():
        return float(params.log_likelihood(inputs, phi).mean())


@dataclass(frozen=True)
class FitResult:
    """The fitted parameters, the start, the mean log-likelihood per update of each on
    the training updates, the optimiser's iteration count, and the free parameters
    that ended at a bound (the data want them beyond it: a feature the model would
    rather drop ends at the lower one)."""

    params: ModelParams
    start: ModelParams
    train_ll: float
    start_train_ll: float
    iterations: int
    seconds: float
    at_bound: tuple[str, ...] = ()


def fit(record: UpdateRecord, start: ModelParams, free: Sequence[str] = PARAMETERS, max_iter: int = 200,
        bounds: tuple[float, float] = (1e-3, 1e3)) -> FitResult:
    """Maximum likelihood of the free parameters (log-parametrised, L-BFGS, float64),
    the others held at ``start``'s; each kept within ``bounds``."""
    unknown = [f for f in free if f not in PARAMETERS]
    if unknown or not free:
        raise ValueError(f"free: expected a non-empty subset of {PARAMETERS}, got {tuple(free)}")
    t0 = time.perf_counter()
    inputs, phi = record.inputs()
    base = dataclasses.asdict(start)
    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    logs = {k: torch.tensor(math.log(base[k]), dtype=torch.float64, requires_grad=True) for k in free}
    opt = torch.optim.LBFGS(list(logs.values()), lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-9, tolerance_change=1e-12)

    def values():
        return {k: (torch.exp(logs[k].clamp(lo, hi)) if k in logs else base[k]) for k in PARAMETERS}

    def closure():
        opt.zero_grad()
        v = values()
        loss = -update_log_likelihood(inputs, phi, v["rationality"], v["distance_cap"],
                                      (v["speed_scale"], 1.0, v["lane_scale"])).mean()
        loss.backward()
        return loss

    opt.step(closure)
    fitted = ModelParams(**{k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in values().items()})
    state = opt.state[next(iter(logs.values()))]
    edge = tuple(k for k in free if not lo + 1e-6 < float(logs[k].detach()) < hi - 1e-6)
    return FitResult(params=fitted, start=start, train_ll=mean_log_likelihood(record, fitted),
                     start_train_ll=mean_log_likelihood(record, start), iterations=int(state.get("n_iter", 0)),
                     seconds=time.perf_counter() - t0, at_bound=edge)


def type_scores(record: UpdateRecord, params: ModelParams, type_means: Sequence[Sequence[float]]) -> dict:
    """Offline: how well ``params`` tell the drivers' types apart.

    For each driver (episode, agent), the log-likelihood ratio of the defensive over
    the aggressive type's mean φ (``type_means`` = (aggressive, defensive)), summed
    over its updates, as P(defensive) = sigmoid(sum) at its last update (even
    prior, no switch). Returns drivers, classified [%] (P on the true type's side
    of 1/2), brier and log_loss of P(defensive), against each driver's last true type.
    """
    if len(type_means) != 2:
        raise ValueError(f"type_means: expected (aggressive, defensive), got {len(type_means)} types")
    inputs, _ = record.inputs()
    S = len(record)
    with torch.no_grad():
        ll = [params.log_likelihood(inputs, torch.tensor(m, dtype=torch.float64).expand(S, 1, 1, 3))[:, 0, 0].numpy()
              for m in type_means]
    llr = ll[1] - ll[0]
    drivers, inverse = np.unique(np.stack([record.episode, record.agent], 1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    total = np.bincount(inverse, weights=llr, minlength=len(drivers))
    last = np.zeros(len(drivers), dtype=np.int64)
    np.maximum.at(last, inverse, np.arange(S))
    y = record.defensive[last].astype(float)
    p = 1.0 / (1.0 + np.exp(-np.clip(total, -50, 50)))
    pc = np.clip(p, 1e-6, 1 - 1e-6)
    return {"drivers": int(len(drivers)), "classified": float(100.0 * np.mean((p > 0.5) == (y > 0.5))),
            "brier": float(np.mean((p - y) ** 2)),
            "log_loss": float(-np.mean(y * np.log(pc) + (1 - y) * np.log(1 - pc)))}
