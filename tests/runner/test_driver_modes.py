"""The planner's mode probabilities from the drivers' own model, per candidate
reference (torchprobe/runner/driver_modes.py)."""
import numpy as np
import pytest
import torch

from torchprobe.config import PHI_AGGRESSIVE_MC, PHI_DEFENSIVE, BeliefConfig, DriverConfig, PlannerConfig
from torchprobe.driver_model import driver_features
from torchprobe.envs import make_env
from torchprobe.envs.observe import HistoryBuffer, observe, stack_observations
from torchprobe.runner.closed_loop import to_observation
from torchprobe.runner.driver_modes import driver_mode_probs, resample_path
from torchprobe.types import GaussianMixture, ParticleBelief

DT, T = 0.1, 25
ACC = (-1.5, 0.0, 1.5)  # the modes: yield, hold, close up


def _observation(scene: str):
    env = make_env(scene)
    env.reset(seed=0)
    u = env.unwrapped
    obs = to_observation(stack_observations([observe(u, HistoryBuffer(len(u.agents), 10))]), dtype=torch.float64)
    v_bar = float(u.scene.v_bar)
    env.close()
    return obs, v_bar


def _speed_modes(obs) -> GaussianMixture:
    """Constant-acceleration modes along +x from each agent's state (the scenes' lanes run along x)."""
    cur = obs.current  # (B, N, 4)
    B, N, _ = cur.shape
    t = DT * torch.arange(1, T + 1, dtype=torch.float64)
    acc = torch.tensor(ACC, dtype=torch.float64)
    v = cur[..., 3, None, None]
    dx = (v * t + 0.5 * acc[:, None] * t * t).clamp_min(0.0)  # no reversing within 2.5 s here
    means = torch.stack([cur[..., 0, None, None] + dx, cur[..., 1, None, None].expand(B, N, 3, T)], -1)
    covs = 0.1 * torch.eye(2, dtype=torch.float64).expand(B, N, 3, T, 2, 2).clone()
    return GaussianMixture(means, covs, torch.full((B, N, 3), 1 / 3, dtype=torch.float64), obs.agent_mask.clone())


def _belief(N: int, weights) -> ParticleBelief:
    """Two particles per agent, one at each type's mean, weights (aggressive, defensive)."""
    phi = torch.tensor([PHI_AGGRESSIVE_MC, PHI_DEFENSIVE], dtype=torch.float64).expand(1, N, 2, 3).clone()
    w = torch.tensor(weights, dtype=torch.float64).log().expand(1, N, 2).clone()
    return ParticleBelief(phi, w)


def _ego_paths(obs, lateral_speeds):
    """(1, C, T, 2): the ego at its speed along x, and at each lateral speed [m/s] across."""
    x0, y0, _, v = obs.ego[0].tolist()
    t = DT * torch.arange(1, T + 1, dtype=torch.float64)
    return torch.stack([torch.stack([x0 + v * t, y0 + vy * t], -1) for vy in lateral_speeds])[None]


def test_resample_path_is_exact_on_a_straight_path_and_holds_its_last_velocity():
    start = torch.tensor([1.0, -2.0], dtype=torch.float64)
    vel = torch.tensor([3.0, 0.5], dtype=torch.float64)
    t = DT * torch.arange(1, T + 1, dtype=torch.float64)
    path = start + t[:, None] * vel
    times = torch.tensor([0.05, 0.1, 0.73, 2.5, 2.9, 3.0], dtype=torch.float64)
    torch.testing.assert_close(resample_path(start, path, DT, times), start + times[:, None] * vel)


