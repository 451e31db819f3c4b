"""Rainbow's double-Q target and PPO's objective and advantages on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from aquashield.training.nets import Arch
from aquashield.training.ppo import PPO, PPOConfig, RunningNorm, clipped_surrogate, gae
from aquashield.training.rainbow import Rainbow, RainbowConfig, action_gap


class _FixedQ(nn.Module):
    def __init__(self, q):
        super().__init__()
        self.q = torch.as_tensor(q, dtype=torch.float32)

    def forward(self, obs, state=None):
        return self.q[: obs.shape[0]], None


def test_double_q_target_picks_with_online_and_values_with_target():
    agent = Rainbow(Arch.MLP, 1)
    agent.q = _FixedQ([[0.0, 5.0, 1.0, 0, 0, 0, 0], [9.0, 0.0, 0.0, 0, 0, 0, 0]])
    agent.target = _FixedQ([[10.0, 2.0, 30.0, 0, 0, 0, 0], [4.0, 7.0, 0.0, 0, 0, 0, 0]])
    y = agent.td_targets(torch.tensor([1.0, 0.5]), torch.tensor([0.9**3, 0.0]), torch.zeros(2, 17), None)
    # row 0: online argmax is action 1 -> target value 2 (not the target's max 30); row 1 is terminal
    assert y.tolist() == pytest.approx([1.0 + 0.729 * 2.0, 0.5])


def test_action_gap_is_the_distance_to_the_best_action():
    q = torch.tensor([[1.0, 4.0, 2.0, 0, 0, 0, 0], [3.0, -1.0, 0.0, 0, 0, 0, 0]])
    assert action_gap(q, torch.tensor([2, 0])).tolist() == [2.0, 0.0]  # row 1 took its best action


@pytest.mark.parametrize("arch", [Arch.MLP, Arch.LSTM])
def test_advantage_learning_lowers_the_target_by_alpha_times_the_gap(arch, monkeypatch):
    """The update's target is the double-Q target minus alpha (max Q'(s) - Q'(s, a)), with
    the target network at the transition's own state (hand-checked against the nets)."""
    cfg = RainbowConfig(advantage_learning=0.5, learning_starts=10**9, batch=8, history=2 if arch is Arch.LSTM else 0)
    agent = Rainbow(arch, 2, cfg)
    _sail(agent, 12, {0: 5})
    with torch.no_grad():  # make the target network differ from the online one
        for p in agent.target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    seen = {}
    monkeypatch.setattr(agent.replay, "sample", lambda batch, beta: (np.arange(batch), np.ones(batch)))
    monkeypatch.setattr(agent, "_step", lambda idx, w, q_all, target: seen.update(target=target) or 0.0)
    agent.update()
    plain = Rainbow(arch, 2, RainbowConfig(advantage_learning=0.0, learning_starts=10**9, batch=8, history=cfg.history))
    plain.q, plain.target, plain.replay = agent.q, agent.target, agent.replay
    monkeypatch.setattr(plain, "_step", lambda idx, w, q_all, target: seen.update(plain=target) or 0.0)
    plain.update()
    rb, idx = agent.replay, np.arange(8)
    with torch.no_grad():
        # the recurrent Q' at the transition's step comes from the window, whose rebuilt
        # state test_windowed_replay_rebuilds_the_state_the_policy_acted_with checks
        q_now = agent._window_q(idx)[3] if arch is Arch.LSTM else agent.target(torch.as_tensor(rb.obs[idx]))[0]
    gap = action_gap(q_now, torch.as_tensor(rb.action[idx]))
    assert (gap > 0).any()
    assert torch.allclose(seen["target"], seen["plain"] - 0.5 * gap, atol=1e-6)
    with pytest.raises(ValueError, match=r"advantage_learning=1\.0"):
        Rainbow(Arch.MLP, 1, RainbowConfig(advantage_learning=1.0))


def test_epsilon_decays_per_episode_to_its_floor():
    agent = Rainbow(Arch.MLP, 2)
    agent.end_episodes(10)
    assert agent.epsilon == pytest.approx(0.995**10)
    agent.end_episodes(2000)
    assert agent.epsilon == 0.02


