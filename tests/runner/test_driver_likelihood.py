"""The belief's observation model "driver": the drivers' own reward model scored
on what the ego observes (torchprobe/runner/driver_likelihood.py)."""
import numpy as np
import pytest
import torch

from torchprobe.config import DriverConfig
from torchprobe.envs import make_env
from torchprobe.envs.observe import HistoryBuffer, observe, stack_observations
from torchprobe.envs.reward_driver import lane_frame
from torchprobe.runner.closed_loop import to_observation
from torchprobe.runner.driver_likelihood import candidate_log_probs, driver_log_likelihood, lane_snapshot

CFG = DriverConfig()
TYPES = torch.tensor([[0.5, 0.3, 0.3], [0.2, 0.6, 0.2]], dtype=torch.float64)


def _episode(seed: int, steps: int):
    """An MC episode with a wandering ego, up to its first crash: (snapshots, speeds after them, true φ (N, 3),
    v̄, the env's lane frames in agent 0's lane of agent 0, the ego, agents 1, 2)."""
    env = make_env("MC")
    env.reset(seed=seed)
    u = env.unwrapped
    hb = HistoryBuffer(len(u.agents), 10)
    rng = np.random.default_rng(seed)
    snaps, speeds, frames = [], [], []
    for t in range(steps + 1):
        o = to_observation(stack_observations([observe(u, hb)]), dtype=torch.float64)
        if t:
            speeds.append(o.current[:, :, 3])
        if t < steps:
            snaps.append(lane_snapshot(o))
            lane = u.road.network.get_lane(u.agents[0].target_lane_index)
            frames.append(np.stack([lane_frame(lane, v) for v in [u.agents[0], u.vehicle, *u.agents[1:]]]))
            env.step(np.array([rng.uniform(-1.0, 1.0), 0.08 * np.sin(t / 8)]))
            if any(v.crashed for v in u.road.vehicles):  # a crashed car brakes whatever it wants: stop there
                snaps.pop()
                frames.pop()
                break
    phi = torch.tensor(np.stack([a.phi for a in u.agents]))
    env.close()
    return snaps, speeds, phi, u.scene.v_bar, frames


@pytest.fixture(scope="module")
def episode():
    return _episode(0, 60)


def test_the_snapshot_is_highway_envs_lane_frame(episode):
    """Independent reference: highway-env's lane.local_coordinates, as the drivers see the road."""
    snaps, _, _, _, frames = episode
    for snap, ref in zip(snaps, frames):
        ours, own = snap.others[0, 0].numpy(), snap.state[0, 0].numpy()  # agent 0's view: the ego, agents 1, 2
        # s from the observed polyline's start, the env's from the lane's: compare s relative to the agent
        assert np.allclose(ours[:, 0] - own[0], ref[1:, 0] - ref[0, 0], atol=1e-6)
        assert np.allclose(ours[:, 1:], ref[1:, 1:], atol=1e-6)
        assert np.allclose(own[1:], ref[0, 1:3], atol=1e-6)
        assert snap.others_mask[0, 0].all() and snap.ok.all()


def test_the_true_phi_reproduces_every_choice_the_drivers_made(episode):
    """From the ego's observation alone, each driver's best candidate under its own φ
    (λ large) is the speed observed one step later, on every step."""
    snaps, speeds, phi, v_bar, _ = episode
    N = phi.shape[0]
    for snap, v_now in zip(snaps, speeds):
        log_p, v_a = candidate_log_probs(snap, phi[None, :, None], torch.full((1, N), v_bar), CFG, 1e4, 0.1)
        best = v_a[0, torch.arange(N), log_p[0, :, 0].argmax(-1)]
        assert torch.allclose(best, v_now[0], atol=1e-6)


def test_the_likelihood_favours_each_drivers_true_type():
    """Data the drivers generated: over an episode, the Bayes factor of the driver's true
    type against the other (the likelihood averaged over 300 draws of each type's φ,
    the MC scenes' spread) favours the true type for every driver that the data says
    anything about, and some do."""
    informative = 0
    g = torch.Generator().manual_seed(0)
    for seed in (0, 1, 2):
        snaps, speeds, phi, v_bar, _ = _episode(seed, 50)
        N = phi.shape[0]
        particles = (TYPES[:, None] + 0.05 * torch.randn(2, 300, 3, generator=g, dtype=torch.float64)).reshape(600, 3)
        particles = particles.clamp(0, 1)[None, None].expand(1, N, 600, 3)
        ll = sum(driver_log_likelihood(s, particles, torch.full((1, N), v_bar), v, CFG, 10.0, 0.02, 0.1)
                 for s, v in zip(snaps, speeds))[0].reshape(N, 2, 300)
        log_evidence = torch.logsumexp(ll, -1)  # (N, 2), up to the same constant
        true = (phi[:, 1] > phi[:, 0]).long()
        log_bf = log_evidence[torch.arange(N), true] - log_evidence[torch.arange(N), 1 - true]
        informative += int((log_bf.abs() > 1.0).sum())
        assert (log_bf > -1.0).all(), (seed, log_bf, phi)
    assert informative >= 3


