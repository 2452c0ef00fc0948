"""Train the learned predictor on recorded trajectories (``torchprobe predictors train``).

The data set is the ``.npz`` written by :mod:`torchprobe.predictors.recording`:
one sample per (episode, step, agent) with

    history (S, H, 4), history_mask (S, H), lane_points (S, 3, P, 2), lane_mask (S, 3),
    future (S, T, 2) world positions, future_mask (S, T), episode (S,),
    ego (S, 4), scene_agents (S, N, 4), scene_agent_mask (S, N), agent (S,)

Episodes are split into train and validation sets by episode id (never by
sample, so no validation episode is seen in training). Loss: the mixture NLL of
the true future per valid step plus a winner-takes-all term
(:func:`~torchprobe.predictors.learned_model.training_loss`). Logged to
TensorBoard (``predictor/train_loss``, ``predictor/val_nll``,
``predictor/val_min_ade``, ``predictor/val_min_fde``, ``predictor/lr``); the
checkpoint kept is the one of the best validation minADE epoch.
"""
from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..config import CheckedConfig, ConfigError
from .learned_model import (ModelConfig, TrajectoryMLP, build_features, mixture_nll, nearest_others,
                            save_checkpoint, to_agent_frame, training_loss)

Tensor = torch.Tensor


@dataclass(frozen=True)
class TrainConfig(CheckedConfig):
    """Training hyperparameters."""

    epochs: int = 30
    batch_size: int = 512
    lr: float = 2e-3  # AdamW, cosine-decayed to 5 % over the run
    weight_decay: float = 1e-4
    val_fraction: float = 0.15  # fraction of episodes held out
    seed: int = 0
    threads: int = 2  # torch CPU threads
    hidden: int = 256
    neighbours: int = 2  # M nearest other agents fed to the network
    wta_weight: float = 1.0  # weight of the winner-takes-all term (0: mixture NLL only)

    def check(self, path: str) -> None:
        for name in ("epochs", "batch_size", "threads", "hidden"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{path}.{name}: expected an integer >= 1, got {getattr(self, name)}")
        for name in ("seed", "neighbours"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{path}.{name}: expected an integer >= 0, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ConfigError(f"{path}.lr: expected a value > 0, got {self.lr}")
        for name in ("weight_decay", "wta_weight"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{path}.{name}: expected a value >= 0, got {getattr(self, name)}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"{path}.val_fraction: expected a fraction in (0, 1), got {self.val_fraction}")


def load_dataset(path: str | Path) -> dict[str, np.ndarray]:
    from .recording import load_recording

    return load_recording(path, require=("history", "history_mask", "lane_points", "lane_mask", "future",
                                         "future_mask", "episode"))


def split_episodes(episode: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Boolean train / validation masks over samples, split by whole episodes."""
    ids = np.unique(episode)
    rng = np.random.default_rng(seed)
    rng.shuffle(ids)
    n_val = max(1, int(round(len(ids) * val_fraction))) if len(ids) > 1 else 0
    val = np.isin(episode, ids[:n_val])
    return ~val, val


def sample_context(data: dict[str, np.ndarray], neighbours: int) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """ego (S, 4), the nearest other agents (S, M, 4) and their mask (S, M) of every
    sample, as :class:`~torchprobe.predictors.learned.LearnedPredictor` computes them
    from a scene observation (None where the recording lacks them)."""
    ego = torch.as_tensor(data["ego"], dtype=torch.float32) if "ego" in data else None
    if neighbours == 0 or "scene_agents" not in data:
        return ego, None, None
    scene = torch.as_tensor(data["scene_agents"], dtype=torch.float32)  # (S, N, 4)
    valid = torch.as_tensor(data["scene_agent_mask"], dtype=torch.bool).clone()
    slot = torch.as_tensor(data["agent"], dtype=torch.long)
    valid[torch.arange(len(slot)), slot] = False  # not itself
    pos = torch.as_tensor(data["history"][:, -1, :2], dtype=torch.float32)
    others, omask = nearest_others(pos, scene, valid, neighbours)
    return ego, others, omask


def prepare_tensors(data: dict[str, np.ndarray], cfg: ModelConfig) -> dict[str, Tensor]:
    """Features, constant-velocity offsets and agent-frame futures for every sample."""
    hist = torch.as_tensor(data["history"], dtype=torch.float32)
    hmask = torch.as_tensor(data["history_mask"], dtype=torch.bool)
    lanes = torch.as_tensor(data["lane_points"], dtype=torch.float32)
    lmask = torch.as_tensor(data["lane_mask"], dtype=torch.bool)
    ego, others, omask = sample_context(data, cfg.neighbours)
    feats, cv = build_features(hist, hmask, lanes, lmask, cfg, ego, others, omask)
    now = hist[:, -1]
    fut = to_agent_frame(torch.as_tensor(data["future"], dtype=torch.float32), now[:, :2], now[:, 2])
    return {"features": feats, "cv": cv, "future": fut,
            "future_mask": torch.as_tensor(data["future_mask"], dtype=torch.bool)}


def displacement_errors(traj: Tensor, future: Tensor, future_mask: Tensor) -> tuple[Tensor, Tensor]:
    """minADE, minFDE over modes per sample (using the last valid step for FDE). -> (S,), (S,)"""
    err = (traj[..., :2] - future[:, None]).norm(dim=-1)  # (S, K, T)
    m = future_mask[:, None].to(err.dtype)
    ade = (err * m).sum(-1) / m.sum(-1).clamp_min(1)
    T = future_mask.shape[-1]
    last = T - 1 - future_mask.flip(-1).long().argmax(-1)  # index of the last valid step
    fde = err.gather(-1, last[:, None, None].expand(-1, err.shape[1], 1))[..., 0]
    return ade.min(-1).values, fde.min(-1).values


def train(dataset: str | Path, out: str | Path, cfg: TrainConfig = TrainConfig(), logdir: str | Path | None = None,
          progress: bool = True) -> dict:
    """Train and write a checkpoint (the best validation-minADE epoch); returns its metrics.

    Deterministic for a given data set, config and thread count.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    data = load_dataset(dataset)
    H, T = data["history"].shape[1], data["future"].shape[1]
    P = data["lane_points"].shape[2]
    mcfg = ModelConfig(horizon=T, history=H, lane_points=P, hidden=cfg.hidden, dt=float(data.get("dt", 0.1)),
                       neighbours=cfg.neighbours)
    tensors = prepare_tensors(data, mcfg)
    tr, va = split_episodes(data["episode"], cfg.val_fraction, cfg.seed)
    tr_idx, va_idx = torch.as_tensor(np.nonzero(tr)[0]), torch.as_tensor(np.nonzero(va)[0])
    model = TrajectoryMLP(mcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, (len(tr_idx) + cfg.batch_size - 1) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs * steps_per_epoch, eta_min=cfg.lr * 0.05)
    writer = SummaryWriter(str(logdir)) if logdir else None
    if writer:
        writer.add_text("predictor/config", str({**asdict(cfg), **{"model": asdict(mcfg)}, "dataset": str(dataset)}))
    g = torch.Generator().manual_seed(cfg.seed)
    metrics: dict = {}
    best: dict = {}
    best_state = None
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.epochs * steps_per_epoch, desc="train", disable=not progress, unit="batch")
    step = 0
    for epoch in range(cfg.epochs):
        model.train()
        perm = tr_idx[torch.randperm(len(tr_idx), generator=g)]
        total, total_nll = 0.0, 0.0
        for i in range(0, len(perm), cfg.batch_size):
            b = perm[i:i + cfg.batch_size]
            traj, logits = model(tensors["features"][b], tensors["cv"][b])
            loss, nll = training_loss(traj, logits, tensors["future"][b], tensors["future_mask"][b], cfg.wta_weight)
            loss = loss.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            sched.step()
            total += loss.item() * len(b)
            total_nll += nll.mean().item() * len(b)
            if writer and step % 10 == 0:
                writer.add_scalar("predictor/train_loss", loss.item(), step)
                writer.add_scalar("predictor/lr", sched.get_last_lr()[0], step)
            step += 1
            bar.update(1)
        metrics = {"epoch": epoch + 1, "train_loss": total / max(1, len(perm)),
                   "train_nll": total_nll / max(1, len(perm))}
        if writer:
            writer.add_scalar("predictor/train_nll_epoch", metrics["train_nll"], epoch + 1)
        if len(va_idx):
            metrics.update(evaluate(model, tensors, va_idx))
            if writer:
                for k in ("val_nll", "val_min_ade", "val_min_fde", "val_miss_rate"):
                    writer.add_scalar(f"predictor/{k}", metrics[k], epoch + 1)
            if not best or metrics["val_min_ade"] < best["val_min_ade"]:
                best, best_state = dict(metrics), copy.deepcopy(model.state_dict())
        bar.set_postfix(epoch=epoch + 1, loss=f"{metrics['train_loss']:.3f}",
                        val_nll=f"{metrics.get('val_nll', float('nan')):.3f}",
                        val_ade=f"{metrics.get('val_min_ade', float('nan')):.3f}")
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
        metrics = best
    metrics["train_seconds"] = time.perf_counter() - t0
    metrics["train_samples"] = int(len(tr_idx))
    metrics["val_samples"] = int(len(va_idx))
    metrics["train_episodes"] = int(len(np.unique(data["episode"][tr])))
    metrics["val_episodes"] = int(len(np.unique(data["episode"][va])))
    save_checkpoint(out, model, extra={"metrics": {k: float(v) for k, v in metrics.items()},
                                       "train_config": asdict(cfg),
                                       "dataset": str(Path(dataset).name),
                                       "dataset_seed": int(data["seed"]) if "seed" in data else -1})
    if writer:
        writer.close()
    return metrics


@torch.no_grad()
def evaluate(model: TrajectoryMLP, tensors: dict[str, Tensor], idx: Tensor, chunk: int = 8192) -> dict:
    """Validation metrics: NLL [nats per valid step], minADE, minFDE [m], miss rate (minFDE > 2 m)."""
    model.eval()
    nlls, ades, fdes = [], [], []
    for i in range(0, len(idx), chunk):
        b = idx[i:i + chunk]
        traj, logits = model(tensors["features"][b], tensors["cv"][b])
        fm = tensors["future_mask"][b]
        nlls.append(mixture_nll(traj, logits, tensors["future"][b], fm) / fm.sum(-1).clamp_min(1))
        ade, fde = displacement_errors(traj, tensors["future"][b], fm)
        ades.append(ade)
        fdes.append(fde)
    nll, ade, fde = torch.cat(nlls), torch.cat(ades), torch.cat(fdes)
    return {"val_nll": nll.mean().item(), "val_min_ade": ade.mean().item(), "val_min_fde": fde.mean().item(),
            "val_miss_rate": (fde > 2.0).float().mean().item()}