def test_gae_matches_a_hand_computation():
    r = np.array([[1.0], [0.0], [2.0]])
    v = np.array([[0.5], [1.0], [0.0]])
    done = np.array([[0.0], [1.0], [0.0]])
    adv, ret = gae(r, v, done, last_value=np.array([3.0]), gamma=0.9, lam=0.8)
    d2 = 2.0 + 0.9 * 3.0 - 0.0          # step 2 bootstraps from the last value
    d1 = 0.0 - 1.0                      # step 1 ends its episode: no bootstrap, no carry
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    assert adv[:, 0].tolist() == pytest.approx([d0 + 0.9 * 0.8 * d1, d1, d2])
    assert np.allclose(ret, adv + v)


def test_clipped_surrogate_clips_only_in_the_improving_direction():
    old = torch.zeros(4)
    new = torch.log(torch.tensor([1.5, 0.5, 1.5, 0.5]))
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    # ratios 1.5, 0.5, 1.5, 0.5 with eps 0.2: min(rA, clip(r)A) = 1.2, 0.5, -1.5, -0.8
    loss = clipped_surrogate(new, old, adv, 0.2)
    assert float(loss) == pytest.approx(-(1.2 + 0.5 - 1.5 - 0.8) / 4)


def test_running_norm_matches_batch_statistics():
    x = np.random.default_rng(0).normal(3.0, 2.0, (1000, 3))
    n = RunningNorm(3, eps=0.0)
    for chunk in np.array_split(x, 7):
        n.update(chunk)
    assert np.allclose(n.mean, x.mean(0)) and np.allclose(n.var, x.var(0))


@pytest.mark.parametrize("cls", [Rainbow, PPO])
def test_begin_episodes_zeroes_only_the_new_episodes_state(cls):
    agent = cls(Arch.LSTM, 3)
    obs = np.random.default_rng(0).random((3, 17)).astype(np.float32)
    agent.act(obs)
    h = agent.state[0].clone()
    assert (h.abs().sum(1) > 0).all()
    agent.begin_episodes(np.array([False, True, False]))
    assert torch.equal(agent.state[0][0], h[0]) and torch.equal(agent.state[0][2], h[2])
    assert float(agent.state[0][1].abs().sum()) == 0.0 and float(agent.state[1][1].abs().sum()) == 0.0


def _exploration_noise(agent: PPO, steps: int, restart_every: int = 0) -> np.ndarray:
    """The standardised exploration noise (steps, envs, 2) of ``agent`` acting on one fixed
    observation (a feed-forward policy's mean is then the same at every step); with
    ``restart_every`` every environment begins an episode that often."""
    obs = np.full((agent.num_envs, 17), 0.5, np.float32)
    with torch.no_grad():
        mean = agent.pi(torch.as_tensor(agent.norm(obs)))[0].numpy()
        std = agent.pi.std().numpy()
    out = []
    for t in range(steps):
        if restart_every and t % restart_every == 0:
            agent.begin_episodes(np.ones(agent.num_envs, bool))
        agent.act(obs)
        out.append((agent._last[1].numpy() - mean) / std)
    return np.asarray(out)


def test_exploration_noise_is_ar1_with_unit_variance_and_fresh_at_episode_starts():
    def lag1(e):
        return np.mean([np.corrcoef(e[:-1, k, j], e[1:, k, j])[0, 1] for k in range(e.shape[1]) for j in range(2)])

    for beta in (0.0, 0.9):
        e = _exploration_noise(PPO(Arch.MLP, 8, PPOConfig(noise_correlation=beta), seed=0), 4000)
        assert abs(e.std() - 1.0) < 0.05 and abs(e.mean()) < 0.1
        assert abs(lag1(e) - beta) < 0.03, (beta, lag1(e))
    # Restarting every step leaves nothing to correlate with: white noise.
    e = _exploration_noise(PPO(Arch.MLP, 8, PPOConfig(noise_correlation=0.9), seed=0), 2000, restart_every=1)
    assert abs(lag1(e)) < 0.03
    with pytest.raises(ValueError, match=r"noise_correlation=1\.0 must lie in"):
        PPOConfig(noise_correlation=1.0)


