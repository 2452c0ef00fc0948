"""How well the belief reads the drivers' types: the estimator's metrics.

Each step the closed loop turns the belief into P(defensive) per agent, the
posterior mass of φ₂ above the scene's type threshold (the midpoint of the
defensive and aggressive drivers' φ₂, the env's ``type_threshold()``), and keeps it
with the drivers' true type then (a B scene's driver switches type). From the
two, at the merge step (the last step for an episode that does not merge):

- classified [%]: the share of the episode's drivers with P(defensive) on the
  correct side of 1/2;
- brier: mean (P(defensive) - y)², y = 1 for a defensive driver;
- log_loss: mean -log P(the true type), P clipped to [1e-6, 1 - 1e-6];
- time_to_classify [s]: mean over the drivers classified correctly at the merge
  step of the time from which their classification stayed correct until then;
- switch_delay [s]: mean over the drivers that switch type of the time from the
  switch to the first step classified as the new type (a driver never
  classified so counts the time to the episode's end: a lower bound).

Per-episode means, so the tables' intervals are over episodes (the drivers of
one episode are not independent draws). Shapes: S steps (S+1 observations),
n agents, B rows, N slots, M particles.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from ..types import ParticleBelief

Tensor = torch.Tensor

#: P clipped to [EPS, 1 - EPS] in the log-loss (a certain wrong belief costs -log EPS ≈ 13.8).
EPS = 1e-6
ESTIMATOR_KEYS = ("classified", "brier", "log_loss", "time_to_classify", "switch_delay")


def defensive_probability(belief: ParticleBelief, threshold: Tensor | float) -> Tensor:
    """P(φ₂ > threshold) under the belief, (B, N): the normalised weight of the
    particles above ``threshold`` (float or (B,))."""
    thr = torch.as_tensor(threshold, dtype=belief.particles.dtype, device=belief.particles.device)
    thr = thr.reshape(-1, 1, 1) if thr.dim() else thr
    w = torch.softmax(belief.log_weights, dim=-1)
    return (w * (belief.particles[..., 1] > thr).to(w.dtype)).sum(-1)


def estimator_metrics(p_defensive: np.ndarray, defensive: np.ndarray, merge_step: int, dt: float) -> dict:
    """The metrics of the module docstring from P(defensive) (S+1, n) and the true
    types (S+1, n) bool; NaN where undefined (no agents, no switch)."""
    out = dict.fromkeys(ESTIMATOR_KEYS, math.nan)
    typed = _typed(p_defensive, defensive)
    if typed is None:
        return out
    p, y = typed
    k = _merge_index(merge_step, len(p))
    correct = (p > 0.5) == y  # (S+1, n); P = 1/2 exactly counts as wrong
    pk, yk = p[k], y[k]
    out["classified"] = 100.0 * float(correct[k].mean())
    out["brier"] = float(np.mean((pk - yk) ** 2))
    pc = np.clip(np.where(yk, pk, 1.0 - pk), EPS, 1.0 - EPS)
    out["log_loss"] = float(np.mean(-np.log(pc)))
    times = [_stayed_correct_since(correct[: k + 1, i]) * dt for i in range(p.shape[1]) if correct[k, i]]
    out["time_to_classify"] = float(np.mean(times)) if times else math.nan
    delays = [d for i in range(p.shape[1]) if (d := _switch_delay(correct[:, i], y[:, i], dt)) is not None]
    out["switch_delay"] = float(np.mean(delays)) if delays else math.nan
    return out


def _typed(p_defensive, defensive) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(P (S+1, n) float, y (S+1, n) bool), or None where the episode has no typed
    drivers (empty, or the shapes disagree)."""
    p = np.asarray(p_defensive if p_defensive is not None else [], dtype=float)
    y = np.asarray(defensive if defensive is not None else [], dtype=bool)
    return (p, y) if p.ndim == 2 and p.size and p.shape == y.shape else None


def _merge_index(merge_step: Optional[int], steps: int) -> int:
    """The merge step, or the last of ``steps`` observations for an episode that did not merge."""
    m = -1 if merge_step is None else int(merge_step)
    return m if 0 <= m < steps else steps - 1


def _stayed_correct_since(correct: np.ndarray) -> int:
    """The first step of the final run of True in ``correct`` (S+1,), whose last is True."""
    wrong = np.flatnonzero(~correct)
    return int(wrong[-1]) + 1 if wrong.size else 0


def _switch_delay(correct: np.ndarray, truth: np.ndarray, dt: float) -> Optional[float]:
    """Time from the first change of ``truth`` to the first correct step from then
    on (to the end if none); None without a change."""
    change = np.flatnonzero(truth[1:] != truth[:-1])
    if not change.size:
        return None
    s = int(change[0]) + 1
    hit = np.flatnonzero(correct[s:])
    return float(hit[0] if hit.size else len(correct) - s) * dt


# --------------------------------------------------------------------------- over many episodes


def merge_step_pairs(rows) -> tuple[np.ndarray, np.ndarray]:
    """(P(defensive) (k,), the true types (k,)) of every driver of ``rows``
    (results lines or dicts with ``p_defensive``, ``defensive``, ``merge_step``) at
    its episode's merge step (the last step without a merge); rows without
    types are skipped. For the calibration diagram."""
    ps, ys = [], []
    for r in rows:
        typed = _typed(r.get("p_defensive"), r.get("defensive"))
        if typed is None:
            continue
        p, y = typed
        k = _merge_index(r.get("merge_step"), len(p))
        ps.append(p[k])
        ys.append(y[k])
    if not ps:
        return np.zeros(0), np.zeros(0, dtype=bool)
    return np.concatenate(ps), np.concatenate(ys)


def classification_over_time(rows, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times (S,), share classified correctly (S,), drivers counted (S,)): at
    each step, over the drivers of the episodes still running then."""
    pairs = [t for r in rows if (t := _typed(r.get("p_defensive"), r.get("defensive"))) is not None]
    S = max((len(p) for p, _ in pairs), default=0)
    hits, counts = np.zeros(S), np.zeros(S)
    for p, y in pairs:
        hits[: len(p)] += ((p > 0.5) == y).sum(1)
        counts[: len(p)] += p.shape[1]
    share = np.divide(hits, counts, out=np.full(S, np.nan), where=counts > 0)
    return np.arange(S) * dt, share, counts