def test_paths_at_constant_velocity_give_the_drivers_own_features():
    rng = np.random.default_rng(0)
    cfg = DriverConfig()
    N, J = 4, 3
    state = np.column_stack([rng.uniform(0, 50, N), rng.uniform(-0.5, 0.5, N), rng.uniform(3, 8, N)])
    others = np.concatenate([rng.uniform(0, 50, (N, J, 1)), rng.uniform(-5, 5, (N, J, 1)), rng.uniform(2, 8, (N, J, 1)),
                             rng.uniform(-1, 1, (N, J, 1))], -1)
    mask = rng.uniform(size=(N, J)) > 0.2
    tau = cfg.dt * np.arange(1, cfg.steps + 1)
    paths = np.stack([others[..., 0:1] + others[..., 2:3] * tau, others[..., 1:2] + others[..., 3:4] * tau], -1)
    f0, m0 = driver_features(state, others, mask, cfg, np.full(N, 6.0))
    f1, m1 = driver_features(state, others, mask, cfg, np.full(N, 6.0), paths=paths)
    np.testing.assert_allclose(f1, f0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(m1, m0, rtol=0, atol=1e-9)


def _reference(obs, belief, pred, ego_paths, v_bar, cfg: BeliefConfig):
    """p̃ written out agent by agent, candidate by candidate, on straight lanes along x."""
    from torchprobe.runner.driver_likelihood import lane_snapshot
    dc = cfg.driver
    snap = lane_snapshot(obs)
    B, C = ego_paths.shape[:2]
    N, K = pred.num_agents, pred.num_modes
    tau = dc.dt * np.arange(1, dc.steps + 1)
    acc = np.asarray(dc.candidates)
    ego0 = obs.ego[0, :2].numpy()
    w = torch.softmax(belief.log_weights[0], -1).numpy()
    out = np.zeros((C, N, K))
    for c in range(C):
        path = ego_paths[0, c].numpy()
        vel = (path[-1] - path[-2]) / DT  # the candidates here are straight lines: exact at every τ
        ego_tau = ego0 + tau[:, None] * vel
        for n in range(N):
            others = snap.others[0, n].numpy()  # (J, 4), the ego first
            paths = np.stack([others[:, 0:1] + others[:, 2:3] * tau, others[:, 1:2] + others[:, 3:4] * tau], -1)
            # the ego in agent n's frame: lanes along +x, so s and l move with x and y
            paths[0, :, 0] = others[0, 0] + (ego_tau[:, 0] - ego0[0])
            paths[0, :, 1] = others[0, 1] + (ego_tau[:, 1] - ego0[1])
            f, m = driver_features(snap.state[0, n:n + 1].numpy(), others[None], snap.others_mask[0, n:n + 1].numpy(),
                                   dc, np.array([v_bar]), paths=paths[None])
            v0 = float(snap.state[0, n, 2])
            means = pred.means[0, n].numpy()  # (K, T, 2)
            step = np.linalg.norm(np.diff(means, axis=1), axis=-1) / DT
            v_k = np.concatenate([step[:, :1], step], axis=1)  # (K, T)
            t = DT * np.arange(1, T + 1)
            for mi, phi in enumerate(belief.particles[0, n].numpy()):
                r = cfg.driver_rationality * f[0] @ phi
                r = np.where(m[0] >= 0, r, -np.inf)
                p = np.exp(r - r.max())
                p /= p.sum()
                for ai, a in enumerate(acc):
                    v_a = np.clip(v0 + a * t, 0.0, dc.max_speed)
                    k = int(np.argmin([np.abs(v_k[j] - v_a).sum() for j in range(K)]))
                    out[c, n, k] += w[n, mi] * p[ai]
    eps = cfg.driver_prediction_share
    return (1 - eps) * out + eps * pred.probs[0].numpy()[None]


def test_driver_mode_probs_equal_a_written_out_reference():
    obs, v_bar = _observation("A.2")
    N = obs.current.shape[1]
    cfg = BeliefConfig(prior="types", observation="driver")
    belief = _belief(N, (0.3, 0.7))
    pred = _speed_modes(obs)
    paths = _ego_paths(obs, (0.0, 0.8))
    got = driver_mode_probs(obs, belief, pred, paths, DT, torch.full((1, N), v_bar, dtype=torch.float64), cfg)
    assert got.shape == (1, 2, N, 3)
    np.testing.assert_allclose(got[0].numpy(), _reference(obs, belief, pred, paths, v_bar, cfg), rtol=0, atol=1e-9)


def test_a_defensive_driver_yields_to_a_candidate_that_noses_in_and_an_aggressive_one_does_not():
    # A.2 at the start: the defensive middle driver is just behind the ego, in the next lane
    obs, v_bar = _observation("A.2")
    N = obs.current.shape[1]
    cfg = BeliefConfig(prior="types", observation="driver")
    pred = _speed_modes(obs)
    paths = _ego_paths(obs, (0.0, 1.2))  # stay in lane / nose in towards the target lane (y = 4)
    vb = torch.full((1, N), v_bar, dtype=torch.float64)
    middle = 1
    defensive = driver_mode_probs(obs, _belief(N, (1e-9, 1.0)), pred, paths, DT, vb, cfg)[0, :, middle]
    aggressive = driver_mode_probs(obs, _belief(N, (1.0, 1e-9)), pred, paths, DT, vb, cfg)[0, :, middle]
    stay, nose = 0, 1
    assert float(defensive[nose, 0]) > float(defensive[stay, 0]) + 0.5  # yields to the ego nosing in
    share = cfg.driver_prediction_share / 3  # the predictor's uniform p_k here
    assert float(aggressive[nose, 0]) < share + 0.05 and float(aggressive[stay, 0]) < share + 0.05  # never yields
    torch.testing.assert_close(defensive.sum(-1), torch.ones(2, dtype=torch.float64))
    # however sure the belief, a mode the predictor finds likely keeps its share and stays guarded
    holding = GaussianMixture(pred.means, pred.covs, torch.tensor([0.05, 0.9, 0.05], dtype=torch.float64).expand(1, N, 3),
                              pred.mask)
    sure = driver_mode_probs(obs, _belief(N, (1e-9, 1.0)), holding, paths, DT, vb, cfg)[0, nose, middle]
    assert float(sure[0]) > 0.9 and float(sure[1]) >= PlannerConfig().safety.prob_floor


def test_padding_agents_keep_the_predicted_probabilities():
    obs, v_bar = _observation("A.2")
    N = obs.current.shape[1]
    pred = _speed_modes(obs)
    probs = torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64).expand(1, N, 3).clone()
    mask = pred.mask.clone()
    mask[0, 2] = False
    pred = GaussianMixture(pred.means, pred.covs, probs, mask)
    got = driver_mode_probs(obs, _belief(N, (0.5, 0.5)), pred, _ego_paths(obs, (0.0,)), DT,
                            torch.full((1, N), v_bar, dtype=torch.float64), BeliefConfig(prior="types",
                                                                                       observation="driver"))
    torch.testing.assert_close(got[0, 0, 2], probs[0, 2])
    assert torch.isfinite(got).all()