@pytest.mark.parametrize("astern", [True, False])
def test_ppo_samples_and_its_log_probability_live_in_the_motor_range(astern):
    agent = PPO(Arch.MLP, 64, PPOConfig(astern=astern, log_std_init=0.0), seed=1)
    low, high = (-1.0, 1.0) if astern else (0.0, 1.0)
    obs = np.random.default_rng(0).random((64, 17)).astype(np.float32)
    a = np.concatenate([agent.act(obs) for _ in range(20)])
    assert a.min() == low and a.max() == high  # wide noise: clipped at both ends
    assert (a < 0).any() == astern
    x, raw, logp = agent._last[0], agent._last[1], agent._last[2]
    mean = agent.pi(x)[0]
    std = (high - low) * np.exp(0.0)
    want = (-0.5 * ((raw - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)
    assert torch.allclose(logp, want.detach(), atol=1e-5)


def test_ppo_keeps_its_optimizer_state_when_the_population_changes_the_policy():
    agent = PPO(Arch.MLP, 4, PPOConfig(rollout=8, minibatch=16), seed=0)
    rng = np.random.default_rng(0)
    obs, none = rng.random((4, 17)).astype(np.float32), np.zeros(4, bool)
    for _ in range(8):
        a = agent.act(obs)
        agent.observe(obs, a, rng.random(4), obs, none, none, none)
    moments = {k: v["exp_avg"].clone() for k, v in agent.opt.state_dict()["state"].items()}
    assert moments and all(m.abs().sum() > 0 for m in moments.values())
    agent.policy_changed()
    after = agent.opt.state_dict()["state"]
    assert all(torch.equal(after[k]["exp_avg"], m) for k, m in moments.items())


def _sail(agent: Rainbow, steps: int, ends: dict[int, int], seed: int = 0) -> dict[tuple[int, int], np.ndarray]:
    """Steps ``agent`` through random observations on its environments (episode of env e
    ends at step ``ends[e]``, gymnasium NEXT_STEP autoreset after it, as training runs them)
    and returns the Q values it computed while acting, keyed (env, step)."""
    rng = np.random.default_rng(seed)
    n = agent.num_envs
    fresh, ignore = np.ones(n, bool), np.zeros(n, bool)
    obs = rng.random((n, 17)).astype(np.float32)
    acted = {}
    for t in range(steps):
        agent.begin_episodes(fresh)
        with torch.no_grad():
            q, _ = agent.q(torch.as_tensor(obs), agent.state)
        for e in range(n):
            acted[e, t] = q[e].numpy().copy()
        actions = agent.act(obs)
        nobs = rng.random((n, 17)).astype(np.float32)
        term = np.array([ends.get(e) == t for e in range(n)])
        agent.observe(obs, actions, np.zeros(n), nobs, term, np.zeros(n, bool), ignore)
        fresh, ignore, obs = ignore, term, nobs
    return acted


def test_windowed_replay_rebuilds_the_state_the_policy_acted_with():
    cfg = RainbowConfig(history=4, n_step=3, learning_starts=10**9)
    agent = Rainbow(Arch.LSTM, 2, cfg)
    acted = _sail(agent, 12, {0: 5})  # env 0: an episode of 6 steps, then a new one
    rb = agent.replay
    assert len(rb) > 0 and rb.window == 4 + 3 + 1
    for i in range(len(rb)):
        q_first, q_next, q_target, q_target_first = agent._window_q(np.array([i]))
        # the replayed prediction equals the Q the agent acted on (the network has not changed)
        matches = [k for k, q in acted.items() if np.allclose(q, q_first[0].detach().numpy(), atol=1e-6)]
        assert matches, f"replayed transition {i} matches no acted step"
        assert torch.allclose(q_next, q_target)  # target network is still a copy
        assert torch.allclose(q_first.detach(), q_target_first)
        # the window holds at most 4 earlier steps and never reaches into a finished episode
        env, step = matches[0]
        first = int(rb.window_first[i])
        assert first == min(4, step if env == 1 or step <= 5 else step - 7)


def test_windowed_replay_learns_and_round_trips_its_state():
    cfg = RainbowConfig(history=3, learning_starts=8, batch=4)
    agent = Rainbow(Arch.LSTM, 2, cfg)
    _sail(agent, 20, {1: 9})
    assert agent.updates > 0
    other = Rainbow(Arch.LSTM, 2, cfg)
    other.load_state_dict(agent.state_dict())
    assert np.array_equal(other.replay.window_obs, agent.replay.window_obs)
    assert [len(p) for p in other._past] == [len(p) for p in agent._past]
    with pytest.raises(ValueError, match="history=-1"):
        Rainbow(Arch.LSTM, 1, RainbowConfig(history=-1))