def test_batched_equals_row_by_row(episode):
    snaps, speeds, phi, v_bar, _ = episode
    a, b = snaps[5], snaps[40]
    stacked = type(a)(*(torch.cat([getattr(a, f), getattr(b, f)]) for f in a.__dataclass_fields__))
    N = phi.shape[0]
    particles = torch.rand(2, N, 7, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    v = torch.cat([speeds[5], speeds[40]])
    both = driver_log_likelihood(stacked, particles, torch.full((2, N), v_bar), v, CFG, 10.0, 0.02, 0.1)
    one = driver_log_likelihood(a, particles[:1], torch.full((1, N), v_bar), v[:1], CFG, 10.0, 0.02, 0.1)
    two = driver_log_likelihood(b, particles[1:], torch.full((1, N), v_bar), v[1:], CFG, 10.0, 0.02, 0.1)
    assert torch.allclose(both, torch.cat([one, two]), atol=1e-12, rtol=0)


def test_a_driver_with_no_safe_choice_says_nothing_about_its_phi(episode):
    """A leader stopped 1 m ahead: every candidate is unsafe, the driver brakes
    hardest whatever its φ, and every particle gets the same likelihood."""
    snap = episode[0][0]
    others = snap.others.clone()
    others[0, 0, 1] = torch.tensor([snap.state[0, 0, 0] + CFG.vehicle_length + 1.0, snap.state[0, 0, 1], 0.0, 0.0])
    stopped = type(snap)(snap.state, others, snap.others_mask, snap.ok, snap.speed)
    particles = torch.rand(1, 3, 9, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    speed_now = snap.speed + CFG.candidates[0] * 0.1
    ll = driver_log_likelihood(stopped, particles, torch.full((1, 3), 6.0), speed_now, CFG, 10.0, 0.02, 0.1)
    assert torch.allclose(ll[0, 0], ll[0, 0, :1].expand(9))


def test_closed_loop_with_the_driver_model_batched_equals_alone():
    """observation "driver", prior "types" in closed loop (cheap planner): each episode's
    belief in a batch of two is the one it has alone, and it moves off the prior."""
    from torchprobe.config import BeliefConfig, PlannerConfig
    from torchprobe.runner import LoopConfig, run_episodes

    cfg = PlannerConfig(name="probing", iterations=2, guesses=("coast",))
    loop = LoopConfig(belief=BeliefConfig(num_particles=20, observation="driver", prior="types"), settle_time=None)
    both = run_episodes("MC", cfg, seeds=[3, 4], loop=loop, max_steps=25, record=False, dtype=torch.float64)
    for r, seed in zip(both, (3, 4)):
        alone = run_episodes("MC", cfg, seeds=[seed], loop=loop, max_steps=25, record=False, dtype=torch.float64)[0]
        assert np.array_equal(r.phi_mean, alone.phi_mean)
        assert np.array_equal(r.p_defensive, alone.p_defensive)
    moved = np.abs(both[0].p_defensive[-1] - 0.5).max()
    assert moved > 0.2  # 2.5 s of drivers settling to their speeds says something about their type


def test_update_refuses_the_driver_model_without_its_evidence():
    from torchprobe.config import BeliefConfig, ObjectiveConfig
    from torchprobe.runner.belief_update import initial_belief, update_belief
    from torchprobe.types import AgentReference, GaussianMixture

    T = 25
    cfg = BeliefConfig(observation="driver", prior="types", num_particles=10)
    belief = initial_belief(cfg, 1, [torch.Generator().manual_seed(0)], dtype=torch.float64)
    pred = GaussianMixture(torch.zeros(1, 1, 3, T, 2, dtype=torch.float64),
                           torch.eye(2, dtype=torch.float64).expand(1, 1, 3, T, 2, 2).clone(),
                           torch.full((1, 1, 3), 1 / 3, dtype=torch.float64), torch.ones(1, 1, dtype=torch.bool))
    agents = AgentReference(torch.full((1, 1), 6.0, dtype=torch.float64), torch.zeros(1, 1, T, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="driver_evidence"):
        update_belief(belief, pred, agents, torch.zeros(1, T, 2, dtype=torch.float64),
                      torch.zeros(1, 1, 2, dtype=torch.float64), torch.ones(1, 1, dtype=torch.bool), cfg,
                      ObjectiveConfig(), [torch.Generator().manual_seed(1)])
